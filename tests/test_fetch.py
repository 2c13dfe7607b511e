"""Fetch Push image env: the scripted expert works, Dyn-Cam changes pixels only, features match."""

from __future__ import annotations

import os

import numpy as np
import pytest

os.environ.setdefault("MUJOCO_GL", "egl")

import gymnasium as gym  # noqa: E402

from lerobot_class.demos.fetch_expert import FEATURES, FetchPushExpert, fetch_frame  # noqa: E402
from lerobot_class.envs import fetch  # noqa: E402


@pytest.fixture(scope="module")
def env():
    e = fetch.make_fetch_env()
    yield e
    e.close()


@pytest.fixture(scope="module")
def dyn_env():
    e = fetch.make_fetch_env(variant="dyn_cam")
    yield e
    e.close()


def _rollout(env: gym.Env, seed: int, actions: list[np.ndarray] | None = None, steps: int = 50):
    """Run the expert (or replay `actions`); return (observations, actions, success)."""
    expert = FetchPushExpert()
    obs, _ = env.reset(seed=seed)
    expert.reset(env)
    observations, taken, success = [obs], [], False
    for t in range(steps if actions is None else len(actions)):
        action = expert.act(env) if actions is None else actions[t]
        obs, _, terminated, truncated, info = env.step(action)
        observations.append(obs)
        taken.append(action)
        success = bool(info["is_success"])
        if actions is None and (success or terminated or truncated):
            break
    return observations, taken, success


def test_expert_succeeds(env):
    successes = [_rollout(env, seed)[2] for seed in (0, 1, 2)]
    assert sum(successes) >= 2, successes


def test_observations_match_features(env):
    obs, _ = env.reset(seed=0)
    features = FEATURES
    assert set(obs) == {"pixels", "agent_pos"}
    assert obs["pixels"].dtype == np.uint8
    assert obs["pixels"].shape == tuple(features["observation.image"]["shape"])
    assert obs["agent_pos"].dtype == np.float32
    assert obs["agent_pos"].shape == tuple(features["observation.state"]["shape"])
    assert env.observation_space.contains(obs)
    assert env.action_space.shape == tuple(features["action"]["shape"])
    obs, *_ = env.step(env.action_space.sample())
    assert env.observation_space.contains(obs)
    frame = fetch_frame(obs, np.zeros(4, dtype=np.float32))
    for key, spec in features.items():
        assert frame[key].shape == tuple(spec["shape"]), key


def test_dyn_cam_moves_pixels_not_physics(env, dyn_env):
    fixed_obs, actions, _ = _rollout(env, seed=3, steps=20)
    dyn_obs, _, _ = _rollout(dyn_env, seed=3, actions=actions)
    for a, b in zip(fixed_obs, dyn_obs, strict=True):
        np.testing.assert_array_equal(a["agent_pos"], b["agent_pos"])
    # the camera moves within an episode ...
    first, last = dyn_obs[0]["pixels"].astype(int), dyn_obs[-1]["pixels"].astype(int)
    assert np.abs(first - last).mean() > 2.0
    # ... and starts elsewhere for another seed; the same seed gives the same view
    other, _ = dyn_env.reset(seed=4)
    assert np.abs(other["pixels"].astype(int) - first).mean() > 2.0
    again, _ = dyn_env.reset(seed=3)
    np.testing.assert_array_equal(again["pixels"], dyn_obs[0]["pixels"])


def test_render_is_the_current_state_frame(env, dyn_env):
    """render() (lerobot-eval's video) returns the observed frame without rendering again, and it is the frame a
    fresh render of the current state gives, after reset and after steps, with a fixed or moving camera."""
    for e in (env, dyn_env):
        obs, _ = e.reset(seed=5)
        for _ in range(3):
            frame = e.render()
            np.testing.assert_array_equal(frame, obs["pixels"])
            np.testing.assert_array_equal(frame, e._render_scene())
            frame[:] = 0  # a caller's edit does not reach the next call
            np.testing.assert_array_equal(e.render(), obs["pixels"])
            obs, *_ = e.step(e.action_space.sample())
        assert not np.array_equal(e.render(), frame)


def test_gym_and_recorder_registration(dyn_env):
    fetch.register_fetch_envs()
    fetch.register_fetch_envs()  # idempotent
    assert "lerobot_class/FetchPushImageDynCam-v0" in gym.registry
    made = gym.make("lerobot_class/FetchPushImageDynCam-v0")
    try:
        assert made.get_wrapper_attr("variant") == "dyn_cam"
        assert type(made.unwrapped) is type(dyn_env.unwrapped)  # the same gymnasium-robotics Fetch Push
        # The registered env is the Dyn-Cam env itself: same seed, same pixels and state, step after step.
        obs, _ = made.reset(seed=0)
        ref, _ = dyn_env.reset(seed=0)
        for t in range(3):
            np.testing.assert_array_equal(obs["pixels"], ref["pixels"])
            np.testing.assert_array_equal(obs["agent_pos"], ref["agent_pos"])
            action = np.array([0.5, -0.5, 0.2, 1.0], dtype=np.float32) * (-1) ** t
            obs, *_ = made.step(action)
            ref, *_ = dyn_env.step(action)
    finally:
        made.close()
    from lerobot_class.demos.record import get_task

    spec = get_task("fetch_push", "dyn_cam")
    assert spec.max_steps == fetch.MAX_STEPS
    assert spec.features == FEATURES
