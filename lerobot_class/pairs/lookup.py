"""O(B^2 log M) lookup of a batch's (B, B) soft-weight matrix from the positives, by frame row."""

from __future__ import annotations

import numpy as np

from .selection import PositivePairs


class PairLookup:
    """Sorted pair keys i * N + j (i < j) with their weights; symmetric by construction."""

    def __init__(self, pairs: PositivePairs):
        self.n_frames = pairs.n_frames
        keys = pairs.i * self.n_frames + pairs.j
        order = np.argsort(keys, kind="stable")
        self.keys = keys[order]
        self.weight = pairs.weight[order].astype(np.float32)

    def weights(self, rows: np.ndarray) -> np.ndarray:
        """(B, B) float32: w[a, b] = weight of frames (rows[a], rows[b]) if positive, else 0 (also a == b)."""
        rows = np.asarray(rows, dtype=np.int64)
        if rows.size and (rows.min() < 0 or rows.max() >= self.n_frames):
            raise IndexError(f"Frame rows must lie in [0, {self.n_frames}); got {rows.min()}..{rows.max()}.")
        lo = np.minimum(rows[:, None], rows[None, :])
        hi = np.maximum(rows[:, None], rows[None, :])
        query = lo * self.n_frames + hi
        pos = np.searchsorted(self.keys, query).clip(max=max(len(self.keys) - 1, 0))
        found = (self.keys[pos] == query) & (lo != hi) if len(self.keys) else np.zeros_like(query, bool)
        return np.where(found, self.weight[pos] if len(self.keys) else 0.0, 0.0).astype(np.float32)
