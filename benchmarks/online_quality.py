"""How close the online pair mode comes to the exact cache, and what that costs the learned encoder.

The online mode (`pair_mode="online"`) never builds the cache: it estimates the global DTW threshold and
the CDF of positive distances from `online_sample_size` sampled frames and weighs each batch on the fly.
On a recorded FetchPush dataset this measures, against the exact cache over random training batches (and
over all pairs when the dataset is small enough): recall (share of the exact positives the online mode
also marks positive), precision, the Pearson correlation of the two weights over the pairs positive in
either, and both thresholds; then trains one ClassKnnPolicy per mode with the same seed, steps and
batches and reports the held-out retrieval error of each (and of the untrained encoder).

"Positive" means DTW <= threshold (membership of the cache for the exact mode), not weight > 0: the
largest positive distance has weight 1 - F = 0 in both modes.

    python benchmarks/online_quality.py                   # 100 episodes, 200 batches, 300 steps
    python benchmarks/online_quality.py --quick           # a smoke run (10 episodes, 5 steps)
    python benchmarks/online_quality.py --dataset-root DIR --out table.md
"""

from __future__ import annotations

import argparse
import os
import platform
import sys
import time
from pathlib import Path

os.environ.setdefault("MUJOCO_GL", "egl")
os.environ.setdefault("HF_HUB_OFFLINE", "1")

import numpy as np  # noqa: E402
import torch  # noqa: E402
from common import machine

REPO_ID = "local/online_quality"


# ------------------------------------------------------------------------------------ pair quality
def upper_pairs(w: np.ndarray) -> np.ndarray:
    """The (B, B) matrix's entries for unordered pairs a < b, row by row (each pair counted once)."""
    a, b = np.triu_indices(w.shape[0], k=1)
    return np.asarray(w)[a, b]


def pair_quality(
    exact_pos: np.ndarray, online_pos: np.ndarray, exact_w: np.ndarray, online_w: np.ndarray
) -> dict[str, float]:
    """Recall, precision and weight correlation of the online positives against the exact ones.

    All four arrays hold one entry per compared pair (the same pairs in the same order): membership of
    each mode's positive set and each mode's weight (0 outside its set). Pearson's r is over the pairs
    positive in either mode (a pair missing from one mode contributes its weight 0 there).
    """
    exact_pos = np.asarray(exact_pos, dtype=bool)
    online_pos = np.asarray(online_pos, dtype=bool)
    both = int(np.count_nonzero(exact_pos & online_pos))
    n_exact, n_online = int(exact_pos.sum()), int(online_pos.sum())
    either = exact_pos | online_pos
    x, y = np.asarray(exact_w, float)[either], np.asarray(online_w, float)[either]
    r = float(np.corrcoef(x, y)[0, 1]) if len(x) > 1 and x.std() > 0 and y.std() > 0 else float("nan")
    return {
        "recall": both / n_exact if n_exact else float("nan"),
        "precision": both / n_online if n_online else float("nan"),
        "pearson": r,
        "n_exact": n_exact,
        "n_online": n_online,
        "n_pairs": len(exact_pos),
    }


class ExactSet:
    """Membership and weight of frame pairs in the exact cache (keys i * N + j, i < j)."""

    def __init__(self, pairs) -> None:
        self.n = pairs.n_frames
        keys = pairs.i * self.n + pairs.j
        order = np.argsort(keys)
        self.keys, self.weight = keys[order], pairs.weight[order]

    def lookup(self, i: np.ndarray, j: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        lo, hi = np.minimum(i, j), np.maximum(i, j)
        q = lo * self.n + hi
        pos = np.searchsorted(self.keys, q).clip(max=len(self.keys) - 1)
        found = (self.keys[pos] == q) & (lo != hi)
        return found, np.where(found, self.weight[pos], 0.0)


def online_weight(online, d: np.ndarray) -> np.ndarray:
    """The online mode's 1 - F(d) under its threshold, for distances d (what `OnlinePairs.weights` does)."""
    f = np.searchsorted(online.positive_distances, d, side="right") / len(online.positive_distances)
    return np.where(d <= online.threshold, 1.0 - f, 0.0)


def batch_quality(windows: np.ndarray, exact: ExactSet, onlines: dict, batches: list[np.ndarray]) -> dict:
    """`pair_quality` over the pairs inside each batch of frame rows, for each online estimate.

    `windows` (N, H, A) are unscaled, as a training batch's actions are. One DTW per batch serves every
    estimate; each estimate's weights are checked against `OnlinePairs.weights` on the first batch.
    """
    from lerobot_class.pairs.online import pairwise_dtw

    scale = next(iter(onlines.values())).scale
    found, dists = [], []
    for rows in batches:
        x = torch.from_numpy(windows[rows])
        scaled = x if scale is None else x * torch.as_tensor(scale, dtype=x.dtype)
        d = pairwise_dtw(scaled, scaled).numpy()
        if not dists:
            for online in onlines.values():
                w = online_weight(online, d)
                np.fill_diagonal(w, 0.0)
                if not np.allclose(w, online.weights(x).numpy(), atol=1e-6):
                    raise AssertionError("online_weight disagrees with OnlinePairs.weights")
        a, b = np.triu_indices(len(rows), k=1)
        found.append(exact.lookup(rows[a], rows[b]))
        dists.append(upper_pairs(d))
    d = np.concatenate(dists)
    is_exact = np.concatenate([f for f, _ in found])
    w_exact = np.concatenate([w for _, w in found])
    return {
        size: pair_quality(is_exact, d <= online.threshold, w_exact, online_weight(online, d))
        for size, online in onlines.items()
    }


def all_pair_distances(windows: np.ndarray, block: int = 256) -> np.ndarray:
    """(P,) DTW of every unordered pair i < j in np.triu_indices order (the online mode's own DTW)."""
    from lerobot_class.pairs.online import pairwise_dtw

    n = len(windows)
    x = torch.from_numpy(windows)
    out = []
    for a in range(0, n, block):
        d = pairwise_dtw(x[a : a + block], x[a:]).numpy()
        r, c = np.triu_indices(n - a, k=1)
        keep = r < len(d)
        out.append(d[r[keep], c[keep]])
    return np.concatenate(out)


def all_pair_quality(windows: np.ndarray, exact: ExactSet, onlines: dict) -> dict[int, dict]:
    """`pair_quality` over all P pairs for each online estimate (one all-pair DTW pass of unscaled windows)."""
    scale = next(iter(onlines.values())).scale
    d = all_pair_distances(windows if scale is None else windows * scale)
    i, j = np.triu_indices(len(windows), k=1)
    found, w_exact = exact.lookup(i, j)
    return {
        size: pair_quality(found, d <= online.threshold, w_exact, online_weight(online, d))
        for size, online in onlines.items()
    }


# --------------------------------------------------------------------------------------- training
def make_config(meta, pair_mode: str, args):
    """The quickstart notebook's CPU preset, with the pair mode under test."""
    from lerobot.configs import FeatureType
    from lerobot.utils.feature_utils import dataset_to_policy_features

    from lerobot_class import ClassKnnConfig

    features = dataset_to_policy_features(meta.features)
    cfg = ClassKnnConfig(
        pretrained_backbone_weights=None,
        device="cpu",
        resize_shape=(64, 64),
        spatial_softmax_num_keypoints=32,
        pair_quantile=0.025,
        pair_mode=pair_mode,
        pair_engine="auto",
        pair_cache_dir=str(args.work_dir / "class_pairs"),
        k_nn=16,
        tau_nn=0.01,
        n_action_steps=4,
        use_state_in_keys=False,
        scheduler_warmup_steps=min(50, max(1, args.steps // 6)),
    )
    cfg.output_features = {k: ft for k, ft in features.items() if ft.type is FeatureType.ACTION}
    cfg.input_features = {k: ft for k, ft in features.items() if k not in cfg.output_features}
    return cfg


def heldout(policy, episode_index: np.ndarray) -> float:
    from lerobot_class.heldout import heldout_retrieval_error

    policy.refresh_bank(progress=False)
    cfg = policy.config
    out = heldout_retrieval_error(
        policy.bank_keys, policy.bank_chunks, episode_index, cfg.k_nn, cfg.tau_nn, cfg.heldout_fraction
    )
    return out["chunk_mae"]


def train(meta, pair_mode: str, args, episode_index: np.ndarray, untrained: bool = False) -> dict:
    """Train one policy in-process as the notebook does; same seed, steps and batch order for both modes.

    `untrained=True` also measures the held-out error of the initial encoder (one extra bank pass).
    """
    from lerobot.datasets import LeRobotDataset
    from lerobot.datasets.factory import resolve_delta_timestamps

    from lerobot_class.policies.class_knn.modeling_class_knn import ClassKnnPolicy
    from lerobot_class.policies.class_knn.processor_class_knn import make_class_knn_pre_post_processors

    cfg = make_config(meta, pair_mode, args)
    torch.manual_seed(args.seed)
    t0 = time.perf_counter()
    policy = ClassKnnPolicy(cfg, dataset_stats=meta.stats, dataset_meta=meta)
    setup_s = time.perf_counter() - t0
    initial = {k: v.clone() for k, v in policy.encoder.state_dict().items()}
    before = heldout(policy, episode_index) if untrained else float("nan")
    preprocess, _ = make_class_knn_pre_post_processors(policy.config, meta.stats)
    # As lerobot-train: the online mode reads the batch's own action windows (action_delta_indices).
    dataset = LeRobotDataset(
        REPO_ID, root=args.dataset_root, delta_timestamps=resolve_delta_timestamps(cfg, meta)
    )
    loader = torch.utils.data.DataLoader(
        dataset,
        batch_size=args.batch_size,
        shuffle=True,
        num_workers=0,
        drop_last=True,
        generator=torch.Generator().manual_seed(args.seed),
    )
    optimizer = cfg.get_optimizer_preset().build(policy.get_optim_params())
    scheduler = cfg.get_scheduler_preset().build(optimizer, args.steps)
    torch.manual_seed(args.seed)  # augmentation draws: the same for both modes
    policy.train()
    step, losses, t0 = 0, [], time.perf_counter()
    while step < args.steps:
        for batch in loader:
            loss, stats = policy.forward(preprocess(batch))
            optimizer.zero_grad()
            loss.backward()
            torch.nn.utils.clip_grad_norm_(policy.get_optim_params(), cfg.optimizer_grad_clip_norm)
            optimizer.step()
            scheduler.step()
            policy.update()
            losses.append(stats["contrastive_loss"])
            step += 1
            if step % 50 == 0:
                print(f"{pair_mode}: step {step}, loss {np.mean(losses[-10:]):.3f}, "
                      f"{time.perf_counter() - t0:.0f} s", flush=True)  # fmt: skip
            if step == args.steps:
                break
    train_s = time.perf_counter() - t0
    policy.eval()
    return {
        "initial": initial,
        "setup_s": setup_s,
        "train_s": train_s,
        "final_loss": float(np.mean(losses[-10:])),
        "heldout": heldout(policy, episode_index),
        "untrained": before,
    }


# -------------------------------------------------------------------------------------------- main
def parse_args(argv: list[str] | None = None) -> argparse.Namespace:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--dataset-root", type=Path, default=None, help="reuse (or record into) this dataset")
    p.add_argument("--work-dir", type=Path, default=Path("outputs/benchmarks/online_quality"))
    p.add_argument("--episodes", type=int, default=100)
    p.add_argument("--batches", type=int, default=200, help="random batches R for the pair quality")
    p.add_argument("--batch-size", type=int, default=64)
    p.add_argument("--steps", type=int, default=300, help="training steps S per mode (0: skip training)")
    p.add_argument("--sample-sizes", default="512,2048,8192", help="online_sample_size values to compare")
    p.add_argument("--all-pairs-max-frames", type=int, default=6000, help="all-pair comparison up to N")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--quick", action="store_true", help="10 episodes, 20 batches, 5 steps, sizes 128,2048")
    p.add_argument("--out", type=Path, default=None, help="also write the markdown table here")
    args = p.parse_args(argv)
    if args.quick:
        args.episodes, args.batches, args.steps = 10, 20, 5
        if args.sample_sizes == p.get_default("sample_sizes"):
            args.sample_sizes = "128,2048"  # 128 < the ~250 frames: an actual estimate
        if args.work_dir == p.get_default("work_dir"):
            args.work_dir = Path("outputs/benchmarks/online_quality_quick")
    if args.dataset_root is None:
        args.dataset_root = args.work_dir / f"fetch_push_{args.episodes}"
    return args


def pair_table(pairs, sizes, onlines, online_s, in_batch, everywhere, args) -> list[str]:
    lines = [
        "| online_sample_size | threshold (exact / online) | estimate s | over | pairs | exact pos. | online pos. "
        "| recall | precision | Pearson r |",
        "|---|---|---|---|---|---|---|---|---|---|",
    ]
    for size in sizes:
        o = onlines[size]
        for where, q in (
            (f"{args.batches} batches of {args.batch_size}", in_batch[size]),
            ("all pairs", everywhere.get(size)),
        ):
            if q is None:
                continue
            lines.append(
                f"| {size} | {pairs.threshold:.4g} / {o.threshold:.4g} | {online_s[size]:.1f} | {where} | "
                f"{q['n_pairs']} | {q['n_exact']} | {q['n_online']} | {fmt(q['recall'])} | "
                f"{fmt(q['precision'])} | {fmt(q['pearson'])} |"
            )
    return lines


def fmt(x: float, digits: int = 3) -> str:
    return "n/a" if x != x else f"{x:.{digits}f}"


def main(argv: list[str] | None = None) -> str:
    args = parse_args(argv)
    torch.set_num_threads(1)
    t_start = time.perf_counter()
    import logging

    logging.getLogger("lerobot.utils.import_utils").setLevel(logging.ERROR)
    from lerobot.datasets import LeRobotDatasetMetadata

    from lerobot_class.data import load_dataset_pairs, pair_inputs
    from lerobot_class.pairs.online import OnlinePairs
    from lerobot_class.pairs.windows import action_windows

    args.work_dir.mkdir(parents=True, exist_ok=True)
    if not (args.dataset_root / "meta" / "info.json").exists():
        from lerobot_class.demos.record import record

        record("fetch_push", root=args.dataset_root, repo_id=REPO_ID, num_episodes=args.episodes, seed=0,
               video=False, progress=False)  # fmt: skip
    meta = LeRobotDatasetMetadata(REPO_ID, root=args.dataset_root)
    cfg = make_config(meta, "exact", args)

    # Pairs: the policy's own inputs (normalised actions, scale) and the exact cache it trains from.
    t0 = time.perf_counter()
    frames, pairs = load_dataset_pairs(cfg, meta, progress=False)
    exact_s = time.perf_counter() - t0
    _, actions, scale = pair_inputs(cfg, meta)
    windows = action_windows(actions, frames.episode_index, cfg.dtw_horizon)  # unscaled, as a batch's
    exact = ExactSet(pairs)
    n = len(windows)
    sizes = [int(s) for s in args.sample_sizes.split(",")]
    onlines, online_s = {}, {}
    for size in sizes:
        t0 = time.perf_counter()
        onlines[size] = OnlinePairs.from_sample(
            actions, frames.episode_index, cfg.dtw_horizon, cfg.pair_quantile, scale, sample_size=size
        )
        online_s[size] = time.perf_counter() - t0
    rng = np.random.default_rng(args.seed)
    batches = [
        np.sort(rng.choice(n, size=min(args.batch_size, n), replace=False)) for _ in range(args.batches)
    ]
    in_batch = batch_quality(windows, exact, onlines, batches)
    everywhere = all_pair_quality(windows, exact, onlines) if n <= args.all_pairs_max_frames else {}
    pair_rows = pair_table(pairs, sizes, onlines, online_s, in_batch, everywhere, args)
    print("\n".join(pair_rows), flush=True)  # the pairs part first: training takes much longer

    # Training: one policy per mode, online at the default sample size.
    trained = {}
    if args.steps > 0:
        for mode in ("exact", "online"):
            trained[mode] = train(meta, mode, args, frames.episode_index, untrained=mode == "exact")
        same_init = all(
            torch.equal(v, trained["online"]["initial"][k]) for k, v in trained["exact"]["initial"].items()
        )
        untrained = trained["exact"]["untrained"]  # the same initial weights in both runs
    wall = time.perf_counter() - t_start

    command = " ".join(["python benchmarks/online_quality.py", *(sys.argv[1:] if argv is None else argv)])
    lines = [
        f"Online pair mode vs the exact cache: FetchPush, {meta.total_episodes} episodes, {n} frames, "
        f"horizon {cfg.dtw_horizon}, quantile {cfg.pair_quantile}; exact threshold {pairs.threshold:.4g} "
        f"({len(pairs)} positives, {exact_s:.1f} s incl. cache read/build).",
        "",
        f"`{command}` on {platform.platform()} ({machine()}, "
        f"{os.cpu_count()} CPUs, torch threads {torch.get_num_threads()}); wall {wall:.0f} s.",
        "",
    ]
    lines += pair_rows
    if trained:
        lines += [
            "",
            f"Held-out retrieval error (chunk MAE, normalised; last {cfg.heldout_fraction:.0%} of episodes vs "
            f"the rest) after {args.steps} steps of batch {args.batch_size}, same seed "
            f"(identical initial encoder: {same_init}); online at online_sample_size {cfg.online_sample_size}.",
            "",
            "| encoder | held-out chunk MAE | final loss (mean of last 10) | pair setup s | train s |",
            "|---|---|---|---|---|",
            f"| untrained | {untrained:.4f} | | | |",
        ]
        for mode, r in trained.items():
            lines.append(
                f"| {mode} | {r['heldout']:.4f} | {r['final_loss']:.3f} | {r['setup_s']:.1f} | {r['train_s']:.0f} |"
            )
    table = "\n".join(lines)
    print(table)
    if args.out is not None:
        args.out.parent.mkdir(parents=True, exist_ok=True)
        args.out.write_text(table + "\n")
    return table


if __name__ == "__main__":
    main()
