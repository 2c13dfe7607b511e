"""Approximate positives for very large N: exact DTW only on candidate pairs found by squared L2.

The squared L2 distance of the flattened windows is the cost of one warping path (the diagonal), so it is
an exact upper bound of this DTW: pairs with a small L2 certainly have a small DTW, and in practice nearly
all small-DTW pairs also have a small L2. Candidates are the pairs whose L2 lies under the quantile of
`candidate_factor * m` pairs (estimated from a deterministic sample), found by blocked float64 matrix
products (or FAISS range search when installed); only they get an exact DTW, and the m smallest of those
are returned. Every returned distance is an exact DTW; only the set may miss a few true positives
(`pair_recall` measures it).
"""

from __future__ import annotations

import logging
import math
from dataclasses import dataclass

import numpy as np
from numba import njit, prange
from tqdm.auto import tqdm

from .fast import (
    SAFETY,
    FrameTiles,
    _cost_tile_cols,
    _envelope_suffix,
    _pair_dp,
    check_m,
    check_windows,
    default_sample_size,
    plan,
    sample_pairs,
    select_smallest,
    total_pairs,
)
from .selection import PositivePairs

logger = logging.getLogger(__name__)


@dataclass(frozen=True)
class ApproximateStats:
    """How much work the approximate mode did; `reduction` = all pairs / DTW evaluations."""

    n_pairs: int  # P = N (N - 1) / 2
    n_candidates: int  # pairs under the L2 candidate threshold = DTW evaluations
    candidate_threshold: float
    backend: str

    @property
    def n_dtw(self) -> int:
        return self.n_candidates

    @property
    def reduction(self) -> float:
        return self.n_pairs / max(self.n_candidates, 1)


@njit(cache=True, parallel=True)
def _candidate_pass(w, lo, hi, ft, r, pi, pj, starts, t, out_d):
    """Exact DTW (inf when > t) of the candidate pairs, grouped in anchor blocks pi[starts[b]:starts[b+1]].

    Each block computes one cost tile between its anchors' frames and the frames its candidates use, then
    runs the same cascade as the exact engine: first + last cell, envelope bound, abandoned DP.
    """
    h = w.shape[1]
    n_frames = ft.shape[1]
    for b in prange(starts.shape[0] - 1):
        s0, s1 = starts[b], starts[b + 1]
        if s1 <= s0:
            continue
        a0 = pi[s0]
        a1 = pi[s0]
        for k in range(s0, s1):
            a0 = min(a0, pi[k])
            a1 = max(a1, pi[k])
        fa = r[a0, 0]
        fb = r[a1, h - 1] + 1
        slot = np.full(n_frames, -1, np.int64)
        cols = np.empty(min(n_frames, (s1 - s0) * h), np.int64)
        n_cols = 0
        for k in range(s0, s1):
            for s in range(h):
                f = r[pj[k], s]
                if slot[f] < 0:
                    slot[f] = n_cols
                    cols[n_cols] = f
                    n_cols += 1
        dm = _cost_tile_cols(ft, fa, fb, cols[:n_cols])
        ncol = np.uint64(n_cols)
        prev = np.empty(h)
        cur = np.empty(h)
        rest = np.empty(h + 1)
        rest[h] = 0.0
        ri = np.empty(h, np.uint64)
        rj = np.empty(h, np.uint64)
        for k in range(s0, s1):
            i, j = pi[k], pj[k]
            for s in range(h):
                ri[s] = r[i, s] - fa
                rj[s] = slot[r[j, s]]
            out_d[k] = np.inf
            c00 = dm[ri[0] * ncol + rj[0]]
            if h == 1:
                if c00 <= t:
                    out_d[k] = c00
                continue
            if c00 + dm[ri[h - 1] * ncol + rj[h - 1]] > t:
                continue
            total = _envelope_suffix(w[i], lo, hi, j, rest)
            if total * SAFETY > t:
                continue
            out_d[k] = _pair_dp(dm, ncol, ri, rj, t, rest, prev, cur)


def _candidate_threshold(x: np.ndarray, fraction: float, seed: int, sample_size: int) -> float:
    """Squared-L2 quantile at `fraction` of all pairs, from a deterministic sample (inf when fraction >= 1)."""
    if fraction >= 1.0:
        return math.inf
    i, j, _ = sample_pairs(len(x), sample_size, seed + 1)
    diff = x[i] - x[j]
    l2 = np.sort(np.einsum("ij,ij->i", diff, diff))
    rank = max(1, math.ceil(fraction * len(l2)))
    return math.inf if rank >= len(l2) else float(l2[rank - 1])


def _candidates_numpy(x: np.ndarray, tau: float, block: int, progress: bool):
    """(i, j) with j > i and squared L2 <= tau, by blocked float64 matrix products, sorted by (i, j); and
    the start of each block of `block` anchors in that list."""
    n = len(x)
    norms = np.einsum("ij,ij->i", x, x)
    iis, js, starts, count = [], [], [0], 0
    for a0 in tqdm(range(0, n - 1, block), desc="L2 candidates", unit="block", disable=not progress):
        a1 = min(a0 + block, n - 1)
        l2 = x[a0:a1] @ x[a0 + 1 :].T  # in place: ||a||^2 + ||b||^2 - 2 a.b
        l2 *= -2.0
        l2 += norms[a0:a1, None]
        l2 += norms[None, a0 + 1 :]
        for r in range(1, a1 - a0):
            l2[r, :r] = np.nan  # pairs with j <= i
        ii, jj = np.nonzero(l2 <= tau)
        iis.append((ii + a0).astype(np.int64))
        js.append((jj + a0 + 1).astype(np.int64))
        count += len(ii)
        starts.append(count)
    return np.concatenate(iis), np.concatenate(js), np.array(starts, dtype=np.int64)


def _candidates_faiss(x: np.ndarray, tau: float, block: int, progress: bool):
    """Same candidates from FAISS range search (float32 L2, so membership at the boundary may differ)."""
    import faiss  # noqa: PLC0415 (optional dependency)

    n, dim = x.shape
    xf = np.ascontiguousarray(x, dtype=np.float32)
    index = faiss.IndexFlatL2(dim)
    index.add(xf)
    radius = float(np.nextafter(np.float32(tau), np.float32(np.inf))) if math.isfinite(tau) else float("inf")
    iis, js, starts, count = [], [], [0], 0
    for a0 in tqdm(range(0, n - 1, block), desc="L2 candidates (faiss)", unit="block", disable=not progress):
        a1 = min(a0 + block, n - 1)
        lims, _, labels = index.range_search(xf[a0:a1], radius)
        rows = np.repeat(np.arange(a0, a1), np.diff(lims.astype(np.int64)))
        keep = labels > rows
        order = np.lexsort((labels[keep], rows[keep]))
        iis.append(rows[keep][order].astype(np.int64))
        js.append(labels[keep][order].astype(np.int64))
        count += int(keep.sum())
        starts.append(count)
    return np.concatenate(iis), np.concatenate(js), np.array(starts, dtype=np.int64)


def approximate_positive_pairs(
    windows: np.ndarray,
    m: int,
    candidate_factor: float = 2.0,
    block: int = 64,
    backend: str = "auto",
    seed: int = 0,
    sample_size: int | None = None,
    progress: bool = False,
) -> tuple[PositivePairs, ApproximateStats]:
    """The m smallest-DTW pairs among ~candidate_factor * m L2 candidates, and the work it took.

    `backend`: "numpy" (blocked matrix products), "faiss" (range search; needs faiss) or "auto" (faiss when
    importable). If the candidates hold fewer than m pairs the candidate threshold is doubled and redone.
    """
    if candidate_factor < 1.0:
        raise ValueError(f"candidate_factor must be >= 1, got {candidate_factor}.")
    w = check_windows(windows)
    n = len(w)
    m = check_m(m, n)
    if backend == "auto":
        try:
            import faiss  # noqa: F401, PLC0415

            backend = "faiss"
        except ImportError:
            backend = "numpy"
    if backend not in ("numpy", "faiss"):
        raise ValueError(f"Unknown backend {backend!r}; valid: 'auto', 'numpy', 'faiss'.")
    x = w.reshape(n, -1)
    x = x - x.mean(axis=0)  # L2 is translation invariant; centring keeps the expanded form accurate
    tiles = FrameTiles(w)
    sample_size = sample_size or default_sample_size(n)
    bounds = list(plan(w, m, seed=seed, sample_size=sample_size).bounds())
    fraction = candidate_factor * m / total_pairs(n)
    while True:
        tau = _candidate_threshold(x, fraction, seed, sample_size)
        if backend == "faiss":
            pi, pj, starts = _candidates_faiss(x, tau, block, progress)
        else:
            pi, pj, starts = _candidates_numpy(x, tau, block, progress)
        logger.info("%d L2 candidates under %.6g (%.2f x m)", len(pi), tau, len(pi) / m)
        if len(pi) >= m:
            break
        if math.isinf(tau):
            raise AssertionError("unreachable: every pair is a candidate")
        fraction *= 2.0
    stats = ApproximateStats(total_pairs(n), len(pi), tau, backend)
    d = np.empty(len(pi))
    for t in bounds:
        _candidate_pass(w, tiles.lo, tiles.hi, tiles.ft, tiles.r, pi, pj, starts, float(t), d)
        keep = np.flatnonzero(d <= t)
        if len(keep) >= m:
            return select_smallest(d[keep], pi[keep], pj[keep], m, n), stats
        logger.info("Only %d candidates under t_hi=%.6g: raising it.", len(keep), t)
    raise AssertionError("unreachable: the last bound is inf")


def pair_recall(approx: PositivePairs, exact: PositivePairs) -> float:
    """Fraction of the exact positives that the approximate set also holds."""
    if approx.n_frames != exact.n_frames:
        raise ValueError(f"Pair sets of different datasets: {approx.n_frames} vs {exact.n_frames} frames.")
    if len(exact) == 0:
        return 1.0
    n = np.int64(exact.n_frames)
    a = np.unique(approx.i.astype(np.int64) * n + approx.j)
    e = np.unique(exact.i.astype(np.int64) * n + exact.j)
    return float(np.isin(e, a, assume_unique=True).sum() / len(e))
