"""Tests for the scripted Push-T expert: it must solve the task, emit imitable targets and be reproducible."""

from __future__ import annotations

import gymnasium
import numpy as np
import pytest

gym_pusht = pytest.importorskip("gym_pusht")

from lerobot_class.demos.pusht_expert import (  # noqa: E402
    MAX_TARGET_STEP,
    ExpertEpisode,
    PushTExpert,
    _Physics,
    _Sim,
    read_state,
    run_pusht_expert,
)

_CACHE: dict[int, ExpertEpisode] = {}


def _episode(seed: int) -> ExpertEpisode:
    """Episodes are a few seconds each; share them between tests."""
    if seed not in _CACHE:
        _CACHE[seed] = run_pusht_expert(seed)
    return _CACHE[seed]


def test_replica_space_is_bit_exact() -> None:
    """The planner's forks are only trustworthy if a replica reproduces the env exactly, contacts included."""
    env = gymnasium.make("gym_pusht/PushT-v0", obs_type="state")
    env.reset(seed=3)
    inner = env.unwrapped
    sim = _Sim(_Physics.from_env(inner))
    sim.load(read_state(inner))
    start = np.array(inner.agent.position)
    block = np.array(inner.block.position)
    touched = False
    for k in range(40):
        # Walk straight through the block so that the rollout contains pushes, not only free motion.
        frac = min(1.0, (k + 1) / 25)
        target = np.float32(start + frac * 1.6 * (block - start))
        env.step(target)
        sim.step((float(target[0]), float(target[1])))
        touched |= not sim.quiet
        assert sim.state() == read_state(inner), f"replica diverged at step {k}"
    env.close()
    assert touched, "the scripted walk never touched the block; the test would not cover contacts"


def test_expert_never_steps_the_env() -> None:
    env = gymnasium.make("gym_pusht/PushT-v0", obs_type="state")
    env.reset(seed=0)
    before = read_state(env.unwrapped)
    expert = PushTExpert(env)
    expert.reset()
    expert.act()
    assert read_state(env.unwrapped) == before
    env.close()


def test_targets_are_smooth_and_inside_the_arena() -> None:
    ep = _episode(0)
    assert ep.actions.shape == (ep.steps, 2)
    assert np.all(ep.actions >= 0.0) and np.all(ep.actions <= 512.0)
    jumps = np.linalg.norm(np.diff(ep.actions.astype(np.float64), axis=0), axis=1)
    assert jumps.max() <= MAX_TARGET_STEP <= 25.0


def test_same_seed_gives_same_actions() -> None:
    first = _episode(0)
    again = run_pusht_expert(0)
    assert again.steps == first.steps and again.success == first.success
    np.testing.assert_array_equal(again.actions, first.actions)


@pytest.mark.slow
def test_solves_the_first_seeds() -> None:
    """Seeds 0, 1, 2 (not hand-picked); allow one failure so that the test tracks the success rate."""
    episodes = [_episode(seed) for seed in (0, 1, 2)]
    assert sum(ep.success for ep in episodes) >= 2, [(ep.success, ep.max_coverage) for ep in episodes]
    for ep in episodes:
        if ep.success:
            assert ep.max_coverage > 0.95 and ep.steps <= 300
