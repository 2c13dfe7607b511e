"""benchmarks/pusht_keys.py: the replay reproduces a real recording, and its neighbours and gaps are literal."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import numpy as np
import pytest

ROOT = Path(__file__).resolve().parents[2]

pytest.importorskip("gym_pusht")
import pusht_keys  # noqa: E402


def test_replay_reproduces_the_recording_and_gives_the_expert_error_key(pusht_dataset) -> None:
    from lerobot.datasets import LeRobotDataset

    from lerobot_class.demos.pusht_feedback import read_pusht_state
    from lerobot_class.demos.pusht_smooth import body_error

    _, root = pusht_dataset
    states = pusht_keys.replay_states(root)
    ds = LeRobotDataset("local/pusht_tiny", root=root)
    cols = ds.hf_dataset.with_format("numpy", columns=["observation.state", "episode_index"])[:]
    np.testing.assert_allclose(states.agent, np.asarray(cols["observation.state"]), atol=1e-2)
    np.testing.assert_array_equal(states.episode_index, np.asarray(cols["episode_index"]))

    # Literal: each episode's first frame from a fresh env reset with the recorder's seed.
    import gym_pusht  # noqa: F401
    import gymnasium as gym

    seeds = json.loads((root / "meta" / "class_record.json").read_text())["seeds"]
    env = gym.make("gym_pusht/PushT-v0", obs_type="state")
    for e, seed in enumerate(seeds):
        env.reset(seed=seed)
        agent, pose = read_pusht_state(env)
        e_t, e_r = body_error(pose[None])
        c, s = np.cos(pose[2]), np.sin(pose[2])
        d = agent - pose[:2]
        expected = [
            *e_t[0],
            pusht_keys.imitability.ANGLE_PX * e_r[0],
            c * d[0] + s * d[1],
            -s * d[0] + c * d[1],
        ]
        first = np.flatnonzero(states.episode_index == e)[0]
        np.testing.assert_allclose(states.key[first], expected, atol=1e-6)


def test_nearest_neighbours_and_gaps_equal_a_literal_computation() -> None:
    rng = np.random.default_rng(0)
    n = 30
    episode = np.repeat(np.arange(5), 6)
    states = pusht_keys.ReplayedStates(rng.normal(size=(n, 2)) * 50, rng.normal(size=(n, 5)) * 40, episode)
    keys = rng.normal(size=(n, 8))
    queries = pusht_keys.heldout_queries(episode, 0.4)
    assert set(episode[queries]) == {3, 4}
    nn = pusht_keys.nearest_in_other_episodes(keys, episode, queries, block=4)
    for q, got in zip(queries, nn, strict=True):
        best, best_sim = None, -np.inf
        for r in range(n):
            if episode[r] in (3, 4):
                continue
            sim = keys[q] @ keys[r] / (np.linalg.norm(keys[q]) * np.linalg.norm(keys[r]))
            if sim > best_sim:
                best, best_sim = r, sim
        assert got == best
    g = pusht_keys.gaps(states, queries, nn)
    literal = [
        np.mean([np.hypot(*(states.agent[a] - states.agent[b])) for a, b in zip(queries, nn, strict=True)]),
        np.mean(
            [np.hypot(*(states.key[a, :2] - states.key[b, :2])) for a, b in zip(queries, nn, strict=True)]
        ),
        np.mean([abs(states.key[a, 2] - states.key[b, 2]) for a, b in zip(queries, nn, strict=True)]),
        np.mean(
            [np.hypot(*(states.key[a, 3:] - states.key[b, 3:])) for a, b in zip(queries, nn, strict=True)]
        ),
    ]
    np.testing.assert_allclose(g, literal)


def test_a_dataset_without_seeds_or_with_wrong_seeds_is_named(pusht_dataset, tmp_path) -> None:
    _, root = pusht_dataset
    copy = tmp_path / "copy"
    shutil.copytree(root, copy)
    record_file = copy / "meta" / "class_record.json"
    record = json.loads(record_file.read_text())
    record["seeds"] = [s + 1 for s in record["seeds"]]
    record_file.write_text(json.dumps(record))
    with pytest.raises(ValueError, match="drifts"):
        pusht_keys.replay_states(copy)
    record_file.unlink()
    with pytest.raises(ValueError, match="class_record.json is missing"):
        pusht_keys.replay_states(copy)
