"""Scripted Aloha transfer-cube expert and the camera-subset Aloha env.

Success checks replay in the render-free env: its physics is bit-identical to the stock env (checked
below), and replaying 300 steps with a camera takes ~30 s on software rendering. One slow test replays
in the default top-only env.
"""

from __future__ import annotations

import os

os.environ.setdefault("MUJOCO_GL", "egl")

import gym_aloha  # noqa: E402,F401  (registers gym_aloha/*)
import gymnasium  # noqa: E402
import numpy as np  # noqa: E402
import pytest  # noqa: E402
from gym_aloha.utils import sample_box_pose  # noqa: E402

from lerobot_class.demos.aloha_expert import (  # noqa: E402
    AlohaPlan,
    box_pose_override,
    plan_transfer_cube,
    plan_transfer_cube_for_pose,
    replay_transfer_cube,
)
from lerobot_class.envs.aloha_fast import FAST_ENV_IDS, make_aloha_env, register_fast_aloha_envs  # noqa: E402


@pytest.fixture(scope="module")
def state_env():
    env = make_aloha_env(obs_type="agent_pos", max_episode_steps=400)
    yield env
    env.close()


def _box_qpos(env: gymnasium.Env) -> np.ndarray:
    physics = env.unwrapped._env.physics
    return physics.named.data.qpos["red_box_joint"].copy()


def test_plan_is_deterministic_and_well_formed():
    a, b = plan_transfer_cube(3), plan_transfer_cube(3)
    assert isinstance(a, AlohaPlan)
    assert a.joint_actions.shape == (400, 14) and a.joint_actions.dtype == np.float32
    np.testing.assert_array_equal(a.joint_actions, b.joint_actions)
    # The plan's cube is exactly where the joint env's reset(seed) puts it.
    np.testing.assert_array_equal(a.box_pose, sample_box_pose(3))
    assert a.planned_success
    # Gripper channels are normalized commands; arm joints stay within the actuators' ranges.
    assert np.all((a.joint_actions[:, [6, 13]] >= 0) & (a.joint_actions[:, [6, 13]] <= 1))
    assert np.all(np.abs(a.joint_actions) < np.pi)
    assert not np.array_equal(a.joint_actions, plan_transfer_cube(4).joint_actions)


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_expert_succeeds_and_keeps_the_cube(seed, state_env):
    plan = plan_transfer_cube(seed)
    success, steps = replay_transfer_cube(plan, env=state_env, seed=seed)
    assert success and steps < len(plan)
    # Run to the end: the left gripper still holds the cube in the air.
    assert replay_transfer_cube(plan, env=state_env, stop_on_success=False) == (True, len(plan))
    assert state_env.unwrapped._env.task.get_reward(state_env.unwrapped._env.physics) == 4


def test_expert_handles_workspace_corner(state_env):
    pose = np.array([0.2, 0.6, 0.05, 1.0, 0.0, 0.0, 0.0])  # farthest corner of sample_box_pose's range
    success, _ = replay_transfer_cube(plan_transfer_cube_for_pose(pose), env=state_env)
    assert success


def test_box_pose_override_and_seeded_reset(state_env):
    pose = np.array([0.05, 0.45, 0.05, 1.0, 0.0, 0.0, 0.0])
    with box_pose_override(pose):
        state_env.reset(seed=11)
    np.testing.assert_array_equal(_box_qpos(state_env), pose)
    state_env.reset(seed=11)  # override gone: back to gym_aloha's seeded sampling
    np.testing.assert_array_equal(_box_qpos(state_env), sample_box_pose(11))


@pytest.mark.slow
def test_expert_succeeds_in_default_top_only_env():
    plan = plan_transfer_cube(5)
    success, steps = replay_transfer_cube(plan)
    assert success and steps < len(plan)


def _rollout(env: gymnasium.Env, actions: np.ndarray, seed: int) -> list:
    obs, info = env.reset(seed=seed)
    out = [(obs, None, None, None, info)]
    for action in actions:
        out.append(env.step(action))
    return out


def test_fast_env_matches_stock_env():
    seed, n_steps = 2, 3
    actions = plan_transfer_cube(seed).joint_actions[:n_steps]
    stock = gymnasium.make("gym_aloha/AlohaTransferCube-v0", obs_type="pixels_agent_pos")
    fast = make_aloha_env(cameras=("top",))
    state = make_aloha_env(obs_type="agent_pos")
    assert fast.observation_space == stock.observation_space
    assert fast.action_space == stock.action_space
    assert fast.spec.max_episode_steps == stock.spec.max_episode_steps
    stock_out, fast_out, state_out = (_rollout(e, actions, seed) for e in (stock, fast, state))
    for (s_obs, *s_rest), (f_obs, *f_rest), (n_obs, *n_rest) in zip(
        stock_out, fast_out, state_out, strict=True
    ):
        assert s_obs.keys() == f_obs.keys() and s_obs["pixels"].keys() == f_obs["pixels"].keys()
        assert f_obs["pixels"]["top"].dtype == np.uint8 and f_obs["pixels"]["top"].shape == (480, 640, 3)
        np.testing.assert_array_equal(s_obs["pixels"]["top"], f_obs["pixels"]["top"])
        assert s_obs["agent_pos"].dtype == f_obs["agent_pos"].dtype
        np.testing.assert_array_equal(s_obs["agent_pos"], f_obs["agent_pos"])
        np.testing.assert_array_equal(s_obs["agent_pos"], n_obs["agent_pos"])
        assert s_rest == f_rest == n_rest  # reward, terminated, truncated, info
    for env in (stock, fast, state):
        env.close()


def test_fast_env_extra_cameras_and_insertion():
    env = make_aloha_env(cameras=("top", "angle"), obs_type="pixels")
    obs, _ = env.reset(seed=0)
    assert set(obs) == {"top", "angle"} and env.observation_space.contains(obs)
    env.close()
    stock = gymnasium.make("gym_aloha/AlohaInsertion-v0", obs_type="pixels")
    fast = make_aloha_env("AlohaInsertion-v0", obs_type="pixels")
    np.testing.assert_array_equal(stock.reset(seed=1)[0]["top"], fast.reset(seed=1)[0]["top"])
    for e in (stock, fast):
        e.close()
    with pytest.raises(ValueError):
        make_aloha_env(cameras=("nope",))
    with pytest.raises(ValueError):
        make_aloha_env(cameras=())


def test_registration_is_idempotent():
    register_fast_aloha_envs()
    register_fast_aloha_envs()
    for fast_id in FAST_ENV_IDS.values():
        assert fast_id in gymnasium.registry
    env = gymnasium.make("lerobot_class/AlohaTransferCubeFast-v0", obs_type="pixels_agent_pos",
                         max_episode_steps=400)  # fmt: skip
    assert env.spec.max_episode_steps == 400
    assert env.unwrapped.cameras == ("top",)
    env.close()
