"""The imitation-friendly Push-T expert: it solves the task, its push model is the closed-form optimum of its
linearised error, and its target moves little when the state moves little (away from its switch surfaces)."""

from __future__ import annotations

import gymnasium
import numpy as np
import pytest

gym_pusht = pytest.importorskip("gym_pusht")

from lerobot_class.demos.pusht_feedback import (  # noqa: E402
    COG,
    MOMENT,
    RHO2,
    PushTFeedbackExpert,
    read_pusht_state,
)
from lerobot_class.demos.pusht_smooth import (  # noqa: E402
    FACE_ARM,
    FACE_INWARD,
    PushTSmoothExpert,
    best_pushes,
    body_error,
    contact_point,
)


def _rollout(seed: int, max_steps: int = 300) -> tuple[bool, list[tuple[np.ndarray, np.ndarray]]]:
    env = gymnasium.make("gym_pusht/PushT-v0", obs_type="state")
    env.reset(seed=seed)
    expert, states = PushTSmoothExpert(), []
    for _ in range(max_steps):
        agent, pose = read_pusht_state(env)
        states.append((agent, pose))
        _, _, _, _, info = env.step(expert.target(agent, pose).astype(np.float32))
        if info["is_success"]:
            return True, states
    return False, states


@pytest.mark.parametrize("seed", [0, 1, 2, 3])
def test_expert_solves_seeds(seed: int) -> None:
    success, _ = _rollout(seed)
    assert success, f"the smooth expert failed seed {seed} within 300 steps"


def test_best_push_is_the_optimum_of_the_linearised_error() -> None:
    """Closed form vs a literal grid search over push length and moment arm, on random pose errors."""
    rng = np.random.default_rng(0)
    for _ in range(20):
        e_t, e_r = rng.normal(0.0, 60.0, 2), float(rng.uniform(-2.0, 2.0))
        base = e_t @ e_t + RHO2 * e_r**2
        reduction, s, arm = best_pushes(e_t, e_r)
        for f in range(8):
            c = np.linspace(FACE_ARM[f].min(), FACE_ARM[f].max(), 241)[:, None]
            length = np.linspace(0.0, 400.0, 1601)[None, :]
            moved = e_t[:, None, None] - length[None] * FACE_INWARD[f][:, None, None]
            after = (moved**2).sum(0) + RHO2 * (e_r - length * c / MOMENT) ** 2
            best = max(0.0, float(base - after.min()))  # brute force over the (arm, length) grid
            assert reduction[f] == pytest.approx(best, rel=0.02, abs=2.0)
            after = np.sum((e_t - s[f] * FACE_INWARD[f]) ** 2) + RHO2 * (e_r - s[f] * arm[f] / MOMENT) ** 2
            assert base - after == pytest.approx(reduction[f], rel=1e-6, abs=1e-6)


def test_contact_point_has_the_requested_moment_arm() -> None:
    for f in range(8):
        for arm in np.linspace(FACE_ARM[f].min(), FACE_ARM[f].max(), 5):
            r = contact_point(f, float(arm)) - COG
            n = FACE_INWARD[f]
            assert r[0] * n[1] - r[1] * n[0] == pytest.approx(arm, abs=1e-9)


def test_body_error_is_zero_at_the_goal_and_wraps() -> None:
    e_t, e_r = body_error(np.array([256.0, 256.0, np.pi / 4]))
    np.testing.assert_allclose(e_t, 0.0, atol=1e-9)
    assert e_r == pytest.approx(0.0)
    assert -np.pi <= body_error(np.array([256.0, 256.0, np.pi / 4 + 3.0 * np.pi]))[1] < np.pi


@pytest.mark.parametrize("expert_cls", [PushTSmoothExpert, PushTFeedbackExpert])
def test_target_depends_on_the_state_only(expert_cls) -> None:
    """An expert with a history and a fresh one give the same target in the same state (both memoryless)."""
    env = gymnasium.make("gym_pusht/PushT-v0", obs_type="state")
    env.reset(seed=4)
    used = expert_cls()
    for _ in range(25):
        env.step(used.target(*read_pusht_state(env)).astype(np.float32))
    agent, pose = read_pusht_state(env)
    np.testing.assert_array_equal(used.target(agent, pose), expert_cls().target(agent, pose))


def test_target_is_continuous_in_the_state_on_most_states() -> None:
    """Perturbing the visited states by ~1 px / 0.01 rad moves the target by a few px, except near its switch
    surfaces: the face choice, the corridor edge, the first touch and the way round the T while walking
    (measured on seeds 0-2: median 1.4 px, 86% below 10 px, 6% above 25 px; the feedback expert: 1.6 px,
    82%, 12%)."""
    _, states = _rollout(5)
    expert, rng = PushTSmoothExpert(), np.random.default_rng(1)
    jumps = []
    for agent, pose in states[::2]:
        t0 = expert.target(agent, pose)
        for _ in range(3):
            da, dp = rng.normal(0.0, 1.0, 2), np.array([*rng.normal(0.0, 1.0, 2), rng.normal(0.0, 0.01)])
            jumps.append(float(np.linalg.norm(expert.target(agent + da, pose + dp) - t0)))
    jumps = np.array(jumps)
    assert np.median(jumps) < 3.0
    share = float(np.mean(jumps < 10.0))
    assert share > 0.75, f"only {share:.0%} of perturbations move the target by < 10 px"
