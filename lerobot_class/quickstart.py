"""The main job on a small embedded default: record demonstrations, pretrain CLASS, build the bank, roll out.

Every stage runs through the real entry points (`record`, `lerobot-train`, `lerobot-eval`). The default task
is the one where a CLASS kNN policy succeeds within minutes of CPU (see the README's imitability table: on
Push-T, retrieval over perfect state keys imitates our expert only with chunks relative to the agent; with the
absolute chunks a class_knn bank holds it reaches 36 %).
Beside CLASS, the same kNN over the untrained encoder (`knn_random`: one step at learning rate 0) shows
what the pretraining bought; it trains and evaluates while CLASS's evaluation runs (its output in
`knn_random.log`).
"""

from __future__ import annotations

import json
import logging
import os
import shutil
import subprocess
import sys
import tempfile
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field, replace
from functools import partial
from pathlib import Path
from typing import Any

logger = logging.getLogger(__name__)


@dataclass(frozen=True)
class Preset:
    """Sizes of one quickstart task, chosen to finish in minutes on 2 CPU cores."""

    episodes: int
    steps: int
    batch_size: int
    eval_episodes: int
    env_args: tuple[str, ...]
    policy_args: tuple[str, ...] = ()
    record_kwargs: dict = field(default_factory=dict)
    # `--head=mlp`: class_mlp on the CLASS checkpoint's encoder, its steps and flags (lerobot-train's).
    head_steps: int = 0
    head_args: tuple[str, ...] = ()


PRESETS: dict[str, Preset] = {
    # 100 FetchPush demos are ~2.5k frames (the expert succeeds in ~25 steps). Keys are the image features
    # alone: with the gripper state in the key, retrieval follows the gripper and ignores the block and goal
    # (25 % vs 15 % success measured here). The paper's k_nn 64, re-planning every 4 steps. A trunk cut after
    # its second stage (stride 8: a 7x7 keypoint grid at the 50x50 crop of 56x56, where the block is ~3 px),
    # batch 32 and quantile 0.05 (~1.5 positives per anchor in the batch), and a memory of the last 2048
    # frames' features in the loss (~100 positives per anchor): 1200 steps reach 36.1 % of 750 episodes over
    # three training seeds, where 1800 steps without the memory reached 36.9 % and 1200 without it 29.5 %
    # (64x64); z a learnt linear map of the keypoints (projection 64, which can express the block's place
    # relative to the gripper and the goal) instead of the keypoints: 41.2 % of 750 (README "The quickstart").
    # 50 evaluation episodes make the two rates comparable; 20 leave a +-10-point noise.
    "fetch_push": Preset(
        episodes=100, steps=1200, batch_size=32, eval_episodes=50, env_args=("--env.type=fetch_push",),
        policy_args=("--policy.resize_shape=[56,56]", "--policy.resnet_stages=2", "--policy.projection_dim=64",
                     "--policy.k_nn=64", "--policy.n_action_steps=4", "--policy.pair_quantile=0.05",
                     "--policy.pair_memory_size=2048", "--policy.use_state_in_keys=false"),
        record_kwargs={"video": False},
        # The paper's MLP head on the frozen CLASS encoder (features computed once per frame), a U-Net a quarter
        # the paper's width. A CPU step is data-bound (~0.7 s: LeRobot reads each frame's 16-action chunk), so 400
        # steps at batch 64 (~10 epochs of 2.5k frames, ~5 min); the loss has flattened by then.
        head_steps=400,
        head_args=("--policy.freeze_encoder=true", "--policy.down_dims=[64,128,256]", "--batch_size=64",
                   "--policy.scheduler_warmup_steps=50"),
    ),
    "pusht": Preset(
        episodes=12, steps=60, batch_size=32, eval_episodes=2,
        env_args=("--env.type=pusht", "--env.observation_height=96", "--env.observation_width=96"),
        policy_args=("--policy.pair_quantile=0.015",),
        head_steps=2, head_args=("--policy.freeze_encoder=true", "--policy.down_dims=[16,32,64]"),
    ),
}  # fmt: skip


def run_entry_point(
    cmd: list[str], log: Path | None = None, threads: int | None = None, env: dict[str, str] | None = None
) -> None:
    """Run one entry point (`lerobot-train`, `lerobot-eval`, ...); `log`: its output goes to that file (a leg
    running beside another), `threads`: its torch threads (two processes on two cores each take one: spinning
    OpenMP threads oversubscribe), `env`: variables set for the command only, over this process's.

    Each command gets a temp folder of its own (`TMPDIR`), removed when it ends: LeRobot 0.6's
    `PreTrainedConfig.from_pretrained` leaves a `tmp*.json` behind every time it loads a checkpoint."""
    with tempfile.TemporaryDirectory(prefix="lerobot_class_run_") as tmp:
        child_env = {**os.environ, **(env or {}), "TMPDIR": tmp}
        if threads is not None:
            child_env["OMP_NUM_THREADS"] = str(threads)
        if log is None:
            logger.info("$ %s", " ".join(cmd))
            subprocess.run(cmd, check=True, env=child_env)
            return
        logger.info("$ %s > %s", " ".join(cmd), log)
        with open(log, "a") as sink:
            proc = subprocess.run(cmd, stdout=sink, stderr=subprocess.STDOUT, env=child_env)
    if proc.returncode != 0:
        name = cmd[2] if cmd[1:2] == ["-m"] else Path(cmd[0]).name
        raise RuntimeError(f"{name} exited with {proc.returncode}; its output is in {log}: {' '.join(cmd)}")


def lerobot_train(
    policy_type: str,
    name: str,
    data: Path,
    repo_id: str,
    out: Path,
    steps: int,
    device: str,
    args: tuple[str, ...],
    save_freq: int | None = None,
    log: Path | None = None,
    threads: int | None = None,
) -> Path:
    """lerobot-train one `policy_type` run of `steps` into `out/name` (a fresh folder) with the flags every
    quickstart run shares and `args`; returns its checkpoints folder. `log` and `threads` as
    `run_entry_point` takes them."""
    train_dir = out / name
    if train_dir.exists():
        shutil.rmtree(train_dir)
    run_entry_point([
        sys.executable, "-m", "lerobot.scripts.lerobot_train", f"--policy.type={policy_type}",
        f"--dataset.repo_id={repo_id}", f"--dataset.root={data}", "--policy.push_to_hub=false",
        f"--policy.device={device}", f"--steps={steps}", f"--save_freq={save_freq or steps}", "--num_workers=0",
        f"--output_dir={train_dir}", f"--log_freq={max(1, steps // 10)}", *args,
    ], log=log, threads=threads)  # fmt: skip
    return train_dir / "checkpoints"


def train(
    name: str,
    data: Path,
    repo_id: str,
    out: Path,
    preset: Preset,
    steps: int,
    device: str,
    backbone_weights: str | None,
    extra: tuple[str, ...] = (),
    save_freq: int | None = None,
    log: Path | None = None,
    threads: int | None = None,
) -> Path:
    """lerobot-train one class_knn run into `out/name` (a fresh folder); returns its checkpoints folder.
    `log` and `threads` as `run_entry_point` takes them."""
    args = (
        f"--policy.pretrained_backbone_weights={backbone_weights or 'null'}",
        f"--batch_size={preset.batch_size}",
        "--policy.scheduler_warmup_steps=50",
        *preset.policy_args,
        *extra,
    )
    return lerobot_train("class_knn", name, data, repo_id, out, steps, device, args, save_freq, log, threads)


def train_head(
    name: str,
    encoder: Path,
    data: Path,
    repo_id: str,
    out: Path,
    preset: Preset,
    device: str,
    steps: int | None = None,
) -> Path:
    """lerobot-train class_mlp on `encoder` (a class_knn checkpoint) into `out/name`; returns its checkpoints."""
    args = (f"--policy.encoder_path={encoder}", *preset.head_args)
    return lerobot_train("class_mlp", name, data, repo_id, out, steps or preset.head_steps, device, args)


def evaluate(
    checkpoint: Path,
    eval_dir: Path,
    preset: Preset,
    eval_episodes: int,
    device: str,
    log: Path | None = None,
    threads: int | None = None,
) -> dict:
    """lerobot-eval a checkpoint's pretrained_model into `eval_dir` (a fresh folder); LeRobot's overall figures.
    `log` and `threads` as `run_entry_point` takes them."""
    if eval_dir.exists():
        shutil.rmtree(eval_dir)
    run_entry_point([
        sys.executable, "-m", "lerobot.scripts.lerobot_eval", f"--policy.path={checkpoint}", *preset.env_args,
        f"--eval.n_episodes={eval_episodes}", "--eval.batch_size=1", f"--policy.device={device}",
        f"--output_dir={eval_dir}",
    ], log=log, threads=threads)  # fmt: skip
    return json.loads((eval_dir / "eval_info.json").read_text())["overall"]


def eval_report(checkpoint: Path, eval_dir: Path, *args: Any, **kwargs: Any) -> dict:
    """`evaluate` (same arguments), then what the quickstart reports of it: the success rate, the first
    videos and the checkpoint's held-out metric."""
    overall = evaluate(checkpoint, eval_dir, *args, **kwargs)
    heldout = checkpoint / "heldout_retrieval.json"
    return {
        "checkpoint": str(checkpoint),
        "success_rate": overall["pc_success"],
        "n_episodes": overall["n_episodes"],
        "videos": overall.get("video_paths", [])[:3],
        "heldout_retrieval": json.loads(heldout.read_text()) if heldout.exists() else None,
    }


def train_and_eval(
    name: str, eval_episodes: int, log: Path | None = None, threads: int | None = None, **train_kwargs: Any
) -> dict:
    """lerobot-train one class_knn run into `out/name` (`train`'s arguments), then lerobot-eval its last checkpoint."""
    checkpoint = train(name, log=log, threads=threads, **train_kwargs) / "last" / "pretrained_model"
    out, preset, device = train_kwargs["out"], train_kwargs["preset"], train_kwargs["device"]
    return eval_report(
        checkpoint, out / f"{name}_eval", preset, eval_episodes, device, log=log, threads=threads
    )


def quickstart(
    task: str = "fetch_push",
    output_dir: str | Path = "outputs/quickstart",
    episodes: int | None = None,
    steps: int | None = None,
    eval_episodes: int | None = None,
    device: str = "cpu",
    backbone_weights: str | None = None,
    baseline: bool = True,
    variant: str | None = None,
    head: str | None = None,
    head_steps: int | None = None,
) -> dict:
    """Record -> pretrain -> bank -> rollout; returns (and prints) CLASS's and knn_random's success rates.

    `variant` (e.g. "dyn_cam") records the demonstrations in that heterogeneous variant (a fresh camera path or
    colours per episode) and evaluates in its env on fresh seeds; the recipe is the fixed preset's. `head="mlp"`
    then fine-tunes class_mlp (the paper's MLP head) on the CLASS encoder for `head_steps` (default: the preset's)
    and evaluates it too."""
    if head not in (None, "mlp"):
        raise ValueError(f"Unknown head {head!r}; valid: ['mlp'] (class_mlp on the CLASS encoder) or none.")
    # Headless rendering for MuJoCo (Fetch, Aloha), here and in the lerobot-train / lerobot-eval it starts.
    os.environ.setdefault("MUJOCO_GL", "egl")
    from .demos.record import record

    if task not in PRESETS:
        raise ValueError(f"No quickstart preset for {task!r}; choose one of {sorted(PRESETS)}.")
    preset = PRESETS[task]
    if variant is not None:
        from .envs.variants import VARIANT_ENV_TYPES

        if (task, variant) not in VARIANT_ENV_TYPES:
            valid = [v for t, v in VARIANT_ENV_TYPES if t == task]
            raise ValueError(
                f"Unknown variant {variant!r} for the {task} quickstart; valid variants: {valid}."
            )
        env_type = f"--env.type={VARIANT_ENV_TYPES[(task, variant)]}"
        preset = replace(
            preset, env_args=(env_type, *(a for a in preset.env_args if not a.startswith("--env.type=")))
        )
    out = Path(output_dir)
    name = f"{task}_{variant}" if variant else task
    data, repo_id = out / f"{name}_demos", f"local/{name}_demos"
    report = record(task, root=data, repo_id=repo_id, num_episodes=episodes or preset.episodes, seed=0,
                    variant=variant, **preset.record_kwargs)  # fmt: skip
    logger.info("Recorded %d expert episodes (%d dropped) into %s", report.recorded, report.dropped, data)
    n_eval = eval_episodes or preset.eval_episodes
    common = dict(data=data, repo_id=repo_id, out=out, preset=preset, device=device,
                  backbone_weights=backbone_weights)  # fmt: skip
    checkpoint = train("class_knn", steps=steps or preset.steps, **common) / "last" / "pretrained_model"
    evaluate_class = partial(eval_report, checkpoint, out / "class_knn_eval", preset, n_eval, device)
    if not baseline:
        result = {"task": task, "variant": variant, "class_knn": evaluate_class()}
    else:
        # The same kNN over the untrained encoder (one step at learning rate 0) trains and evaluates beside
        # CLASS's evaluation: lerobot-eval keeps about one core busy (software rendering, one image a query), so
        # on 2 cores the two legs overlap at a torch thread each. The baseline's output goes to its log.
        log = out / "knn_random.log"
        log.unlink(missing_ok=True)
        logger.info("knn_random (the untrained encoder) runs beside CLASS's evaluation; its log: %s", log)
        with ThreadPoolExecutor(max_workers=2) as legs:
            random_leg = legs.submit(
                train_and_eval, "knn_random", n_eval, steps=1, log=log, threads=1,
                extra=("--policy.optimizer_lr=0", "--policy.heldout_fraction=0"), **common,
            )  # fmt: skip
            class_leg = legs.submit(evaluate_class, threads=1)
            result = {"task": task, "variant": variant, "class_knn": class_leg.result(),
                      "knn_random": random_leg.result()}  # fmt: skip
    if head == "mlp":
        mlp = (
            train_head("class_mlp", checkpoint, data, repo_id, out, preset, device, steps=head_steps)
            / "last"
            / "pretrained_model"
        )
        result["class_mlp"] = eval_report(mlp, out / "class_mlp_eval", preset, n_eval, device)
    summary = {
        "task": task,
        "variant": variant,
        "class_knn_success_%": result["class_knn"]["success_rate"],
        "knn_random_success_%": result.get("knn_random", {}).get("success_rate"),
        **({"class_mlp_success_%": result["class_mlp"]["success_rate"]} if head else {}),
        "eval_episodes": n_eval,
        "videos": result["class_knn"]["videos"],
        "checkpoint": result["class_knn"]["checkpoint"],
    }
    print(json.dumps(summary, indent=2))
    (out / "quickstart_result.json").write_text(json.dumps(result, indent=2))
    return result
