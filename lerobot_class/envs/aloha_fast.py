"""gym_aloha envs that render only the cameras a policy actually consumes.

Stock gym_aloha tasks render three 480x640 cameras (``top``, ``angle``, ``front_close``) on every
step, but the gymnasium env only returns ``top``. With software rendering that is ~0.1 s per
camera, so two thirds of each step is wasted. The classes here reuse gym_aloha's env and tasks
unchanged except for ``get_observation``, which renders only the requested cameras, so physics,
rewards, ``agent_pos`` and the pixels of the rendered cameras stay identical to the stock env.

They also render directly at ``observation_height x observation_width`` (LeRobot's convention; stock
gym_aloha always renders 480x640). Rendering is render-only state: the physics of a reduced-size env is
bit-identical to the stock env. With software rendering most of a frame's cost is the 4096x4096 shadow
map, not the pixels, so by default the shadow map shrinks with the image (same shadow texels per pixel,
``scaled_shadow_size``): at 480x640 it stays 4096 and the pixels equal the stock env's. For CPU
experiments ``shadow_size=0`` and ``multisamples=0`` (no shadows, no anti-aliasing) render ~4x faster
again, a flatter image with hard edges; recorder and eval env must then use the same settings.
"""

from __future__ import annotations

import collections
import logging
import math
import numbers
from typing import Any

import gymnasium
import numpy as np
from dm_control import mujoco
from dm_control.rl import control
from gym_aloha.constants import ASSETS_DIR, DT, JOINTS
from gym_aloha.env import AlohaEnv
from gym_aloha.tasks.sim import InsertionTask, TransferCubeTask
from gymnasium import spaces

from . import check_render_setting, descriptions

logger = logging.getLogger(__name__)

#: Cameras defined in gym_aloha's scene and arm XMLs.
KNOWN_CAMERAS: tuple[str, ...] = (
    "top",
    "angle",
    "front_close",
    "left_pillar",
    "right_pillar",
    "left_wrist",
    "right_wrist",
)

#: gymnasium task name -> (gym_aloha internal task name, joint-space XML file, task class).
_TASKS: dict[str, tuple[str, str, type]] = {
    "AlohaTransferCube-v0": ("transfer_cube", "bimanual_viperx_transfer_cube.xml", TransferCubeTask),
    "AlohaInsertion-v0": ("insertion", "bimanual_viperx_insertion.xml", InsertionTask),
}

#: Registered fast ids, keyed by the stock task name.
FAST_ENV_IDS: dict[str, str] = {
    "AlohaTransferCube-v0": "lerobot_class/AlohaTransferCubeFast-v0",
    "AlohaInsertion-v0": "lerobot_class/AlohaInsertionFast-v0",
}

# Same episode limit as gym_aloha's own registration, so `gymnasium.make` defaults match.
_STOCK_MAX_EPISODE_STEPS = 300

#: gym_aloha's image size (height, width) and the shadow map size of its scene XML.
STOCK_IMAGE_SIZE: tuple[int, int] = (480, 640)
STOCK_SHADOW_SIZE = 4096
#: Multisample anti-aliasing samples of gym_aloha's offscreen buffer (MuJoCo's default ``offsamples``).
STOCK_MULTISAMPLES = 4
_MIN_SHADOW_SIZE = 256


def scaled_shadow_size(height: int, width: int) -> int:
    """Shadow map size giving a ``height x width`` image the stock 480x640 image's shadow texels per pixel.

    Never above the stock size (a larger image keeps the stock map) nor below 256 (blocky shadows).
    """
    scale = max(height / STOCK_IMAGE_SIZE[0], width / STOCK_IMAGE_SIZE[1])
    return max(_MIN_SHADOW_SIZE, min(STOCK_SHADOW_SIZE, math.ceil(STOCK_SHADOW_SIZE * scale)))


class _CameraSubsetMixin:
    """Overrides a gym_aloha task's ``get_observation`` to render a chosen subset of cameras.

    Everything except the image dict comes from the task's own static getters, so the state part of
    the observation cannot drift from the stock task.
    """

    cameras: tuple[str, ...]
    image_height: int
    image_width: int

    def get_observation(self, physics: mujoco.Physics) -> collections.OrderedDict:
        obs = collections.OrderedDict()
        obs["qpos"] = self.get_qpos(physics)  # type: ignore[attr-defined]
        obs["qvel"] = self.get_qvel(physics)  # type: ignore[attr-defined]
        obs["env_state"] = self.get_env_state(physics)  # type: ignore[attr-defined]
        obs["images"] = {
            cam: physics.render(height=self.image_height, width=self.image_width, camera_id=cam)
            for cam in self.cameras
        }
        return obs


def _make_task(task_cls: type, cameras: tuple[str, ...], height: int, width: int) -> Any:
    """Instantiates a camera-subset subclass of a gym_aloha joint-space task."""
    fast_cls = type(f"Fast{task_cls.__name__}", (_CameraSubsetMixin, task_cls), {})
    task = fast_cls()
    task.cameras = cameras
    task.image_height = height
    task.image_width = width
    return task


class FastAlohaEnv(AlohaEnv):
    """gym_aloha ``AlohaEnv`` whose task renders only ``cameras``.

    With ``cameras=("top",)`` (the default) observations, spaces, rewards and ``info`` match the stock
    env exactly. Extra cameras appear next to ``top`` (under ``pixels`` for ``pixels_agent_pos``).
    ``obs_type="agent_pos"`` (not in stock gym_aloha) renders nothing and returns ``{"agent_pos": ...}``:
    the fastest way to check whether a joint trajectory succeeds.
    Images are rendered directly at ``observation_height x observation_width`` (the offscreen framebuffer
    grows if that exceeds the XML's 640x480); stock gym_aloha always renders 480x640 whatever those are
    set to, so the two agree only at the default size. ``shadow_size`` (None: ``scaled_shadow_size``)
    sets the scene's shadow map, a render-only setting; pass 4096 for the stock map at any size, or 0 for
    no shadows (~2x faster again on software rendering, but a visibly different, flatter image).
    ``multisamples`` (None: the stock 4) sets the offscreen buffer's anti-aliasing samples; 0 renders
    hard edges, ~1.6x faster on software rendering (with ``shadow_size=0``: ~4x at 120x160).
    ``render()`` (LeRobot's eval videos) defaults to the observation size, not gym_aloha's 480x640, and then
    returns the ``top`` frame the last step already rendered instead of rendering again (a second 480x640
    render per step made lerobot-eval ~3x slower on software rendering); pass ``visualization_height`` /
    ``visualization_width`` for larger videos.
    """

    def __init__(
        self,
        task: str,
        cameras: tuple[str, ...] | list[str] = ("top",),
        shadow_size: int | None = None,
        multisamples: int | None = None,
        **kwargs: Any,
    ) -> None:
        cameras = tuple(cameras)
        obs_type = kwargs.get("obs_type", "pixels")
        if obs_type == "agent_pos":
            cameras = ()
        elif not cameras:
            raise ValueError(f"obs_type={obs_type!r} needs at least one camera; use obs_type='agent_pos'")
        unknown = [c for c in cameras if c not in KNOWN_CAMERAS]
        if unknown:
            raise ValueError(f"Unknown camera(s) {unknown}; known: {KNOWN_CAMERAS}")
        if len(set(cameras)) != len(cameras):
            raise ValueError(f"Duplicate cameras in {cameras}")
        height = kwargs.get("observation_height", STOCK_IMAGE_SIZE[0])
        width = kwargs.get("observation_width", STOCK_IMAGE_SIZE[1])
        for name, value in (("observation_height", height), ("observation_width", width)):
            if isinstance(value, bool) or not isinstance(value, numbers.Integral) or value <= 0:
                raise ValueError(f"{name} must be a positive int (pixels), got {value!r}")
        check_render_setting("shadow_size", shadow_size, "0: no shadows; None: scaled with the image")
        check_render_setting("multisamples", multisamples, "0: no anti-aliasing; None: the stock 4")
        # AlohaEnv.__init__ builds the task via _make_env_task, which needs these attributes.
        self.cameras = cameras
        self._image_size = (int(height), int(width))
        self.shadow_size = scaled_shadow_size(*self._image_size) if shadow_size is None else int(shadow_size)
        self.multisamples = STOCK_MULTISAMPLES if multisamples is None else int(multisamples)
        kwargs.setdefault("visualization_height", int(height))
        kwargs.setdefault("visualization_width", int(width))
        self._last_top: np.ndarray | None = None
        super().__init__(task, **kwargs)
        self.observation_space = self._build_observation_space()

    def _build_observation_space(self) -> spaces.Dict:
        # Same bounds and dtype as gym_aloha's pixels_agent_pos definition.
        agent_pos = spaces.Box(low=-1000.0, high=1000.0, shape=(len(JOINTS),), dtype=np.float64)
        if self.obs_type == "agent_pos":
            return spaces.Dict({"agent_pos": agent_pos})
        if self.obs_type not in ("pixels", "pixels_agent_pos"):
            raise NotImplementedError(self.obs_type)
        height, width = self._image_size
        images = spaces.Dict(
            {
                cam: spaces.Box(low=0, high=255, shape=(height, width, 3), dtype=np.uint8)
                for cam in self.cameras
            }
        )
        if self.obs_type == "pixels":
            return images
        return spaces.Dict(
            {
                "pixels": images,
                "agent_pos": agent_pos,
            }
        )

    def _make_env_task(self, task_name: str) -> control.Environment:
        by_internal = {internal: (xml, cls) for internal, xml, cls in _TASKS.values()}
        if task_name not in by_internal:
            raise NotImplementedError(f"FastAlohaEnv supports {sorted(by_internal)}, got {task_name!r}")
        xml, task_cls = by_internal[task_name]
        physics = mujoco.Physics.from_xml_path(str(ASSETS_DIR / xml))
        self._configure_rendering(physics)
        task = _make_task(task_cls, self.cameras, *self._image_size)
        # Same construction as gym_aloha: the time limit is left to gymnasium's TimeLimit wrapper.
        return control.Environment(
            physics, task, float("inf"), control_timestep=DT, n_sub_steps=None, flat_observation=False
        )

    def _configure_rendering(self, physics: mujoco.Physics) -> None:
        """Render-only model fields, read when the GL context is made (at the first render, not yet)."""
        visual = physics.model.vis
        height, width = self._image_size
        # The framebuffer caps every render of this physics, env.render()'s visualization size included.
        need_h = max(height, self.visualization_height)
        need_w = max(width, self.visualization_width)
        if need_h > visual.global_.offheight or need_w > visual.global_.offwidth:
            logger.debug("Offscreen framebuffer grown to %dx%d", need_h, need_w)
            visual.global_.offheight = max(visual.global_.offheight, need_h)
            visual.global_.offwidth = max(visual.global_.offwidth, need_w)
        visual.quality.shadowsize = self.shadow_size
        visual.quality.offsamples = self.multisamples

    @property
    def task_description(self) -> str:
        """lerobot-eval's ``observation["task"]`` (see ``descriptions``: async eval workers need it)."""
        return descriptions.ALOHA[self.task]

    def render(self) -> np.ndarray:
        """The ``top`` camera at the visualization size: the last observation's frame when it is that size."""
        same_size = (self.visualization_height, self.visualization_width) == self._image_size
        if same_size and self._last_top is not None:
            return self._last_top.copy()
        return super().render()

    def close(self) -> None:
        """Free the physics and its GL context now, on the thread that rendered with it. gym_aloha's close
        leaves them to garbage collection, on whatever thread that runs, where an EGL context still current
        on the rendering thread cannot be freed (`record` renders on a thread of its own)."""
        self._env.physics.free()
        super().close()

    def _format_raw_obs(self, raw_obs: dict) -> dict:
        self._last_top = raw_obs.get("images", {}).get("top")
        if self.obs_type == "agent_pos":
            return {"agent_pos": raw_obs["qpos"]}
        images = {cam: raw_obs["images"][cam].copy() for cam in self.cameras}
        if self.obs_type == "pixels":
            return images
        if self.obs_type == "pixels_agent_pos":
            return {"pixels": images, "agent_pos": raw_obs["qpos"]}
        raise NotImplementedError(self.obs_type)


def register_fast_aloha_envs() -> None:
    """Registers the fast envs as gymnasium ids (idempotent): ``lerobot_class/Aloha*Fast-v0``."""
    for stock_name, fast_id in FAST_ENV_IDS.items():
        if fast_id in gymnasium.registry:
            continue
        gymnasium.register(
            id=fast_id,
            entry_point=f"{__name__}:FastAlohaEnv",
            max_episode_steps=_STOCK_MAX_EPISODE_STEPS,
            nondeterministic=True,  # mirrors gym_aloha's registration
            kwargs={"obs_type": "pixels", "task": _TASKS[stock_name][0], "cameras": ("top",)},
        )
        logger.debug("Registered %s", fast_id)


def make_aloha_env(
    task: str = "AlohaTransferCube-v0",
    cameras: tuple[str, ...] = ("top",),
    obs_type: str = "pixels_agent_pos",
    **kwargs: Any,
) -> gymnasium.Env:
    """Like ``gymnasium.make("gym_aloha/" + task, obs_type=obs_type, **kwargs)`` but renders only ``cameras``.

    ``kwargs`` go to ``gymnasium.make`` (e.g. ``max_episode_steps=400`` as LeRobot uses, ``render_mode``,
    ``observation_height=120, observation_width=160`` for a reduced-size image, ``shadow_size``,
    ``multisamples``).
    """
    task = task.removeprefix("gym_aloha/")
    if task not in FAST_ENV_IDS:
        raise ValueError(f"Unsupported task {task!r}; supported: {sorted(FAST_ENV_IDS)}")
    register_fast_aloha_envs()
    return gymnasium.make(FAST_ENV_IDS[task], obs_type=obs_type, cameras=tuple(cameras), **kwargs)


# Importing the module is enough to make the ids available (LeRobot imports an env's package by name).
register_fast_aloha_envs()
