"""The bank's frames: chunks gathered in memory equal LeRobot's own delta-timestamp query, padding included."""

from __future__ import annotations

import pytest
import torch
from lerobot.datasets import LeRobotDataset
from lerobot.utils.constants import ACTION

from lerobot_class.bank import bank_dataset


@pytest.mark.parametrize("chunk_size", [1, 5, 30])  # 30 > an episode's 24 frames: every chunk is padded
def test_chunks_equal_lerobots_delta_timestamps(pusht_dataset, chunk_size):
    repo_id, root = pusht_dataset
    reference = LeRobotDataset(
        repo_id, root=root, delta_timestamps={ACTION: [t / 10 for t in range(chunk_size)]}
    )
    ours = bank_dataset(repo_id, root, chunk_size)
    assert len(ours) == len(reference)
    for i in range(len(reference)):
        expected, item = reference[i], ours[i]
        assert item[ACTION].shape == (chunk_size, 2)
        torch.testing.assert_close(item[ACTION], expected[ACTION], rtol=0, atol=0)
        assert torch.equal(item[f"{ACTION}_is_pad"], expected[f"{ACTION}_is_pad"])
        assert int(item["index"]) == i and int(item["episode_index"]) == int(expected["episode_index"])
        torch.testing.assert_close(item["observation.image"], expected["observation.image"], rtol=0, atol=0)
