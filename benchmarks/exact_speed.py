"""Exact numba pair engine vs aeon's `dtw_pairwise_distance`, timed on the same data in the same run.

The data is `smooth_trajectories` of benchmarks/pair_cache.py (piecewise-linear smoothed moves, 10-D by
default). Each repeat times the whole exact engine (plan + pass + selection) on all N(N-1)/2 pairs and
aeon (n_jobs = numba threads) on a random subset of windows, and compares pairs per second (aeon's rate
scaled by its pair count). Repeats interleave the two, so machine load hits both; the median ratio is the
figure to quote, the spread shows the noise.

    python benchmarks/exact_speed.py                     # N = 15k, A = 10, 3 repeats
    python benchmarks/exact_speed.py --n 3000 --repeats 1 --aeon-subset 200   # seconds
"""

from __future__ import annotations

import argparse
import time

import numba
import numpy as np
from common import machine
from pair_cache import smooth_trajectories

from lerobot_class.pairs import action_windows, num_positives  # noqa: E402
from lerobot_class.pairs.numba_dtw import numba_positive_pairs  # noqa: E402


def aeon_seconds_per_pair(windows: np.ndarray, subset: int, n_jobs: int, seed: int) -> tuple[float, float]:
    """(wall, CPU) seconds per pair of aeon's dtw_pairwise_distance on `subset` random windows."""
    from aeon.distances import dtw_pairwise_distance

    rng = np.random.default_rng(seed)
    idx = np.sort(rng.choice(len(windows), size=min(subset, len(windows)), replace=False))
    series = np.ascontiguousarray(windows[idx].transpose(0, 2, 1))  # aeon: (cases, channels, time)
    wall, cpu = time.perf_counter(), time.process_time()
    dtw_pairwise_distance(series, n_jobs=n_jobs)
    wall, cpu = time.perf_counter() - wall, time.process_time() - cpu
    pairs = len(idx) * (len(idx) - 1) / 2
    return wall / pairs, cpu / pairs


def main() -> None:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--n", type=int, default=15_000, help="frames")
    parser.add_argument("--dim", type=int, default=10, help="action dimensions")
    parser.add_argument("--horizon", type=int, default=16)
    parser.add_argument("--quantile", type=float, default=0.025)
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--aeon-subset", type=int, default=600, help="windows in aeon's timed subset")
    parser.add_argument("--threads", type=int, default=numba.config.NUMBA_NUM_THREADS)
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args()
    numba.set_num_threads(args.threads)

    from aeon.distances import dtw_pairwise_distance

    actions, episodes = smooth_trajectories(args.n, args.dim, args.seed + args.dim)
    windows = action_windows(actions, episodes, args.horizon)
    m = num_positives(len(windows), args.quantile)
    total = len(windows) * (len(windows) - 1) / 2
    warm = windows[:300]  # compile / load both caches outside the timings
    numba_positive_pairs(warm, num_positives(len(warm), args.quantile), sample_size=1_000)
    dtw_pairwise_distance(np.ascontiguousarray(warm[:20].transpose(0, 2, 1)), n_jobs=args.threads)

    print("| repeat | exact s | exact CPU s | exact Mpairs/s | aeon Mpairs/s | ratio | ratio (CPU) |")
    print("|---:|---:|---:|---:|---:|---:|---:|")
    ratios, cpu_ratios, first = [], [], None
    for rep in range(args.repeats):
        wall, cpu = time.perf_counter(), time.process_time()
        got = numba_positive_pairs(windows, m, seed=args.seed)
        wall, cpu = time.perf_counter() - wall, time.process_time() - cpu
        if first is None:
            first = got
        else:  # the engine is deterministic: every repeat returns the same pairs
            assert np.array_equal(first.i, got.i) and np.array_equal(first.j, got.j)
        a_wall, a_cpu = aeon_seconds_per_pair(windows, args.aeon_subset, args.threads, args.seed + rep)
        ratio, cpu_ratio = a_wall * total / wall, a_cpu * total / cpu
        ratios.append(ratio)
        cpu_ratios.append(cpu_ratio)
        print(
            f"| {rep} | {wall:.2f} | {cpu:.2f} | {total / wall / 1e6:.1f} | {1 / a_wall / 1e6:.3f} "
            f"| {ratio:.0f}x | {cpu_ratio:.0f}x |",
            flush=True,
        )
    print(
        f"\nmedian ratio {np.median(ratios):.0f}x (min {min(ratios):.0f}x, max {max(ratios):.0f}x); "
        f"median CPU-time ratio {np.median(cpu_ratios):.0f}x. N={args.n:,}, A={args.dim}, H={args.horizon}, "
        f"q={args.quantile}, m={m:,}; {args.threads} numba threads, aeon n_jobs={args.threads} on "
        f"{args.aeon_subset} random windows per repeat; {machine()}."
    )


if __name__ == "__main__":
    main()
