"""Online pairs (paper Appendix B): no precomputation; each batch's DTW on the fly.

The global threshold and the CDF of positive distances are estimated once from a deterministic sample of
the dataset's windows; a batch pair is positive when its DTW is under that threshold, weighted 1 - F(d).
"""

from __future__ import annotations

import logging
from dataclasses import dataclass

import numpy as np
import torch
from torch import Tensor

from .selection import num_positives
from .torch_dtw import pairwise_dtw
from .windows import action_windows

logger = logging.getLogger(__name__)

__all__ = ["OnlinePairs", "pairwise_dtw"]


@dataclass
class OnlinePairs:
    """Threshold and sorted positive distances from a sample; weights of any batch of windows."""

    threshold: float
    positive_distances: np.ndarray  # sorted
    scale: np.ndarray | None

    @classmethod
    def from_sample(
        cls,
        actions: np.ndarray,
        episode_index: np.ndarray,
        horizon: int,
        quantile: float,
        scale: np.ndarray | None = None,
        sample_size: int = 2048,
        seed: int = 0,
        block: int = 64,
    ) -> OnlinePairs:
        windows = action_windows(actions, episode_index, horizon, scale)
        n = len(windows)
        rows = np.sort(np.random.default_rng(seed).choice(n, size=min(sample_size, n), replace=False))
        sample = torch.from_numpy(windows[rows])
        m = num_positives(len(rows), quantile)
        dists = []
        for a in range(0, len(rows), block):
            d = pairwise_dtw(sample[a : a + block], sample).numpy()
            upper = np.arange(len(rows))[None, :] > (a + np.arange(len(d)))[:, None]  # pairs i < j only
            dists.append(d[upper])
        d = np.sort(np.concatenate(dists))
        positives = d[:m]
        logger.info(
            "Online pairs: threshold %.4g from %d sampled frames (%d positives)", positives[-1], len(rows), m
        )
        return cls(float(positives[-1]), positives, scale)

    def weights(self, action_windows_batch: Tensor) -> Tensor:
        """(B, B) weights of a batch of normalised action windows (B, H, A) (LeRobot pads by repetition)."""
        x = action_windows_batch.detach().double().cpu()
        if self.scale is not None:
            x = x * torch.as_tensor(self.scale, dtype=x.dtype)
        d = pairwise_dtw(x, x).numpy()
        f = np.searchsorted(self.positive_distances, d, side="right") / len(self.positive_distances)
        w = np.where(d <= self.threshold, 1.0 - f, 0.0)
        np.fill_diagonal(w, 0.0)
        return torch.from_numpy(w.astype(np.float32))
