"""The retrieval bank: one (key, action chunk) row per training frame, in dataset order.

Keys come from the policy's `embed` (EMA encoder, no augmentation, + normalised state); chunks are the
normalised next `chunk_size` actions, the episode's last action repeated past its end (LeRobot's
delta-timestamp padding), so the postprocessor maps a retrieved chunk back to real actions.
"""

from __future__ import annotations

import logging
from collections.abc import Callable
from typing import Any

import torch
from lerobot.datasets import LeRobotDataset
from lerobot.utils.constants import ACTION
from torch import Tensor
from tqdm.auto import tqdm

logger = logging.getLogger(__name__)


def bank_dataset(repo_id: str, root: str | None, fps: int, chunk_size: int) -> LeRobotDataset:
    """The dataset as the bank reads it: single observation frames and the next `chunk_size` actions."""
    return LeRobotDataset(repo_id, root=root, delta_timestamps={ACTION: [t / fps for t in range(chunk_size)]})


@torch.no_grad()
def build_bank(
    embed: Callable[[dict[str, Tensor]], Tensor],
    dataset: LeRobotDataset,
    preprocessor: Callable[[dict[str, Any]], dict[str, Any]],
    batch_size: int = 64,
    num_workers: int = 0,
    progress: bool = True,
) -> tuple[Tensor, Tensor]:
    """Encode every frame of `dataset`: returns keys (N, D) and normalised chunks (N, T, A) on the CPU."""
    loader = torch.utils.data.DataLoader(
        dataset, batch_size=batch_size, shuffle=False, num_workers=num_workers
    )
    keys, chunks, seen = [], [], []
    for batch in tqdm(loader, desc="Building the kNN bank", disable=not progress, unit="batch"):
        seen.append(batch["index"])
        batch = preprocessor(batch)
        keys.append(embed(batch).float().cpu())
        chunks.append(batch[ACTION].float().cpu())
    index = torch.cat(seen)
    if not torch.equal(index, torch.arange(len(index))):
        raise ValueError("The bank expects a dataset whose frame `index` runs 0..N-1 in order.")
    logger.info("Built a kNN bank of %d frames", len(index))
    return torch.cat(keys), torch.cat(chunks)
