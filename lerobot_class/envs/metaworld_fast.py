"""LeRobot's MetaWorld env rendered directly at a reduced size, and a Dyn-Cam variant of its camera.

Why: LeRobot's `MetaworldEnv` renders `corner2` at 480x480 with MetaWorld's 4096-texel shadow map; on a
2-core CPU that is ~8 steps/s, so recording and evaluating at the size a CPU encoder consumes (64-128 px)
spends most of its time on pixels nobody looks at. `FastMetaworldEnv` *is* LeRobot's env (a subclass: the
same MT1 task, seeding, corner2 placement, image flip, `agent_pos`, success signal and termination), with the
renderer's output size set before its first frame. `shadow_size` / `multisamples` optionally drop shadows
and anti-aliasing (render-only; evaluate with what the data was recorded with).

`camera="dyn_cam"`: the paper's moving camera (Appendix E, "Simulation Camera Placement"): corner2 moved on
a sphere around a look-at target over the table, a random start and tangent direction per episode (seeded by
the reset seed), a fixed arc step per env step. The sphere maths is FetchPush's `DynamicCamera`.

Task names are LeRobot's (`push-v3`, optionally `metaworld-push-v3`); a task list is comma separated and may
name LeRobot's difficulty groups (`easy`, `medium`, `hard`, `very_hard`) or `mt10` (MetaWorld's MT10).
"""

from __future__ import annotations

import logging
import warnings
from collections.abc import Callable, Sequence
from typing import Any

import numpy as np
from lerobot.envs.metaworld import DIFFICULTY_TO_TASKS, TASK_DESCRIPTIONS, MetaworldEnv

from . import check_render_setting
from .fetch import DynamicCamera

logger = logging.getLogger(__name__)

FPS = 80  # LeRobot's MetaworldEnv metadata / config
#: The horizon lerobot-eval runs: the env's `_max_episode_steps` (MT1's max_path_length). LeRobot's config
#: says `episode_length=400`, but its MetaWorld env never reads it.
MAX_STEPS = 500
STOCK_IMAGE_SIZE = (480, 480)
CAMERA = "corner2"
CAMERAS = (None, "dyn_cam")


def _mt10() -> list[str]:
    from metaworld.env_dict import MT10_V3

    return list(MT10_V3)


def task_groups() -> dict[str, list[str]]:
    """Group name -> tasks: LeRobot's difficulty groups plus MetaWorld's MT10."""
    return {**DIFFICULTY_TO_TASKS, "mt10": _mt10()}


def resolve_tasks(spec: str) -> list[str]:
    """`push-v3,reach-v3` / `mt10` / `easy` -> task names (deduplicated, in order); unknown names raise an
    error listing the valid tasks and groups."""
    groups = task_groups()
    tasks: list[str] = []
    for item in (s.strip().removeprefix("metaworld-") for s in spec.split(",")):
        if not item:
            continue
        names = groups.get(item, [item])
        unknown = [n for n in names if n not in TASK_DESCRIPTIONS]
        if unknown:
            raise ValueError(
                f"Unknown MetaWorld task {unknown[0]!r}; valid groups: {sorted(groups)}; "
                f"valid tasks: {sorted(TASK_DESCRIPTIONS)}."
            )
        tasks += [n for n in names if n not in tasks]
    if not tasks:
        raise ValueError(f"No MetaWorld task in {spec!r}; valid groups: {sorted(groups)}.")
    return tasks


# ---------------------------------------------------------------------------------------------- Dyn-Cam
# Look-at target over the middle of the table (objects and goals lie around y 0.4-0.9, z 0-0.3), radius 1.0 and
# polar angle in [pi/3, 2pi/3] from +z, as the paper. A path is kept only if at every step the camera stays
# above the table (z >= target z + 0.1) and not behind the robot's base plane (y >= 0, the base is at the
# origin facing +y): no view from under the table or through the arm's back.
DYN_CAM_TARGET = (0.0, 0.6, 0.1)
DYN_CAM_RADIUS = 1.0
DYN_CAM_MIN_ABOVE = 0.1
DYN_CAM_MIN_Y = 0.0
# The reference code's 0.0015 rad per step (the paper's text: 1.5e-4): ~0.75 rad over a 500-step episode.
DYN_CAM_ARC_STEP = 0.0015


class MetaworldDynamicCamera(DynamicCamera):
    """`DynamicCamera` with MetaWorld's allowed region: above the target and not behind the robot's base."""

    def __init__(self, min_y: float = DYN_CAM_MIN_Y, horizon: int = MAX_STEPS, **kwargs: Any):
        kwargs = {"target": DYN_CAM_TARGET, "radius": DYN_CAM_RADIUS, "arc_step": DYN_CAM_ARC_STEP, **kwargs}
        super().__init__(min_front=None, min_above=DYN_CAM_MIN_ABOVE, horizon=horizon, **kwargs)
        self.min_y = min_y

    def allowed(self, offsets: np.ndarray) -> bool:
        behind = bool((self.target[1] + offsets[:, 1] < self.min_y).any())
        return not behind and super().allowed(offsets)

    def pose(self) -> tuple[np.ndarray, np.ndarray]:
        """(position, quaternion wxyz) of a fixed MuJoCo camera at the current offset looking at the target.

        MuJoCo cameras look along their -z with +y up; the frame is rolled by 180 degrees because LeRobot
        flips every corner2 image (both axes), so the flipped image is upright with world +z up.
        """
        import mujoco

        back = self.offset / np.linalg.norm(self.offset)  # camera +z: from the target towards the camera
        right = np.cross([0.0, 0.0, 1.0], back)
        right /= np.linalg.norm(right)
        up = np.cross(back, right)
        rot = np.stack([-right, -up, back], axis=1)  # columns: camera x, y, z in world (rolled 180 deg)
        quat = np.zeros(4)
        mujoco.mju_mat2Quat(quat, rot.reshape(-1))
        return self.target + self.offset, quat


# ------------------------------------------------------------------------------------------------- env
class FastMetaworldEnv(MetaworldEnv):
    """LeRobot's MetaworldEnv rendering at `observation_height` x `observation_width` (same camera, same flip,
    same physics); keeps the raw 39-D MetaWorld observation (`last_raw_obs`) for the scripted experts."""

    def __init__(
        self,
        task: str,
        observation_height: int = STOCK_IMAGE_SIZE[0],
        observation_width: int = STOCK_IMAGE_SIZE[1],
        episode_length: int = MAX_STEPS,
        camera: str | None = None,
        shadow_size: int | None = None,
        multisamples: int | None = None,
        **kwargs: Any,
    ):
        if camera not in CAMERAS:
            raise ValueError(f"Unknown MetaWorld camera {camera!r}; valid: {list(CAMERAS)}.")
        check_render_setting("shadow_size", shadow_size, "0: no shadows; None: MetaWorld's 4096")
        check_render_setting("multisamples", multisamples, "0: no anti-aliasing; None: MuJoCo's 4")
        if task.removeprefix("metaworld-") not in TASK_DESCRIPTIONS:
            resolve_tasks(task)  # an unknown name fails here, listing the valid ones
            raise ValueError(
                f"One task per env, got the group {task!r} (create_fast_metaworld_envs takes groups)."
            )
        super().__init__(
            task,
            camera_name=CAMERA,
            observation_height=observation_height,
            observation_width=observation_width,
            **kwargs,
        )
        if not 0 < episode_length <= MAX_STEPS:
            raise ValueError(f"episode_length must be in [1, {MAX_STEPS}] (MetaWorld's own limit).")
        self._max_episode_steps = episode_length
        self.shadow_size, self.multisamples = shadow_size, multisamples
        self.dyn_cam = MetaworldDynamicCamera(horizon=episode_length) if camera == "dyn_cam" else None
        self.last_raw_obs: np.ndarray | None = None

    def _ensure_env(self) -> None:
        if self._env is not None:
            return
        super()._ensure_env()
        renderer = self._env.mujoco_renderer
        if renderer._viewers:  # LeRobot's setup rendered already: sizes and quality are fixed by then
            raise RuntimeError("MetaWorld's renderer started before its size could be set")
        renderer.width, renderer.height = self.observation_width, self.observation_height
        self._env.width, self._env.height = self.observation_width, self.observation_height
        quality = self._env.model.vis.quality
        if self.shadow_size is not None:
            quality.shadowsize = int(self.shadow_size)
        if self.multisamples is not None:
            quality.offsamples = int(self.multisamples)
        import mujoco

        self._camera_id = mujoco.mj_name2id(self._env.model, mujoco.mjtObj.mjOBJ_CAMERA, CAMERA)

    def _format_raw_obs(self, raw_obs: np.ndarray) -> dict[str, Any]:
        self.last_raw_obs = np.asarray(raw_obs, dtype=np.float64).copy()
        return super()._format_raw_obs(raw_obs)

    def _place_camera(self) -> None:
        pos, quat = self.dyn_cam.pose()
        self._env.model.cam_pos[self._camera_id] = pos
        self._env.model.cam_quat[self._camera_id] = quat

    def reset(self, seed: int | None = None, **kwargs: Any) -> tuple[dict, dict]:
        if self.dyn_cam is not None:
            self._ensure_env()
            # Own generator from the reset seed: MetaWorld's np_random (object placement) is never consumed.
            self.dyn_cam.reset(np.random.default_rng(None if seed is None else [seed, 0xCA]))
            self._place_camera()
        return super().reset(seed=seed, **kwargs)

    def step(self, action: np.ndarray) -> tuple[dict, float, bool, bool, dict]:
        if self.dyn_cam is not None:
            self._ensure_env()
            self.dyn_cam.step()  # the frame after this step is seen from the next point of the path
            self._place_camera()
        return super().step(action)

    def expert_action(self) -> np.ndarray:
        """MetaWorld's own scripted policy for this task (LeRobot's TASK_POLICY_MAPPING) at the last obs."""
        if self.last_raw_obs is None:
            raise RuntimeError("reset the env before asking its expert")
        # "Constant(s) may be too high": MetaWorld's policies warn on their gains, which are clipped by design.
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", UserWarning)
            return np.asarray(self.expert_policy.get_action(self.last_raw_obs), dtype=np.float32)


def make_metaworld_env(task: str = "push-v3", **kwargs: Any) -> FastMetaworldEnv:
    """gym entry point (`lerobot_class/MetaworldFast-v0`, `.../MetaworldDynCam-v0`): one task's env."""
    return FastMetaworldEnv(task, **kwargs)


def create_fast_metaworld_envs(
    task: str,
    n_envs: int,
    gym_kwargs: dict[str, Any] | None = None,
    env_cls: Callable[[Sequence[Callable[[], Any]]], Any] | None = None,
) -> dict[str, dict[int, Any]]:
    """{group: {task_id: vec env of n_envs}}, the shape LeRobot's `create_metaworld_envs` returns (so
    lerobot-eval reports each task), built from `FastMetaworldEnv`; groups may also be `mt10`."""
    if env_cls is None or n_envs <= 0:
        raise ValueError("env_cls must wrap a list of env factories and n_envs must be positive.")
    out: dict[str, dict[int, Any]] = {}
    for group in (g.strip().removeprefix("metaworld-") for g in task.split(",") if g.strip()):
        names = resolve_tasks(group)
        logger.info("MetaWorld group %s: %s", group, names)
        out[group] = {
            tid: env_cls([lambda tn=name: FastMetaworldEnv(tn, **(gym_kwargs or {})) for _ in range(n_envs)])
            for tid, name in enumerate(names)
        }
    return out
