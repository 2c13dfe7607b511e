"""The DTW pair cache: which frames are positives of each other, and how strongly.

Arrays in, arrays out (plus the cache file): nothing here knows torch modules or LeRobot policies.
"""

from __future__ import annotations

import numpy as np

from .selection import PositivePairs, num_positives, soft_weights
from .windows import action_windows, check_actions, window_rows

__all__ = [
    "PositivePairs",
    "action_windows",
    "check_actions",
    "find_positive_pairs",
    "num_positives",
    "soft_weights",
    "window_rows",
]

ENGINES = ("aeon", "numba", "torch")  # all exact; "auto": torch on CUDA when available, else numba


def find_positive_pairs(
    actions: np.ndarray,
    episode_index: np.ndarray,
    horizon: int = 16,
    quantile: float = 0.025,
    scale: np.ndarray | None = None,
    engine: str = "auto",
    progress: bool = False,
) -> PositivePairs:
    """Positives = exactly the floor(quantile * P) smallest-DTW of all P unordered pairs of distinct frames.

    `actions` (N, A) are compared as given (normalise before calling); `scale` (A,) multiplies each
    dimension; each frame's window holds its next `horizon` actions, the episode's last action repeated
    past its end. DTW is aeon's: unconstrained, squared Euclidean point cost summed along the path.
    """
    windows = action_windows(actions, episode_index, horizon, scale)
    m = num_positives(len(windows), quantile)
    if engine not in ("auto", *ENGINES):
        raise ValueError(f"Unknown pair engine {engine!r}; valid: {['auto', *ENGINES]}.")
    if engine == "auto":
        import torch

        engine = "torch" if torch.cuda.is_available() else "numba"
    if engine == "numba":
        from .fast import numba_positive_pairs

        return numba_positive_pairs(windows, m, progress=progress)
    if engine == "torch":
        from .torch_dtw import torch_positive_pairs

        return torch_positive_pairs(windows, m, progress=progress)
    from .reference import aeon_positive_pairs

    return aeon_positive_pairs(windows, m, progress=progress)
