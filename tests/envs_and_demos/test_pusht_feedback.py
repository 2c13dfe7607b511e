"""The memoryless Push-T expert: it solves the task, its target is a function of the state alone, and its
push model agrees with the real physics."""

from __future__ import annotations

import gymnasium
import numpy as np
import pytest

gym_pusht = pytest.importorskip("gym_pusht")

from lerobot_class.demos.pusht_feedback import (  # noqa: E402
    AGENT_RADIUS,
    CENTROID,
    LEAD,
    OUTLINE,
    RHO2,
    WALK_SPEED,
    PushTFeedbackExpert,
    pose_error,
    read_pusht_state,
    simulate_pushes,
    to_world,
)


def _rollout(seed: int, max_steps: int = 300) -> tuple[bool, list[np.ndarray]]:
    env = gymnasium.make("gym_pusht/PushT-v0", obs_type="state")
    env.reset(seed=seed)
    expert, targets = PushTFeedbackExpert(), []
    for _ in range(max_steps):
        target = expert.target(*read_pusht_state(env))
        targets.append(target)
        _, _, _, _, info = env.step(target.astype(np.float32))
        if info["is_success"]:
            return True, targets
    return False, targets


@pytest.mark.slow
@pytest.mark.parametrize("seed", [2, 3, 5])
def test_expert_solves_seeds(seed: int) -> None:
    success, targets = _rollout(seed)
    assert success, f"the feedback expert failed seed {seed} within 300 steps"
    jumps = np.linalg.norm(np.diff(np.array(targets), axis=0), axis=1)
    # A target leads the agent by at most LEAD * WALK_SPEED, so even a switch of direction moves it by at
    # most twice that; most steps move it by about the agent's speed.
    assert jumps.max() <= 2 * LEAD * WALK_SPEED + 1.0, "targets should follow the agent, not teleport"
    assert np.median(jumps) < 25.0


def test_pose_error_is_mean_squared_displacement_of_the_t() -> None:
    """e = |d centroid|^2 + 2 (1 - cos d angle) rho^2 equals the mean squared displacement of the T's area."""
    rng = np.random.default_rng(0)
    # Uniform samples of the T's area in the body frame.
    bar = np.stack([rng.uniform(-60, 60, 40000), rng.uniform(0, 30, 40000)], 1)
    stem = np.stack([rng.uniform(-15, 15, 30000), rng.uniform(30, 120, 30000)], 1)
    pts = np.concatenate([bar, stem])
    np.testing.assert_allclose(pts.mean(0), CENTROID, atol=0.3)
    goal = (256.0, 256.0, np.pi / 4)
    for pose in ([200.0, 300.0, 0.3], [256.0, 256.0, np.pi / 4 + 0.5], [300.0, 240.0, -2.0]):
        pose = np.array(pose)
        msd = ((to_world(pose, pts) - to_world(np.array(goal), pts)) ** 2).sum(1).mean()
        np.testing.assert_allclose(pose_error(pose, goal), msd, rtol=0.01)
    assert 1900 < RHO2 < 1960


def test_push_model_matches_the_simulator() -> None:
    """A straight push through the middle of the bar's long face moves the block as the physics does."""
    env = gymnasium.make("gym_pusht/PushT-v0", obs_type="state")
    env.reset(seed=0, options={"reset_to_state": [256.0, 120.0, 256.0, 256.0, 0.0]})
    agent, pose = read_pusht_state(env)
    # The bar's bottom face is y = 0 in the body frame; with angle 0 it faces -y in the world.
    contact = to_world(pose, np.array([[10.0, 0.0]]))[0]
    start = contact - np.array([0.0, AGENT_RADIUS])
    env.unwrapped.agent.position = tuple(start)
    predicted = simulate_pushes(pose, start[None], np.array([[0.0, 1.0]]))[0]
    # Push 30 px slowly so that the agent's PD lag does not matter.
    for k in range(1, 31):
        env.step(np.array([start[0], start[1] + k], dtype=np.float32))
    for _ in range(10):
        env.step(np.array([start[0], start[1] + 30], dtype=np.float32))
    _, moved = read_pusht_state(env)
    steps = int(30 / 2.0)  # PUSH_STEP is 2 px
    np.testing.assert_allclose(pose_error(moved), predicted[steps - 1], rtol=0.05)
    assert OUTLINE.shape == (8, 2)
