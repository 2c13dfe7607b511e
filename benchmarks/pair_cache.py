"""Benchmark of the pair cache engines on realistic action data.

For each action dimension and dataset size: throughput (pairs/s over all N(N-1)/2 pairs) and peak memory
of the exact numba engine, aeon's `dtw_pairwise_distance` timed in the same run on a subset, their ratio,
and the approximate mode's recall and reduction in DTW evaluations. Prints a markdown table.

    python benchmarks/pair_cache.py                       # N = 5k..40k, A = 2 and 10
    python benchmarks/pair_cache.py --quick               # a few seconds
    python benchmarks/pair_cache.py --sizes 27000 --dims 2 --out table.md

Approximate mode at scale (`--approximate`): for each size, one fresh process builds the approximate cache
from actions (`find_positive_pairs(..., mode="approximate")`) and reports wall time, its absolute peak
RSS, the recall measured on exact anchor rows, and DTW evaluations; the baseline (the exact numba engine) is
run in the same invocation, in full for sizes <= --exact-max (then the true recall is printed too) and
otherwise on an --exact-probe-frame prefix, its time projected to N by the pair count. The quantile gives
--per-frame positives per frame (q = k / (N - 1), see lerobot_class/pairs/approximate.py).

    python benchmarks/pair_cache.py --approximate --sizes 250000 1000000 --dims 10
    python benchmarks/pair_cache.py --approximate --sizes 250000 --dataset /path/to/lerobot/dataset
"""

from __future__ import annotations

import argparse
import json
import logging
import multiprocessing
import os
import resource
import threading
import time
import tracemalloc
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path

import numba
import numpy as np
from common import machine

from lerobot_class.pairs import action_windows, find_positive_pairs_with_stats, num_positives
from lerobot_class.pairs.approximate import approximate_positive_pairs, quantile_for
from lerobot_class.pairs.numba_dtw import numba_positive_pairs
from lerobot_class.pairs.recall import pair_recall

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


def recorded_actions(root: str, n: int, seed: int) -> tuple[np.ndarray, np.ndarray]:
    """A recorded LeRobot dataset's actions, min-max normalised to [-1, 1] (as the policy sees them), its
    episodes repeated until n frames, each copy with its own offset (sd 0.05) and noise (sd 0.01)."""
    from lerobot_class.data import read_dataset_actions

    frames = read_dataset_actions(root)
    act = np.asarray(frames.action, dtype=np.float64)
    lo, hi = act.min(axis=0), act.max(axis=0)
    act = 2.0 * (act - lo) / np.where(hi > lo, hi - lo, 1.0) - 1.0
    episodes = np.asarray(frames.episode_index)
    bounds = np.flatnonzero(np.diff(episodes)) + 1
    parts = np.split(act, bounds)
    rng = np.random.default_rng(seed)
    out, eps, total, e = [], [], 0, 0
    while total < n:
        part = parts[e % len(parts)][: n - total]
        out.append(part + rng.normal(0.0, 0.05, size=act.shape[1]) + rng.normal(0.0, 0.01, size=part.shape))
        eps.append(np.full(len(part), e))
        total += len(part)
        e += 1
    return np.concatenate(out), np.concatenate(eps)


def bench_data(source: str, n: int, dim: int, seed: int) -> tuple[np.ndarray, np.ndarray]:
    return (
        smooth_trajectories(n, dim, seed + dim)
        if source == "synthetic"
        else recorded_actions(source, n, seed)
    )


def _approx_run(source: str, n: int, dim: int, args: dict) -> dict:
    """One approximate build in this (fresh) process: timings, absolute peak RSS, the build's stats."""
    numba.set_num_threads(args["threads"])
    actions, episodes = bench_data(source, n, dim, args["seed"])
    q = quantile_for(n, args["per_frame"])
    warm_a, warm_e = smooth_trajectories(3000, actions.shape[1], 1)  # compile/load kernels outside the timing
    find_positive_pairs_with_stats(
        warm_a, warm_e, args["horizon"], quantile_for(3000, 20), mode="approximate"
    )
    wall, cpu = time.perf_counter(), time.process_time()
    with PeakRSS() as mem:
        pairs, stats = find_positive_pairs_with_stats(
            actions, episodes, args["horizon"], q, mode="approximate", approximate_options=args["options"]
        )
    wall, cpu = time.perf_counter() - wall, time.process_time() - cpu
    out = {
        "source": source, "n": n, "A": actions.shape[1], "q": q, "m": len(pairs), "wall": wall, "cpu": cpu,
        **stats, "peak_rss_mib": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024,
        "build_mib": mem.peak_mib,
    }  # fmt: skip
    if n <= args["exact_max"]:
        windows = action_windows(actions, episodes, args["horizon"])
        t0, c0 = time.perf_counter(), time.process_time()
        exact = numba_positive_pairs(windows, len(pairs), seed=args["seed"])
        out["exact_wall"], out["exact_cpu"] = time.perf_counter() - t0, time.process_time() - c0
        out["true_recall"] = pair_recall(pairs, exact)
    else:
        probe = args["exact_probe"]
        windows = action_windows(actions[:probe], episodes[:probe], args["horizon"])
        m_probe = num_positives(probe, quantile_for(probe, args["per_frame"]))
        t0, c0 = time.perf_counter(), time.process_time()
        numba_positive_pairs(windows, m_probe, seed=args["seed"])
        ratio = (n * (n - 1)) / (probe * (probe - 1))
        out["exact_wall"] = (time.perf_counter() - t0) * ratio
        out["exact_cpu"] = (time.process_time() - c0) * ratio
        out["exact_projected"] = True
    return out


def approximate_benchmark(args: argparse.Namespace) -> list[str]:
    header = (
        "| data | A | N | per frame | m | approx s | CPU s | peak RSS MiB | build MiB | recall (anchors) "
        "| recall >= | true recall | DTW candidates | DPs | fewer DTW evals | exact CPU s | speed-up (CPU) "
        "| search s | DTW s | recall s |"
    )
    lines = [header, "|" + "---|" * (header.count("|") - 1)]
    print(lines[0], lines[1], sep="\n", flush=True)
    options = json.loads(args.options) if args.options else {}
    options.setdefault("threads", args.threads)
    options.setdefault("candidate_factor", args.candidate_factor)
    shared = {
        "threads": args.threads, "seed": args.seed, "per_frame": args.per_frame, "horizon": args.horizon,
        "options": options, "exact_max": args.exact_max, "exact_probe": args.exact_probe,
    }  # fmt: skip
    sources = list(args.dataset or [])
    if not sources or args.synthetic_too:
        sources.insert(0, "synthetic")
    ctx = multiprocessing.get_context("spawn")
    for source in sources:
        for dim in args.dims if source == "synthetic" else [0]:
            for n in args.sizes:
                with ProcessPoolExecutor(max_workers=1, mp_context=ctx) as pool:
                    r = pool.submit(_approx_run, source, n, dim, shared).result()
                name = "synthetic" if source == "synthetic" else Path(source).name
                exact = f"{r['exact_cpu']:.0f}" + (" (proj.)" if r.get("exact_projected") else "")
                true = f"{r['true_recall']:.4f}" if "true_recall" in r else "-"
                row = (
                    f"| {name} | {r['A']} | {n:,} | {2 * r['m'] / n:.0f} | {r['m'] / 1e6:.2f} M | {r['wall']:.1f} "
                    f"| {r['cpu']:.1f} | {r['peak_rss_mib']:.0f} | {r['build_mib']:.0f} "
                    f"| {r['recall']:.4f} ({r['recall_anchors']}) | {r['recall_lower_bound']:.4f} | {true} "
                    f"| {r['n_candidates'] / 1e6:.1f} M | {r['n_dp'] / 1e6:.1f} M | {r['reduction']:.0f}x | {exact} "
                    f"| {r['exact_cpu'] / r['cpu']:.1f}x | {r['search_s']:.1f} | {r['dtw_s']:.1f} "
                    f"| {r['seconds']['recall']:.1f} |"
                )
                lines.append(row)
                print(row, flush=True)
                logger.info("stats: %s", json.dumps(r, default=str))
    lines.append(
        f"\nmachine: {machine()}, {args.threads} "
        f"numba/FAISS threads; H={args.horizon}, q = {args.per_frame} / (N - 1) (~{args.per_frame} positives per "
        f"frame); options {options}. approx s / CPU s: wall and process CPU time of "
        "find_positive_pairs(mode='approximate') from actions (index, plan, candidates + DTW, selection, "
        "recall); peak RSS: the whole fresh process (data and the torch + lerobot imports, ~0.9 GiB, included); "
        "build MiB: peak RSS above the start of the build; recall: on exact anchor rows at the approximate "
        "threshold, 'recall >=' its implied bound against the exact m-set, 'true recall' against the exact "
        "engine (sizes <= --exact-max); exact CPU s: the exact numba engine in the same run (proj.: its CPU "
        "time on an --exact-probe prefix x the pair-count ratio); speed-up by CPU time (robust when other "
        "jobs share the cores)."
    )
    print(lines[-1])
    return lines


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
        "--candidate-factor",
        type=float,
        default=2.0,
        help="approximate: candidates per anchor / positives per frame",
    )
    parser.add_argument("--no-approx", action="store_true", help="skip the approximate mode")
    parser.add_argument("--approximate", action="store_true", help="the approximate-mode benchmark at scale")
    parser.add_argument("--per-frame", type=float, default=40, help="approximate: positives per frame")
    parser.add_argument(
        "--dataset", nargs="+", help="approximate: recorded LeRobot dataset root(s), tiled to N"
    )
    parser.add_argument(
        "--synthetic-too", action="store_true", help="with --dataset: also the synthetic data"
    )
    parser.add_argument(
        "--exact-max", type=int, default=30_000, help="approximate: full exact baseline up to N"
    )
    parser.add_argument("--exact-probe", type=int, default=20_000, help="approximate: exact baseline prefix")
    parser.add_argument("--options", help="approximate options as JSON, e.g. '{\"nprobe\": 8}'")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--out", type=Path, help="also write the markdown table to this file")
    args = parser.parse_args()
    logging.basicConfig(level=logging.WARNING, format="%(levelname)s %(name)s: %(message)s")
    logger.setLevel(logging.INFO)
    if args.quick:
        args.sizes, args.aeon_subset = [2_000], 200
    numba.set_num_threads(args.threads)
    if args.approximate:
        lines = approximate_benchmark(args)
        if args.out:
            args.out.write_text("\n".join(lines) + "\n")
        return

    warm = action_windows(*smooth_trajectories(300, 2, 0), args.horizon)  # compile outside the timings
    numba_positive_pairs(warm, num_positives(len(warm), args.quantile), sample_size=1_000)
    approximate_positive_pairs(warm, num_positives(len(warm), args.quantile))
    logging.getLogger("lerobot_class.pairs.approximate").setLevel(logging.ERROR)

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
                    approximate_positive_pairs, windows, m, {"candidate_factor": args.candidate_factor}
                )
                row += (
                    f" {a_wall:.2f} | {pair_recall(approx, exact):.4f} | {stats['n_dtw'] / 1e6:.2f} M "
                    f"| {stats['reduction']:.0f}x |"
                )
            lines.append(row)
            print(row, flush=True)
    notes = (
        f"\nmachine: {machine()}, {args.threads} numba "
        f"threads (aeon n_jobs={args.threads}); q={args.quantile}, H={args.horizon}, m = floor(q N(N-1)/2). "
        "exact s / CPU s: wall and process CPU time of the exact numba engine (plan + pass + selection); "
        "Mpairs/s = all N(N-1)/2 pairs per wall second; peak = resident memory above the start of the call; "
        f"aeon = dtw_pairwise_distance on {args.aeon_subset} random windows, same run; speed-up (CPU) compares "
        "pairs per CPU second (robust when other jobs share the cores); approx = exact DTW on the "
        f"ANN candidates ({args.candidate_factor} x the positives per frame), recall vs the exact positives, "
        "'fewer DTW evals' = all pairs / DTW evaluations."
    )
    print(notes)
    if args.out:
        args.out.write_text("\n".join(lines) + "\n" + notes + "\n")


if __name__ == "__main__":
    main()
