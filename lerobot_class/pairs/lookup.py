"""O(B C log M) lookup of soft weights between frame rows (a batch's (B, B) matrix, or the batch against a
memory of earlier frames) from the positives."""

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
        self._both: tuple[np.ndarray, np.ndarray] | None = None  # (i, j) and (j, i) keys, built on first use

    def weights(self, rows: np.ndarray, cols: np.ndarray | None = None) -> np.ndarray:
        """(B, C) float32: w[a, b] = weight of frames (rows[a], cols[b]) if positive, else 0 (also for one
        frame with itself); `cols` defaults to `rows`, the batch's own (B, B) matrix."""
        rows = np.asarray(rows, dtype=np.int64)
        for r in (rows,) if cols is None else (rows, cols):
            r = np.asarray(r)
            if r.size and (r.min() < 0 or r.max() >= self.n_frames):
                raise IndexError(f"Frame rows must lie in [0, {self.n_frames}); got {r.min()}..{r.max()}.")
        if not len(self.keys):
            return np.zeros((len(rows), len(rows) if cols is None else len(cols)), dtype=np.float32)
        if cols is not None:
            return self._rectangular(rows, np.asarray(cols, dtype=np.int64))
        lo = np.minimum(rows[:, None], rows[None, :])
        hi = np.maximum(rows[:, None], rows[None, :])
        query = lo * self.n_frames + hi
        pos = np.searchsorted(self.keys, query).clip(max=len(self.keys) - 1)
        found = (self.keys[pos] == query) & (lo != hi)
        return np.where(found, self.weight[pos], 0.0).astype(np.float32)

    def _rectangular(self, rows: np.ndarray, cols: np.ndarray) -> np.ndarray:
        """A batch against many columns (a feature memory): both orientations of every pair, the columns
        sorted, so each row's queries are one ascending run (3-7x faster than the batch path's min/max)."""
        if self._both is None:
            i, j = np.divmod(self.keys, self.n_frames)
            keys = np.concatenate([self.keys, j * self.n_frames + i])
            order = np.argsort(keys, kind="stable")
            self._both = keys[order], np.concatenate([self.weight, self.weight])[order]
        keys, weight = self._both
        order = np.argsort(cols, kind="stable")
        query = rows[:, None] * self.n_frames + cols[order][None, :]
        pos = np.searchsorted(keys, query).clip(max=len(keys) - 1)
        out = np.empty(query.shape, dtype=np.float32)
        out[:, order] = np.where(keys[pos] == query, weight[pos], 0.0)
        return out
