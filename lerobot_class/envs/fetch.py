"""gymnasium-robotics Fetch Push with LeRobot-style image observations, a scripted expert and Dyn-Cam.

Why this exists: CLASS needs an end-effector arm task recorded as a LeRobotDataset (`pixels` +
`agent_pos`, like `lerobot/pusht`) and a visually shifted twin of it whose only difference is the
camera. Frames come from our own `mujoco.Renderer` with a free `MjvCamera`, so the fixed and the
moving ("dyn_cam", paper Appendix E.1) cameras share one code path and rendering never touches
physics: the same seed and actions give the same states with either camera.

Task: `FetchPush-v4` (block gripper, 4-D action = end-effector delta xyz + gripper in [-1, 1]),
50 steps per episode (the env's own time limit), 25 Hz (`n_substeps=20` x 2 ms). The red goal site
(`target0`) is drawn in every frame (the env's `_render_callback` moves it onto the goal).
"""

from __future__ import annotations

import logging
from typing import Any

import gymnasium as gym
import numpy as np
from gymnasium import spaces

logger = logging.getLogger(__name__)

TASK_ID = "FetchPush-v4"
MAX_STEPS = 50
FPS = 25  # n_substeps (20) x timestep (0.002 s) = 0.04 s per env step
IMAGE_SIZE = 96
STATE_NAMES = ["grip_x", "grip_y", "grip_z", "finger_right", "finger_left"]
ACTION_NAMES = ["dx", "dy", "dz", "gripper"]

# Fixed camera: a free camera over the table, in front of the robot, that keeps the whole object/goal
# range (initial gripper xy +- 0.15 m) in the 96 x 96 frame.
FIXED_CAMERA = {"lookat": (1.32, 0.75, 0.42), "distance": 1.0, "azimuth": 180.0, "elevation": -70.0}
# Dyn-Cam: sphere around the table centre (paper Appendix E.1), radius tuned so the workspace stays in view.
DYN_CAM_TARGET = (1.32, 0.75, 0.42)
DYN_CAM_RADIUS = 1.0
DYN_CAM_POLAR = (np.pi / 3, 2 * np.pi / 3)  # angle from the world up axis: fairly horizontal views
# The paper moves 1.5e-4 rad per step over long episodes; 50-step episodes need a larger step to move the
# view visibly: 0.01 rad per step sweeps ~0.5 rad (~29 degrees) of arc per episode.
DYN_CAM_ARC_STEP = 0.01

_GYM_IDS = {
    "lerobot_class/FetchPushImage-v0": None,
    "lerobot_class/FetchPushImageDynCam-v0": "dyn_cam",
}


def _import_robotics() -> None:
    import gymnasium_robotics

    gym.register_envs(gymnasium_robotics)


def _look_at_params(offset: np.ndarray) -> tuple[float, float, float]:
    """(distance, azimuth deg, elevation deg) of an MjvCamera at `target + offset` looking at target.

    A free MjvCamera is a look-at camera with world up +z: it sits at lookat - distance * forward, with
    forward = (cos el cos az, cos el sin az, sin el).
    """
    dist = float(np.linalg.norm(offset))
    forward = -offset / dist
    elevation = float(np.degrees(np.arcsin(np.clip(forward[2], -1.0, 1.0))))
    azimuth = float(np.degrees(np.arctan2(forward[1], forward[0])))
    return dist, azimuth, elevation


class DynamicCamera:
    """A camera on a sphere around a target that drifts along a great circle, one arc step per env step.

    Per episode (from the reset seed): azimuth ~ U[0, 2pi), polar angle ~ U[polar range] from +z; a
    direction (x ~ U[-1, 1], y ~ U[-0.01, 0.3], z = 0) projected onto the sphere's tangent plane at the
    start; each step the position vector rotates about the axis perpendicular to it and that direction.
    """

    def __init__(
        self,
        target: tuple[float, float, float] = DYN_CAM_TARGET,
        radius: float = DYN_CAM_RADIUS,
        polar_range: tuple[float, float] = DYN_CAM_POLAR,
        arc_step: float = DYN_CAM_ARC_STEP,
    ):
        self.target = np.asarray(target, dtype=np.float64)
        self.radius = radius
        self.polar_range = polar_range
        self.arc_step = arc_step
        self.offset = np.array([0.0, 0.0, radius])
        self.axis = np.array([1.0, 0.0, 0.0])

    def reset(self, rng: np.random.Generator) -> None:
        azimuth = rng.uniform(0.0, 2 * np.pi)
        polar = rng.uniform(*self.polar_range)
        unit = np.array([np.sin(polar) * np.cos(azimuth), np.sin(polar) * np.sin(azimuth), np.cos(polar)])
        self.offset = self.radius * unit
        while True:
            direction = np.array([rng.uniform(-1.0, 1.0), rng.uniform(-0.01, 0.3), 0.0])
            tangent = direction - direction.dot(unit) * unit
            if np.linalg.norm(tangent) > 1e-3:
                break
        axis = np.cross(unit, tangent)
        self.axis = axis / np.linalg.norm(axis)

    def step(self) -> None:
        """Rotate the position vector by `arc_step` radians about the fixed axis (Rodrigues)."""
        k, v, a = self.axis, self.offset, self.arc_step
        self.offset = v * np.cos(a) + np.cross(k, v) * np.sin(a) + k * k.dot(v) * (1 - np.cos(a))

    def params(self) -> dict[str, Any]:
        dist, azimuth, elevation = _look_at_params(self.offset)
        return {"lookat": tuple(self.target), "distance": dist, "azimuth": azimuth, "elevation": elevation}

    @property
    def position(self) -> np.ndarray:
        return self.target + self.offset


class FetchImageEnv(gym.Wrapper):
    """Fetch env with `{"pixels", "agent_pos"}` observations; `variant="dyn_cam"` moves the camera.

    The underlying goal-env observation stays available as `self.last_raw_obs` (the expert reads it).
    """

    metadata = {"render_modes": ["rgb_array"], "render_fps": FPS}

    def __init__(self, env: gym.Env, variant: str | None = None, image_size: int = IMAGE_SIZE):
        super().__init__(env)
        if variant not in (None, "dyn_cam"):
            raise ValueError(f"Unknown Fetch variant {variant!r}; valid: [None, 'dyn_cam'].")
        import mujoco

        self._mujoco = mujoco
        self.variant = variant
        self.image_size = image_size
        raw = env.unwrapped
        self._renderer = mujoco.Renderer(raw.model, height=image_size, width=image_size)
        self._camera = mujoco.MjvCamera()
        self._camera.type = mujoco.mjtCamera.mjCAMERA_FREE
        self.dyn_cam = DynamicCamera() if variant == "dyn_cam" else None
        self._set_camera(FIXED_CAMERA)
        self.observation_space = spaces.Dict(
            {
                "pixels": spaces.Box(0, 255, (image_size, image_size, 3), dtype=np.uint8),
                "agent_pos": spaces.Box(-np.inf, np.inf, (len(STATE_NAMES),), dtype=np.float32),
            }
        )
        self.action_space = env.action_space
        self.last_raw_obs: dict[str, np.ndarray] | None = None

    @property
    def render_mode(self) -> str:
        return "rgb_array"

    def _set_camera(self, params: dict[str, Any]) -> None:
        self._camera.lookat[:] = params["lookat"]
        self._camera.distance = params["distance"]
        self._camera.azimuth = params["azimuth"]
        self._camera.elevation = params["elevation"]

    def render(self) -> np.ndarray:
        raw = self.env.unwrapped
        raw._render_callback()  # moves the goal site onto the goal (a visual-only site; mj_forward only)
        self._renderer.update_scene(raw.data, camera=self._camera)
        return self._renderer.render().copy()

    def _observation(self, raw_obs: dict[str, np.ndarray]) -> dict[str, np.ndarray]:
        self.last_raw_obs = raw_obs
        state = raw_obs["observation"]
        agent_pos = np.concatenate([state[0:3], state[9:11]]).astype(np.float32)
        return {"pixels": self.render(), "agent_pos": agent_pos}

    def reset(self, *, seed: int | None = None, options: dict | None = None) -> tuple[dict, dict]:
        raw_obs, info = self.env.reset(seed=seed, options=options)
        if self.dyn_cam is not None:
            # Own generator, seeded from the reset seed: the env's np_random (physics) is never consumed.
            self.dyn_cam.reset(np.random.default_rng(None if seed is None else [seed, 0xCA]))
            self._set_camera(self.dyn_cam.params())
        return self._observation(raw_obs), info

    def step(self, action: np.ndarray) -> tuple[dict, float, bool, bool, dict]:
        raw_obs, reward, terminated, truncated, info = self.env.step(action)
        if self.dyn_cam is not None:
            self.dyn_cam.step()
            self._set_camera(self.dyn_cam.params())
        return self._observation(raw_obs), float(reward), terminated, truncated, info

    def close(self) -> None:
        self._renderer.close()
        super().close()


def make_fetch_env(
    task: str = TASK_ID,
    variant: str | None = None,
    image_size: int = IMAGE_SIZE,
    seed: int | None = None,
    max_episode_steps: int = MAX_STEPS,
) -> FetchImageEnv:
    """The Fetch task as a LeRobot-style image env (optionally reset once with `seed`)."""
    _import_robotics()
    env = FetchImageEnv(gym.make(task, max_episode_steps=max_episode_steps), variant, image_size)
    if seed is not None:
        env.reset(seed=seed)
    return env


# ------------------------------------------------------------------------------------------- expert
class FetchPushExpert:
    """Scripted push from the simulator state (not pixels): get behind the block, lower, push to goal.

    Phases: (1) rise straight up to a hover height clear of the block, (2) fly over to the point behind
    the block on the goal->block line, (3) descend, (4) push along the block->goal line at limited speed,
    re-centring on that line each step; it goes back to (1) if the block slips off the pushing line.
    Deterministic given the state.
    """

    def __init__(
        self,
        gain: float = 12.0,
        behind: float = 0.06,
        contact: float = 0.035,
        hover: float = 0.08,
        push_speed: float = 0.6,
    ):
        self.gain = gain
        self.behind = behind  # where to descend, behind the block centre (m)
        self.contact = contact  # block half-size + finger half-width (m)
        self.hover = hover
        self.push_speed = push_speed

    def reset(self, env: gym.Env) -> None:
        self.phase = "lift"

    @staticmethod
    def _state(env: gym.Env) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        raw = env.unwrapped
        state = raw._get_obs()["observation"]
        return state[0:3].copy(), state[3:6].copy(), np.asarray(raw.goal, dtype=np.float64).copy()

    def _toward(self, grip: np.ndarray, target: np.ndarray, limit: float = 1.0) -> np.ndarray:
        delta = np.clip(self.gain * (target - grip), -limit, limit)
        return np.concatenate([delta, [-1.0]]).astype(np.float32)

    def act(self, env: gym.Env) -> np.ndarray:
        grip, obj, goal = self._state(env)
        to_goal = goal[:2] - obj[:2]
        dist = float(np.linalg.norm(to_goal))
        if dist < 1e-6:
            return np.array([0.0, 0.0, 0.0, -1.0], dtype=np.float32)
        d = to_goal / dist
        rel = grip[:2] - obj[:2]
        along = float(rel.dot(d))  # negative: the gripper is behind the block
        lateral = float(rel[0] * d[1] - rel[1] * d[0])
        low_z, high_z = obj[2], obj[2] + self.hover
        behind = np.array([*(obj[:2] - d * self.behind), low_z])

        if self.phase == "push" and (along > -0.015 or abs(lateral) > 0.025):
            self.phase = "lift"
        if self.phase == "lift":
            if grip[2] > high_z - 0.015:
                self.phase = "over"
            else:
                return self._toward(grip, np.array([grip[0], grip[1], high_z]))
        if self.phase == "over":
            if np.linalg.norm(grip[:2] - behind[:2]) < 0.012:
                self.phase = "descend"
            else:
                return self._toward(grip, np.array([behind[0], behind[1], high_z]))
        if self.phase == "descend":
            if grip[2] < low_z + 0.01:
                self.phase = "push"
            else:
                return self._toward(grip, behind)
        advance = min(0.03, dist)
        target = np.array([*(obj[:2] - d * (self.contact - advance)), low_z])
        return self._toward(grip, target, self.push_speed)


# ------------------------------------------------------------------------------------------- LeRobot
def _fetch_frame(obs: dict, action: np.ndarray) -> dict[str, np.ndarray]:
    return {
        "observation.image": obs["pixels"],
        "observation.state": np.asarray(obs["agent_pos"], dtype=np.float32),
        "action": np.asarray(action, dtype=np.float32),
    }


FEATURES: dict[str, dict] = {
    "observation.image": {
        "dtype": "video",
        "shape": (IMAGE_SIZE, IMAGE_SIZE, 3),
        "names": ["height", "width", "channel"],
    },
    "observation.state": {
        "dtype": "float32",
        "shape": (len(STATE_NAMES),),
        "names": {"motors": STATE_NAMES},
    },
    "action": {"dtype": "float32", "shape": (len(ACTION_NAMES),), "names": {"motors": ACTION_NAMES}},
}


def register_fetch_envs() -> None:
    """Register `lerobot_class/FetchPushImage-v0` and its Dyn-Cam twin with gymnasium (idempotent)."""
    for env_id, variant in _GYM_IDS.items():
        if env_id not in gym.registry:
            gym.register(
                id=env_id,
                entry_point=f"{__name__}:make_fetch_env",
                kwargs={"variant": variant},
                disable_env_checker=True,
                order_enforce=False,
            )


def _register_recorder_task() -> None:
    from ..demos.record import Driver, TaskSpec, register_task

    class FetchPushExpertDriver(Driver):
        """The recorder's driver around `FetchPushExpert`."""

        def reset(self, env: gym.Env, seed: int) -> dict:
            obs = super().reset(env, seed)
            self.expert = FetchPushExpert()
            self.expert.reset(env)
            return obs

        def act(self, env: gym.Env, obs: dict) -> np.ndarray:
            return self.expert.act(env)

    register_task(
        TaskSpec(
            name="fetch_push",
            fps=FPS,
            max_steps=MAX_STEPS,
            robot_type="fetch",
            description="Push the block to the red goal on the table.",
            features=FEATURES,
            make_env=lambda variant: make_fetch_env(variant=variant),
            to_frame=_fetch_frame,
            expert=FetchPushExpertDriver,
        ),
        variants=("dyn_cam",),
    )


_import_robotics()  # ImportError here tells the recorder that gymnasium-robotics is not installed
_register_recorder_task()
