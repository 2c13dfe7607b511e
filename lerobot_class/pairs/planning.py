"""The threshold plan shared by every engine: a deterministic pair sample, its exact DTW, and increasing
upper bounds of the m-th smallest distance; plus the index arithmetic of unordered pairs.
"""

from __future__ import annotations

import math
from collections.abc import Iterator

import numpy as np

from .kernels import _paired_dtw, _paired_l2

# Pairs sampled to plan the threshold (all pairs for small N, see `default_sample_size`).
SAMPLE_PAIRS = 200_000
# Up to this many pairs (N <= 2829) the plan's sample is every pair, so no tile pass runs: its kernels take
# ~40 s to compile on a first build (2 CPU cores), while every pair of 2.5k windows takes ~1 s to compute.
EXHAUSTIVE_PAIRS = 4_000_000
SAMPLE_Z = 5.0  # safety margin of the planned rank, in binomial standard deviations


def total_pairs(n: int) -> int:
    """P = N (N - 1) / 2 unordered pairs of distinct frames."""
    return n * (n - 1) // 2


def check_windows(windows: np.ndarray) -> np.ndarray:
    """(N, H, A) finite float64 C-contiguous windows with N >= 2; raises ValueError otherwise."""
    w = np.ascontiguousarray(windows, dtype=np.float64)
    if w.ndim != 3 or w.shape[0] < 2 or w.shape[1] < 1 or w.shape[2] < 1:
        raise ValueError(f"windows must be an (N >= 2, H >= 1, A >= 1) array, got shape {np.shape(windows)}.")
    if not np.isfinite(w).all():
        row = int(np.flatnonzero(~np.isfinite(w).all(axis=(1, 2)))[0])
        raise ValueError(f"Non-finite value in window {row}.")
    return w


def check_m(m: int, n: int) -> int:
    """m as an int in [1, P]; ValueError otherwise."""
    total = total_pairs(n)
    if not 1 <= int(m) <= total:
        raise ValueError(f"m must lie in [1, {total}] for {n} frames, got {m}.")
    return int(m)


def pair_from_index(k: np.ndarray, n: int) -> tuple[np.ndarray, np.ndarray]:
    """Unordered pair (i < j) of each linear index k in [0, P), row-major over the upper triangle."""
    k = np.asarray(k, dtype=np.int64)

    def start(i: np.ndarray) -> np.ndarray:  # linear index of the first pair of row i
        return i * (2 * n - i - 1) // 2

    b = 2.0 * n - 1.0
    i = np.floor((b - np.sqrt(np.maximum(b * b - 8.0 * k, 0.0))) / 2).astype(np.int64)
    i = np.clip(i, 0, n - 2)
    for _ in range(3):  # repair float rounding of the closed form
        i = np.where(start(i) > k, i - 1, i)
        i = np.where(start(i + 1) <= k, i + 1, i)
    start_i = start(i)
    j = k - start_i + i + 1
    return i, j


class ThresholdPlan:
    """Increasing upper-bound candidates for the m-th smallest distance, from a deterministic pair sample.

    The first bound is the sample's order statistic at rank k = q S + z sd(Binomial(S, q)), so that
    count(d <= t) >= m fails with a probability of order 1e-7; each later bound doubles k (the last is inf).
    For the first bound only the k smallest sampled distances matter, and they are at most the k-th smallest
    squared L2 (an upper bound of DTW), so every sampled pair above that is abandoned early. When the
    sample is all pairs, the first bound is the exact m-th smallest distance and `sample` holds them all.
    """

    def __init__(self, w: np.ndarray, i: np.ndarray, j: np.ndarray, m: int, exhaustive: bool) -> None:
        self._w, self._i, self._j = w, i, j
        self._lo, self._hi = w.min(axis=1), w.max(axis=1)
        self.m = m
        self.exhaustive = exhaustive
        size = len(i)
        if exhaustive:  # the sample is every pair: its m-th smallest is the exact m-th distance
            self.rank = m
        else:
            q = m / total_pairs(len(w))
            self.rank = min(
                size, int(math.ceil(q * size + SAMPLE_Z * math.sqrt(size * q * (1 - q)) + SAMPLE_Z**2))
            )
        # The rank-th smallest squared L2 bounds the rank-th smallest DTW: abandon every pair above it.
        cap = float(np.partition(_paired_l2(w, i, j), self.rank - 1)[self.rank - 1])
        cap *= 1.0 + 1e-9  # DTW <= L2 holds in reals; the margin absorbs rounding when they are equal
        d = _paired_dtw(w, self._lo, self._hi, i, j, cap)
        self.first = float(np.partition(d, self.rank - 1)[self.rank - 1])
        if not math.isfinite(self.first):  # cannot happen beyond rounding; stay exact regardless
            d = _paired_dtw(w, self._lo, self._hi, i, j, np.inf)
            self.first = float(np.partition(d, self.rank - 1)[self.rank - 1])
        self.sample: tuple[np.ndarray, np.ndarray, np.ndarray] | None = (d, i, j) if exhaustive else None

    def bounds(self) -> Iterator[float]:
        yield self.first
        full = np.sort(_paired_dtw(self._w, self._lo, self._hi, self._i, self._j, np.inf))
        rank = 2 * self.rank
        while rank <= len(full):
            yield float(full[rank - 1])
            rank *= 2
        yield math.inf


def sample_pairs(n: int, size: int, seed: int) -> tuple[np.ndarray, np.ndarray, bool]:
    """`size` uniform unordered pairs (with replacement), or all P pairs when P <= size. Deterministic."""
    total = total_pairs(n)
    if total <= size:
        i, j = np.triu_indices(n, k=1)
        return i.astype(np.int64), j.astype(np.int64), True
    rng = np.random.default_rng(seed)
    k = rng.integers(0, total, size=size, dtype=np.int64)
    i, j = pair_from_index(k, n)
    return i, j, False


def default_sample_size(n: int) -> int:
    """Pairs sampled for the plan: all of them up to EXHAUSTIVE_PAIRS, else SAMPLE_PAIRS."""
    total = total_pairs(n)
    return total if total <= EXHAUSTIVE_PAIRS else SAMPLE_PAIRS


def plan(windows: np.ndarray, m: int, seed: int = 0, sample_size: int | None = None) -> ThresholdPlan:
    """Threshold plan from the exact DTW of a deterministic sample of pairs."""
    w = check_windows(windows)
    m = check_m(m, len(w))
    sample_size = sample_size or default_sample_size(len(w))
    i, j, exhaustive = sample_pairs(len(w), sample_size, seed)
    return ThresholdPlan(w, i, j, m, exhaustive)
