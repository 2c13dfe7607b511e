"""The exact numba pair engine: the floor(q * P) smallest-DTW pairs without evaluating most pairs in full.

Why it is fast, and why it stays exact:

* Sliding windows share frames, so every DTW cell cost of every pair is one entry of a frame-by-frame
  squared-distance matrix. A tile of it (a block of anchors' frames x a chunk of candidates' frames) is
  computed once, in float64 by direct differences (the same operation order as the sampled distances, so a
  pair's distance does not depend on where it is computed), then shared by all pairs of the tile.
* A global upper bound ``t_hi`` of the m-th smallest distance comes from a deterministic random sample of
  pairs. Pairs are then rejected by lower bounds that hold in floating point (first + last cell, plus the
  cheapest second and second-to-last cell, all on every warping path) or abandoned once a DP row exceeds
  ``t_hi``. Every pair with ``d <= t_hi`` is kept; if fewer than m are, ``t_hi`` is raised and the pass
  redone, never approximated. The m smallest survivors, ties broken by (distance, i, j), are the answer.
* Memory is O(tile + survivors): one tile per thread, never N x N.
"""

from __future__ import annotations

import contextlib
import logging
import math
from collections.abc import Iterator

import numba
import numpy as np
from numba import njit, prange
from tqdm.auto import tqdm

from .selection import PositivePairs, soft_weights

logger = logging.getLogger(__name__)

ANCHOR_BLOCK = 64  # anchors per tile
CANDIDATE_BLOCK = 2048  # candidates per tile
SAMPLE_PAIRS = 200_000  # pairs sampled to plan the threshold
SAMPLE_Z = 5.0  # safety margin of the planned rank, in binomial standard deviations


# ----------------------------------------------------------------------------------------------------------
# numba kernels (no fastmath: the pruning bounds rely on IEEE round-to-nearest monotonicity)
# ----------------------------------------------------------------------------------------------------------


@njit(cache=True)
def _frame_index(w: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Deduplicate the points of sliding windows: R (N, H) frame ids and the flat source row of each frame.

    A window that equals the previous one shifted by a step reuses its frames, and a point equal to the
    previous point of its window (episode-end padding) reuses that frame. Any R with equal points is valid;
    this one makes frame ids non-decreasing along windows and steps, so a block's frames are a range.
    """
    n, h, a = w.shape
    r = np.empty((n, h), np.int64)
    src = np.empty(n * h, np.int64)
    k = 0
    for i in range(n):
        shifted = i > 0 and h > 1
        if shifted:
            for s in range(h - 1):
                for c in range(a):
                    if w[i, s, c] != w[i - 1, s + 1, c]:
                        shifted = False
                        break
                if not shifted:
                    break
        start = 0
        if shifted:
            for s in range(h - 1):
                r[i, s] = r[i - 1, s + 1]
            start = h - 1
        for s in range(start, h):
            same = s > 0
            if same:
                for c in range(a):
                    if w[i, s, c] != w[i, s - 1, c]:
                        same = False
                        break
            if same:
                r[i, s] = r[i, s - 1]
            else:
                src[k] = i * h + s
                r[i, s] = k
                k += 1
    return r, src[:k]


@njit(cache=True, inline="always")
def _pair_dp(dm: np.ndarray, ri: np.ndarray, rj: np.ndarray, t: float, c_last: float, prev, cur) -> float:
    """DTW of one pair from its cell costs dm[ri[p], rj[q]], abandoned (inf) once it must exceed t.

    Same recurrence as aeon (cost + min of the three predecessors). A row whose minimum plus the last cell
    (on every path, after that row) exceeds t proves d > t, since path prefix sums never decrease.
    """
    h = ri.shape[0]
    r0 = ri[0]
    acc = 0.0
    for q in range(h):
        acc = dm[r0, rj[q]] + acc
        prev[q] = acc
    for p in range(1, h):
        rp = ri[p]
        v = dm[rp, rj[0]] + prev[0]
        cur[0] = v
        row_min = v
        for q in range(1, h):
            m = prev[q - 1]
            if prev[q] < m:
                m = prev[q]
            if v < m:
                m = v
            v = dm[rp, rj[q]] + m
            cur[q] = v
            if v < row_min:
                row_min = v
        if p < h - 1 and c_last + row_min > t:
            return np.inf
        for q in range(h):
            prev[q] = cur[q]
    return prev[h - 1]


@njit(cache=True, inline="always")
def _lower_bound(dm, ri, rj) -> tuple[float, float]:
    """(first + last cell, cheap 4-cell bound): both <= the DTW distance exactly in floating point."""
    h = ri.shape[0]
    c00 = dm[ri[0], rj[0]]
    c_last = dm[ri[h - 1], rj[h - 1]]
    return c00, c_last


@njit(cache=True, inline="always")
def _four_cell_bound(dm, ri, rj, c00: float, c_last: float) -> float:
    """c_last + (min second-to-last + (min second + c00)): every path of H >= 4 holds one of each triple."""
    h = ri.shape[0]
    a = dm[ri[0], rj[1]]
    b = dm[ri[1], rj[0]]
    c = dm[ri[1], rj[1]]
    m2 = a if a < b else b
    m2 = m2 if m2 < c else c
    a = dm[ri[h - 2], rj[h - 1]]
    b = dm[ri[h - 1], rj[h - 2]]
    c = dm[ri[h - 2], rj[h - 2]]
    m3 = a if a < b else b
    m3 = m3 if m3 < c else c
    return c_last + (m3 + (m2 + c00))


@njit(cache=True, parallel=True)
def _tile_pass(ft, r, items, t, cap, out_i, out_j, out_d, counts):
    """All pairs with d <= t of each item (anchor rows [a0, a1) x candidates [c0, c1), j > i).

    Item k writes at most `cap` pairs at out[k * cap:]; counts[k] is always the true count, so an item that
    overflowed is rerun with a larger cap.
    """
    n_ch = ft.shape[0]
    h = r.shape[1]
    for k in prange(items.shape[0]):
        a0, a1, c0, c1 = items[k, 0], items[k, 1], items[k, 2], items[k, 3]
        jlo = max(c0, a0 + 1)
        counts[k] = 0
        if jlo >= c1:
            continue
        fa = r[a0, 0]
        fb = r[a1 - 1, h - 1] + 1
        fc = r[jlo, 0]
        fd = r[c1 - 1, h - 1] + 1
        dm = np.empty((fb - fa, fd - fc))
        for x in range(fb - fa):
            row = dm[x]
            f = fa + x
            v = ft[0, f]
            col = ft[0, fc:fd]
            for y in range(fd - fc):
                diff = v - col[y]
                row[y] = diff * diff
            for c in range(1, n_ch):
                v = ft[c, f]
                col = ft[c, fc:fd]
                for y in range(fd - fc):
                    diff = v - col[y]
                    row[y] += diff * diff
        prev = np.empty(h)
        cur = np.empty(h)
        ri = np.empty(h, np.int64)
        rj = np.empty(h, np.int64)
        base = k * cap
        cnt = 0
        for i in range(a0, a1):
            for s in range(h):
                ri[s] = r[i, s] - fa
            for j in range(max(jlo, i + 1), c1):
                for s in range(h):
                    rj[s] = r[j, s] - fc
                c00, c_last = _lower_bound(dm, ri, rj)
                if h == 1:
                    d = c00
                else:
                    if c00 + c_last > t:
                        continue
                    if h >= 4 and _four_cell_bound(dm, ri, rj, c00, c_last) > t:
                        continue
                    d = _pair_dp(dm, ri, rj, t, c_last, prev, cur)
                if d <= t:
                    if cnt < cap:
                        out_i[base + cnt] = i
                        out_j[base + cnt] = j
                        out_d[base + cnt] = d
                    cnt += 1
        counts[k] = cnt


@njit(cache=True, parallel=True)
def _paired_dtw(w: np.ndarray, pi: np.ndarray, pj: np.ndarray) -> np.ndarray:
    """Full DTW of the listed pairs straight from the windows (same cell-cost operation order as tiles)."""
    n_pairs = pi.shape[0]
    h = w.shape[1]
    n_ch = w.shape[2]
    out = np.empty(n_pairs)
    for k in prange(n_pairs):
        x = w[pi[k]]
        y = w[pj[k]]
        dm = np.empty((h, h))
        for p in range(h):
            for q in range(h):
                diff = x[p, 0] - y[q, 0]
                v = diff * diff
                for c in range(1, n_ch):
                    diff = x[p, c] - y[q, c]
                    v += diff * diff
                dm[p, q] = v
        idx = np.arange(h)
        prev = np.empty(h)
        cur = np.empty(h)
        out[k] = _pair_dp(dm, idx, idx, np.inf, 0.0, prev, cur)
    return out


# ----------------------------------------------------------------------------------------------------------
# planning and selection (shared with the shard, torch and approximate engines)
# ----------------------------------------------------------------------------------------------------------


def total_pairs(n: int) -> int:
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

    The first bound is the sample's order statistic at rank q S + z sd(Binomial(S, q)), so that
    count(d <= t) >= m fails with a probability of order 1e-7; each later bound doubles that rank (the last is
    inf). When the sample is all pairs, the first bound is the exact m-th smallest distance.
    """

    def __init__(self, sample: np.ndarray, m: int, n_frames: int, exhaustive: bool) -> None:
        self.sorted = np.sort(sample)
        self.m = m
        self.exhaustive = exhaustive
        size = len(self.sorted)
        if exhaustive:
            self.rank = m
        else:
            q = m / total_pairs(n_frames)
            self.rank = int(math.ceil(q * size + SAMPLE_Z * math.sqrt(size * q * (1 - q)) + SAMPLE_Z**2))

    def bounds(self) -> Iterator[float]:
        rank = self.rank
        while rank <= len(self.sorted):
            yield float(self.sorted[rank - 1])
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


def plan(windows: np.ndarray, m: int, seed: int = 0, sample_size: int = SAMPLE_PAIRS) -> ThresholdPlan:
    """Threshold plan from the exact DTW of a deterministic sample of pairs."""
    w = check_windows(windows)
    m = check_m(m, len(w))
    i, j, exhaustive = sample_pairs(len(w), sample_size, seed)
    return ThresholdPlan(_paired_dtw(w, i, j), m, len(w), exhaustive)


def select_smallest(d: np.ndarray, i: np.ndarray, j: np.ndarray, m: int, n_frames: int) -> PositivePairs:
    """The m smallest (d, i, j) triples, sorted by (d, i, j); equal to TopPairs' result on the same input."""
    if len(d) < m:
        raise RuntimeError(f"Only {len(d)} of the {m} required pairs were collected.")
    if len(d) > m:
        kth = np.partition(d, m - 1)[m - 1]
        below = np.flatnonzero(d < kth)
        ties = np.flatnonzero(d == kth)
        need = m - len(below)
        if need < len(ties):
            ties = ties[np.lexsort((j[ties], i[ties]))[:need]]
        keep = np.concatenate([below, ties])
        d, i, j = d[keep], i[keep], j[keep]
    n = np.int64(n_frames)
    key = i.astype(np.int64) * n + j.astype(np.int64)
    order = np.lexsort((key, d))
    d = np.ascontiguousarray(d[order], dtype=np.float64)
    key = key[order]
    i_out, j_out = key // n, key % n
    return PositivePairs(
        i=i_out, j=j_out, distance=d, weight=soft_weights(d), threshold=float(d[-1]), n_frames=n_frames
    )


@contextlib.contextmanager
def numba_threads(n_threads: int | None) -> Iterator[None]:
    """Temporarily run numba's parallel loops on `n_threads` threads (None: numba's default)."""
    if n_threads is None:
        yield
        return
    old = numba.get_num_threads()
    numba.set_num_threads(max(1, min(int(n_threads), numba.config.NUMBA_NUM_THREADS)))
    try:
        yield
    finally:
        numba.set_num_threads(old)


# ----------------------------------------------------------------------------------------------------------
# the pass
# ----------------------------------------------------------------------------------------------------------


class FrameTiles:
    """Windows as shared frames (ft: (A, K) frame coordinates, r: (N, H) frame ids) plus tile sizes."""

    def __init__(self, windows: np.ndarray) -> None:
        w = check_windows(windows)
        self.n, self.h, _ = w.shape
        self.r, src = _frame_index(w)
        self.ft = np.ascontiguousarray(w.reshape(-1, w.shape[2])[src].T)
        per_window = max(1, math.ceil(self.ft.shape[1] / self.n))  # ~1 for sliding windows, H otherwise
        self.anchor_block = max(4, ANCHOR_BLOCK // per_window)
        self.candidate_block = max(64, CANDIDATE_BLOCK // per_window)
        logger.debug("%d windows share %d frames", self.n, self.ft.shape[1])

    def items(self, lo: int, hi: int) -> np.ndarray:
        """(k, 4) tiles [a0, a1, c0, c1) covering all pairs with anchor i in [lo, hi) and j > i."""
        out = []
        for a0 in range(lo, hi, self.anchor_block):
            a1 = min(a0 + self.anchor_block, hi)
            for c0 in range(a0, self.n, self.candidate_block):
                out.append((a0, a1, c0, min(c0 + self.candidate_block, self.n)))
        return np.array(out, dtype=np.int64).reshape(-1, 4)


def _item_pairs(items: np.ndarray) -> np.ndarray:
    """Number of pairs (i < j) in each tile."""
    a0, a1, c0, c1 = items.T
    total = np.zeros(len(items), np.int64)
    for i_off in range(int((a1 - a0).max()) if len(items) else 0):
        i = a0 + i_off
        valid = i < a1
        lo = np.maximum(c0, i + 1)
        total += np.where(valid, np.maximum(c1 - lo, 0), 0)
    return total


def collect_pairs(
    tiles: FrameTiles, t: float, lo: int = 0, hi: int | None = None, progress: bool = False, desc: str = "DTW pairs"
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Every pair (i, j) with anchor i in [lo, hi), j > i and DTW d <= t, as (d float64, i int32, j int32)."""
    hi = tiles.n if hi is None else hi
    items = tiles.items(lo, hi)
    sizes = _item_pairs(items)
    batch = max(8, 8 * numba.get_num_threads())
    rate = 0.05  # survivors per pair, adapted as the pass goes
    ds, iis, js = [], [], []
    seen = kept = 0
    with tqdm(total=int(sizes.sum()), desc=desc, unit="pair", unit_scale=True, disable=not progress) as bar:
        for b0 in range(0, len(items), batch):
            part, part_sizes = items[b0 : b0 + batch], sizes[b0 : b0 + batch]
            cap = int(min(part_sizes.max(), math.ceil(4 * rate * part_sizes.max()) + 1024))
            d, i, j, counts = _run_items(tiles, part, t, cap)
            over = np.flatnonzero(counts > cap)
            redo = {}
            if len(over):  # rerun the overflowing tiles with room for all their pairs
                d2, i2, j2, c2 = _run_items(tiles, part[over], t, int(counts[over].max()))
                redo = {int(k): (d2[x], i2[x], j2[x]) for x, k in enumerate(over)}
            for k in range(len(part)):
                c = int(counts[k])
                if c:
                    dk, ik, jk = redo.get(k, (d[k], i[k], j[k]))
                    ds.append(dk[:c].copy())
                    iis.append(ik[:c].copy())
                    js.append(jk[:c].copy())
            seen += int(part_sizes.sum())
            kept += int(counts.sum())
            rate = max(kept / max(seen, 1), 1e-4)
            bar.update(int(part_sizes.sum()))
    if not ds:
        return np.empty(0), np.empty(0, np.int32), np.empty(0, np.int32)
    return np.concatenate(ds), np.concatenate(iis), np.concatenate(js)


def _run_items(tiles: FrameTiles, items: np.ndarray, t: float, cap: int):
    k = len(items)
    out_i = np.empty(k * cap, np.int32)
    out_j = np.empty(k * cap, np.int32)
    out_d = np.empty(k * cap, np.float64)
    counts = np.zeros(k, np.int64)
    with numba.parallel_chunksize(1):
        _tile_pass(tiles.ft, tiles.r, items, float(t), cap, out_i, out_j, out_d, counts)
    return out_d.reshape(k, cap), out_i.reshape(k, cap), out_j.reshape(k, cap), counts


def numba_positive_pairs(
    windows: np.ndarray, m: int, progress: bool = False, n_threads: int | None = None, seed: int = 0
) -> PositivePairs:
    """Exactly the m smallest-DTW unordered pairs of (N, H, A) windows (same result as the aeon reference)."""
    w = check_windows(windows)
    m = check_m(m, len(w))
    with numba_threads(n_threads):
        threshold_plan = plan(w, m, seed=seed)
        tiles = FrameTiles(w)
        for t in threshold_plan.bounds():
            d, i, j = collect_pairs(tiles, t, progress=progress)
            logger.info("DTW pass at t_hi=%.6g kept %d pairs (need %d)", t, len(d), m)
            if len(d) >= m:
                return select_smallest(d, i, j, m, len(w))
            logger.warning("Only %d pairs under t_hi=%.6g, %d needed: raising the bound.", len(d), t, m)
    raise AssertionError("unreachable: the last bound is inf")
