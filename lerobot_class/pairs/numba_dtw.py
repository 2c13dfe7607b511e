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

import logging
import math

import numba
import numpy as np
from tqdm.auto import tqdm

from .kernels import LANES, _frame_index, _tile_pass, numba_threads
from .planning import check_m, check_windows, plan
from .selection import PositivePairs
from .smallest import select_smallest

logger = logging.getLogger(__name__)

ANCHOR_BLOCK = 64  # anchors per tile
CANDIDATE_BLOCK = 2048  # candidates per tile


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
