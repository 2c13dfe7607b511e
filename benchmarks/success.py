"""Success rates in the protocol of the paper's Table 1, on the project's own tasks.

For each task x method x seed: train with the real `lerobot-train`, evaluate every saved checkpoint with
the real `lerobot-eval`, and report the maximum and the final success rate (mean over seeds). Methods:

- `class_knn`     CLASS pretraining, kNN acting (non-parametric)
- `knn_random`    the same kNN over a random, untrained encoder (lr 0: the encoder never moves)
- `knn_imagenet`  kNN over the ImageNet encoder (needs the weights; skipped when they cannot be fetched)
- `class_dp`      Diffusion Policy fine-tuned from the CLASS encoder (class_diffusion)
- `dp`            LeRobot's Diffusion Policy from ImageNet (from random init when offline)
- `class_mlp`     the paper's MLP head (class_mlp) fine-tuned with the CLASS encoder; its row `class_mlp_knn` is
                  the kNN over its fine-tuned encoder (class_knn's acting settings, as the paper reports both)
- `mlp`           the same head and encoder architecture from random init (behaviour cloning), with `mlp_knn`
- `dp_5x`, `mlp_5x` the from-scratch heads again at 5x the head steps (the reference code trains from scratch for
                  100 epochs against 20 after CLASS): the comparison is not against an unconverged baseline
- `oracle`        the ceiling: the same kNN over privileged simulator state (`benchmarks/imitability.py`) on
                  the same demonstrations and the same evaluation seeds

Scales: `cpu-small` (a real number in under 30 minutes on 2 CPU cores: low-resolution Push-T, few
steps, 10 evaluation episodes), `cpu` (<= 90 minutes per task on 2 CPU cores: Aloha transfer-cube from 50
demonstrations rendered flat (no shadows, no anti-aliasing) at 120x160, 3000 steps of a 2-stage trunk and
tau_nn 0.0025 (the lowest held-out retrieval error; `--render=stock` for the stock look), Push-T from 206
with 6000 steps of a 3-stage trunk at batch 128 and a 4096-frame memory of earlier frames in the loss
(`pair_memory_size`);
50 evaluation episodes for the final checkpoint, every parametric head (class_dp, dp, class_mlp, mlp) trained for the same
number of steps: those Diffusion Policy fits in the wall-clock time CLASS took) and `gpu-full` (the paper's settings on one
GPU: 50 evaluation episodes, 3 seeds, all tasks). `--tiny` is a smoke configuration for tests. Writes
`results.csv`, `results.md` and `success_vs_step.png` into `--out-dir`.
"""

from __future__ import annotations

import argparse
import csv
import json
import logging
import os
import re
import shutil
import sys
import time
from dataclasses import dataclass, field, replace
from functools import partial
from pathlib import Path

from common import machine

from lerobot_class.policies.class_mlp.configuration_class_mlp import ENCODER_FIELDS
from lerobot_class.quickstart import PRESETS

logger = logging.getLogger("benchmarks.success")
BIN = Path(sys.executable).parent


@dataclass(frozen=True)
class Scale:
    tasks: tuple[str, ...]
    methods: tuple[str, ...]
    seeds: tuple[int, ...]
    episodes: dict[str, int]
    steps: int
    dp_steps: int
    evals: int  # checkpoints evaluated during training (the last one is the final value)
    eval_episodes: int
    batch_size: int
    image: list[int] | dict[str, list[int]] | None  # the encoder's input (H, W), or per task family
    keypoints: int
    dp_down_dims: list[int] | None
    dp_inference_steps: int
    max_episode_steps: dict[str, int] = field(default_factory=dict)
    device: str = "cpu"
    driver: str = "expert"  # "random" only for the smoke configuration
    record_image: dict[str, tuple[int, int]] = field(default_factory=dict)  # render size per task family
    video: bool = True  # False: PNG frames (a CPU training step decodes them in ms)
    # Render-only env settings per family, for recording and evaluation alike (Aloha: shadow_size, multisamples).
    render: dict[str, dict[str, int]] = field(default_factory=dict)
    knn_args: dict[str, tuple[str, ...]] = field(default_factory=dict)  # extra class_knn flags per family
    # k_nn per family for the kNN methods and the oracle alike (default 64, the paper's). Push-T's smooth expert
    # is multimodal at a state: averaging 64 neighbours stalls the agent (0 %), the nearest one does not.
    k_nn: dict[str, int] = field(default_factory=dict)
    # tau_nn per family for the kNN methods and the oracle alike (default PAPER_TAU's). Acting settings only:
    # the encoder trains the same whatever they are.
    tau_nn: dict[str, float] = field(default_factory=dict)
    # Episodes at the checkpoints before the last (None: eval_episodes).
    curve_eval_episodes: int | None = None
    # DP trains for the wall-clock seconds class_knn took (its steps from a short timing run).
    dp_equal_time: bool = False
    # Scale fields that differ for one task family (e.g. {"aloha": {"steps": 3000}}): see `for_family`.
    family_overrides: dict[str, dict] = field(default_factory=dict)

    def for_family(self, family: str) -> Scale:
        """This scale as it applies to one task family's runs."""
        return replace(self, **self.family_overrides.get(family, {}))

    def image_for(self, family: str) -> list[int] | None:
        return self.image.get(family) if isinstance(self.image, dict) else self.image

    def tau_for(self, family: str, hetero: bool = False) -> float:
        return self.tau_nn.get(family, PAPER_TAU.get(family, (0.01, 0.02))[1 if hetero else 0])


PAPER_K = {"pusht": 0.015}  # pair_quantile per task family; 0.025 otherwise
PAPER_TAU = {"pusht": (0.001, 0.002)}  # tau_nn (fixed, heterogeneous); (0.01, 0.02) otherwise

# MetaWorld: one encoder and one bank over several MT10 tasks (one dataset, each episode tagged with its task),
# evaluated per task by lerobot-eval. Three tasks at the cpu scale, a budget of ~25 min on 2 cores for recording,
# training and evaluating class_knn, knn_random and the oracle: reach (no object), push (an object to a goal) and
# drawer-close (an articulated object), whose scripted policies succeed 50/50 within 80 steps (docs/metaworld.md).
METAWORLD_TASKS = "reach-v3,push-v3,drawer-close-v3"

# task name -> (recording task, variant, lerobot-eval env args)
TASKS = {
    "pusht": (
        "pusht",
        None,
        ["--env.type=pusht", "--env.observation_height=96", "--env.observation_width=96"],
    ),
    "pusht_rand_color": ("pusht", "rand_color", ["--env.type=pusht_rand_color"]),
    "aloha": ("aloha_transfer_cube", None, ["--env.type=aloha_fast", "--env.task=AlohaTransferCube-v0"]),
    "aloha_dyn_cam": ("aloha_transfer_cube", "dyn_cam", ["--env.type=aloha_dyn_cam"]),
    "fetch_push": ("fetch_push", None, ["--env.type=fetch_push"]),
    "fetch_push_dyn_cam": ("fetch_push", "dyn_cam", ["--env.type=fetch_push_dyn_cam"]),
    "metaworld": (f"metaworld/{METAWORLD_TASKS}", None, ["--env.type=metaworld_fast", f"--env.task={METAWORLD_TASKS}"]),
    "metaworld_dyn_cam": (f"metaworld/{METAWORLD_TASKS}", "dyn_cam",
                          ["--env.type=metaworld_dyn_cam", f"--env.task={METAWORLD_TASKS}"]),
}  # fmt: skip
# The paper's heterogeneous setting of each fixed task (`--setting heterogeneous`): demonstrations recorded with a
# fresh camera path or colours per episode, evaluated on seeds whose draws were never recorded.
HETEROGENEOUS = {
    "pusht": "pusht_rand_color",
    "aloha": "aloha_dyn_cam",
    "fetch_push": "fetch_push_dyn_cam",
    "metaworld": "metaworld_dyn_cam",
}
SETTINGS = ("fixed", "heterogeneous", "both")
ALL_METHODS = ("class_knn", "knn_random", "knn_imagenet", "class_dp", "dp", "class_mlp", "mlp", "dp_5x", "mlp_5x",
               "oracle")  # fmt: skip
# Parametric heads: all train for the same head steps (x FROM_SCRATCH_FACTOR for the `_5x` rows).
PARAMETRIC = ("class_dp", "dp", "class_mlp", "mlp", "dp_5x", "mlp_5x")
FROM_SCRATCH_FACTOR = 5
# The rows of the table, in order: each class_mlp-type run also gives the kNN over its fine-tuned encoder.
ROW_METHODS = ("class_knn", "knn_random", "knn_imagenet", "class_dp", "dp", "dp_5x", "class_mlp", "class_mlp_knn",
               "mlp", "mlp_knn", "mlp_5x", "mlp_5x_knn", "oracle")  # fmt: skip
# Push-T recording driver -> the imitability benchmark's expert of the same demonstrations.
ORACLE_EXPERT = {"expert": "smooth", "smooth": "smooth", "planner": "planner", "feedback": "feedback"}

# Aloha without shadows or anti-aliasing: ~4x the steps/s of software rendering (benchmarks/aloha_render.py).
FLAT_RENDER = {"shadow_size": 0, "multisamples": 0}
RENDERS = {"stock": {}, "flat": FLAT_RENDER}

# FetchPush at the cpu scale is the quickstart's preset (its resize is the scale's `image`; its pair quantile
# 0.05 rides here, after the scale's paper K, and wins).
FETCH_KNN_ARGS = tuple(
    a for a in PRESETS["fetch_push"].policy_args if not a.startswith("--policy.resize_shape")
)

SCALES = {
    "cpu-small": Scale(
        tasks=("pusht",), methods=("class_knn", "knn_random", "knn_imagenet", "class_dp", "dp"), seeds=(0,),
        episodes={"pusht": 30}, steps=800, dp_steps=400, evals=2, eval_episodes=10, batch_size=64,
        image=[48, 48], keypoints=16, dp_down_dims=[64, 128, 256], dp_inference_steps=10,
    ),
    "cpu": Scale(
        tasks=("aloha", "pusht"), methods=("class_knn", "knn_random", "oracle", "dp"), seeds=(0,),
        episodes={"aloha": 50, "pusht": 206, "fetch_push": 100, "metaworld": 150}, steps=2000, dp_steps=0, evals=2, eval_episodes=50,
        batch_size=64, image={"aloha": [72, 96], "pusht": [64, 64], "fetch_push": [56, 56], "metaworld": [96, 96]},
        keypoints=32,
        dp_down_dims=[64, 128, 256],
        dp_inference_steps=10, record_image={"aloha": (120, 160), "metaworld": (96, 96)}, video=False,
        render={"aloha": FLAT_RENDER, "metaworld": FLAT_RENDER},
        # MetaWorld: 150 steps (2x its experts' longest success here) instead of LeRobot's 500 bounds a failed
        # evaluation episode's cost; flat 96x96 frames step ~7x as fast as the stock 480x480 ones, and show the
        # 2 cm goal marker as 5-9 pixels (64x64: 2-3, at the edge of what a crop and noise leave).
        max_episode_steps={"metaworld": 150},
        knn_args={"aloha": ("--policy.use_state_in_keys=false", "--policy.resnet_stages=2"),
                  "pusht": ("--policy.pair_memory_size=4096", "--policy.resnet_stages=3"),
                  "fetch_push": FETCH_KNN_ARGS}, k_nn={"pusht": 1},
        tau_nn={"aloha": 0.0025}, curve_eval_episodes=10, dp_equal_time=True,
        family_overrides={"aloha": {"steps": 3000, "evals": 1}, "pusht": {"steps": 6000, "batch_size": 128},
                          "fetch_push": {"steps": 1200, "batch_size": 32, "evals": 1},
                          # 3 tasks x 50 demos, 20 evaluation episodes per task (lerobot-eval's n_episodes is per task)
                          "metaworld": {"steps": 1500, "evals": 1, "eval_episodes": 20,
                                        "methods": ("class_knn", "knn_random", "oracle")}},
    ),
    "gpu-full": Scale(
        tasks=tuple(TASKS), methods=ALL_METHODS, seeds=(0, 1, 2),
        episodes={"pusht": 206, "aloha": 100, "fetch_push": 100, "metaworld": 500}, steps=50_000, dp_steps=100_000, evals=10,
        eval_episodes=50, batch_size=160, image=None, keypoints=32, dp_down_dims=None, dp_inference_steps=16,
        device="cuda",
    ),
    "tiny": Scale(
        tasks=("pusht",), methods=("class_knn", "knn_random", "class_dp", "oracle"), seeds=(0,),
        episodes={"pusht": 2, "metaworld": 2}, steps=2, dp_steps=2, evals=1, eval_episodes=1, batch_size=8,
        image=[48, 48], keypoints=8, dp_down_dims=[16, 32, 64], dp_inference_steps=2,
        max_episode_steps={"pusht": 8, "metaworld": 8}, driver="random",
        # `--tiny --tasks metaworld`: 2 random-walk episodes of 8 steps at 48x48 flat, 1 episode per task.
        record_image={"metaworld": (48, 48)}, render={"metaworld": FLAT_RENDER},
    ),
}  # fmt: skip


def run(cmd: list[str], log: Path) -> None:
    """One entry point, offline unless the caller says otherwise, its output appended to `log` (the quickstart's
    runner: its own temp folder, so LeRobot's checkpoint loads leave no `tmp*.json` in /tmp)."""
    from lerobot_class.quickstart import run_entry_point

    run_entry_point(cmd, log=log, env={"HF_HUB_OFFLINE": os.environ.get("HF_HUB_OFFLINE", "1")})


def imagenet_available() -> bool:
    import torchvision

    try:
        torchvision.models.resnet18(weights="ResNet18_Weights.IMAGENET1K_V1")
        return True
    except Exception:
        return False


def _family(task: str) -> str:
    """The task a variant belongs to (aloha_dyn_cam -> aloha): the key of the per-family settings."""
    return task.split("_dyn")[0].split("_rand")[0]


def dataset_for(task: str, scale: Scale, out: Path, mirror: bool = False) -> tuple[str, Path]:
    """The task's recorded dataset (resumed if present); with `mirror` (Push-T), that doubled by its twins."""
    from lerobot_class.demos.record import record

    rec_task, variant, _ = TASKS[task]
    family = _family(task)
    n = scale.episodes.get(family, scale.episodes.get(task, 20))
    root = out / "datasets" / task
    repo_id = f"local/bench_{task}"
    record(rec_task, root=root, repo_id=repo_id, num_episodes=n, seed=RECORD_SEED, variant=variant,
           max_steps=scale.max_episode_steps.get(family), driver=scale.driver, progress=False,
           image_size=scale.record_image.get(family), video=scale.video,
           render=scale.render.get(family))  # fmt: skip
    if not mirror:
        return repo_id, root
    from lerobot_class.demos.pusht_mirror import mirror_dataset

    if rec_task != "pusht":
        raise ValueError(f"--mirror is Push-T's symmetry; {task} has none.")
    mirror_root = out / "datasets" / f"{task}_mirror"
    if not mirror_root.exists():  # it appears whole or not at all
        mirror_dataset(repo_id, root, f"{repo_id}_mirror", mirror_root, progress=False)
    return f"{repo_id}_mirror", mirror_root


def oracle(task: str, scale: Scale, seed: int, mirror: bool = False,
           per_task: dict[str, tuple[float, float]] | None = None) -> tuple[float, float]:  # fmt: skip
    """(success %, mean best reward) of the state-key kNN on the demonstrations the image methods train on
    (with `mirror`, also on their Push-T mirror twins, as the image methods then are). A multi-task MetaWorld
    bank is evaluated per task, on each task's evaluation seeds as lerobot-eval runs them, into `per_task`."""
    import imitability

    family = _family(task)
    name = TASKS[task][0]
    state_task = imitability.make_task(name, ORACLE_EXPERT.get(scale.driver) if name == "pusht" else None)
    demos = imitability.record_demos(state_task, scale.episodes[family], dart=0.0, seed=RECORD_SEED)
    if mirror:
        demos = demos.with_mirror_twins(state_task)
    bank = imitability.OracleBank.build(demos, chunk=16)
    evaluate_one = partial(imitability.evaluate_oracle, state_task, bank, scale.eval_episodes,
                           k=scale.k_nn.get(family, 64), tau=scale.tau_for(family), n_action_steps=16,
                           first_seed=EVAL_SEED + seed)  # fmt: skip
    if isinstance(state_task, imitability.MetaWorldTask):
        # lerobot-eval's horizon
        state_task.max_steps = scale.max_episode_steps.get(family, state_task.max_steps)
        results = {}
        for name in state_task.tasks:
            state_task.eval_task = name
            results[name] = evaluate_one()
        if per_task is not None:
            per_task.update({name: (100.0 * r, b) for name, (r, b) in results.items()})
        rate, best = (sum(r[i] for r in results.values()) / len(results) for i in (0, 1))
    else:
        rate, best = evaluate_one()
    return 100.0 * rate, best * state_task.reward_scale  # in the env's reward units, as lerobot-eval reports


def dp_steps_for(seconds: float, task: str, scale: Scale, seed: int, repo_id: str, root: Path, out: Path,
                 weights: str) -> int:  # fmt: skip
    """Diffusion Policy steps that fit in `seconds`, from a short timing run's update + data time per step."""
    probe = replace(scale, dp_steps=40, evals=1)
    log = out / "dp_timing.log"
    log.unlink(missing_ok=True)
    timing_dir = out / "runs" / f"{task}-dp-timing"
    shutil.rmtree(timing_dir, ignore_errors=True)
    run(train_args("dp", task, probe, seed, repo_id, root, timing_dir, None, weights), log)
    times = [float(a) + float(b) for a, b in re.findall(r"updt_s:([\d.]+) data_s:([\d.]+)", log.read_text())]
    if len(times) < 2:
        raise RuntimeError(f"no step timings (updt_s / data_s) in the DP timing run's log {log}")
    per_step = sum(times[1:]) / (len(times) - 1)  # the first log line includes warm-up
    return max(1, int(seconds / per_step))


RECORD_SEED = 10_000  # demonstrations use seeds from here on
EVAL_SEED = 1_000  # evaluation episodes use seeds EVAL_SEED + seed, + 1, ...


def train_args(method: str, task: str, scale: Scale, seed: int, repo_id: str, root: Path, run_dir: Path,
               encoder: Path | None, weights: str) -> list[str]:  # fmt: skip
    family = _family(task)
    hetero = task != family
    base = method.removesuffix("_5x")
    steps = scale.steps
    if method in PARAMETRIC:
        steps = scale.dp_steps * (FROM_SCRATCH_FACTOR if method != base else 1)
    if method in ("knn_random", "knn_imagenet", "knn_head"):
        steps = 1
    save_freq = max(
        1, -(-steps // scale.evals)
    )  # ceil: the last checkpoint is the final step, not one before it
    common = [
        f"--dataset.repo_id={repo_id}", f"--dataset.root={root}", "--policy.push_to_hub=false",
        f"--policy.device={scale.device}", f"--batch_size={scale.batch_size}", f"--steps={steps}",
        f"--save_freq={save_freq}", f"--seed={seed}", f"--output_dir={run_dir}", "--num_workers=0",
        f"--log_freq={max(1, steps // 10)}",
    ]  # fmt: skip
    if method.startswith("class_knn") or method.startswith("knn"):
        tau = scale.tau_for(family, hetero)
        args = [
            "--policy.type=class_knn", f"--policy.pair_quantile={PAPER_K.get(family, 0.025)}",
            f"--policy.tau_nn={tau}", f"--policy.spatial_softmax_num_keypoints={scale.keypoints}",
            f"--policy.pretrained_backbone_weights={weights if method == 'knn_imagenet' else 'null'}",
        ]  # fmt: skip
        if scale.device == "cuda" and method == "class_knn":
            args[-1] = f"--policy.pretrained_backbone_weights={weights}"
        if method != "class_knn":
            args.append("--policy.optimizer_lr=0")  # the encoder never moves: kNN on the initial encoder
        if method == "knn_head":  # ... which is a head's fine-tuned encoder
            args.append(f"--policy.encoder_path={encoder}")
        if image := scale.image_for(family):
            args.append(f"--policy.resize_shape=[{image[0]},{image[1]}]")
        args += scale.knn_args.get(family, ())
        if family in scale.k_nn:
            args.append(f"--policy.k_nn={scale.k_nn[family]}")
        if scale.steps < 500:
            args.append(f"--policy.scheduler_warmup_steps={max(1, scale.steps // 10)}")
    elif base in ("class_mlp", "mlp"):
        args = ["--policy.type=class_mlp", f"--policy.scheduler_warmup_steps={min(500, max(1, steps // 8))}"]
        if base == "class_mlp":  # the encoder's architecture and image size come from its spec
            args.append(f"--policy.encoder_path={encoder}")
        else:  # class_knn's encoder architecture, from random init; a from-scratch encoder learns at the head's rate
            args += ["--policy.encoder_lr=1e-4", f"--policy.pretrained_backbone_weights={weights}",
                     f"--policy.spatial_softmax_num_keypoints={scale.keypoints}"]  # fmt: skip
            args += [a for a in scale.knn_args.get(family, ()) if _flag_name(a) in ENCODER_FIELDS]
            if image := scale.image_for(family):
                args.append(f"--policy.resize_shape=[{image[0]},{image[1]}]")
        if scale.dp_down_dims:
            args.append(f"--policy.down_dims=[{','.join(map(str, scale.dp_down_dims))}]")
    else:
        args = [f"--policy.num_inference_steps={scale.dp_inference_steps}"]
        if method == "class_dp":
            args += ["--policy.type=class_diffusion", f"--policy.encoder_path={encoder}"]
        else:
            args += ["--policy.type=diffusion", "--policy.noise_scheduler_type=DDIM", "--policy.n_obs_steps=1",
                     "--policy.horizon=16", "--policy.n_action_steps=12",
                     # GroupNorm (DP's default) from scratch; BatchNorm only under ImageNet weights, as LeRobot requires
                     f"--policy.use_group_norm={str(weights == 'null').lower()}",
                     f"--policy.pretrained_backbone_weights={weights}"]  # fmt: skip
            if image := scale.image_for(family):
                crop = [round(0.9 * x) for x in image]
                args += [f"--policy.resize_shape=[{image[0]},{image[1]}]",
                         f"--policy.crop_shape=[{crop[0]},{crop[1]}]"]  # fmt: skip
        if scale.dp_down_dims:
            args.append(f"--policy.down_dims=[{','.join(map(str, scale.dp_down_dims))}]")
    return [str(BIN / "lerobot-train"), *args, *common]


def _flag_name(flag: str) -> str:
    """`--policy.resnet_stages=2` -> `resnet_stages`."""
    return flag.split("=", 1)[0].removeprefix("--policy.")


def env_flags(task: str, scale: Scale) -> list[str]:
    """lerobot-eval's `--env.*` flags for `task`: its env type, and the size and render it was recorded with."""
    family = _family(task)
    flags = list(TASKS[task][2])
    if family in scale.max_episode_steps:
        flags.append(f"--env.episode_length={scale.max_episode_steps[family]}")
    if size := scale.record_image.get(family):
        flags += [f"--env.observation_height={size[0]}", f"--env.observation_width={size[1]}"]
    return flags + [f"--env.{k}={v}" for k, v in scale.render.get(family, {}).items()]


def per_task_rows(eval_dir: Path, row: dict) -> list[dict]:
    """`row` per task of a multi-task env (`<task>:<env task>`), from lerobot-eval's per-group results."""
    groups = json.loads((eval_dir / "eval_info.json").read_text()).get("per_group", {})
    if len(groups) < 2:
        return []
    return [{**row, "task": f"{row['task']}:{name}", "success": float(g["pc_success"]),
             "max_reward": float(g["avg_max_reward"])} for name, g in groups.items()]  # fmt: skip


def evaluate(ckpt: Path, task: str, scale: Scale, seed: int, out: Path, log: Path,
             episodes: int | None = None) -> tuple[float, float]:  # fmt: skip
    """(success %, mean over episodes of the episode's max reward: Push-T's best goal coverage)."""
    run([
        str(BIN / "lerobot-eval"), f"--policy.path={ckpt}", *env_flags(task, scale),
        f"--eval.n_episodes={episodes or scale.eval_episodes}", "--eval.batch_size=1",
        f"--policy.device={scale.device}", f"--seed={EVAL_SEED + seed}", f"--output_dir={out}",
    ], log)  # fmt: skip
    overall = json.loads((out / "eval_info.json").read_text())["overall"]
    return float(overall["pc_success"]), float(overall["avg_max_reward"])


def head_knn(name: str, head_ckpt: Path, task: str, scale: Scale, seed: int, repo_id: str, root: Path, out: Path,
             log: Path, weights: str, fields: dict) -> dict:  # fmt: skip
    """The row of the kNN over a head's fine-tuned encoder: class_knn's acting settings and bank over the
    training dataset, the encoder the head's final checkpoint (`lerobot-train` at lr 0, as knn_random)."""
    run_dir = out / "runs" / f"{task}-{name}-s{seed}"
    if run_dir.exists():
        shutil.rmtree(run_dir)
    encoder = head_ckpt / "pretrained_model"
    run(train_args("knn_head", task, scale, seed, repo_id, root, run_dir, encoder, weights), log)
    knn = run_dir / "checkpoints" / "last" / "pretrained_model"
    succ, reward = evaluate(knn, task, scale, seed, run_dir / f"eval_{head_ckpt.name}", log)
    note = fields["note"] + "kNN over its fine-tuned encoder"
    return {"task": task, "method": name, "seed": seed, "step": int(head_ckpt.name), "success": succ,
            "max_reward": reward, **fields, "note": note}  # fmt: skip


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--scale", choices=sorted(SCALES), default="cpu-small")
    parser.add_argument("--tiny", action="store_true", help="smoke configuration (same as --scale tiny)")
    parser.add_argument("--tasks", nargs="+", default=None, choices=sorted(TASKS))
    parser.add_argument("--methods", nargs="+", default=None, choices=ALL_METHODS)
    parser.add_argument("--setting", choices=SETTINGS, default="fixed",
                        help="heterogeneous: each fixed task in --tasks runs as its variant (Dyn-Cam, Rand-Color) "
                             "with the fixed task's recipe; both: the fixed task and its variant")  # fmt: skip
    parser.add_argument("--seeds", nargs="+", type=int, default=None)
    parser.add_argument("--out-dir", type=Path, default=Path("outputs/benchmarks/success"))
    parser.add_argument("--device", default=None)
    parser.add_argument("--steps", type=int, default=None, help="pretraining steps (default: the scale's)")
    parser.add_argument(
        "--evals", type=int, default=None, help="checkpoints evaluated (default: the scale's)"
    )
    parser.add_argument("--eval-episodes", type=int, default=None, help="episodes at the final checkpoint")
    parser.add_argument("--mirror", action="store_true",
                        help="Push-T: every method learns from the demonstrations and their mirror twins")  # fmt: skip
    parser.add_argument("--dp-seconds", type=float, default=None,
                        help="DP's wall-clock training budget (default: the time class_knn took in this run)")  # fmt: skip
    parser.add_argument("--head-steps", type=int, default=None,
                        help="steps of every parametric head (x5 for the _5x rows; default: the scale's, or DP's at "
                             "class_knn's wall clock)")  # fmt: skip
    parser.add_argument("--render", choices=sorted(RENDERS), default=None,
                        help="Aloha's renderer, recorded and evaluated alike: flat (no shadows, no anti-aliasing: "
                             "~4x the steps/s of software rendering) or stock (default: the scale's)")  # fmt: skip
    parser.add_argument("--knn-flag", action="append", default=[],
                        help="an extra lerobot-train flag for class_knn and knn_random, after the scale's "
                             "(e.g. --knn-flag=--policy.resnet_stages=2); repeatable")  # fmt: skip
    return parser


def scale_from_args(args: argparse.Namespace) -> Scale:
    """The chosen scale with the command line's overrides applied."""
    scale = SCALES["tiny" if args.tiny else args.scale]
    scale = replace(scale, **{k: tuple(v) for k, v in (("tasks", args.tasks), ("methods", args.methods),
                                                         ("seeds", args.seeds)) if v})  # fmt: skip
    if args.setting != "fixed":
        fixed = [t for t in scale.tasks if t in HETEROGENEOUS]
        if len(fixed) != len(scale.tasks):
            raise SystemExit(f"--setting {args.setting} takes the fixed tasks {sorted(HETEROGENEOUS)} in --tasks "
                             f"(their variants follow), got {list(scale.tasks)}.")  # fmt: skip
        variants = tuple(HETEROGENEOUS[t] for t in fixed)
        scale = replace(scale, tasks=variants if args.setting == "heterogeneous" else (*fixed, *variants))
    overrides = {
        "device": args.device,
        "steps": args.steps,
        "evals": args.evals,
        "eval_episodes": args.eval_episodes,
    }
    given = {k: v for k, v in overrides.items() if v is not None}
    family_overrides = {
        f: {k: v for k, v in o.items() if k not in given and not (k == "methods" and args.methods)}
        for f, o in scale.family_overrides.items()
    }
    scale = replace(scale, **given, family_overrides=family_overrides)  # the command line beats the scale
    if args.render is not None:
        scale = replace(scale, render={**scale.render, "aloha": RENDERS[args.render]})
    if args.knn_flag:
        families = {_family(t) for t in scale.tasks}
        knn_args = {f: (*scale.knn_args.get(f, ()), *args.knn_flag) for f in families}
        scale = replace(scale, knn_args={**scale.knn_args, **knn_args})
    return scale


def main(argv: list[str] | None = None) -> int:
    # Headless MuJoCo for the in-process recording (Aloha, Fetch) and the lerobot-train / lerobot-eval runs it
    # starts, as the lerobot-class CLI does: without a backend, recording fails with "gladLoadGL error".
    os.environ.setdefault("MUJOCO_GL", "egl")
    args = build_parser().parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(message)s")
    scale = scale_from_args(args)
    out = args.out_dir
    out.mkdir(parents=True, exist_ok=True)
    log = out / "commands.log"
    weights = "ResNet18_Weights.IMAGENET1K_V1" if imagenet_available() else "null"
    t0 = time.time()
    rows: list[dict] = []
    task_minutes: dict[str, float] = {}
    base_scale = scale
    for task in base_scale.tasks:
        scale = base_scale.for_family(_family(task))
        t_task = time.time()
        repo_id, root = dataset_for(task, scale, out, args.mirror)
        for seed in scale.seeds:
            encoder, knn_seconds, knn_train_s, head_steps = None, args.dp_seconds, 0.0, args.head_steps
            for method in scale.methods:
                if method == "oracle":
                    per_task: dict[str, tuple[float, float]] = {}
                    succ, reward = oracle(task, scale, seed, args.mirror, per_task)
                    note = "state keys (imitability.py)" + ("; mirror twins" if args.mirror else "")
                    rows.append({"task": task, "method": method, "seed": seed, "step": 0, "success": succ,
                                 "max_reward": reward, "train_min": 0.0, "note": note})  # fmt: skip
                    rows += [{**rows[-1], "task": f"{task}:{name}", "success": s, "max_reward": r}
                             for name, (s, r) in per_task.items()]  # fmt: skip
                    write_outputs(rows, scale, out, time.time() - t0)
                    continue
                if method == "knn_imagenet" and weights == "null":
                    logger.info("skipping knn_imagenet: ImageNet weights cannot be fetched here")
                    rows.append({"task": task, "method": method, "seed": seed, "step": None, "success": None,
                                 "max_reward": None, "train_min": None, "note": "ImageNet weights unavailable"})  # fmt: skip
                    continue
                run_dir = out / "runs" / f"{task}-{method}-s{seed}"
                if run_dir.exists():
                    shutil.rmtree(run_dir)
                on_class = method in ("class_dp", "class_mlp")
                if on_class and encoder is None:
                    raise RuntimeError(f"{method} needs class_knn earlier in --methods (its encoder).")
                run_scale, note = scale, ("mirror twins; " if args.mirror else "")
                if method in PARAMETRIC:
                    # Every head the same steps: --head-steps, DP's at equal wall clock, or the scale's.
                    if head_steps is None:
                        head_steps = scale.dp_steps
                        if scale.dp_equal_time:
                            if knn_seconds is None:
                                raise RuntimeError(f"{method} at DP's equal wall-clock steps needs class_knn earlier "
                                                   "in --methods (or --dp-seconds).")  # fmt: skip
                            head_steps = dp_steps_for(
                                knn_seconds, task, scale, seed, repo_id, root, out, weights
                            )
                    run_scale = replace(scale, dp_steps=head_steps)
                    steps = head_steps * (FROM_SCRATCH_FACTOR if method.endswith("_5x") else 1)
                    note += f"{steps} head steps" + (
                        f" (DP's in {knn_seconds / 60:.0f} min); "
                        if scale.dp_equal_time and args.head_steps is None
                        else "; "
                    )
                if method.startswith("dp") and weights == "null":
                    note += "random init (ImageNet unavailable)"
                t_train = time.time()
                run(train_args(method, task, run_scale, seed, repo_id, root, run_dir, encoder, weights), log)
                train_s = time.time() - t_train
                if method == "class_knn":
                    knn_train_s = train_s
                    if args.dp_seconds is None:
                        knn_seconds = train_s
                # A CLASS head's wall clock includes the CLASS pretraining it starts from.
                train_min = (train_s + (knn_train_s if on_class else 0.0)) / 60
                ckpts = sorted(p for p in (run_dir / "checkpoints").iterdir() if p.name != "last")
                for ck in ckpts:
                    final = ck == ckpts[-1]
                    episodes = scale.eval_episodes if final else scale.curve_eval_episodes
                    succ, reward = evaluate(
                        ck / "pretrained_model", task, scale, seed, run_dir / f"eval_{ck.name}", log, episodes
                    )
                    rows.append({"task": task, "method": method, "seed": seed, "step": int(ck.name),
                                 "success": succ, "max_reward": reward, "train_min": train_min,
                                 "note": note})  # fmt: skip
                    rows += per_task_rows(run_dir / f"eval_{ck.name}", rows[-1])
                if method == "class_knn":
                    from lerobot_class.export import export_encoder

                    encoder = export_encoder(ckpts[-1] / "pretrained_model", run_dir / "encoder")
                if method.removesuffix("_5x") in ("class_mlp", "mlp"):
                    rows.append(head_knn(f"{method}_knn", ckpts[-1], task, scale, seed, repo_id, root, out, log,
                                         weights, {"train_min": train_min, "note": note}))  # fmt: skip
                write_outputs(rows, scale, out, time.time() - t0)  # a cut run keeps what it measured
        task_minutes[task] = (time.time() - t_task) / 60
        logger.info("%s took %.1f min", task, task_minutes[task])
    write_outputs(rows, base_scale, out, time.time() - t0, task_minutes)
    print((out / "results.md").read_text())
    return 0


def summarize(rows: list[dict]) -> list[dict]:
    """Per task x method: max over evaluation points and final value, each averaged over seeds."""
    out = []
    keys = sorted({(r["task"], r["method"]) for r in rows}, key=lambda k: (k[0], ROW_METHODS.index(k[1])))
    for task, method in keys:
        rs = [r for r in rows if r["task"] == task and r["method"] == method]
        if all(r["success"] is None for r in rs):
            out.append({"task": task, "method": method, "max": None, "final": None, "reward": None,
                        "train_min": None, "note": rs[0]["note"]})  # fmt: skip
            continue
        seeds = sorted({r["seed"] for r in rs})
        per_seed = [[r for r in rs if r["seed"] == s] for s in seeds]
        mx = sum(max(r["success"] for r in p) for p in per_seed) / len(seeds)
        final = sum(max(p, key=lambda r: r["step"])["success"] for p in per_seed) / len(seeds)
        reward = sum(max(p, key=lambda r: r["step"])["max_reward"] for p in per_seed) / len(seeds)
        train_min = sum(float(p[0].get("train_min") or 0.0) for p in per_seed) / len(seeds)
        out.append({"task": task, "method": method, "max": mx, "final": final, "reward": reward,
                    "train_min": train_min, "note": rs[0]["note"], "seeds": len(seeds)})  # fmt: skip
    return out


def write_outputs(
    rows: list[dict], scale: Scale, out: Path, seconds: float, task_minutes: dict[str, float] | None = None
) -> None:
    with (out / "results.csv").open("w", newline="") as f:
        writer = csv.DictWriter(
            f, fieldnames=["task", "method", "seed", "step", "success", "max_reward", "train_min", "note"]
        )
        writer.writeheader()
        writer.writerows(rows)
    summary = summarize(rows)
    families = sorted({_family(r["task"].split(":")[0]) for r in rows}) or ["?"]
    episodes = ", ".join(
        f"{f} {scale.for_family(f).eval_episodes}" + (" per task" if f == "metaworld" else "")
        for f in families
    )
    lines = [
        f"Success rate (%), max over evaluation points / final, and the final checkpoint's mean per-episode max reward "
        f"(Push-T: best goal coverage); episodes at the final checkpoint: {episodes} "
        f"({scale.curve_eval_episodes or scale.eval_episodes} at the earlier ones), "
        f"{len(scale.seeds)} seed(s); {machine()}, device {scale.device}; {seconds / 60:.1f} min"
        + (
            " (" + ", ".join(f"{t} {m:.0f} min" for t, m in task_minutes.items()) + ")."
            if task_minutes
            else "."
        ),
        "",
        "| task | method | success max | success final | final max reward | train min | note |",
        "|---|---|---:|---:|---:|---:|---|",
    ]
    for s in summary:
        fmt = lambda v: "n/a" if v is None else f"{v:.1f}"  # noqa: E731
        reward = "n/a" if s["reward"] is None else f"{s['reward']:.3f}"
        lines.append(
            f"| {s['task']} | {s['method']} | {fmt(s['max'])} | {fmt(s['final'])} | {reward} | "
            f"{fmt(s['train_min'])} | {s['note']} |"
        )
    (out / "results.md").write_text("\n".join(lines) + "\n")
    plot(rows, out / "success_vs_step.png")


def plot(rows: list[dict], path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    tasks = sorted({r["task"] for r in rows})
    fig, axes = plt.subplots(1, len(tasks), figsize=(5 * len(tasks), 3.5), squeeze=False)
    for ax, task in zip(axes[0], tasks, strict=True):
        for method in ROW_METHODS:
            if method == "oracle":  # one number, no training steps: a line
                for r in rows:
                    if r["task"] == task and r["method"] == method:
                        ax.axhline(r["success"], ls="--", color="gray", label="oracle (state keys)")
                continue
            pts = sorted((r["step"], r["success"]) for r in rows
                         if r["task"] == task and r["method"] == method and r["success"] is not None)  # fmt: skip
            if pts:
                steps = sorted({p[0] for p in pts})
                mean = [
                    sum(s for st, s in pts if st == x) / sum(1 for st, _ in pts if st == x) for x in steps
                ]
                ax.plot(steps, mean, marker="o", label=method)
        ax.set(title=task, xlabel="training step", ylabel="success (%)", ylim=(-2, 102))
        ax.legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)


if __name__ == "__main__":
    sys.exit(main())
