"""Numba kernels of the exact DTW: the one-pair and 8-lane DPs, shared cost tiles, lower bounds.

Shared by the exact tile engine (`numba_dtw`), the threshold plan (`planning`) and the approximate engine.
No fastmath: the pruning bounds rely on IEEE round-to-nearest monotonicity; every kernel computes a pair's
DTW in the same operation order, so its distance does not depend on which kernel computed it.
"""

from __future__ import annotations

import contextlib
from collections.abc import Iterator

import numba
import numpy as np
from numba import njit, prange

SAFETY = 1.0 - 1e-12  # real-arithmetic bounds prune only when beyond float rounding (~1e-14 relative)
SUB_BLOCK = 32  # candidates per box test inside a tile
LANES = 8  # pairs per interleaved DP
CHECK_EVERY = 4  # rows between the lanes' abandoning tests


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
# the approximate engine's kernels (`approximate`, `candidates`, `recall`): windows as shared frames
# ----------------------------------------------------------------------------------------------------------


@njit(cache=True, parallel=True)
def _boxes(ft, r):
    n, h = r.shape
    a = ft.shape[0]
    lo = np.empty((n, a))
    hi = np.empty((n, a))
    for i in prange(n):
        for c in range(a):
            v = ft[c, r[i, 0]]
            lo_v, hi_v = v, v
            for s in range(1, h):
                v = ft[c, r[i, s]]
                lo_v = min(lo_v, v)
                hi_v = max(hi_v, v)
            lo[i, c] = lo_v
            hi[i, c] = hi_v
    return lo, hi


# ----------------------------------------------------------------------------------------------------------
# numba kernels (same cell-cost operation order as `kernels`, so a pair gets the same bits in every engine)
# ----------------------------------------------------------------------------------------------------------


@njit(cache=True, inline="always")
def _direct_dtw(ft, r, lo, hi, i, j, t, x, dm, rest, prev, cur, idx):
    """DTW of windows i, j (inf when proven > t) straight from the frames; buffers passed in."""
    h = r.shape[1]
    n_ch = ft.shape[0]
    c00 = 0.0
    c_last = 0.0
    for c in range(n_ch):
        diff = ft[c, r[i, 0]] - ft[c, r[j, 0]]
        c00 = diff * diff if c == 0 else c00 + diff * diff
        diff = ft[c, r[i, h - 1]] - ft[c, r[j, h - 1]]
        c_last = diff * diff if c == 0 else c_last + diff * diff
    if h == 1:
        return c00 if c00 <= t else np.inf
    if c00 + c_last > t:
        return np.inf
    for p in range(h):
        for c in range(n_ch):
            x[p, c] = ft[c, r[i, p]]
    total = _envelope_suffix(x, lo, hi, j, rest)
    if total * SAFETY > t:
        return np.inf
    for p in range(h):
        fp = r[i, p]
        for q in range(h):
            fq = r[j, q]
            diff = ft[0, fp] - ft[0, fq]
            v = diff * diff
            for c in range(1, n_ch):
                diff = ft[c, fp] - ft[c, fq]
                v += diff * diff
            dm[p * h + q] = v
    d = _pair_dp(dm, np.uint64(h), idx, idx, t, rest, prev, cur)
    return d if d <= t else np.inf


@njit(cache=True)
def _direct_scratch(h, n_ch):
    """The scratch buffers of `_direct_dtw`, allocated once per chunk of pairs (not once per pair)."""
    rest = np.empty(h + 1)
    rest[h] = 0.0
    idx = np.arange(h).astype(np.uint64)
    return np.empty((h, n_ch)), np.empty(h * h), rest, np.empty(h), np.empty(h), idx


@njit(cache=True, parallel=True)
def _pairs_dtw(ft, r, lo, hi, pi, pj, t):
    """DTW of the listed pairs (inf when > t), in chunks so buffers are allocated once per chunk."""
    n_pairs = pi.shape[0]
    h = r.shape[1]
    out = np.empty(n_pairs)
    chunk = 1024
    for b in prange((n_pairs + chunk - 1) // chunk):
        x, dm, rest, prev, cur, idx = _direct_scratch(h, ft.shape[0])
        for k in range(b * chunk, min((b + 1) * chunk, n_pairs)):
            out[k] = _direct_dtw(ft, r, lo, hi, pi[k], pj[k], t, x, dm, rest, prev, cur, idx)
    return out


@njit(cache=True, parallel=True)
def _row_dtw(ft, r, lo, hi, i, t):
    """DTW of window i against every window (inf for j == i and for pairs proven > t)."""
    n = r.shape[0]
    h = r.shape[1]
    out = np.empty(n)
    chunk = 4096
    for b in prange((n + chunk - 1) // chunk):
        x, dm, rest, prev, cur, idx = _direct_scratch(h, ft.shape[0])
        for j in range(b * chunk, min((b + 1) * chunk, n)):
            out[j] = np.inf if j == i else _direct_dtw(ft, r, lo, hi, i, j, t, x, dm, rest, prev, cur, idx)
    return out


@njit(cache=True, parallel=True)
def _candidate_dtw(ft, r, lo, hi, anchors, cand, c0, t, out, n_dp):
    """DTW (inf when > t) of anchor b with its candidates cand[b, c0:], written to out[b, c0:].

    One cost tile per anchor: its own frames x the union of its candidates' frame ranges (candidates that
    are temporal neighbours share most frames), then the exact engine's cascade. n_dp[b] = (distinct
    candidates evaluated, DPs run); a candidate listed twice is evaluated once (the other copies stay inf).
    """
    n_anchor, k = cand.shape
    h = r.shape[1]
    n_ch = ft.shape[0]
    for b in prange(n_anchor):
        i = anchors[b]
        n_dp[b, 0] = 0
        n_dp[b, 1] = 0
        valid = np.empty(k - c0, np.int64)
        nv = 0
        for c in range(c0, k):
            out[b, c] = np.inf
            j = cand[b, c]
            if j >= 0 and j != i:
                valid[nv] = c
                nv += 1
        if nv == 0:
            continue
        valid = valid[:nv]
        ids = np.empty(nv, np.int64)
        for v in range(nv):
            ids[v] = cand[b, valid[v]]
        order = np.argsort(ids)  # by j, hence by first frame r[j, 0] (non-decreasing in j); repeats adjacent
        cols = np.empty(nv * h, np.int64)
        col_start = np.empty(nv, np.int64)  # per sorted candidate: first frame / column of its interval
        col_off = np.empty(nv, np.int64)
        n_cols = 0
        cur_start = -2
        cur_end = -2
        cur_off = 0
        for v in range(nv):
            j = cand[b, valid[order[v]]]
            f0 = r[j, 0]
            f1 = r[j, h - 1]
            if f0 > cur_end + 1:
                cur_start = f0
                cur_end = f0 - 1
                cur_off = n_cols
            for f in range(cur_end + 1, f1 + 1):
                cols[n_cols] = f
                n_cols += 1
            if f1 > cur_end:
                cur_end = f1
            col_start[v] = cur_start
            col_off[v] = cur_off
        fa = r[i, 0]
        fb = r[i, h - 1] + 1
        dm = _cost_tile_cols(ft, fa, fb, cols[:n_cols])
        ncol = np.uint64(n_cols)
        x = np.empty((h, n_ch))
        for p in range(h):
            for c in range(n_ch):
                x[p, c] = ft[c, r[i, p]]
        prev = np.empty(h)
        cur = np.empty(h)
        rest = np.empty(h + 1)
        rest[h] = 0.0
        ri = np.empty(h, np.uint64)
        rj = np.empty(h, np.uint64)
        for s in range(h):
            ri[s] = r[i, s] - fa
        count = 0
        distinct = 0
        last_j = -1
        for v in range(nv):
            c = valid[order[v]]
            j = cand[b, c]
            if j == last_j:  # a repeated candidate: its first copy holds the distance
                continue
            last_j = j
            distinct += 1
            for s in range(h):
                rj[s] = col_off[v] + r[j, s] - col_start[v]
            c00 = dm[ri[0] * ncol + rj[0]]
            if h == 1:
                if c00 <= t:
                    out[b, c] = c00
                continue
            if c00 + dm[ri[h - 1] * ncol + rj[h - 1]] > t:
                continue
            total = _envelope_suffix(x, lo, hi, j, rest)
            if total * SAFETY > t:
                continue
            count += 1
            d = _pair_dp(dm, ncol, ri, rj, t, rest, prev, cur)
            if d <= t:
                out[b, c] = d
        n_dp[b, 0] = distinct
        n_dp[b, 1] = count
