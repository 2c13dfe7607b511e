"""Scripted expert for gym_aloha's ``AlohaTransferCube-v0``.

The expert plans in gym_aloha's end-effector (mocap) variant of the task, where each gripper is welded
to a mocap body that can be placed anywhere: a few Cartesian keyframes per arm are enough to pick the
cube with the right arm and hand it to the left arm. The joint positions visited along the way then form
a trajectory for the joint-space env (the one LeRobot evaluates), replayed with the same cube pose.

Two details matter under MuJoCo 3.x:

* the weld shipped in the XML is too soft to make the grippers follow the mocap bodies closely, so it is
  stiffened (``eq_solimp``) in the private planning physics; the weld's relative pose is kept;
* gym_aloha's end-effector task samples the cube unseeded, so planning uses its own task subclass fed with
  ``gym_aloha.utils.sample_box_pose(seed)``: exactly the pose ``AlohaEnv.reset(seed=seed)`` gives the
  joint env, so a plain ``env.reset(seed=seed)`` already places the cube where the plan expects it.
"""

from __future__ import annotations

import collections
import contextlib
import logging
from collections.abc import Iterator
from dataclasses import dataclass

import gymnasium
import mujoco as mj
import numpy as np
from dm_control import mujoco
from dm_control.rl import control
from gym_aloha import env as aloha_env_module
from gym_aloha.constants import ASSETS_DIR, DT
from gym_aloha.tasks.sim_end_effector import BimanualViperXEndEffectorTask, TransferCubeEndEffectorTask
from gym_aloha.utils import sample_box_pose

logger = logging.getLogger(__name__)

#: Stiffer weld than the XML's ``.25 .25 0.001``: with the XML's, the grippers lag the mocap bodies by
#: centimetres and only ~1 in 10 scripted episodes succeeds.
STIFF_WELD_SOLIMP = (0.9, 0.95, 0.001, 0.5, 2.0)

_MAX_REWARD = 4


@dataclass
class AlohaPlan:
    """A scripted episode: joint-space actions plus the cube pose they were planned for."""

    joint_actions: np.ndarray  # (T, 14) float32 actions for the joint-space env
    box_pose: np.ndarray  # (7,) cube pose used (xyz + quat wxyz)
    planned_success: bool = False  # whether the end-effector rollout itself reached reward 4

    def __len__(self) -> int:
        return len(self.joint_actions)


# ----------------------------------------------------------------------------- quaternions (w, x, y, z)


def _quat_axis_angle(axis: tuple[float, float, float], degrees: float) -> np.ndarray:
    axis_arr = np.asarray(axis, dtype=np.float64)
    half = np.deg2rad(degrees) / 2.0
    return np.concatenate([[np.cos(half)], np.sin(half) * axis_arr / np.linalg.norm(axis_arr)])


def _quat_rotate(q: np.ndarray, v: np.ndarray) -> np.ndarray:
    out = np.empty(3)
    mj.mju_rotVecQuat(out, np.asarray(v, dtype=np.float64), np.asarray(q, dtype=np.float64))
    return out


def _slerp(q0: np.ndarray, q1: np.ndarray, frac: float) -> np.ndarray:
    """Shortest-path spherical interpolation (orientations change smoothly between keyframes)."""
    dot = float(np.dot(q0, q1))
    if dot < 0.0:
        q1, dot = -q1, -dot
    if dot > 0.9995:
        q = q0 + frac * (q1 - q0)
        return q / np.linalg.norm(q)
    theta = np.arccos(dot)
    return (np.sin((1 - frac) * theta) * q0 + np.sin(frac * theta) * q1) / np.sin(theta)


# ----------------------------------------------------------------------------- keyframes


@dataclass(frozen=True)
class _Key:
    """Target for one arm at step ``t``: where its tool point (between the fingers) should be."""

    t: int
    center: np.ndarray  # world xyz of the tool point
    quat: np.ndarray  # mocap orientation
    gripper: float  # normalized opening, 0 closed .. 1 open


def _interpolate(keys: list[_Key], t: float) -> tuple[np.ndarray, np.ndarray, float]:
    """Piecewise-linear (slerp for orientation) interpolation between keyframes, clamped at the ends."""
    if t <= keys[0].t:
        return keys[0].center, keys[0].quat, keys[0].gripper
    for k0, k1 in zip(keys[:-1], keys[1:], strict=True):
        if t <= k1.t:
            frac = (t - k0.t) / max(k1.t - k0.t, 1)
            center = k0.center + frac * (k1.center - k0.center)
            return center, _slerp(k0.quat, k1.quat, frac), k0.gripper + frac * (k1.gripper - k0.gripper)
    return keys[-1].center, keys[-1].quat, keys[-1].gripper


# Orientations, relative to each mocap's reset orientation (identity).
# Right arm: fingers tilted 60 deg down towards the table (rotation about world y), closing along y.
_RIGHT_PICK_QUAT = _quat_axis_angle((0.0, 1.0, 0.0), -60.0)
# Left arm: fingers horizontal, pointing at the right arm, rolled 90 deg so they close along z and
# take the cube by its top and bottom faces, which the right fingers (on the +-y faces) leave free.
_LEFT_TAKE_QUAT = _quat_axis_angle((1.0, 0.0, 0.0), 90.0)
_IDENTITY_QUAT = np.array([1.0, 0.0, 0.0, 0.0])

# Where the right arm presents the cube (world frame, tool point), clear of the table and both bases.
_MEET_XYZ = np.array([0.0, 0.5, 0.24])
_X = np.array([1.0, 0.0, 0.0])
_Z = np.array([0.0, 0.0, 1.0])

# Step at which the right arm has presented the cube and the left arm's approach is re-aimed at the
# cube's measured position, and the step after which both arms just hold still.
T_PRESENT = 215
T_DONE = 345


def _right_keys(cube_xyz: np.ndarray, start: np.ndarray, tool_height: float) -> list[_Key]:
    """Pick the resting cube from above, bring it to the meet point, release it once the left holds it."""
    grasp = np.array([cube_xyz[0], cube_xyz[1], tool_height])
    return [
        _Key(0, start, _IDENTITY_QUAT, 0.0),
        _Key(80, grasp + 0.10 * _Z, _RIGHT_PICK_QUAT, 1.0),  # hover above the cube, open
        _Key(120, grasp, _RIGHT_PICK_QUAT, 1.0),  # descend around it
        _Key(140, grasp, _RIGHT_PICK_QUAT, 0.0),  # close
        _Key(155, grasp, _RIGHT_PICK_QUAT, 0.0),  # let the grip settle before lifting
        _Key(195, _MEET_XYZ + 0.05 * _X + 0.03 * _Z, _RIGHT_PICK_QUAT, 0.0),  # lift
        _Key(T_PRESENT, _MEET_XYZ, _RIGHT_PICK_QUAT, 0.0),  # present the cube
        _Key(285, _MEET_XYZ, _RIGHT_PICK_QUAT, 0.0),  # hold while the left arm grasps
        _Key(300, _MEET_XYZ, _RIGHT_PICK_QUAT, 1.0),  # release
        _Key(T_DONE, _MEET_XYZ + 0.10 * _X + 0.04 * _Z, _RIGHT_PICK_QUAT, 1.0),  # back off
    ]


_LEFT_WAIT_OFFSET = -0.11 * _X  # open left fingers wait this far from the cube, pointing at it
_LEFT_TAKE_OFFSET = -0.015 * _X  # and close this far from its centre (tips stay clear of the right hand)


def _left_keys(start: np.ndarray, cube_at_meet: np.ndarray | None) -> list[_Key]:
    """Wait beside the meet point, then (once the cube's position there is known) take it and carry it off.

    Before ``T_PRESENT`` the keys depend only on the nominal meet point; afterwards on ``cube_at_meet``.
    """
    wait = _MEET_XYZ + _LEFT_WAIT_OFFSET
    keys = [
        _Key(0, start, _IDENTITY_QUAT, 0.0),
        _Key(110, wait, _LEFT_TAKE_QUAT, 1.0),
        _Key(T_PRESENT, wait, _LEFT_TAKE_QUAT, 1.0),
    ]
    if cube_at_meet is None:
        return keys
    take = cube_at_meet + _LEFT_TAKE_OFFSET
    return keys + [
        _Key(T_PRESENT + 15, cube_at_meet + _LEFT_WAIT_OFFSET, _LEFT_TAKE_QUAT, 1.0),  # line up with it
        _Key(T_PRESENT + 45, take, _LEFT_TAKE_QUAT, 1.0),  # slide the open fingers over it
        _Key(T_PRESENT + 65, take, _LEFT_TAKE_QUAT, 0.0),  # close
        _Key(300, take, _LEFT_TAKE_QUAT, 0.0),  # hold while the right arm releases
        _Key(T_DONE, take - 0.10 * _X + 0.02 * _Z, _LEFT_TAKE_QUAT, 0.0),  # carry the cube away
    ]


# ----------------------------------------------------------------------------- planning physics


class _SeededTransferCubeEETask(TransferCubeEndEffectorTask):
    """End-effector task with a caller-chosen cube pose and no rendering (planning needs only state)."""

    def __init__(self, box_pose: np.ndarray) -> None:
        super().__init__(random=0)
        self._box_pose = np.asarray(box_pose, dtype=np.float64)

    def initialize_episode(self, physics: mujoco.Physics) -> None:
        self.initialize_robots(physics)
        joint_id = physics.model.name2id("red_box_joint", "joint")
        start = physics.model.jnt_qposadr[joint_id]
        physics.data.qpos[start : start + 7] = self._box_pose
        # Skip TransferCubeEndEffectorTask.initialize_episode, which would resample the cube unseeded.
        super(BimanualViperXEndEffectorTask, self).initialize_episode(physics)

    def get_observation(self, physics: mujoco.Physics) -> collections.OrderedDict:
        obs = collections.OrderedDict()
        obs["qpos"] = self.get_qpos(physics)
        return obs


def _make_planning_env(box_pose: np.ndarray) -> control.Environment:
    physics = mujoco.Physics.from_xml_path(str(ASSETS_DIR / "bimanual_viperx_end_effector_transfer_cube.xml"))
    physics.model.eq_solimp[:] = STIFF_WELD_SOLIMP
    task = _SeededTransferCubeEETask(box_pose)
    return control.Environment(
        physics, task, float("inf"), control_timestep=DT, n_sub_steps=None, flat_observation=False
    )


# The finger meshes end 0.154 m along the gripper link's x axis. The point the planner steers sits between
# the fingers, 2.4 cm in from their tips: deep enough for a firm grip, shallow enough to stay off the table.
_TOOL_IN_LINK = np.array([0.13, 0.0, 0.002])
# Height of that point when grasping the resting cube (its centre rests at its half-size, 0.02 m).
_RIGHT_TOOL_HEIGHT = 0.028


def _tool_offset_in_mocap_frame(physics: mujoco.Physics, weld_id: int) -> np.ndarray:
    """Offset from a mocap body to its gripper's tool point, in the mocap frame.

    The weld holds the gripper link at the model-defined relative pose stored in ``eq_data`` (MuJoCo
    computes it from the reference configuration), so the offset is that pose applied to the tool point.
    """
    rel_pos = physics.model.eq_data[weld_id, 3:6]
    rel_quat = physics.model.eq_data[weld_id, 6:10]
    return rel_pos + _quat_rotate(rel_quat, _TOOL_IN_LINK)


def _weld_ids(physics: mujoco.Physics) -> dict[str, int]:
    """Which equality constraint welds which mocap body (do not rely on XML order)."""
    model = physics.model
    ids = {}
    for eq in range(model.neq):
        names = {model.id2name(model.eq_obj1id[eq], "body"), model.id2name(model.eq_obj2id[eq], "body")}
        for side in ("left", "right"):
            if f"mocap_{side}" in names:
                ids[side] = eq
    return ids


def plan_transfer_cube(seed: int, episode_length: int = 400) -> AlohaPlan:
    """Plans one transfer-cube episode for the cube pose ``AlohaEnv.reset(seed=seed)`` produces.

    Runs the end-effector task privately (no rendering, well under a second) and returns the joint
    trajectory it produced, with the gripper channels set to the commanded (not measured) openings so
    that the joint-space env squeezes the cube as hard as the planner did.
    """
    return plan_transfer_cube_for_pose(sample_box_pose(seed), episode_length)


def plan_transfer_cube_for_pose(box_pose: np.ndarray, episode_length: int = 400) -> AlohaPlan:
    """Like :func:`plan_transfer_cube` for an explicit cube pose; replay it under ``box_pose_override``."""
    box_pose = np.asarray(box_pose, dtype=np.float64).copy()
    env = _make_planning_env(box_pose)
    env.reset()
    physics = env.physics
    welds = _weld_ids(physics)
    offsets = {side: _tool_offset_in_mocap_frame(physics, welds[side]) for side in ("left", "right")}
    mocap_index = {
        side: physics.model.body_mocapid[physics.model.name2id(f"mocap_{side}", "body")]
        for side in ("left", "right")
    }

    def tool_point(side: str) -> np.ndarray:
        m = mocap_index[side]
        return physics.data.mocap_pos[m] + _quat_rotate(physics.data.mocap_quat[m], offsets[side])

    keys = {
        "left": _left_keys(tool_point("left"), cube_at_meet=None),
        "right": _right_keys(box_pose[:3], tool_point("right"), _RIGHT_TOOL_HEIGHT),
    }
    if episode_length < T_DONE:
        logger.warning("episode_length=%d cuts the %d-step script short", episode_length, T_DONE)

    actions = np.empty((episode_length, 14), dtype=np.float32)
    max_reward = 0
    for t in range(episode_length):
        if t == T_PRESENT:
            # Where the cube ended up in the right hand varies a little; aim the left hand at it.
            keys["left"] = _left_keys(keys["left"][0].center, physics.named.data.xpos["box"].copy())
        ee_action = []
        grippers = []
        for side in ("left", "right"):
            center, quat, gripper = _interpolate(keys[side], t + 1)
            ee_action.append(np.concatenate([center - _quat_rotate(quat, offsets[side]), quat, [gripper]]))
            grippers.append(gripper)
        timestep = env.step(np.concatenate(ee_action))
        max_reward = max(max_reward, timestep.reward)
        qpos = timestep.observation["qpos"].copy()
        # Measured finger openings lag and saturate on the cube; the replay needs the commands. The
        # end-effector task's gripper command and the joint env's gripper action share one normalization
        # (both go through unnormalize_puppet_gripper_position), so the command is copied as is.
        qpos[6], qpos[13] = grippers
        actions[t] = qpos
    planned_success = max_reward >= _MAX_REWARD
    if not planned_success:
        logger.warning("Cube at %s: end-effector rollout reached reward %d only", box_pose[:3], max_reward)
    return AlohaPlan(joint_actions=actions, box_pose=box_pose, planned_success=planned_success)


# ----------------------------------------------------------------------------- replay in the joint env


@contextlib.contextmanager
def box_pose_override(pose: np.ndarray) -> Iterator[None]:
    """Makes gym_aloha's ``AlohaEnv.reset`` place the cube at ``pose`` whatever seed it is given.

    ``AlohaEnv.reset`` overwrites ``gym_aloha.tasks.sim.BOX_POSE`` with ``sample_box_pose(seed)``, so
    setting ``BOX_POSE`` beforehand has no effect; this swaps the sampler it calls instead. Not needed for
    plans from :func:`plan_transfer_cube` when the env is reset with the same seed.
    """
    pose = np.asarray(pose, dtype=np.float64).copy()
    original = aloha_env_module.sample_box_pose
    aloha_env_module.sample_box_pose = lambda seed=None: pose.copy()
    try:
        yield
    finally:
        aloha_env_module.sample_box_pose = original


def replay_transfer_cube(
    plan: AlohaPlan,
    env: gymnasium.Env | None = None,
    seed: int | None = None,
    stop_on_success: bool = True,
) -> tuple[bool, int]:
    """Steps a joint-space env through ``plan``; returns (success, steps taken).

    ``env`` defaults to a fast env rendering only ``top``. The cube is placed at ``plan.box_pose``
    regardless of ``seed`` (which only seeds the env's RNG). Stops at the first success (LeRobot's
    env terminates there too) unless ``stop_on_success`` is False, and on truncation.
    """
    own_env = env is None
    if env is None:
        from lerobot_class.envs.aloha_fast import make_aloha_env

        env = make_aloha_env(cameras=("top",), max_episode_steps=len(plan))
    try:
        with box_pose_override(plan.box_pose):
            env.reset(seed=seed)
        success = False
        steps = 0
        for action in plan.joint_actions:
            _, _, terminated, truncated, info = env.step(action)
            steps += 1
            success = success or bool(info.get("is_success", False))
            if (success and stop_on_success) or truncated or (terminated and not success):
                break
        return success, steps
    finally:
        if own_env:
            env.close()
