"""Benchmark of the pair cache engines on realistic action data.

For each action dimension and dataset size: throughput (pairs/s over all N(N-1)/2 pairs) and peak memory
of the exact numba engine, aeon's `dtw_pairwise_distance` timed in the same run on a subset, their ratio,
and the approximate mode's recall and reduction in DTW evaluations. Prints a markdown table.

    python benchmarks/pair_cache.py                       # N = 5k..40k, A = 2 and 10
    python benchmarks/pair_cache.py --quick               # a few seconds
    python benchmarks/pair_cache.py --sizes 27000 --dims 2 --out table.md
"""

from __future__ import annotations

import argparse
import logging
import os
import platform
import threading
import time
import tracemalloc
from pathlib import Path

import numba
import numpy as np

from lerobot_class.pairs import action_windows, num_positives
from lerobot_class.pairs.approximate import approximate_positive_pairs, pair_recall
from lerobot_class.pairs.fast import numba_positive_pairs

logger = logging.getLogger("pair_cache_benchmark")


def smooth_trajectories(n: int, dim: int, seed: int, lengths: tuple[int, int] = (100, 300)):
    """Multi-episode actions like teleoperated demos: piecewise-linear moves between random waypoints,
    smoothed (moving average), plus small sensor noise. Returns (actions (n, dim), episode_index (n,))."""
    rng = np.random.default_rng(seed)
    actions, episodes, total, e = [], [], 0, 0
    kernel = np.ones(9) / 9
    while total < n:
        size = min(int(rng.integers(lengths[0], lengths[1] + 1)), n - total)
        pad = 10
        knots = np.unique(
            np.concatenate([[0, size + 2 * pad], rng.integers(1, size + 2 * pad, size // 25 + 1)])
        )
        waypoints = np.cumsum(rng.normal(0.0, 0.5, size=(len(knots), dim)), axis=0)
        t = np.arange(size + 2 * pad)
        path = np.stack([np.interp(t, knots, waypoints[:, c]) for c in range(dim)], axis=1)
        path = np.stack([np.convolve(path[:, c], kernel, mode="same") for c in range(dim)], axis=1)
        actions.append(path[pad : pad + size] + rng.normal(0.0, 0.005, size=(size, dim)))
        episodes.append(np.full(size, e))
        total += size
        e += 1
    return np.concatenate(actions), np.concatenate(episodes)


class PeakRSS:
    """Peak resident memory above the level at entry, sampled every few ms (numba allocations included,
    which tracemalloc does not see); falls back to tracemalloc where /proc is missing."""

    def __init__(self) -> None:
        self.peak_mib = 0.0

    @staticmethod
    def _rss() -> int | None:
        try:
            with open("/proc/self/statm") as f:
                return int(f.read().split()[1]) * os.sysconf("SC_PAGE_SIZE")
        except OSError:
            return None

    def __enter__(self) -> PeakRSS:
        self._base = self._rss()
        self._peak = self._base or 0
        self._stop = threading.Event()
        if self._base is None:
            tracemalloc.start()
        else:
            self._thread = threading.Thread(target=self._watch, daemon=True)
            self._thread.start()
        return self

    def _watch(self) -> None:
        while not self._stop.wait(0.005):
            self._peak = max(self._peak, self._rss() or 0)

    def __exit__(self, *exc) -> None:
        if self._base is None:
            self.peak_mib = tracemalloc.get_traced_memory()[1] / 2**20
            tracemalloc.stop()
            return
        self._stop.set()
        self._thread.join()
        self._peak = max(self._peak, self._rss() or 0)
        self.peak_mib = (self._peak - self._base) / 2**20


def timed(fn, *args, **kwargs):
    wall, cpu = time.perf_counter(), time.process_time()
    with PeakRSS() as mem:
        out = fn(*args, **kwargs)
    return out, time.perf_counter() - wall, time.process_time() - cpu, mem.peak_mib


def aeon_rate(windows: np.ndarray, subset: int, n_jobs: int, seed: int) -> tuple[float, float]:
    """aeon (pairs per wall second, pairs per CPU second): dtw_pairwise_distance on a random subset."""
    from aeon.distances import dtw_pairwise_distance

    rng = np.random.default_rng(seed)
    idx = np.sort(rng.choice(len(windows), size=min(subset, len(windows)), replace=False))
    series = np.ascontiguousarray(windows[idx].transpose(0, 2, 1))
    dtw_pairwise_distance(series[:20], n_jobs=n_jobs)  # compile / load the cache outside the timing
    wall, cpu = time.perf_counter(), time.process_time()
    dtw_pairwise_distance(series, n_jobs=n_jobs)
    pairs = len(idx) * (len(idx) - 1) / 2
    return pairs / (time.perf_counter() - wall), pairs / (time.process_time() - cpu)


def main() -> None:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--sizes", type=int, nargs="+", default=[5_000, 10_000, 20_000, 27_000, 40_000])
    parser.add_argument("--dims", type=int, nargs="+", default=[2, 10])
    parser.add_argument("--quick", action="store_true", help="tiny run (N = 2000, small aeon subset)")
    parser.add_argument("--quantile", type=float, default=0.025)
    parser.add_argument("--horizon", type=int, default=16)
    parser.add_argument("--threads", type=int, default=numba.config.NUMBA_NUM_THREADS)
    parser.add_argument("--aeon-subset", type=int, default=600, help="windows in aeon's timed subset")
    parser.add_argument(
        "--candidate-factor", type=float, default=2.0, help="approximate mode: candidates / m"
    )
    parser.add_argument("--no-approx", action="store_true", help="skip the approximate mode")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--out", type=Path, help="also write the markdown table to this file")
    args = parser.parse_args()
    logging.basicConfig(level=logging.WARNING, format="%(levelname)s %(name)s: %(message)s")
    if args.quick:
        args.sizes, args.aeon_subset = [2_000], 200
    numba.set_num_threads(args.threads)

    warm = action_windows(*smooth_trajectories(300, 2, 0), args.horizon)  # compile outside the timings
    numba_positive_pairs(warm, num_positives(len(warm), args.quantile), sample_size=1_000)
    approximate_positive_pairs(warm, num_positives(len(warm), args.quantile))

    header = (
        "| A | N | pairs | exact s | CPU s | Mpairs/s | peak MiB | aeon Mpairs/s | speed-up | speed-up (CPU) "
        "| approx s | recall | DTW evals | fewer DTW evals |"
    )
    lines = [header, "|" + "---|" * (header.count("|") - 1)]
    print(lines[0], flush=True)
    print(lines[1], flush=True)
    for dim in args.dims:
        for n in args.sizes:
            actions, episodes = smooth_trajectories(n, dim, args.seed + dim)
            windows = action_windows(actions, episodes, args.horizon)
            m = num_positives(n, args.quantile)
            total = n * (n - 1) // 2
            exact, wall, cpu, peak = timed(numba_positive_pairs, windows, m, seed=args.seed)
            aeon_wall, aeon_cpu = aeon_rate(windows, args.aeon_subset, args.threads, args.seed)
            row = (
                f"| {dim} | {n:,} | {total / 1e6:.1f} M | {wall:.2f} | {cpu:.2f} | {total / wall / 1e6:.1f} "
                f"| {peak:.0f} | {aeon_wall / 1e6:.2f} | {total / wall / aeon_wall:.0f}x "
                f"| {total / cpu / aeon_cpu:.0f}x |"
            )
            if args.no_approx:
                row += " - | - | - | - |"
            else:
                (approx, stats), a_wall, _, _ = timed(
                    approximate_positive_pairs,
                    windows,
                    m,
                    candidate_factor=args.candidate_factor,
                    seed=args.seed,
                )
                row += (
                    f" {a_wall:.2f} | {pair_recall(approx, exact):.4f} | {stats.n_dtw / 1e6:.2f} M "
                    f"| {stats.reduction:.0f}x |"
                )
            lines.append(row)
            print(row, flush=True)
    notes = (
        f"\nmachine: {platform.processor() or platform.machine()}, {os.cpu_count()} CPUs, {args.threads} numba "
        f"threads (aeon n_jobs={args.threads}); q={args.quantile}, H={args.horizon}, m = floor(q N(N-1)/2). "
        "exact s / CPU s: wall and process CPU time of the exact numba engine (plan + pass + selection); "
        "Mpairs/s = all N(N-1)/2 pairs per wall second; peak = resident memory above the start of the call; "
        f"aeon = dtw_pairwise_distance on {args.aeon_subset} random windows, same run; speed-up (CPU) compares "
        "pairs per CPU second (robust when other jobs share the cores); approx = exact DTW on the "
        f"{args.candidate_factor} m smallest-L2 candidates, recall vs the exact positives, "
        "'fewer DTW evals' = all pairs / DTW evaluations."
    )
    print(notes)
    if args.out:
        args.out.write_text("\n".join(lines) + "\n" + notes + "\n")


if __name__ == "__main__":
    main()
