"""The exact numba pair engine: the floor(q * P) smallest-DTW pairs without evaluating most pairs in full.

Why it is fast, and why it stays exact:

* Sliding windows share frames, so every DTW cell cost of every pair is one entry of a frame-by-frame
  squared-distance matrix. A tile of it (a block of anchors' frames x a chunk of candidates' frames) is
  computed once, in float64 by direct differences (the same operation order as the sampled distances, so a
  pair's distance does not depend on where it is computed), then shared by all pairs of the tile.
* A global upper bound ``t_hi`` of the m-th smallest distance comes from a deterministic random sample of
  pairs. Pairs are then rejected by lower bounds, cheapest and widest first. Per sub-block of SUB_BLOCK
  candidates: an anchor whose frames' squared distances to the sub-block's bounding box sum above ``t_hi``
  skips the whole sub-block, then so does a candidate whose frames are that far from the box of the
  remaining anchors (every warping path visits every row and every column); 85-90 % of the sub-blocks of
  smooth data go no further, and the cost tile is only computed for the rest. Per pair: first + last cell
  (on every path; exact in floating point), the envelope bound (each row of a path costs at least the
  distance of x_p to y's bounding box, LB_Keogh without a band), and a DP abandoned once its row minimum
  plus the envelope of the remaining rows exceeds ``t_hi``. Bounds derived in real arithmetic only prune
  with a 1e-12 relative margin, far above float64 rounding of 16-step sums. Every pair with ``d <= t_hi``
  is kept; if fewer than m are, ``t_hi`` is raised and the pass redone, never approximated. The m smallest
  survivors, ties broken by (distance, i, j), are the answer.
* The DP, most of the time, runs LANES = 8 pairs side by side: one anchor against 8 consecutive sliding
  windows, whose cell costs are 8 adjacent entries of the cost tile. Each lane is the one-pair recurrence in
  the same operation order (same bits as `_pair_dp` and the sampled distances); the eight independent
  add/min chains overlap instead of waiting on one chain's latency.
* Memory is O(tiles in flight + survivors), never N x N.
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

from .selection import PositivePairs

logger = logging.getLogger(__name__)

ANCHOR_BLOCK = 64  # anchors per tile
CANDIDATE_BLOCK = 2048  # candidates per tile
SAMPLE_PAIRS = 200_000  # pairs sampled to plan the threshold (fewer for small N, see `default_sample_size`)
SAMPLE_Z = 5.0  # safety margin of the planned rank, in binomial standard deviations
SAFETY = 1.0 - 1e-12  # real-arithmetic bounds prune only when beyond float rounding (~1e-14 relative)
SUB_BLOCK = 32  # candidates per box test inside a tile
LANES = 8  # pairs per interleaved DP
CHECK_EVERY = 4  # rows between the lanes' abandoning tests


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
def _pair_dp(
    dm: np.ndarray, ncol: np.uint64, ri: np.ndarray, rj: np.ndarray, t: float, rest: np.ndarray, prev, cur
):
    """DTW of one pair from its cell costs dm[ri[p] * ncol + rj[q]], abandoned (inf) once it must exceed t.

    Same recurrence as aeon (cost + min of the three predecessors). After row p every path still pays at
    least rest[p + 1] (a lower bound of the rows below, see `_box_gaps`), and path prefix sums never
    decrease, so (row minimum + rest[p + 1]) * SAFETY > t proves d > t. Flat storage and unsigned indices
    keep the inner loop free of wraparound checks.
    """
    h = ri.shape[0]
    r0 = ri[0] * ncol
    acc = 0.0
    for q in range(h):
        acc = dm[r0 + rj[q]] + acc
        prev[q] = acc
    for p in range(1, h):
        rp = ri[p] * ncol
        v = dm[rp + rj[0]] + prev[0]
        cur[0] = v
        row_min = v
        for q in range(1, h):
            a = prev[q - 1]
            b = prev[q]
            m = a if a < b else b
            m = m if m < v else v
            v = dm[rp + rj[q]] + m
            cur[q] = v
            row_min = row_min if row_min < v else v
        if p < h - 1 and (row_min + rest[p + 1]) * SAFETY > t:
            return np.inf
        prev, cur = cur, prev
    return prev[h - 1]


@njit(cache=True, inline="always")
def _cost_tile_into(ft: np.ndarray, fa: int, fb: int, fc: int, fd: int, dm: np.ndarray) -> None:
    """dm[x * (fd - fc) + y] = squared distance of frames fa + x and fc + y, channels summed in order."""
    n_ch = ft.shape[0]
    ncol = fd - fc
    for x in range(fb - fa):
        row = dm[x * ncol : (x + 1) * ncol]
        v = ft[0, fa + x]
        col = ft[0, fc:fd]
        for y in range(ncol):
            diff = v - col[y]
            row[y] = diff * diff
        for c in range(1, n_ch):
            v = ft[c, fa + x]
            col = ft[c, fc:fd]
            for y in range(ncol):
                diff = v - col[y]
                row[y] += diff * diff


@njit(cache=True, inline="always")
def _cost_tile_cols(ft: np.ndarray, fa: int, fb: int, cols: np.ndarray) -> np.ndarray:
    """`_cost_tile_into` against an explicit list of column frames (same operation order, so same bits)."""
    n_ch = ft.shape[0]
    ncol = cols.shape[0]
    dm = np.empty((fb - fa) * ncol)
    for x in range(fb - fa):
        row = dm[x * ncol : (x + 1) * ncol]
        v = ft[0, fa + x]
        for y in range(ncol):
            diff = v - ft[0, cols[y]]
            row[y] = diff * diff
        for c in range(1, n_ch):
            v = ft[c, fa + x]
            for y in range(ncol):
                diff = v - ft[c, cols[y]]
                row[y] += diff * diff
    return dm


@njit(cache=True, inline="always")
def _box_gaps(ft: np.ndarray, f0: int, f1: int, low: np.ndarray, high: np.ndarray, out: np.ndarray) -> None:
    """out[x] = squared distance of frame f0 + x to the box [low, high] (0 inside).

    Every cell of a row p of a pair costs at least the gap of x_p to any box holding all of y's points,
    and every warping path visits each row (and each column), so sums of gaps over a window's frames are
    lower bounds of its DTW to every window inside the box (in real arithmetic; compared with SAFETY).
    """
    n_ch = ft.shape[0]
    for x in range(f1 - f0):
        out[x] = 0.0
    for c in range(n_ch):
        lo_c = low[c]
        hi_c = high[c]
        col = ft[c, f0:f1]
        for x in range(f1 - f0):
            v = col[x]
            g = lo_c - v
            g2 = v - hi_c
            if g2 > g:
                g = g2
            if g < 0.0:
                g = 0.0
            out[x] += g * g


@njit(cache=True, inline="always")
def _window_sum(gaps: np.ndarray, r: np.ndarray, i: int, f0: int) -> float:
    """Sum of gaps[frame - f0] over the frames of window i."""
    total = 0.0
    for p in range(r.shape[1]):
        total += gaps[r[i, p] - f0]
    return total


# Eight DP lanes as tuples: LLVM keeps them in registers, and the eight independent add/min chains overlap
# (the scalar DP is bound by the latency of one chain). LANES must stay 8 to match these helpers.
@njit(cache=True)
def _load8(a: np.ndarray, i: np.uint64):
    u = np.uint64
    return (a[i], a[i + u(1)], a[i + u(2)], a[i + u(3)], a[i + u(4)], a[i + u(5)], a[i + u(6)], a[i + u(7)])


@njit(cache=True)
def _store8(a: np.ndarray, i: np.uint64, v) -> None:
    u = np.uint64
    a[i], a[i + u(1)], a[i + u(2)], a[i + u(3)] = v[0], v[1], v[2], v[3]
    a[i + u(4)], a[i + u(5)], a[i + u(6)], a[i + u(7)] = v[4], v[5], v[6], v[7]


@njit(cache=True)
def _min1(a: float, b: float) -> float:
    return a if a < b else b


@njit(cache=True)
def _min8(a, b):
    return (
        _min1(a[0], b[0]), _min1(a[1], b[1]), _min1(a[2], b[2]), _min1(a[3], b[3]),
        _min1(a[4], b[4]), _min1(a[5], b[5]), _min1(a[6], b[6]), _min1(a[7], b[7]),
    )  # fmt: skip


@njit(cache=True)
def _add8(a, b):
    return (
        a[0] + b[0],
        a[1] + b[1],
        a[2] + b[2],
        a[3] + b[3],
        a[4] + b[4],
        a[5] + b[5],
        a[6] + b[6],
        a[7] + b[7],
    )


@njit(cache=True)
def _dp_lanes(dm, ncol, ri, col0, t, rest, prev, cur, alive, out):
    """`_pair_dp` of LANES pairs at once: one anchor against LANES consecutive sliding windows.

    Lane x's cell (p, q) costs dm[ri[p] * ncol + col0 + q + x], so a row of all lanes is one contiguous
    stretch. Per lane it is `_pair_dp`'s recurrence in the same operation order (the same bits). A lane is
    abandoned (inf) by `_pair_dp`'s test (row minimum + envelope of the rows below, so only when d > t),
    made every CHECK_EVERY rows: the row minimum costs a quarter of the inner loop, and 60 % of the pairs
    that reach the DP are kept anyway. Lanes with alive[x] False start abandoned; stops once all are.
    """
    h = ri.shape[0]
    lanes = np.uint64(LANES)
    r0 = ri[0] * ncol + col0
    acc = (0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0)
    for q in range(h):
        acc = _add8(_load8(dm, r0 + np.uint64(q)), acc)
        _store8(prev, np.uint64(q) * lanes, acc)
    for p in range(1, h):
        rp = ri[p] * ncol + col0
        a = _load8(prev, np.uint64(0))
        v = _add8(_load8(dm, rp), a)
        _store8(cur, np.uint64(0), v)
        if p % CHECK_EVERY != 0 or p == h - 1:  # no abandoning test after this row: no row minimum
            for q in range(1, h):
                o = np.uint64(q) * lanes
                b = _load8(prev, o)
                v = _add8(_load8(dm, rp + np.uint64(q)), _min8(_min8(a, b), v))
                _store8(cur, o, v)
                a = b
            prev, cur = cur, prev
            continue
        row_min = v
        for q in range(1, h):
            o = np.uint64(q) * lanes
            b = _load8(prev, o)
            v = _add8(_load8(dm, rp + np.uint64(q)), _min8(_min8(a, b), v))
            _store8(cur, o, v)
            row_min = _min8(row_min, v)
            a = b
        if p < h - 1:
            n_alive = 0
            for x in range(LANES):
                if alive[x] and (row_min[x] + rest[x, p + 1]) * SAFETY > t:
                    alive[x] = False
                n_alive += alive[x]
            if n_alive == 0:
                break
        prev, cur = cur, prev
    last = np.uint64(h - 1) * lanes
    for x in range(LANES):
        out[x] = prev[last + np.uint64(x)] if alive[x] else np.inf


@njit(cache=True)
def _tile_item(lo, hi, ft, r, regular, items, k, t, cap, out_i, out_j, out_d, counts):
    """Item k of `_tile_pass`. A plain function: with this body inline in the prange loop, numba 0.63's
    parfor passes miscompiled it (pairs silently lost), so they must not see its loops."""
    h = r.shape[1]
    n_ch = ft.shape[0]
    S = SUB_BLOCK
    a0, a1, c0, c1 = items[k, 0], items[k, 1], items[k, 2], items[k, 3]
    jlo = max(c0, a0 + 1)
    counts[k] = 0
    if jlo >= c1:
        return
    fa = r[a0, 0]
    fb = r[a1 - 1, h - 1] + 1
    max_cols = 1
    for s0 in range(jlo, c1, S):
        max_cols = max(max_cols, r[min(s0 + S, c1) - 1, h - 1] + 1 - r[s0, 0])
    dm = np.empty((fb - fa) * max_cols)
    env = np.empty(S * (fb - fa))
    gap_a = np.empty(fb - fa)
    gap_c = np.empty(max_cols)
    alive_a = np.empty(a1 - a0, np.int64)
    alive_c = np.empty(S, np.bool_)
    blo = np.empty(n_ch)
    bhi = np.empty(n_ch)
    prev = np.empty(h * LANES)
    cur = np.empty(h * LANES)
    rest = np.zeros((LANES, h + 1))
    lane_ok = np.empty(LANES, np.bool_)
    lane_d = np.empty(LANES)
    ri = np.empty(h, np.uint64)
    rj = np.empty(h, np.uint64)
    base = k * cap
    cnt = 0
    for s0 in range(jlo, c1, S):
        s1 = min(s0 + S, c1)
        i_end = min(a1, s1 - 1)  # anchors with a candidate j > i in the sub-block
        fc = r[s0, 0]
        fd = r[s1 - 1, h - 1] + 1
        for c in range(n_ch):
            blo[c] = lo[s0, c]
            bhi[c] = hi[s0, c]
        for j in range(s0 + 1, s1):
            for c in range(n_ch):
                blo[c] = min(blo[c], lo[j, c])
                bhi[c] = max(bhi[c], hi[j, c])
        _box_gaps(ft, fa, r[i_end - 1, h - 1] + 1, blo, bhi, gap_a)
        na = 0
        for i in range(a0, i_end):
            if _window_sum(gap_a, r, i, fa) * SAFETY <= t:
                alive_a[na] = i
                na += 1
        if na == 0:
            continue
        for c in range(n_ch):
            blo[c] = lo[alive_a[0], c]
            bhi[c] = hi[alive_a[0], c]
        for x in range(1, na):
            for c in range(n_ch):
                blo[c] = min(blo[c], lo[alive_a[x], c])
                bhi[c] = max(bhi[c], hi[alive_a[x], c])
        _box_gaps(ft, fc, fd, blo, bhi, gap_c)
        ra = r[alive_a[0], 0]
        rb = r[alive_a[na - 1], h - 1] + 1
        nrow = rb - ra
        nc = 0
        for j in range(s0, s1):
            ok = False
            if j > alive_a[0]:
                ok = _window_sum(gap_c, r, j, fc) * SAFETY <= t
            alive_c[j - s0] = ok
            if ok:
                nc += 1
                _box_gaps(ft, ra, rb, lo[j], hi[j], env[(j - s0) * nrow : (j - s0 + 1) * nrow])
        if nc == 0:
            continue
        ncol = np.uint64(fd - fc)
        _cost_tile_into(ft, ra, rb, fc, fd, dm)
        for ai in range(na):
            i = alive_a[ai]
            for s in range(h):
                ri[s] = r[i, s] - ra
            ri0 = ri[0] * ncol
            ril = ri[h - 1] * ncol
            for g0 in range(s0, s1, LANES):
                g1 = min(g0 + LANES, s1)
                if g1 <= i + 1:
                    continue
                n_pass = 0
                for x in range(LANES):
                    lane_ok[x] = False
                for j in range(max(g0, i + 1), g1):
                    if not alive_c[j - s0]:
                        continue
                    c00 = dm[ri0 + np.uint64(r[j, 0] - fc)]
                    if h == 1:
                        if c00 <= t:
                            if cnt < cap:
                                out_i[base + cnt] = i
                                out_j[base + cnt] = j
                                out_d[base + cnt] = c00
                            cnt += 1
                        continue
                    if c00 + dm[ril + np.uint64(r[j, h - 1] - fc)] > t:
                        continue
                    erow = env[(j - s0) * nrow : (j - s0 + 1) * nrow]
                    total = 0.0
                    for p in range(h):
                        total += erow[ri[p]]
                    if total * SAFETY > t:
                        continue
                    lane = j - g0
                    total = 0.0
                    for p in range(h - 1, -1, -1):
                        total += erow[ri[p]]
                        rest[lane, p] = total
                    lane_ok[lane] = True
                    n_pass += 1
                if n_pass == 0:
                    continue
                if g1 - g0 == LANES and regular[g0]:
                    col0 = np.uint64(r[g0, 0] - fc)
                    _dp_lanes(dm, ncol, ri, col0, t, rest, prev, cur, lane_ok, lane_d)
                else:
                    for x in range(g1 - g0):
                        lane_d[x] = np.inf
                        if lane_ok[x]:
                            for s in range(h):
                                rj[s] = r[g0 + x, s] - fc
                            lane_d[x] = _pair_dp(dm, ncol, ri, rj, t, rest[x], prev, cur)
                for x in range(g1 - g0):
                    d = lane_d[x]
                    if lane_ok[x] and d <= t:
                        if cnt < cap:
                            out_i[base + cnt] = i
                            out_j[base + cnt] = g0 + x
                            out_d[base + cnt] = d
                        cnt += 1
    counts[k] = cnt


@njit(cache=True, parallel=True)
def _tile_pass(lo, hi, ft, r, regular, items, t, cap, out_i, out_j, out_d, counts):
    """All pairs with d <= t of each item (anchor rows [a0, a1) x candidates [c0, c1), j > i).

    Item k writes at most `cap` pairs at out[k * cap:]; counts[k] is always the true count, so an item that
    overflowed is rerun with a larger cap. The candidates are taken SUB_BLOCK at a time; per sub-block,
    anchors whose frames' gaps to the sub-block's box exceed t drop out, then candidates whose frames' gaps
    to the box of the remaining anchors do, and only then are the cost tile and the per-window envelope
    gaps computed, for the rows and windows still alive. Per pair: first + last cell (exact in floats), the
    envelope bound, then the DP (abandoned by row minimum + envelope of the remaining rows): LANES
    consecutive candidates at once where `regular` says they slide by one frame, one by one otherwise.
    """
    for k in prange(items.shape[0]):
        _tile_item(lo, hi, ft, r, regular, items, k, t, cap, out_i, out_j, out_d, counts)


@njit(cache=True, inline="always")
def _envelope_suffix(x: np.ndarray, lo: np.ndarray, hi: np.ndarray, j: int, rest: np.ndarray) -> float:
    """rest[p] = sum over rows p.. of x's squared distance to window j's bounding box [lo[j], hi[j]].

    Every warping path visits each row of x, so rest[p] lower-bounds the DTW still to pay below row p.
    Returns rest[0]. One loop order for every caller, so the same pair always gets the same bits.
    """
    h, n_ch = x.shape
    total = 0.0
    for p in range(h - 1, -1, -1):
        e = 0.0
        for c in range(n_ch):
            v = x[p, c]
            gap = lo[j, c] - v
            gap2 = v - hi[j, c]
            gap = gap2 if gap2 > gap else gap
            if gap > 0.0:
                e += gap * gap
        total += e
        rest[p] = total
    return total


@njit(cache=True, parallel=True)
def _paired_dtw(w: np.ndarray, lo: np.ndarray, hi: np.ndarray, pi: np.ndarray, pj: np.ndarray, t: float):
    """DTW of the listed pairs straight from the windows, inf for pairs proven > t (t = inf: all exact).

    Same cell-cost operation order and cascade as the tile pass, so the same pair gets the same bits.
    """
    n_pairs = pi.shape[0]
    h = w.shape[1]
    n_ch = w.shape[2]
    out = np.empty(n_pairs)
    idx = np.arange(h).astype(np.uint64)
    for k in prange(n_pairs):
        i, j = pi[k], pj[k]
        out[k] = np.inf
        x = w[i]
        y = w[j]
        if h > 1:
            c00 = 0.0
            c_last = 0.0
            for c in range(n_ch):
                diff = x[0, c] - y[0, c]
                c00 = diff * diff if c == 0 else c00 + diff * diff
                diff = x[h - 1, c] - y[h - 1, c]
                c_last = diff * diff if c == 0 else c_last + diff * diff
            if c00 + c_last > t:
                continue
        rest = np.empty(h + 1)
        rest[h] = 0.0
        total = _envelope_suffix(x, lo, hi, j, rest)
        if total * SAFETY > t:
            continue
        dm = np.empty(h * h)
        for p in range(h):
            for q in range(h):
                diff = x[p, 0] - y[q, 0]
                v = diff * diff
                for c in range(1, n_ch):
                    diff = x[p, c] - y[q, c]
                    v += diff * diff
                dm[p * h + q] = v
        prev = np.empty(h)
        cur = np.empty(h)
        d = _pair_dp(dm, np.uint64(h), idx, idx, t, rest, prev, cur)
        if d <= t:
            out[k] = d
    return out


@njit(cache=True, parallel=True)
def _paired_l2(w: np.ndarray, pi: np.ndarray, pj: np.ndarray) -> np.ndarray:
    """Squared L2 of flattened window pairs = cost of the diagonal warping path, an upper bound of DTW."""
    out = np.empty(pi.shape[0])
    for k in prange(pi.shape[0]):
        x = w[pi[k]]
        y = w[pj[k]]
        total = 0.0
        for p in range(w.shape[1]):
            for c in range(w.shape[2]):
                diff = x[p, c] - y[p, c]
                total += diff * diff
        out[k] = total
    return out


def dtw_of_pairs(windows: np.ndarray, i: np.ndarray, j: np.ndarray) -> np.ndarray:
    """Exact DTW of the pairs (windows[i[k]], windows[j[k]]), as every engine here computes it."""
    w = check_windows(windows)
    i = np.asarray(i, dtype=np.int64)
    j = np.asarray(j, dtype=np.int64)
    return _paired_dtw(w, w.min(axis=1), w.max(axis=1), i, j, np.inf)


# ----------------------------------------------------------------------------------------------------------
# planning and selection (shared with the shard, torch and approximate engines)
# ----------------------------------------------------------------------------------------------------------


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
        if exhaustive:
            d = _paired_dtw(w, self._lo, self._hi, i, j, np.inf)
            self.sample: tuple[np.ndarray, np.ndarray, np.ndarray] | None = (d, i, j)
            self.rank = m
            self.first = float(np.partition(d, m - 1)[m - 1])
            return
        self.sample = None
        q = m / total_pairs(len(w))
        self.rank = min(
            size, int(math.ceil(q * size + SAMPLE_Z * math.sqrt(size * q * (1 - q)) + SAMPLE_Z**2))
        )
        cap = float(np.partition(_paired_l2(w, i, j), self.rank - 1)[self.rank - 1])
        cap *= 1.0 + 1e-9  # DTW <= L2 holds in reals; the margin absorbs rounding when they are equal
        d = _paired_dtw(w, self._lo, self._hi, i, j, cap)
        self.first = float(np.partition(d, self.rank - 1)[self.rank - 1])
        if not math.isfinite(self.first):  # cannot happen beyond rounding; stay exact regardless
            d = _paired_dtw(w, self._lo, self._hi, i, j, np.inf)
            self.first = float(np.partition(d, self.rank - 1)[self.rank - 1])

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
    """Pairs sampled for the plan: SAMPLE_PAIRS, but at most ~5% of all pairs (floor 20k) for small N."""
    return min(SAMPLE_PAIRS, max(20_000, total_pairs(n) // 20))


def plan(windows: np.ndarray, m: int, seed: int = 0, sample_size: int | None = None) -> ThresholdPlan:
    """Threshold plan from the exact DTW of a deterministic sample of pairs."""
    w = check_windows(windows)
    m = check_m(m, len(w))
    sample_size = sample_size or default_sample_size(len(w))
    i, j, exhaustive = sample_pairs(len(w), sample_size, seed)
    return ThresholdPlan(w, i, j, m, exhaustive)


@njit(cache=True)
def _compact(d: np.ndarray, i: np.ndarray, j: np.ndarray, n: int, kth: float):
    """(d, key = i * n + j) of every triple with d <= kth, in two linear passes and no index arrays."""
    size = 0
    for k in range(d.shape[0]):
        size += d[k] <= kth
    out_d = np.empty(size)
    out_key = np.empty(size, np.int64)
    c = 0
    for k in range(d.shape[0]):
        if d[k] <= kth:
            out_d[c] = d[k]
            out_key[c] = np.int64(i[k]) * n + np.int64(j[k])
            c += 1
    return out_d, out_key


@njit(cache=True, inline="always")
def _insertion_sort(d: np.ndarray, key: np.ndarray, s0: int, s1: int) -> None:
    """Sort d[s0:s1], key[s0:s1] in place by (d, key); linear time on nearly sorted input."""
    for a in range(s0 + 1, s1):
        dv, kv = d[a], key[a]
        b = a - 1
        while b >= s0 and (d[b] > dv or (d[b] == dv and key[b] > kv)):
            d[b + 1] = d[b]
            key[b + 1] = key[b]
            b -= 1
        d[b + 1] = dv
        key[b + 1] = kv


@njit(cache=True, parallel=True)
def _sort_pairs(d: np.ndarray, key: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(d, key) sorted lexicographically: a counting-sort scatter into ~16-element value buckets
    (monotone bucket of d >= 0), then each bucket sorted in place, in parallel. ~5x faster than np.argsort
    on 20 M pairs, and ties come out ordered by key."""
    size = d.shape[0]
    out_d = np.empty(size)
    out_key = np.empty(size, np.int64)
    if size == 0:
        return out_d, out_key
    n_buckets = max(1, size // 16)
    top = d.max()
    scale = n_buckets / top if top > 0.0 else 0.0
    bucket = np.empty(size, np.int64)
    starts = np.zeros(n_buckets + 1, np.int64)
    for k in range(size):
        b = min(int(d[k] * scale), n_buckets - 1)
        bucket[k] = b
        starts[b + 1] += 1
    for b in range(n_buckets):
        starts[b + 1] += starts[b]
    fill = starts[:-1].copy()
    for k in range(size):
        b = bucket[k]
        out_d[fill[b]] = d[k]
        out_key[fill[b]] = key[k]
        fill[b] += 1
    for b in prange(n_buckets):
        s0, s1 = starts[b], starts[b + 1]
        if s1 - s0 <= 64:
            _insertion_sort(out_d, out_key, s0, s1)
            continue
        # a crowded bucket (skewed or tied distances): by key, then stably by d, in O(n log n)
        seg_d = out_d[s0:s1].copy()
        seg_key = out_key[s0:s1].copy()
        by_key = np.argsort(seg_key)
        by_d = np.argsort(seg_d[by_key], kind="mergesort")
        for x in range(s1 - s0):
            o = by_key[by_d[x]]
            out_d[s0 + x] = seg_d[o]
            out_key[s0 + x] = seg_key[o]
    return out_d, out_key


@njit(cache=True)
def _split_and_weigh(key: np.ndarray, d: np.ndarray, n: int):
    """(i, j) from the keys and w = 1 - F(d), F the right-continuous empirical CDF of d (ascending)."""
    m = d.shape[0]
    w = np.empty(m)
    out_i = np.empty(m, np.int64)
    out_j = np.empty(m, np.int64)
    end = m
    for k in range(m - 1, -1, -1):
        if k < m - 1 and d[k] != d[k + 1]:
            end = k + 1
        w[k] = 1.0 - end / m
        out_i[k] = key[k] // n
        out_j[k] = key[k] % n
    return out_i, out_j, w


def select_smallest(d: np.ndarray, i: np.ndarray, j: np.ndarray, m: int, n_frames: int) -> PositivePairs:
    """The m smallest (d, i, j) triples, sorted by (d, i, j); equal to TopPairs' result on the same input.

    Partition, then a bucketed sort of (d, i * N + j) (np.lexsort on three keys would take ~10 s on 10 M
    pairs).
    """
    if len(d) < m:
        raise RuntimeError(f"Only {len(d)} of the {m} required pairs were collected.")
    d = np.ascontiguousarray(d, dtype=np.float64)
    kth = float(np.partition(d, m - 1)[m - 1]) if len(d) > m else math.inf
    d, key = _compact(d, np.ascontiguousarray(i), np.ascontiguousarray(j), n_frames, kth)
    d, key = _sort_pairs(d, key)  # by (d, i, j); only ties at kth can make it longer than m
    if len(d) > m:
        d, key = d[:m].copy(), key[:m].copy()
    out_i, out_j, weight = _split_and_weigh(key, d, n_frames)
    return PositivePairs(
        i=out_i, j=out_j, distance=d, weight=weight, threshold=float(d[-1]), n_frames=n_frames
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
        self.w = w
        self.lo = np.ascontiguousarray(w.min(axis=1))  # (N, A) bounding box of each window
        self.hi = np.ascontiguousarray(w.max(axis=1))
        self.n, self.h, _ = w.shape
        self.r, src = _frame_index(w)
        self.ft = np.ascontiguousarray(w.reshape(-1, w.shape[2])[src].T)
        self.regular = _regular_runs(self.r, LANES)
        per_window = max(1.0, self.ft.shape[1] / self.n)  # ~1 for sliding windows, H otherwise
        self.anchor_block = max(4, int(ANCHOR_BLOCK / per_window))
        self.candidate_block = max(64, int(CANDIDATE_BLOCK / per_window))
        logger.debug("%d windows share %d frames", self.n, self.ft.shape[1])

    def items(self, lo: int, hi: int) -> np.ndarray:
        """(k, 4) tiles [a0, a1, c0, c1) covering all pairs with anchor i in [lo, hi) and j > i."""
        out = []
        for a0 in range(lo, hi, self.anchor_block):
            a1 = min(a0 + self.anchor_block, hi)
            for c0 in range(a0, self.n, self.candidate_block):
                out.append((a0, a1, c0, min(c0 + self.candidate_block, self.n)))
        return np.array(out, dtype=np.int64).reshape(-1, 4)


def _regular_runs(r: np.ndarray, lanes: int) -> np.ndarray:
    """regular[j]: windows j .. j + lanes - 1 all exist and window j + x has frames r[j, 0] + x + (0 .. H-1).

    Such a run of candidates reads each DP row of every lane from one contiguous stretch of the cost tile.
    """
    n, h = r.shape
    window_ok = (r == r[:, :1] + np.arange(h)).all(axis=1)
    step_ok = np.zeros(n, bool)
    step_ok[:-1] = r[1:, 0] == r[:-1, 0] + 1
    # run j is regular iff window_ok on [j, j + lanes) and step_ok on [j, j + lanes - 1)
    bad_w = np.concatenate([[0], np.cumsum(~window_ok)])
    bad_s = np.concatenate([[0], np.cumsum(~step_ok)])
    j = np.arange(n)
    end = np.minimum(j + lanes, n)
    ok = (j + lanes <= n) & (bad_w[end] == bad_w[j])
    ok &= bad_s[np.minimum(j + lanes - 1, n)] == bad_s[j]
    return np.ascontiguousarray(ok)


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
    tiles: FrameTiles,
    t: float,
    lo: int = 0,
    hi: int | None = None,
    progress: bool = False,
    desc: str = "DTW pairs",
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Every pair (i, j) with anchor i in [lo, hi), j > i and DTW d <= t, as (d float64, i int32, j int32)."""
    hi = tiles.n if hi is None else hi
    items = tiles.items(lo, hi)
    sizes = _item_pairs(items)
    batch = max(16, 32 * numba.get_num_threads())  # tiles per kernel call: few barriers, steady progress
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
        _tile_pass(
            tiles.lo,
            tiles.hi,
            tiles.ft,
            tiles.r,
            tiles.regular,
            items,
            float(t),
            cap,
            out_i,
            out_j,
            out_d,
            counts,
        )
    return out_d.reshape(k, cap), out_i.reshape(k, cap), out_j.reshape(k, cap), counts


def numba_positive_pairs(
    windows: np.ndarray,
    m: int,
    progress: bool = False,
    n_threads: int | None = None,
    seed: int = 0,
    sample_size: int | None = None,
) -> PositivePairs:
    """Exactly the m smallest-DTW unordered pairs of (N, H, A) windows (same result as the aeon reference).

    `seed` and `sample_size` only steer the threshold plan (speed), never the result.
    """
    w = check_windows(windows)
    m = check_m(m, len(w))
    with numba_threads(n_threads):
        threshold_plan = plan(w, m, seed=seed, sample_size=sample_size)
        if threshold_plan.sample is not None:  # the "sample" already holds every pair
            return select_smallest(*threshold_plan.sample, m, len(w))
        tiles = FrameTiles(w)
        for t in threshold_plan.bounds():
            d, i, j = collect_pairs(tiles, t, progress=progress)
            logger.info("DTW pass at t_hi=%.6g kept %d pairs (need %d)", t, len(d), m)
            if len(d) >= m:
                return select_smallest(d, i, j, m, len(w))
            logger.warning("Only %d pairs under t_hi=%.6g, %d needed: raising the bound.", len(d), t, m)
    raise AssertionError("unreachable: the last bound is inf")
