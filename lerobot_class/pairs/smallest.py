"""`select_smallest`: the m smallest of many (distance, i, j) candidates, as PositivePairs, with numba.

Beside `selection` (numpy only, imported whenever the policy config is) so that registering the policy types
never loads numba; every engine's last step calls this.
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit, prange

from .selection import PositivePairs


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


# Up to this many candidates numpy selects in well under a second; the numba kernels, which pay off on tens of
# millions, take ~18 s to compile on a first build (2 CPU cores).
NUMPY_CANDIDATES = 4_000_000


def select_smallest(d: np.ndarray, i: np.ndarray, j: np.ndarray, m: int, n_frames: int) -> PositivePairs:
    """The m smallest (d, i, j) triples, sorted by (d, i, j); equal to TopPairs' result on the same input.

    Partition, then a sort of (d, i * N + j): np.lexsort up to NUMPY_CANDIDATES, a bucketed numba sort beyond
    (np.lexsort on three keys would take ~10 s on 10 M pairs).
    """
    if len(d) < m:
        raise RuntimeError(f"Only {len(d)} of the {m} required pairs were collected.")
    d = np.ascontiguousarray(d, dtype=np.float64)
    kth = float(np.partition(d, m - 1)[m - 1]) if len(d) > m else math.inf
    if len(d) <= NUMPY_CANDIDATES:
        out_i, out_j, d, weight = _select_numpy(d, np.asarray(i), np.asarray(j), m, n_frames, kth)
    else:
        d, key = _compact(d, np.ascontiguousarray(i), np.ascontiguousarray(j), n_frames, kth)
        d, key = _sort_pairs(d, key)  # by (d, i, j); only ties at kth can make it longer than m
        if len(d) > m:
            d, key = d[:m].copy(), key[:m].copy()
        out_i, out_j, weight = _split_and_weigh(key, d, n_frames)
    return PositivePairs(
        i=out_i, j=out_j, distance=d, weight=weight, threshold=float(d[-1]), n_frames=n_frames
    )


def _select_numpy(d: np.ndarray, i: np.ndarray, j: np.ndarray, m: int, n: int, kth: float):
    """`select_smallest`'s numba steps (compact, sort by (d, i * n + j), split and weigh) in numpy."""
    keep = d <= kth
    d = d[keep]
    key = i[keep].astype(np.int64) * n + j[keep].astype(np.int64)
    order = np.lexsort((key, d))[:m]
    d, key = d[order], key[order]
    weight = 1.0 - np.searchsorted(d, d, side="right") / len(d)  # 1 - F(d), F right-continuous
    return key // n, key % n, d, weight
