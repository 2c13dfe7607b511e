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
            raise KeyError(f"Frame indices {bad[:5].tolist()} are not in the dataset the pairs were built on.")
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
