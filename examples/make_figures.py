"""The README's pictures, from one real run at the quickstart's defaults (FetchPush, CPU, minutes).

Records the quickstart's demonstrations, pretrains CLASS with `lerobot-train` (a checkpoint every quarter of
the run), evaluates every checkpoint and the untrained encoder (`knn_random`) with `lerobot-eval`, then draws:

- `rollout.gif`: one evaluation episode of the last CLASS checkpoint (a successful one when there is one);
- `success_vs_step.png`: success rate against pretraining steps (step 0 = knn_random);
- `dtw_histogram.png`: sampled all-pair DTW distances of the dataset's action windows and the threshold of
  its pair cache;
- `latent_trajectories.png`: t-SNE of the trained and of the untrained encoder's features, per episode.

    python examples/make_figures.py                        # writes examples/figures/*, ~15-20 min on 2 cores
    python examples/make_figures.py --steps 40 --episodes 10 --eval-episodes 2 --figures /tmp/figs   # smoke run
"""

from __future__ import annotations

import argparse
import json
import logging
import os
from pathlib import Path

import matplotlib

matplotlib.use("Agg")

import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
import torch  # noqa: E402
import torch.nn.functional as F  # noqa: E402, N812

logger = logging.getLogger("make_figures")
FIGURES = Path(__file__).resolve().parent / "figures"


def success_curve(points: list[tuple[int, float]], n_episodes: int, path: Path) -> None:
    fig, ax = plt.subplots(figsize=(4.8, 3.0))
    steps, rates = zip(*points, strict=True)
    ax.plot(steps, rates, marker="o")
    ax.set_xlabel("pretraining step (0 = untrained encoder)")
    ax.set_ylabel(f"success % ({n_episodes} episodes)")
    ax.set_ylim(0, 100)
    ax.set_title("class_knn on FetchPush (CPU quickstart)")
    ax.grid(alpha=0.3)
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)


def rollout_gif(eval_dir: Path, path: Path, size: int = 160, max_frames: int = 60) -> Path:
    """The first successful evaluation video (else the first one) as a small looping GIF."""
    import imageio.v2 as imageio

    from lerobot_class import viz

    info = json.loads((eval_dir / "eval_info.json").read_text())
    videos = [Path(v) for v in info["overall"].get("video_paths", [])]
    if not videos:
        raise FileNotFoundError(f"lerobot-eval wrote no video (eval_info.json in {eval_dir}).")
    successes = (info.get("per_task") or [{}])[0].get("metrics", {}).get("successes", [])
    pick = next((i for i, ok in enumerate(successes) if ok and i < len(videos)), 0)
    frames = [f for f in imageio.mimread(videos[pick], memtest=False)][:max_frames]
    step = max(1, frames[0].shape[0] // size)
    return viz.save_rollout_video([f[::step, ::step] for f in frames], path, fps=12)


def dtw_histogram(checkpoint: Path, data: Path, repo_id: str, path: Path, sample: int = 600) -> None:
    """Sampled all-pair DTW distances of the normalised windows, with the threshold of the run's cache."""
    from lerobot.datasets import LeRobotDatasetMetadata

    from lerobot_class import ClassKnnConfig, viz
    from lerobot_class.data import load_dataset_pairs, pair_inputs
    from lerobot_class.pairs import action_windows
    from lerobot_class.pairs.online import pairwise_dtw

    cfg = ClassKnnConfig.from_pretrained(str(checkpoint))  # the run's pair settings; no weights needed
    meta = LeRobotDatasetMetadata(repo_id, root=data)
    frames, pairs = load_dataset_pairs(cfg, meta, progress=False)
    _, actions, scale = pair_inputs(cfg, meta)
    windows = action_windows(actions, frames.episode_index, cfg.dtw_horizon, scale)
    rows = np.sort(
        np.random.default_rng(0).choice(len(windows), size=min(sample, len(windows)), replace=False)
    )
    x = torch.from_numpy(windows[rows])
    d = np.concatenate([pairwise_dtw(x[a : a + 64], x).numpy() for a in range(0, len(rows), 64)])
    fig = viz.plot_dtw_histogram(d[np.triu_indices(len(rows), k=1)], pairs.threshold)
    fig.axes[0].set_title(
        f"DTW of 16-step action windows: {len(pairs)} positives (quantile {cfg.pair_quantile})"
    )
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)


@torch.no_grad()
def _features(checkpoint: Path, dataset) -> np.ndarray:
    from lerobot.policies.factory import make_pre_post_processors

    from lerobot_class.policies.class_knn.modeling_class_knn import ClassKnnPolicy

    policy = ClassKnnPolicy.from_pretrained(str(checkpoint)).eval()
    pre, _ = make_pre_post_processors(policy.config, pretrained_path=str(checkpoint))
    loader = torch.utils.data.DataLoader(dataset, batch_size=128, shuffle=False, num_workers=0)
    out = []
    for batch in loader:
        batch = pre({k: v for k, v in batch.items() if k.startswith("observation.")})
        out.append(F.normalize(policy.acting_encoder(batch, augment=False), dim=-1))
    return torch.cat(out).numpy()


def latent_trajectories(
    trained: Path, untrained: Path, data: Path, repo_id: str, steps: int, path: Path
) -> None:
    from lerobot.datasets import LeRobotDataset

    from lerobot_class import viz

    dataset = LeRobotDataset(repo_id, root=data)
    episode_index = np.asarray(dataset.hf_dataset["episode_index"])
    embeddings = {
        f"CLASS ({steps} steps)": _features(trained, dataset),
        "untrained": _features(untrained, dataset),
    }
    fig = viz.plot_latent_trajectories(embeddings, episode_index, max_episodes=8, seed=0)
    fig.tight_layout()
    fig.savefig(path, dpi=90)
    plt.close(fig)


def main(argv: list[str] | None = None) -> int:
    from lerobot_class.demos.record import record
    from lerobot_class.quickstart import PRESETS, evaluate, train

    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--output-dir", type=Path, default=Path("outputs/figures"), help="runs and evals")
    parser.add_argument("--figures", type=Path, default=FIGURES, help="where the pictures go")
    parser.add_argument("--episodes", type=int, default=None, help="demonstrations (default: the preset's)")
    parser.add_argument("--steps", type=int, default=None, help="pretraining steps (default: the preset's)")
    parser.add_argument(
        "--eval-episodes", type=int, default=None, help="per checkpoint (default: the preset's)"
    )
    args = parser.parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(levelname)s %(name)s: %(message)s")
    os.environ.setdefault("MUJOCO_GL", "egl")

    preset = PRESETS["fetch_push"]
    steps, n_eval = args.steps or preset.steps, args.eval_episodes or preset.eval_episodes
    out = args.output_dir
    data, repo_id = out / "fetch_push_demos", "local/fetch_push_demos"
    record("fetch_push", root=data, repo_id=repo_id, num_episodes=args.episodes or preset.episodes, seed=0,
           **preset.record_kwargs)  # fmt: skip
    common = dict(data=data, repo_id=repo_id, out=out, preset=preset, device="cpu", backbone_weights=None)
    baseline = train("knn_random", steps=1, extra=("--policy.optimizer_lr=0", "--policy.heldout_fraction=0"),
                     **common) / "last" / "pretrained_model"  # fmt: skip
    quarter = max(1, steps // 4)
    checkpoints = train("class_knn", steps=steps, save_freq=quarter, **common)

    points = [(0, evaluate(baseline, out / "eval_step0", preset, n_eval, "cpu")["pc_success"])]
    for ckpt in sorted(p for p in checkpoints.iterdir() if p.name.isdigit()):
        step = int(ckpt.name)
        points.append((step, evaluate(ckpt / "pretrained_model", out / f"eval_step{step}", preset, n_eval, "cpu")
                       ["pc_success"]))  # fmt: skip
        logger.info("step %d: %.0f %% success", step, points[-1][1])
    last = checkpoints / "last" / "pretrained_model"

    figs = args.figures
    figs.mkdir(parents=True, exist_ok=True)
    success_curve(points, n_eval, figs / "success_vs_step.png")
    rollout_gif(out / f"eval_step{points[-1][0]}", figs / "rollout.gif")
    dtw_histogram(last, data, repo_id, figs / "dtw_histogram.png")
    latent_trajectories(last, baseline, data, repo_id, steps, figs / "latent_trajectories.png")
    (figs / "figures.json").write_text(
        json.dumps({"success_vs_step": points, "eval_episodes": n_eval}, indent=2)
    )
    for f in sorted(figs.iterdir()):
        print(f"{f}  {f.stat().st_size / 1024:.0f} KB")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
