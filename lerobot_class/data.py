"""What CLASS reads from a LeRobotDataset without decoding video: actions, episodes, frame indices."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pyarrow.dataset as pads
from lerobot.utils.constants import ACTION


@dataclass(frozen=True)
class DatasetActions:
    """Every frame's action in dataset order, with its episode and global frame `index`."""

    action: np.ndarray  # (N, A) float
    episode_index: np.ndarray  # (N,) int64
    index: np.ndarray  # (N,) int64, sorted

    def rows(self, frame_index: np.ndarray) -> np.ndarray:
        """Dataset rows of global frame indices (the batch's `index`); errors for unknown frames."""
        frame_index = np.asarray(frame_index, dtype=np.int64)
        rows = np.searchsorted(self.index, frame_index).clip(max=len(self.index) - 1)
        if not np.array_equal(self.index[rows], frame_index):
            bad = frame_index[self.index[rows] != frame_index]
            raise KeyError(
                f"Frame indices {bad[:5].tolist()} are not in the dataset the pairs were built on."
            )
        return rows


def read_dataset_actions(root: str | Path) -> DatasetActions:
    """Read `action`, `episode_index` and `index` from the dataset's parquet files (`root/data`)."""
    data_dir = Path(root) / "data"
    if not data_dir.exists():
        raise FileNotFoundError(f"No parquet data under {data_dir}: is {root} a LeRobotDataset root?")
    table = pads.dataset(str(data_dir), format="parquet")
    names = set(table.schema.names)
    if ACTION not in names:
        raise ValueError(
            f"The dataset at {root} has no '{ACTION}' column (columns: {sorted(names)}). CLASS learns from "
            "action sequences: record or convert the dataset with actions."
        )
    cols = table.to_table(columns=[ACTION, "episode_index", "index"])
    index = cols.column("index").to_numpy().astype(np.int64)
    order = np.argsort(index, kind="stable")
    action = np.stack(cols.column(ACTION).to_numpy(zero_copy_only=False))
    return DatasetActions(
        action=np.asarray(action, dtype=np.float64)[order],
        episode_index=cols.column("episode_index").to_numpy().astype(np.int64)[order],
        index=index[order],
    )


def normalized_actions(actions: np.ndarray, config, stats: dict) -> np.ndarray:
    """Actions through the same LeRobot normalizer the preprocessor applies (min-max to [-1, 1])."""
    import torch
    from lerobot.processor import NormalizerProcessorStep, TransitionKey, create_transition

    if stats is None or ACTION not in stats:
        raise ValueError(
            "Dataset stats with an 'action' entry are required to normalise actions for the pairs."
        )
    step = NormalizerProcessorStep(
        features={ACTION: config.action_feature}, norm_map=config.normalization_mapping, stats=stats
    )
    out = step(create_transition(action=torch.from_numpy(actions).float()))[TransitionKey.ACTION]
    return out.double().numpy()


def pair_cache_path(config, root: str | Path | None = None) -> Path:
    """`<pair_cache_dir or dataset root/class_pairs>/pairs-h<horizon>-q<quantile>.npz`."""
    name = f"pairs-h{config.dtw_horizon}-q{config.pair_quantile:g}.npz"
    if config.pair_cache_dir:
        return Path(config.pair_cache_dir) / name
    if root is None:
        raise ValueError("Need the dataset root (or pair_cache_dir) to locate the pair cache.")
    return Path(root) / "class_pairs" / name


def pair_inputs(
    config, meta, stats: dict | None = None
) -> tuple[DatasetActions, np.ndarray, np.ndarray | None]:
    """(frames, normalised actions, per-dim scale) of a dataset: exactly what its pair cache is built from."""
    frames = read_dataset_actions(meta.root)
    actions = normalized_actions(frames.action, config, stats if stats is not None else meta.stats)
    scale = np.asarray(config.dtw_scale, dtype=np.float64) if config.dtw_scale else None
    return frames, actions, scale


def load_dataset_pairs(config, meta, stats: dict | None = None, progress: bool = True):
    """(frames, positives) of a dataset: the cache if valid, else built by rank 0 while other ranks wait."""
    from accelerate import PartialState

    from .pairs.cache import load_or_build_pairs

    frames, actions, scale = pair_inputs(config, meta, stats)
    with PartialState().main_process_first():
        pairs = load_or_build_pairs(
            pair_cache_path(config, meta.root),
            actions,
            frames.episode_index,
            horizon=config.dtw_horizon,
            quantile=config.pair_quantile,
            scale=scale,
            engine=config.pair_engine,
            progress=progress,
        )
    return frames, pairs
