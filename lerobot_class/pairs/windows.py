"""Validated action windows: one `horizon`-step future window per frame, padded at episode ends."""

from __future__ import annotations

import numpy as np


def check_actions(actions: np.ndarray, episode_index: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Validate the (N, A) actions and (N,) episode index that every pair engine consumes.

    Returns `(actions as float64, episode start row of every frame)`. Raises `ValueError` naming the
    offending episode and frame for NaN/inf actions, and for episodes whose frames are not contiguous.
    """
    actions = np.asarray(actions)
    episode_index = np.asarray(episode_index)
    if actions.ndim != 2:
        raise ValueError(f"actions must be an (N, A) array, got shape {actions.shape}.")
    if episode_index.shape != (actions.shape[0],):
        raise ValueError(
            f"episode_index must have shape ({actions.shape[0]},) to match actions, got {episode_index.shape}."
        )
    if actions.shape[0] < 2:
        raise ValueError(f"Need at least 2 frames to form pairs, got {actions.shape[0]}.")
    actions = actions.astype(np.float64, copy=False)
    starts = episode_starts(episode_index)
    bad = ~np.isfinite(actions).all(axis=1)
    if bad.any():
        row = int(np.flatnonzero(bad)[0])
        raise ValueError(
            f"Non-finite action (NaN or inf) in episode {episode_index[row]} at frame {row - starts[row]} "
            f"(dataset row {row}): {actions[row].tolist()}. Clean or drop that episode before training."
        )
    return actions, starts


def episode_starts(episode_index: np.ndarray) -> np.ndarray:
    """Row of each frame's episode start; errors if an episode's frames are split into several runs."""
    episode_index = np.asarray(episode_index)
    change = np.flatnonzero(np.diff(episode_index) != 0) + 1
    run_starts = np.concatenate([[0], change])
    run_ids = episode_index[run_starts]
    if len(np.unique(run_ids)) != len(run_ids):
        ids, counts = np.unique(run_ids, return_counts=True)
        raise ValueError(
            f"Episode(s) {ids[counts > 1].tolist()} are not contiguous: each episode's frames must be "
            "consecutive rows in time order."
        )
    lengths = np.diff(np.concatenate([run_starts, [len(episode_index)]]))
    return np.repeat(run_starts, lengths)


def episode_ends(episode_index: np.ndarray) -> np.ndarray:
    """Row of each frame's episode end (its last frame); errors like `episode_starts`."""
    # The last row of a frame's episode is the start row of the same episode seen from the end.
    return len(episode_index) - 1 - episode_starts(np.asarray(episode_index)[::-1])[::-1]


def window_rows(episode_index: np.ndarray, horizon: int) -> np.ndarray:
    """(N, horizon) row indices of each frame's future window, the episode's last row repeated at its end."""
    if horizon < 1:
        raise ValueError(f"horizon must be >= 1, got {horizon}.")
    rows = np.arange(len(episode_index))[:, None] + np.arange(horizon)[None, :]
    return np.minimum(rows, episode_ends(episode_index)[:, None])


def action_windows(
    actions: np.ndarray, episode_index: np.ndarray, horizon: int, scale: np.ndarray | None = None
) -> np.ndarray:
    """(N, horizon, A) float64 windows of the (optionally per-dimension scaled) actions."""
    return scaled_actions(actions, episode_index, scale)[window_rows(episode_index, horizon)]


def scaled_actions(
    actions: np.ndarray, episode_index: np.ndarray, scale: np.ndarray | None = None
) -> np.ndarray:
    """The checked (N, A) float64 actions, each dimension multiplied by `scale` (A,) when given: the points
    every window is made of."""
    actions, _ = check_actions(actions, episode_index)
    if scale is None:
        return actions
    scale = np.asarray(scale, dtype=np.float64)
    if scale.shape != (actions.shape[1],):
        raise ValueError(
            f"scale must have shape ({actions.shape[1]},) (one per action dim), got {scale.shape}."
        )
    return actions * scale
