"""Approximate positives for 100k-1M+ frames: exact DTW only on ANN candidates, recall measured.

Pipeline (every returned distance is an exact DTW; only the *set* may miss a few true positives):

1. Windows are read as shared frames (`WindowFrames`: frame coordinates + (N, H) frame ids), so the (N, H, A)
   window array is never materialised when building from actions.
2. Flattened windows, centred and PCA-reduced (`pca_dim`), go into a FAISS index (IVF-Flat by default, HNSW
   or exact flat on request; exact flat, FAISS or numpy, for small N). Squared L2 of flattened windows is the
   cost of the diagonal warping path, an upper bound of DTW, so L2-near windows are DTW-near.
3. Each anchor gets its k_c nearest windows, k_c = candidate_factor x the expected positives per frame
   (2 m / N), plus each candidate's windows `shifts` steps earlier and later (DTW absorbs a time shift that
   L2 punishes: on recorded demos this lifts recall from ~0.96 to >= 0.995). Anchors with a positive among
   the last quarter (`frontier`) of their candidates get 2 k_c, repeatedly, up to `max_candidates`.
4. Exact DTW of every candidate pair with the numba kernels of `kernels` (one shared cost tile per anchor,
   first + last cell and envelope bounds, abandoned DP) at one global t: the exact engine's pair-sample
   bound t_hi, refined on sampled anchor rows to ~1.1 m pairs (`refine_threshold`; rerun at t_hi if it
   proves too small). The m smallest unique (distance, i, j) survivors are the positives.
5. Verification: the sampled pairs under the final threshold are counted against m / P (a missing-pairs
   z score, warned about), and the recall is measured on S deterministic anchor rows: exact DTW of each
   against all N frames under the same threshold (and the same (d, i, j) tie rule) vs what the set holds.
   The set is a subset of those exact rows, so this is the recall at the approximate threshold; the recall
   against the exact m-set is at least 2 - 1 / recall (`recall_lower_bound`).

Choosing the quantile for large N. m = floor(q N (N - 1) / 2) grows as N^2: the paper's q = 0.025 means
~q N positives per frame, ~600 on Push-T (25k frames) but 25 000 per frame (1.25e10 pairs, 400 GB) at 1M.
Pick q from a per-frame count instead: q = k / (N - 1) gives ~k positives per frame (`quantile_for`). Each
positive costs 32 bytes in the cache and ~100 bytes at the peak of the build (survivors, dedup, selection,
output), i.e. ~50 k N bytes, on top of ~0.6 KB per frame (frames, boxes, index): with 4 GiB and torch
loaded keep k <= ~40 at 1M frames (benchmark: 2.1 GiB build peak, 3.2 GiB process), ~150 at 250k.
`approximate_from_frames` refuses (ValueError naming the largest quantile that fits) when its estimate
exceeds `max_memory_gb` (default: MemAvailable).
"""

from __future__ import annotations

import logging
import math
import os
import time
from dataclasses import dataclass

import numpy as np
from numba import njit, prange
from tqdm.auto import tqdm

from .kernels import SAFETY, _cost_tile_cols, _envelope_suffix, _pair_dp, numba_threads
from .numba_dtw import FrameTiles
from .planning import SAMPLE_PAIRS, SAMPLE_Z, check_m, check_windows, sample_pairs, total_pairs
from .selection import PositivePairs
from .smallest import select_smallest
from .windows import scaled_actions, window_rows

logger = logging.getLogger(__name__)

BYTES_PER_POSITIVE = 100  # peak bytes per positive during the build (survivors, dedup, selection, output)

DEFAULT_OPTIONS: dict = {
    "index": "auto",  # "auto" (flat for N <= flat_max, else ivf), "ivf", "hnsw", "flat"
    "candidate_factor": 2.0,  # initial candidates per anchor / expected positives per frame (2 m / N)
    "min_candidates": 32,
    "max_candidates": None,  # doubling cap (None: 16 x the initial k_c)
    "frontier": 0.25,  # double k_c for anchors with a positive in this last fraction of their candidates
    "shifts": 1,  # also each candidate's windows 1..shifts steps earlier and later
    "pca_dim": 48,  # None or 0: no PCA
    "nlist": None,  # IVF lists (None: 2 sqrt(N))
    "nprobe": 16,
    "hnsw_m": 32,
    "ef_search": 128,
    "flat_max": 20_000,
    "seed": 0,
    "sample_size": None,  # plan sample (None: SAMPLE_PAIRS, all pairs when fewer)
    # below: do not change the pair set (left out of the cache fingerprint)
    "block": 8192,  # anchors per search batch
    "recall_anchors": 128,  # anchor rows of the recall estimate (0: skip)
    "threads": None,  # numba + FAISS threads (None: numba's default)
    "max_memory_gb": None,  # refuse larger builds (None: MemAvailable)
}
RESULT_OPTIONS = tuple(
    k for k in DEFAULT_OPTIONS if k not in ("block", "recall_anchors", "threads", "max_memory_gb")
)


def resolve_options(options: dict | None) -> dict:
    """DEFAULT_OPTIONS updated with `options`; ValueError on an unknown key."""
    options = dict(options or {})
    unknown = sorted(set(options) - set(DEFAULT_OPTIONS))
    if unknown:
        raise ValueError(f"Unknown approximate option(s) {unknown}; valid: {sorted(DEFAULT_OPTIONS)}.")
    out = {**DEFAULT_OPTIONS, **options}
    if out["index"] not in ("auto", "ivf", "hnsw", "flat"):
        raise ValueError(f"approximate index must be 'auto', 'ivf', 'hnsw' or 'flat', got {out['index']!r}.")
    if out["candidate_factor"] <= 0:
        raise ValueError(f"candidate_factor must be > 0, got {out['candidate_factor']}.")
    return out


def result_options(options: dict | None) -> dict:
    """The options that decide the pair set (what the cache fingerprint and shard metadata record)."""
    full = resolve_options(options)
    return {k: full[k] for k in RESULT_OPTIONS}


def quantile_for(n_frames: int, per_frame: float) -> float:
    """The quantile giving ~`per_frame` positives per frame (2 m / N) on `n_frames` frames."""
    return min(0.5, per_frame / max(n_frames - 1, 1))


# ----------------------------------------------------------------------------------------------------------
# windows as frames
# ----------------------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class WindowFrames:
    """Windows as frames: window i, step s is frame r[i, s] (coordinates ft[:, f]); lo/hi its bounding box."""

    ft: np.ndarray  # (A, K) float64
    r: np.ndarray  # (N, H) int64, non-decreasing along rows and steps
    lo: np.ndarray  # (N, A)
    hi: np.ndarray  # (N, A)

    @property
    def n(self) -> int:
        return self.r.shape[0]

    @property
    def h(self) -> int:
        return self.r.shape[1]

    @classmethod
    def from_actions(
        cls, actions: np.ndarray, episode_index: np.ndarray, horizon: int, scale: np.ndarray | None = None
    ) -> WindowFrames:
        """Same values as `action_windows(...)`, in O(N (A + H)) memory instead of O(N H A)."""
        ft = np.ascontiguousarray(scaled_actions(actions, episode_index, scale).T)
        r = np.ascontiguousarray(window_rows(episode_index, horizon), dtype=np.int64)
        lo, hi = _boxes(ft, r)
        return cls(ft, r, lo, hi)

    @classmethod
    def from_windows(cls, windows: np.ndarray) -> WindowFrames:
        tiles = FrameTiles(windows)
        return cls(tiles.ft, tiles.r, tiles.lo, tiles.hi)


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


@njit(cache=True, parallel=True)
def _pairs_dtw(ft, r, lo, hi, pi, pj, t):
    """DTW of the listed pairs (inf when > t), in chunks so buffers are allocated once per chunk."""
    n_pairs = pi.shape[0]
    h = r.shape[1]
    out = np.empty(n_pairs)
    chunk = 1024
    for b in prange((n_pairs + chunk - 1) // chunk):
        x = np.empty((h, ft.shape[0]))
        dm = np.empty(h * h)
        rest = np.empty(h + 1)
        rest[h] = 0.0
        prev = np.empty(h)
        cur = np.empty(h)
        idx = np.arange(h).astype(np.uint64)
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
        x = np.empty((h, ft.shape[0]))
        dm = np.empty(h * h)
        rest = np.empty(h + 1)
        rest[h] = 0.0
        prev = np.empty(h)
        cur = np.empty(h)
        idx = np.arange(h).astype(np.uint64)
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


# ----------------------------------------------------------------------------------------------------------
# planning
# ----------------------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class SamplePlan:
    """Exact DTW of a deterministic pair sample: increasing bounds of the m-th smallest, and a check."""

    distances: np.ndarray  # sorted sampled DTWs
    exhaustive: bool
    m: int
    n_pairs: int
    bounds: tuple[float, ...]

    def check(self, threshold: float) -> dict:
        """Sampled pairs <= threshold vs the m / P expected: a large z says the candidates miss pairs."""
        below = int(np.searchsorted(self.distances, threshold, side="right"))
        q = self.m / self.n_pairs
        expected = q * len(self.distances)
        z = (below - expected) / math.sqrt(max(expected * (1 - q), 1e-12))
        return {
            "sample_pairs": len(self.distances),
            "sample_below": below,
            "sample_expected": expected,
            "sample_z": z,
        }


def plan_bounds(frames: WindowFrames, m: int, seed: int = 0, sample_size: int | None = None) -> SamplePlan:
    """t_hi candidates: the sample's order statistic at rank q S + 5 sd + 25, then doubled ranks, then inf."""
    n = frames.n
    m = check_m(m, n)
    size = sample_size or SAMPLE_PAIRS
    i, j, exhaustive = sample_pairs(n, size, seed)
    d = np.sort(_pairs_dtw(frames.ft, frames.r, frames.lo, frames.hi, i, j, np.inf))
    if exhaustive:
        return SamplePlan(d, True, m, total_pairs(n), (float(d[m - 1]), math.inf))
    q = m / total_pairs(n)
    rank = int(math.ceil(q * len(d) + SAMPLE_Z * math.sqrt(len(d) * q * (1 - q)) + SAMPLE_Z**2))
    bounds = []
    while rank <= len(d):
        bounds.append(float(d[rank - 1]))
        rank *= 2
    return SamplePlan(d, False, m, total_pairs(n), (*bounds, math.inf))


# ----------------------------------------------------------------------------------------------------------
# the index
# ----------------------------------------------------------------------------------------------------------


class WindowIndex:
    """kNN over flattened, centred, optionally PCA-reduced windows (FAISS; numpy brute force for flat)."""

    def __init__(self, frames: WindowFrames, opts: dict, progress: bool = False) -> None:
        self.frames = frames
        n = frames.n
        self.ftT = np.ascontiguousarray(frames.ft.T)
        rng = np.random.default_rng(opts["seed"] + 7)
        fit_rows = np.sort(rng.choice(n, size=min(n, 20_000), replace=False))
        x = self._flat(fit_rows)
        self.mean = x.mean(axis=0)
        x -= self.mean
        dim = x.shape[1]
        pca = opts["pca_dim"]
        self.proj = None
        if pca and pca < dim:
            _, _, vt = np.linalg.svd(x, full_matrices=False)
            self.proj = np.ascontiguousarray(vt[:pca].T)
            dim = pca
        self.dim = dim
        kind = opts["index"]
        if kind == "auto":
            kind = "flat" if n <= opts["flat_max"] else "ivf"
        self.kind = kind
        self.params: dict = {
            "index": kind,
            "dim": dim,
            "pca_dim": self.proj.shape[1] if self.proj is not None else 0,
        }
        try:
            import faiss  # noqa: PLC0415 (optional dependency, the [index] extra)
        except ImportError as err:
            if kind != "flat":
                raise ImportError(
                    f"The approximate pair mode with index={kind!r} needs FAISS: "
                    "pip install lerobot_policy_class[index] (or set index='flat' for small datasets)."
                ) from err
            faiss = None
        self._faiss = faiss
        if faiss is None:
            self.index = None
            self._all = self.embed(np.arange(n))
            self.params["backend"] = "numpy"
            return
        self.params["backend"] = "faiss"
        if kind == "flat":
            index = faiss.IndexFlatL2(dim)
        elif kind == "hnsw":
            index = faiss.IndexHNSWFlat(dim, int(opts["hnsw_m"]))
            index.hnsw.efSearch = int(opts["ef_search"])
            self.params.update(hnsw_m=int(opts["hnsw_m"]), ef_search=int(opts["ef_search"]))
        else:
            nlist = int(opts["nlist"] or max(1, min(int(2 * math.sqrt(n)), n // 40)))
            quantizer = faiss.IndexFlatL2(dim)
            index = faiss.IndexIVFFlat(quantizer, dim, nlist)
            index.cp.seed = int(opts["seed"]) + 1234
            index.cp.niter = 10
            train_rows = np.sort(rng.choice(n, size=min(n, 64 * nlist), replace=False))
            index.train(self.embed(train_rows))
            index.nprobe = min(int(opts["nprobe"]), nlist)
            self.params.update(nlist=nlist, nprobe=int(index.nprobe))
            self._quantizer = quantizer
        step = 65_536
        for a in tqdm(range(0, n, step), desc="ANN index", unit="block", disable=not progress):
            index.add(self.embed(np.arange(a, min(a + step, n))))
        self.index = index

    def _flat(self, rows: np.ndarray) -> np.ndarray:
        return self.ftT[self.frames.r[rows]].reshape(len(rows), -1)

    def embed(self, rows: np.ndarray) -> np.ndarray:
        x = self._flat(rows)
        x -= self.mean
        if self.proj is not None:
            x = x @ self.proj
        return np.ascontiguousarray(x, dtype=np.float32)

    def search(self, rows: np.ndarray, k: int) -> np.ndarray:
        """(len(rows), k) ids of the k nearest windows (the row itself usually first; -1 where fewer)."""
        k = min(k, self.frames.n)
        q = self.embed(rows)
        if self.index is not None:
            return self.index.search(q, k)[1]
        d2 = (q**2).sum(1)[:, None] + (self._all**2).sum(1)[None, :] - 2.0 * (q @ self._all.T)
        part = np.argpartition(d2, k - 1, axis=1)[:, :k]
        order = np.argsort(np.take_along_axis(d2, part, axis=1), axis=1, kind="stable")
        return np.take_along_axis(part, order, axis=1).astype(np.int64)


# ----------------------------------------------------------------------------------------------------------
# candidates -> survivors
# ----------------------------------------------------------------------------------------------------------


class Survivors:
    """Unique pairs (key = i N + j, i < j) with DTW <= bound; `bound` drops to the m-th smallest when known."""

    def __init__(self, m: int, n: int, t: float) -> None:
        self.m, self.n, self.bound = m, n, float(t)
        self._d: list[np.ndarray] = []
        self._key: list[np.ndarray] = []
        self.size = 0

    def add(self, d: np.ndarray, key: np.ndarray) -> None:
        keep = d <= self.bound
        if len(d) == 0 or not keep.any():
            return
        self._d.append(d[keep])
        self._key.append(key[keep])
        self.size += int(keep.sum())
        if self.size > 2 * self.m + 4_000_000:
            self.compact()

    def compact(self) -> None:
        """Drop duplicates (a pair found from both ends) and everything above the m-th smallest."""
        if not self._d:
            return
        d, key = np.concatenate(self._d), np.concatenate(self._key)
        self._d = self._key = []
        key, first = np.unique(key, return_index=True)
        d = d[first]
        if len(d) > self.m:
            kth = float(np.partition(d, self.m - 1)[self.m - 1])
            keep = d <= kth  # ties at kth all stay: the final (d, i, j) order decides among them
            d, key = d[keep], key[keep]
            self.bound = min(self.bound, kth)
        self._d, self._key = [d], [key]
        self.size = len(d)

    def arrays(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(d, i, j) of the unique survivors."""
        self.compact()
        if not self._d:
            return np.empty(0), np.empty(0, np.int64), np.empty(0, np.int64)
        d, key = self._d[0], self._key[0]
        return d, key // self.n, key % self.n


def _shifted(cand: np.ndarray, shifts: int, n: int) -> np.ndarray:
    """cand with each candidate's next and previous `shifts` windows appended ([c, c - 1, c + 1, ...]).

    A window one step later than an L2 neighbour is often DTW-nearer than any L2 neighbour (DTW absorbs
    the shift, L2 does not); a shift across an episode boundary is only a wasted candidate.
    """
    if shifts <= 0:
        return np.ascontiguousarray(cand)
    parts = [cand]
    for s in range(1, shifts + 1):
        for sign in (-1, 1):
            moved = cand + sign * s
            moved[(cand < 0) | (moved < 0) | (moved >= n)] = -1
            parts.append(moved)
    return np.ascontiguousarray(np.concatenate(parts, axis=1))


def candidate_counts(m: int, n: int, opts: dict, widen: float = 1.0) -> tuple[int, int]:
    """(initial, largest) neighbours searched per anchor, the anchor itself included."""
    per_frame = 2.0 * m / n
    k0 = max(int(opts["min_candidates"]), int(math.ceil(opts["candidate_factor"] * per_frame)))
    k0 = min(int(math.ceil(widen * k0)) + 1, n)  # + 1: the anchor itself is usually its first neighbour
    cap = opts["max_candidates"] or 16 * (k0 - 1)
    return k0, min(n, max(k0, int(math.ceil(widen * cap)) + 1))


def collect_candidates(
    frames: WindowFrames,
    index: WindowIndex,
    m: int,
    t: float,
    opts: dict,
    lo: int = 0,
    hi: int | None = None,
    progress: bool = False,
    widen: float = 1.0,
    anchors: np.ndarray | None = None,
    prune: bool = True,
) -> tuple[Survivors, dict]:
    """Exact DTW <= t of the candidate pairs of anchors [lo, hi) (or `anchors`): unique survivors and work
    counters.

    Each anchor's candidates depend on that anchor and t alone (the frontier test compares with t, never
    with a running bound), so any split of anchors (blocks, shards) yields the same union. prune=False
    keeps every pair <= t (for the threshold refinement).
    """
    n = frames.n
    anchors = np.arange(lo, n if hi is None else hi, dtype=np.int64) if anchors is None else anchors
    k0, kmax = candidate_counts(m, n, opts, widen)
    shifts = int(opts["shifts"])
    store = Survivors(m if prune else 2**62, n, t)
    counts = {"n_candidates": 0, "n_dp": 0, "n_expanded": 0, "k_initial": k0 - 1, "k_max": kmax - 1}
    clock = {"search_s": 0.0, "dtw_s": 0.0}
    block = int(opts["block"])
    with tqdm(total=len(anchors), desc="ANN candidates + DTW", unit="anchor", disable=not progress) as bar:
        for a0 in range(0, len(anchors), block):
            rows = anchors[a0 : a0 + block]
            k, prev_k, active = k0, 0, rows
            dks, keys = [], []
            while len(active):
                tic = time.perf_counter()
                cand = np.ascontiguousarray(index.search(active, k), dtype=np.int64)
                clock["search_s"] += time.perf_counter() - tic
                tic = time.perf_counter()
                csub = _shifted(cand[:, prev_k:], shifts, n)
                sub = np.empty(csub.shape)
                n_dp = np.zeros((len(active), 2), np.int64)
                _candidate_dtw(frames.ft, frames.r, frames.lo, frames.hi, active, csub, 0, t, sub, n_dp)
                clock["dtw_s"] += time.perf_counter() - tic
                counts["n_candidates"] += int(n_dp[:, 0].sum())
                counts["n_dp"] += int(n_dp[:, 1].sum())
                bi, bc = np.nonzero(np.isfinite(sub))
                i, j = active[bi], csub[bi, bc]
                keys.append(np.minimum(i, j) * n + np.maximum(i, j))
                dks.append(sub[bi, bc])
                if k >= kmax or k >= n:
                    break
                # the frontier: a positive among the last ranks (or their shifts) of this round's candidates
                width = k - prev_k
                tail_cols = np.arange(width - max(1, int(k * opts["frontier"])), width)
                tail_cols = tail_cols[tail_cols >= 0]
                tail_cols = (tail_cols[None, :] + width * np.arange(2 * shifts + 1)[:, None]).ravel()
                tail = np.isfinite(sub[:, tail_cols]).any(axis=1)
                active = active[tail]
                counts["n_expanded"] += len(active)
                prev_k, k = k, min(2 * k, kmax)
            key = np.concatenate(keys)
            key, first = np.unique(key, return_index=True)
            store.add(np.concatenate(dks)[first], key)
            bar.update(len(rows))
    counts.update({k: round(v, 3) for k, v in clock.items()})
    return store, counts


REFINE_ANCHORS = 4096  # anchor rows of the threshold refinement (at least; 1% of N beyond 409 600 frames)
REFINE_MARGIN = 1.1


def refine_threshold(
    frames: WindowFrames, index: WindowIndex, m: int, t_hi: float, opts: dict
) -> tuple[float, int]:
    """A tight t for the pass: the pair count under t estimated from sampled anchor rows reaches 1.1 m.

    Row entries of A random anchors under t count each pair under t 2 A / N times in expectation, so the
    r-th smallest, r = 1.1 (2 A m / N) + 5 sd, estimates a t with >= 1.1 m pairs below. It is only a
    speed-up (tighter abandon and frontier tests); when it proves too small the pass reruns at t_hi.
    Deterministic in (frames, index, m, t_hi, options): every shard computes the same value. Returns
    (t, candidate pairs evaluated).
    """
    n = frames.n
    count = min(n, max(REFINE_ANCHORS, n // 100))
    if count >= n or not math.isfinite(t_hi):
        return t_hi, 0
    rng = np.random.default_rng(int(opts["seed"]) + 5)
    anchors = np.sort(rng.choice(n, size=count, replace=False)).astype(np.int64)
    store, counts = collect_candidates(frames, index, m, t_hi, opts, anchors=anchors, prune=False)
    d = np.sort(store.arrays()[0])
    # a pair of two sampled anchors counts once here (twice in rows): a slightly larger, safe t
    expected = 2.0 * count * m / n
    rank = int(math.ceil(REFINE_MARGIN * expected + SAMPLE_Z * math.sqrt(expected) + SAMPLE_Z**2))
    return (float(d[rank - 1]) if rank <= len(d) else t_hi), counts["n_candidates"]


def pass_bounds(
    frames: WindowFrames, index: WindowIndex, m: int, opts: dict
) -> tuple[SamplePlan, tuple[float, ...], int]:
    """The pair-sample plan, the increasing thresholds to try (the refined t, then the plan's bounds), and
    the candidate pairs the refinement evaluated."""
    sample_plan = plan_bounds(frames, m, seed=opts["seed"], sample_size=opts["sample_size"])
    if sample_plan.exhaustive:  # the sample is every pair: its first bound is the exact m-th distance
        return sample_plan, sample_plan.bounds, 0
    t, evaluated = refine_threshold(frames, index, m, sample_plan.bounds[0], opts)
    return sample_plan, (t, *(b for b in sample_plan.bounds if b > t)), evaluated


# ----------------------------------------------------------------------------------------------------------
# recall
# ----------------------------------------------------------------------------------------------------------


def recall_anchors(n: int, count: int, seed: int = 0) -> np.ndarray:
    """The deterministic anchor rows of the recall estimate."""
    rng = np.random.default_rng(seed + 11)
    return np.sort(rng.choice(n, size=min(count, n), replace=False)).astype(np.int64)


def measure_recall(frames: WindowFrames, pairs: PositivePairs, anchors: np.ndarray) -> dict:
    """Recall on exact anchor rows: of the pairs (a, j) an exact build at `pairs`' threshold would select
    (d < T, or d == T and (i, j) <= the last selected pair), the fraction `pairs` holds."""
    n = frames.n
    if len(pairs) == 0 or len(anchors) == 0:
        return {"recall": 1.0, "recall_anchors": len(anchors), "recall_pairs": 0}
    t = pairs.threshold
    last = int(pairs.i[-1]) * n + int(pairs.j[-1])
    exact_keys = []
    for a in anchors:
        d = _row_dtw(frames.ft, frames.r, frames.lo, frames.hi, int(a), t)
        j = np.flatnonzero(d <= t)
        key = np.minimum(a, j) * n + np.maximum(a, j)
        exact_keys.append(key[(d[j] < t) | (key <= last)])
    exact = np.unique(np.concatenate(exact_keys))
    in_rows = np.isin(pairs.i, anchors) | np.isin(pairs.j, anchors)
    held = np.unique(pairs.i[in_rows].astype(np.int64) * n + pairs.j[in_rows])
    found = int(np.isin(exact, held, assume_unique=True).sum())
    recall = found / len(exact) if len(exact) else 1.0
    return {
        "recall": recall,
        "recall_lower_bound": max(0.0, 2.0 - 1.0 / recall) if recall > 0 else 0.0,
        "recall_anchors": len(anchors),
        "recall_pairs": len(exact),
        "recall_found": found,
    }


# ----------------------------------------------------------------------------------------------------------
# the engine
# ----------------------------------------------------------------------------------------------------------


def _available_bytes() -> int:
    try:
        with open("/proc/meminfo") as f:
            for line in f:
                if line.startswith("MemAvailable:"):
                    return int(line.split()[1]) * 1024
    except OSError:
        pass
    return os.sysconf("SC_PAGE_SIZE") * os.sysconf("SC_PHYS_PAGES")


def check_memory(n: int, h: int, a: int, m: int, opts: dict) -> int:
    """Estimated peak bytes of the build; ValueError (with the largest quantile that fits) beyond the limit."""
    dim = min(opts["pca_dim"] or h * a, h * a)
    fixed = n * (8 * h + 8 * 3 * a + 4 * dim + 16)
    need = fixed + BYTES_PER_POSITIVE * m
    limit = opts["max_memory_gb"] * 2**30 if opts["max_memory_gb"] else _available_bytes()
    if need > limit:
        fit = max(0, (limit - fixed) // BYTES_PER_POSITIVE)
        raise ValueError(
            f"The approximate pair build needs ~{need / 2**30:.1f} GiB for m={m:,} positives over {n:,} frames "
            f"({2 * m / n:.0f} per frame), above the {limit / 2**30:.1f} GiB limit. Lower the quantile to at "
            f"most {fit / total_pairs(n):.3g} (~{2 * fit / n:.0f} positives per frame; q = k / (N - 1) gives ~k "
            "per frame) or raise max_memory_gb."
        )
    return need


@dataclass
class ApproximateResult:
    pairs: PositivePairs
    stats: dict


def approximate_from_frames(
    frames: WindowFrames, m: int, options: dict | None = None, progress: bool = False
) -> ApproximateResult:
    """The m smallest-DTW pairs among ANN candidates, with the work done and the measured recall."""
    opts = resolve_options(options)
    n = frames.n
    m = check_m(m, n)
    need = check_memory(n, frames.h, frames.ft.shape[0], m, opts)
    stats: dict = {
        "mode": "approximate",
        "n_frames": n,
        "m": m,
        "n_pairs": total_pairs(n),
        "est_peak_gib": need / 2**30,
    }
    times: dict = {}
    with numba_threads(opts["threads"]), _faiss_threads(opts["threads"]):
        start = time.perf_counter()
        index = WindowIndex(frames, opts, progress=progress)
        times["index"] = time.perf_counter() - start
        stats.update(index.params)
        start = time.perf_counter()
        sample_plan, bounds, refine_evaluated = pass_bounds(frames, index, m, opts)
        times["plan"] = time.perf_counter() - start
        start = time.perf_counter()
        widen = 1.0
        while True:
            for t in bounds:
                store = d = i = j = None  # free a failed pass before the next
                store, counts = collect_candidates(frames, index, m, t, opts, progress=progress, widen=widen)
                d, i, j = store.arrays()
                logger.info("Approximate pass at t_hi=%.6g kept %d unique pairs (need %d)", t, len(d), m)
                if len(d) >= m:
                    break
                logger.warning(
                    "Only %d candidate pairs under t_hi=%.6g, %d needed: raising the bound.", len(d), t, m
                )
            if len(d) >= m:
                break
            if counts["k_initial"] >= n - 1:
                raise AssertionError("unreachable: every pair is a candidate")
            widen *= 2.0
            logger.warning(
                "The candidates hold fewer than m=%d pairs: doubling the candidates per anchor.", m
            )
        del store, index
        pairs = select_smallest(d, i, j, m, n)
        del d, i, j
        times["candidates"] = time.perf_counter() - start
        stats.update(counts, t_hi=t, t_sample=sample_plan.bounds[0], threshold=pairs.threshold)
        stats.update(sample_plan.check(pairs.threshold))
        start = time.perf_counter()
        anchors = recall_anchors(n, int(opts["recall_anchors"]), opts["seed"])
        stats.update(measure_recall(frames, pairs, anchors))
        times["recall"] = time.perf_counter() - start
    # every pair whose DTW was started (cascade), the plan sample, refinement and recall rows included
    stats["n_dtw"] = (
        counts["n_candidates"]
        + refine_evaluated
        + len(sample_plan.distances)
        + stats["recall_anchors"] * (n - 1)
    )
    stats["reduction"] = stats["n_pairs"] / max(stats["n_dtw"], 1)
    stats["seconds"] = times
    stats["options"] = result_options(opts)
    if stats["sample_z"] > SAMPLE_Z:
        logger.warning(
            "Approximate pairs: %d sampled pairs lie under the threshold, %.0f expected (z=%.1f): the candidates "
            "miss positives; raise candidate_factor or nprobe.",
            stats["sample_below"],
            stats["sample_expected"],
            stats["sample_z"],
        )
    logger.info(
        "Approximate pairs: %d positives, threshold %.4g, recall %.4f on %d anchor rows, %d DTW candidates",
        m,
        pairs.threshold,
        stats["recall"],
        stats["recall_anchors"],
        counts["n_candidates"],
    )
    return ApproximateResult(pairs, stats)


def approximate_positive_pairs(
    windows: np.ndarray, m: int, options: dict | None = None, progress: bool = False
) -> tuple[PositivePairs, dict]:
    """`approximate_from_frames` on (N, H, A) windows: (positives, stats)."""
    result = approximate_from_frames(WindowFrames.from_windows(check_windows(windows)), m, options, progress)
    return result.pairs, result.stats


class _faiss_threads:
    """Temporarily set FAISS's OpenMP threads (no-op without FAISS or when n is None)."""

    def __init__(self, n: int | None) -> None:
        self.n = n

    def __enter__(self) -> None:
        self.old = None
        if self.n is None:
            return
        try:
            import faiss  # noqa: PLC0415
        except ImportError:
            return
        self.old = faiss.omp_get_max_threads()
        faiss.omp_set_num_threads(int(self.n))

    def __exit__(self, *exc) -> None:
        if self.old is not None:
            import faiss  # noqa: PLC0415

            faiss.omp_set_num_threads(self.old)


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
