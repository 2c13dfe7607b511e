"""Success rates in the protocol of the paper's Table 1, on the project's own tasks.

For each task x method x seed: train with the real `lerobot-train`, evaluate every saved checkpoint with
the real `lerobot-eval`, and report the maximum and the final success rate (mean over seeds). Methods:

- `class_knn`     CLASS pretraining, kNN acting (non-parametric)
- `knn_random`    the same kNN over a random, untrained encoder (lr 0: the encoder never moves)
- `knn_imagenet`  kNN over the ImageNet encoder (needs the weights; skipped when they cannot be fetched)
- `class_dp`      Diffusion Policy fine-tuned from the CLASS encoder (class_diffusion)
- `dp`            LeRobot's Diffusion Policy from ImageNet (from random init when offline)

Scales: `cpu-small` (a real number in under 30 minutes on 2 CPU cores: low-resolution Push-T, few
steps, 10 evaluation episodes) and `gpu-full` (the paper's settings on one GPU: 50 evaluation episodes,
3 seeds, all tasks). `--tiny` is a smoke configuration for tests. Writes `results.csv`, `results.md`
and `success_vs_step.png` into `--out-dir`.
"""

from __future__ import annotations

import argparse
import csv
import json
import logging
import os
import platform
import subprocess
import sys
import time
from dataclasses import dataclass, field, replace
from pathlib import Path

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
    image: list[int] | None
    keypoints: int
    dp_down_dims: list[int] | None
    dp_inference_steps: int
    max_episode_steps: dict[str, int] = field(default_factory=dict)
    device: str = "cpu"
    driver: str = "expert"  # "random" only for the smoke configuration


PAPER_K = {"pusht": 0.015}  # pair_quantile per task family; 0.025 otherwise
PAPER_TAU = {"pusht": (0.001, 0.002)}  # tau_nn (fixed, heterogeneous); (0.01, 0.02) otherwise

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
}
ALL_METHODS = ("class_knn", "knn_random", "knn_imagenet", "class_dp", "dp")

SCALES = {
    "cpu-small": Scale(
        tasks=("pusht",), methods=("class_knn", "knn_random", "knn_imagenet", "class_dp", "dp"), seeds=(0,),
        episodes={"pusht": 30}, steps=800, dp_steps=400, evals=2, eval_episodes=10, batch_size=64,
        image=[48, 48], keypoints=16, dp_down_dims=[64, 128, 256], dp_inference_steps=10,
    ),
    "gpu-full": Scale(
        tasks=tuple(TASKS), methods=ALL_METHODS, seeds=(0, 1, 2),
        episodes={"pusht": 206, "aloha": 100, "fetch_push": 100}, steps=50_000, dp_steps=100_000, evals=10,
        eval_episodes=50, batch_size=160, image=None, keypoints=32, dp_down_dims=None, dp_inference_steps=16,
        device="cuda",
    ),
    "tiny": Scale(
        tasks=("pusht",), methods=("class_knn", "knn_random", "class_dp"), seeds=(0,), episodes={"pusht": 2},
        steps=2, dp_steps=2, evals=1, eval_episodes=1, batch_size=8, image=[32, 32], keypoints=8,
        dp_down_dims=[16, 32, 64], dp_inference_steps=2, max_episode_steps={"pusht": 8}, driver="random",
    ),
}  # fmt: skip


def run(cmd: list[str], log: Path) -> None:
    logger.info("$ %s", " ".join(cmd))
    env = {**os.environ, "HF_HUB_OFFLINE": os.environ.get("HF_HUB_OFFLINE", "1"), "MUJOCO_GL": "egl"}
    with log.open("a") as f:
        proc = subprocess.run(cmd, stdout=f, stderr=subprocess.STDOUT, env=env)
    if proc.returncode != 0:
        raise RuntimeError(f"command failed (see {log}): {' '.join(cmd)}")


def imagenet_available() -> bool:
    import torchvision

    try:
        torchvision.models.resnet18(weights="ResNet18_Weights.IMAGENET1K_V1")
        return True
    except Exception:
        return False


def dataset_for(task: str, scale: Scale, out: Path) -> tuple[str, Path]:
    from lerobot_class.demos.record import record

    rec_task, variant, _ = TASKS[task]
    family = task.split("_dyn")[0].split("_rand")[0]
    n = scale.episodes.get(family, scale.episodes.get(task, 20))
    root = out / "datasets" / task
    repo_id = f"local/bench_{task}"
    record(rec_task, root=root, repo_id=repo_id, num_episodes=n, seed=10_000, variant=variant,
           max_steps=scale.max_episode_steps.get(family), driver=scale.driver, progress=False)  # fmt: skip
    return repo_id, root


def train_args(method: str, task: str, scale: Scale, seed: int, repo_id: str, root: Path, run_dir: Path,
               encoder: Path | None, weights: str) -> list[str]:  # fmt: skip
    family = task.split("_dyn")[0].split("_rand")[0]
    hetero = task != family
    steps = scale.dp_steps if method in ("dp", "class_dp") else scale.steps
    if method in ("knn_random", "knn_imagenet"):
        steps = 1
    save_freq = max(1, steps // scale.evals)
    common = [
        f"--dataset.repo_id={repo_id}", f"--dataset.root={root}", "--policy.push_to_hub=false",
        f"--policy.device={scale.device}", f"--batch_size={scale.batch_size}", f"--steps={steps}",
        f"--save_freq={save_freq}", f"--seed={seed}", f"--output_dir={run_dir}", "--num_workers=0",
        f"--log_freq={max(1, steps // 10)}",
    ]  # fmt: skip
    if method.startswith("class_knn") or method.startswith("knn"):
        tau = PAPER_TAU.get(family, (0.01, 0.02))[1 if hetero else 0]
        args = [
            "--policy.type=class_knn", f"--policy.pair_quantile={PAPER_K.get(family, 0.025)}",
            f"--policy.tau_nn={tau}", f"--policy.spatial_softmax_num_keypoints={scale.keypoints}",
            f"--policy.pretrained_backbone_weights={weights if method == 'knn_imagenet' else 'null'}",
        ]  # fmt: skip
        if scale.device == "cuda" and method == "class_knn":
            args[-1] = f"--policy.pretrained_backbone_weights={weights}"
        if method != "class_knn":
            args.append("--policy.optimizer_lr=0")  # the encoder never moves: kNN on the initial encoder
        if scale.image:
            args.append(f"--policy.resize_shape=[{scale.image[0]},{scale.image[1]}]")
        if scale.steps < 500:
            args.append(f"--policy.scheduler_warmup_steps={max(1, scale.steps // 10)}")
    else:
        args = [f"--policy.num_inference_steps={scale.dp_inference_steps}"]
        if method == "class_dp":
            args += ["--policy.type=class_diffusion", f"--policy.encoder_path={encoder}"]
        else:
            args += ["--policy.type=diffusion", "--policy.noise_scheduler_type=DDIM", "--policy.n_obs_steps=1",
                     "--policy.horizon=16", "--policy.n_action_steps=12", "--policy.use_group_norm=false",
                     f"--policy.pretrained_backbone_weights={weights}"]  # fmt: skip
            if scale.image:
                crop = [round(0.9 * x) for x in scale.image]
                args += [f"--policy.resize_shape=[{scale.image[0]},{scale.image[1]}]",
                         f"--policy.crop_shape=[{crop[0]},{crop[1]}]"]  # fmt: skip
        if scale.dp_down_dims:
            args.append(f"--policy.down_dims=[{','.join(map(str, scale.dp_down_dims))}]")
    return [str(BIN / "lerobot-train"), *args, *common]


def evaluate(ckpt: Path, task: str, scale: Scale, seed: int, out: Path, log: Path) -> tuple[float, float]:
    """(success %, mean over episodes of the episode's max reward: Push-T's best goal coverage)."""
    family = task.split("_dyn")[0].split("_rand")[0]
    extra = (
        [f"--env.episode_length={scale.max_episode_steps[family]}"]
        if family in scale.max_episode_steps
        else []
    )
    run([
        str(BIN / "lerobot-eval"), f"--policy.path={ckpt}", *TASKS[task][2], *extra,
        f"--eval.n_episodes={scale.eval_episodes}", "--eval.batch_size=1", f"--policy.device={scale.device}",
        f"--seed={1000 + seed}", f"--output_dir={out}",
    ], log)  # fmt: skip
    overall = json.loads((out / "eval_info.json").read_text())["overall"]
    return float(overall["pc_success"]), float(overall["avg_max_reward"])


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--scale", choices=sorted(SCALES), default="cpu-small")
    parser.add_argument("--tiny", action="store_true", help="smoke configuration (same as --scale tiny)")
    parser.add_argument("--tasks", nargs="+", default=None, choices=sorted(TASKS))
    parser.add_argument("--methods", nargs="+", default=None, choices=ALL_METHODS)
    parser.add_argument("--seeds", nargs="+", type=int, default=None)
    parser.add_argument("--out-dir", type=Path, default=Path("outputs/benchmarks/success"))
    parser.add_argument("--device", default=None)
    args = parser.parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(message)s")
    scale = SCALES["tiny" if args.tiny else args.scale]
    scale = replace(scale, **{k: tuple(v) for k, v in (("tasks", args.tasks), ("methods", args.methods),
                                                         ("seeds", args.seeds)) if v})  # fmt: skip
    if args.device:
        scale = replace(scale, device=args.device)
    out = args.out_dir
    out.mkdir(parents=True, exist_ok=True)
    log = out / "commands.log"
    weights = "ResNet18_Weights.IMAGENET1K_V1" if imagenet_available() else "null"
    t0 = time.time()
    rows: list[dict] = []
    for task in scale.tasks:
        repo_id, root = dataset_for(task, scale, out)
        for seed in scale.seeds:
            encoder = None
            for method in scale.methods:
                if method == "knn_imagenet" and weights == "null":
                    logger.info("skipping knn_imagenet: ImageNet weights cannot be fetched here")
                    rows.append({"task": task, "method": method, "seed": seed, "step": None, "success": None,
                                 "max_reward": None, "note": "ImageNet weights unavailable"})  # fmt: skip
                    continue
                run_dir = out / "runs" / f"{task}-{method}-s{seed}"
                if run_dir.exists():
                    import shutil

                    shutil.rmtree(run_dir)
                if method == "class_dp":
                    if encoder is None:
                        raise RuntimeError("class_dp needs class_knn earlier in --methods (its encoder).")
                run(train_args(method, task, scale, seed, repo_id, root, run_dir, encoder, weights), log)
                ckpts = sorted(p for p in (run_dir / "checkpoints").iterdir() if p.name != "last")
                for ck in ckpts:
                    succ, reward = evaluate(
                        ck / "pretrained_model", task, scale, seed, run_dir / f"eval_{ck.name}", log
                    )
                    note = (
                        "random init (ImageNet unavailable)" if method == "dp" and weights == "null" else ""
                    )
                    rows.append({"task": task, "method": method, "seed": seed, "step": int(ck.name),
                                 "success": succ, "max_reward": reward, "note": note})  # fmt: skip
                if method == "class_knn":
                    from lerobot_class.export import export_encoder

                    encoder = export_encoder(ckpts[-1] / "pretrained_model", run_dir / "encoder")
    write_outputs(rows, scale, out, time.time() - t0)
    print((out / "results.md").read_text())
    return 0


def summarize(rows: list[dict]) -> list[dict]:
    """Per task x method: max over evaluation points and final value, each averaged over seeds."""
    out = []
    keys = sorted({(r["task"], r["method"]) for r in rows}, key=lambda k: (k[0], ALL_METHODS.index(k[1])))
    for task, method in keys:
        rs = [r for r in rows if r["task"] == task and r["method"] == method]
        if all(r["success"] is None for r in rs):
            out.append({"task": task, "method": method, "max": None, "final": None, "reward": None,
                        "note": rs[0]["note"]})  # fmt: skip
            continue
        seeds = sorted({r["seed"] for r in rs})
        per_seed = [[r for r in rs if r["seed"] == s] for s in seeds]
        mx = sum(max(r["success"] for r in p) for p in per_seed) / len(seeds)
        final = sum(max(p, key=lambda r: r["step"])["success"] for p in per_seed) / len(seeds)
        reward = sum(max(p, key=lambda r: r["step"])["max_reward"] for p in per_seed) / len(seeds)
        out.append({"task": task, "method": method, "max": mx, "final": final, "reward": reward,
                    "note": rs[0]["note"], "seeds": len(seeds)})  # fmt: skip
    return out


def write_outputs(rows: list[dict], scale: Scale, out: Path, seconds: float) -> None:
    with (out / "results.csv").open("w", newline="") as f:
        writer = csv.DictWriter(
            f, fieldnames=["task", "method", "seed", "step", "success", "max_reward", "note"]
        )
        writer.writeheader()
        writer.writerows(rows)
    summary = summarize(rows)
    machine = f"{platform.machine()}, {os.cpu_count()} cores, device {scale.device}"
    lines = [
        f"Success rate (%), max over evaluation points / final, and the final checkpoint's mean per-episode max reward "
        f"(Push-T: best goal coverage); {scale.eval_episodes} episodes per point, "
        f"{len(scale.seeds)} seed(s); {machine}; {seconds / 60:.1f} min.",
        "",
        "| task | method | success max | success final | final max reward | note |",
        "|---|---|---:|---:|---:|---|",
    ]
    for s in summary:
        fmt = lambda v: "n/a" if v is None else f"{v:.1f}"  # noqa: E731
        reward = "n/a" if s["reward"] is None else f"{s['reward']:.3f}"
        lines.append(
            f"| {s['task']} | {s['method']} | {fmt(s['max'])} | {fmt(s['final'])} | {reward} | {s['note']} |"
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
        for method in ALL_METHODS:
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
