"""The reference engine: aeon's DTW, block of anchor rows against all later frames.

Slow (aeon evaluates each pair independently) but the definition every faster engine is tested against.
"""

from __future__ import annotations

import numpy as np
from aeon.distances import dtw_pairwise_distance
from tqdm.auto import tqdm

from .selection import PositivePairs, TopPairs


def aeon_positive_pairs(
    windows: np.ndarray, m: int, block: int = 256, progress: bool = True
) -> PositivePairs:
    """The m smallest-DTW unordered pairs of (N, H, A) windows, in O(block * N + m) memory."""
    n = windows.shape[0]
    series = np.ascontiguousarray(windows.transpose(0, 2, 1))  # aeon: (cases, channels, timepoints)
    top = TopPairs(m)
    for a in tqdm(range(0, n, block), desc="DTW pairs (aeon)", disable=not progress, unit="block"):
        b = min(a + block, n)
        dist = dtw_pairwise_distance(series[a:b], series[a:])  # (b - a, n - a)
        rows, cols = np.triu_indices(b - a, k=1, m=n - a)
        top.add(dist[rows, cols], rows + a, cols + a)
    return top.result(n)
