"""The retrieval bank: one (key, action chunk) row per training frame, in dataset order.

Keys come from the policy's `embed` (EMA encoder, no augmentation, + normalised state); chunks are the
normalised next `chunk_size` actions, the episode's last action repeated past its end (LeRobot's
delta-timestamp padding), so the postprocessor maps a retrieved chunk back to real actions. With relative
chunks (`relative_actions`), a row holds its chunk minus its own state, both in the action's normalised units
(`state_to_action_scale`), and acting adds the query's state back: a neighbour's motion, replayed from here.
"""

from __future__ import annotations

import logging
from collections.abc import Callable
from typing import Any

import numpy as np
import torch
from lerobot.datasets import LeRobotDataset
from lerobot.utils.constants import ACTION
from torch import Tensor
from tqdm.auto import tqdm

from .data import read_dataset_actions
from .pairs.windows import episode_ends

logger = logging.getLogger(__name__)


class BankFrames(torch.utils.data.Dataset):
    """The dataset's single frames, each with its next `chunk_size` actions and their `action_is_pad` flags.

    The chunks are gathered from the action column held in memory, padded as LeRobot's delta timestamps pad
    them (the episode's last action repeated past its end): on a CPU bank build, LeRobot's per-frame query of
    the 16 future actions was 54 % of the time (Push-T, 28k frames, 64x64).
    """

    def __init__(self, frames: LeRobotDataset, chunk_size: int):
        self.frames = frames
        actions = read_dataset_actions(frames.root)  # checks that every episode is one run in time order
        self.actions = torch.from_numpy(actions.action.astype(np.float32))
        self.last = torch.from_numpy(episode_ends(actions.episode_index))
        self.offsets = torch.arange(chunk_size)

    def __len__(self) -> int:
        return len(self.frames)

    def __getitem__(self, i: int) -> dict[str, Any]:
        item = self.frames[i]
        rows = i + self.offsets
        item[ACTION] = self.actions[rows.clamp(max=int(self.last[i]))]
        item[f"{ACTION}_is_pad"] = rows > self.last[i]
        return item


def bank_dataset(repo_id: str, root: str | None, chunk_size: int) -> BankFrames:
    """The dataset as the bank reads it: single observation frames and the next `chunk_size` actions."""
    return BankFrames(LeRobotDataset(repo_id, root=root), chunk_size)


def state_to_action_scale(
    stats: dict[str, dict[str, Any]], norm_map: dict[str, Any], state_dim: int, action_dim: int
) -> Tensor:
    """(A,) factor taking a normalised-state displacement to the same raw displacement in normalised action
    units, for the first `action_dim` state dimensions: LeRobot's normaliser is affine per dimension, so the
    factor is its action slope over its state slope (measured through the normaliser itself, any mode)."""
    from lerobot.configs import FeatureType, PolicyFeature
    from lerobot.processor import NormalizerProcessorStep, TransitionKey, create_transition
    from lerobot.utils.constants import OBS_STATE

    features = {
        OBS_STATE: PolicyFeature(type=FeatureType.STATE, shape=(state_dim,)),
        ACTION: PolicyFeature(type=FeatureType.ACTION, shape=(action_dim,)),
    }
    normalizer = NormalizerProcessorStep(features=features, norm_map=norm_map, stats=stats)

    def slope(raw_state: float, raw_action: float) -> tuple[Tensor, Tensor]:
        out = normalizer(
            create_transition(
                observation={OBS_STATE: torch.full((1, state_dim), raw_state, dtype=torch.float64)},
                action=torch.full((1, action_dim), raw_action, dtype=torch.float64),
            )
        )
        return out[TransitionKey.OBSERVATION][OBS_STATE][0, :action_dim], out[TransitionKey.ACTION][0]

    (s0, a0), (s1, a1) = slope(0.0, 0.0), slope(1.0, 1.0)
    return ((a1 - a0) / (s1 - s0)).float()


@torch.no_grad()
def build_bank(
    embed: Callable[[dict[str, Tensor]], Tensor],
    dataset: torch.utils.data.Dataset,
    preprocessor: Callable[[dict[str, Any]], dict[str, Any]],
    batch_size: int = 64,
    num_workers: int = 0,
    progress: bool = True,
    chunk_of: Callable[[dict[str, Tensor]], Tensor] | None = None,
) -> tuple[Tensor, Tensor]:
    """Encode every frame of `dataset`: returns keys (N, D) and normalised chunks (N, T, A) on the CPU.

    `chunk_of(batch)` turns a preprocessed batch into its bank chunks (default: its actions as they are).
    The loader draws its seed from a generator of its own: a bank built at a mid-run checkpoint must leave
    training's global RNG (crops, noise, the next epoch's shuffle) where it was."""
    loader = torch.utils.data.DataLoader(
        dataset, batch_size=batch_size, shuffle=False, num_workers=num_workers, generator=torch.Generator()
    )
    keys, chunks, seen = [], [], []
    for batch in tqdm(loader, desc="Building the kNN bank", disable=not progress, unit="batch"):
        seen.append(batch["index"])
        batch = preprocessor(batch)
        keys.append(embed(batch).float().cpu())
        chunks.append((batch[ACTION] if chunk_of is None else chunk_of(batch)).float().cpu())
    index = torch.cat(seen)
    if not torch.equal(index, torch.arange(len(index))):
        raise ValueError("The bank expects a dataset whose frame `index` runs 0..N-1 in order.")
    logger.info("Built a kNN bank of %d frames", len(index))
    return torch.cat(keys), torch.cat(chunks)
