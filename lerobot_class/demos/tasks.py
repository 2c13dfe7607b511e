"""The tasks the recorder knows: each task's simulator, expert driver, frame layout and dataset features.

`TaskSpec` is what `record` needs of a task; `get_task` resolves a name (and a heterogeneous variant) to one,
MetaWorld's tasks through `metaworld_expert`.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field, replace
from functools import partial

import gymnasium as gym
import numpy as np

from ..envs import descriptions
from ..envs.fetch import FPS as FETCH_FPS
from ..envs.fetch import MAX_STEPS as FETCH_MAX_STEPS
from ..envs.variants import VARIANTS, wrap_variant
from .fetch_expert import FEATURES as FETCH_FEATURES
from .fetch_expert import FetchPushExpert, fetch_frame


@dataclass(frozen=True)
class TaskSpec:
    """How to make a task's env, read its frames, and which LeRobot features a recording has."""

    name: str
    fps: int
    max_steps: int
    robot_type: str
    description: str
    features: dict[str, dict]
    make_env: Callable[[str | None], gym.Env]
    to_frame: Callable[[dict, np.ndarray], dict[str, np.ndarray]]
    expert: Callable[[], Driver]
    # Further drivers of this task by name (`record --driver=NAME`), e.g. another expert.
    other_drivers: dict[str, Callable[[], Driver]] = field(default_factory=dict)
    # The video feature the env can render at any (height, width), with `make_env(variant, image_size=)`.
    sized_image: str | None = None
    # Render-only keyword arguments `make_env` takes (Aloha: shadow_size, multisamples), for `with_render`.
    render_options: tuple[str, ...] = ()

    @property
    def image_size(self) -> tuple[int, int] | None:
        """(height, width) of `sized_image` in this spec's features; None for a fixed-size task."""
        return None if self.sized_image is None else tuple(self.features[self.sized_image]["shape"][:2])

    def with_frames_as_images(self) -> TaskSpec:
        """Cameras stored as per-frame PNG images in the parquet files instead of AV1 video: larger on disk,
        but a training step decodes a batch in milliseconds (video decoding was ~45 % of a CPU step)."""
        features = {
            k: ({**v, "dtype": "image"} if v.get("dtype") == "video" else v) for k, v in self.features.items()
        }
        return replace(self, features=features)

    def with_image_size(self, image_size: tuple[int, int] | None) -> TaskSpec:
        """This task recorded at `image_size` (height, width): env and dataset features follow; None: as is."""
        if image_size is None or tuple(image_size) == self.image_size:
            return self
        height, width = (int(v) for v in image_size)
        if self.sized_image is None:
            raise ValueError(f"Task {self.name!r} records at a fixed image size; drop --image_size for it.")
        if height <= 0 or width <= 0:
            raise ValueError(f"image_size must be positive (height, width), got {tuple(image_size)}.")
        feature = self.features[self.sized_image]
        shape = (height, width, feature["shape"][2])
        features = {**self.features, self.sized_image: {**feature, "shape": shape}}
        return replace(self, features=features, make_env=partial(self.make_env, image_size=(height, width)))

    def with_render(self, render: dict[str, int] | None) -> TaskSpec:
        """This task rendered with `render` (e.g. {"shadow_size": 0, "multisamples": 0}); None or {}: as is."""
        if not render:
            return self
        unknown = sorted(set(render) - set(self.render_options))
        if unknown:
            valid = list(self.render_options) or "none"
            raise ValueError(f"Task {self.name!r} takes no render setting {unknown}; it takes: {valid}.")
        return replace(self, make_env=partial(self.make_env, **render))


class Driver:
    """Chooses the actions of one episode: `reset` the env for a seed, then `act` once per step."""

    keeps_failures = False  # experts drop failed episodes; the random driver keeps everything

    def reset(self, env: gym.Env, seed: int) -> dict:
        obs, _ = env.reset(seed=seed)
        return obs

    def act(self, env: gym.Env, obs: dict) -> np.ndarray:
        raise NotImplementedError

    def executed(self, action: np.ndarray) -> np.ndarray:
        """The action sent to the env; a DART driver perturbs it while `act`'s clean action is recorded."""
        return action


class RandomWalkDriver(Driver):
    """Smooth random motion inside the action space: cheap data for smoke tests, not a demonstration."""

    keeps_failures = True

    def __init__(self, step_fraction: float = 0.03):
        self.step_fraction = step_fraction

    def reset(self, env: gym.Env, seed: int) -> dict:
        obs = super().reset(env, seed)
        self.rng = np.random.default_rng(seed)
        space = env.action_space
        self.low, self.high = space.low.astype(np.float64), space.high.astype(np.float64)
        self.pos = self.rng.uniform(
            self.low + 0.25 * (self.high - self.low), self.high - 0.25 * (self.high - self.low)
        )
        self.vel = np.zeros_like(self.pos)
        return obs

    def act(self, env: gym.Env, obs: dict) -> np.ndarray:
        span = self.high - self.low
        self.vel = 0.8 * self.vel + 0.2 * self.rng.normal(size=self.pos.shape) * span * self.step_fraction
        self.pos = np.clip(self.pos + self.vel, self.low, self.high)
        return self.pos.astype(np.float32)


# ------------------------------------------------------------------------------------------ Push-T
class PushTExpertDriver(Driver):
    """`--driver=planner`: the search planner of `pusht_expert` (exact, but not imitable by retrieval)."""

    def reset(self, env: gym.Env, seed: int) -> dict:
        from .pusht_expert import PushTExpert

        obs = super().reset(env, seed)
        self.expert = PushTExpert(env)
        self.expert.reset()
        return obs

    def act(self, env: gym.Env, obs: dict) -> np.ndarray:
        return np.asarray(self.expert.act(), dtype=np.float32)


PUSHT_DART_STD = 10.0  # px of executed-target noise for `--driver=feedback_dart` / `smooth_dart`


def pusht_state_expert(name: str):
    """A memoryless Push-T expert by name: its `target(agent, block_pose)` is a function of the state."""
    if name == "smooth":
        from .pusht_smooth import PushTSmoothExpert

        return PushTSmoothExpert()
    from .pusht_feedback import PushTFeedbackExpert

    return PushTFeedbackExpert()


class PushTStateExpertDriver(Driver):
    """A memoryless Push-T expert (`feedback`: pusht_feedback, `smooth`: pusht_smooth); with `dart_std` > 0 px
    the executed target is perturbed by Gaussian noise (DART) while the clean target is recorded as the label."""

    def __init__(self, expert: str = "feedback", dart_std: float = 0.0):
        self.expert_name = expert
        self.dart_std = dart_std

    def reset(self, env: gym.Env, seed: int) -> dict:
        obs = super().reset(env, seed)
        self.expert = pusht_state_expert(self.expert_name)
        self.rng = np.random.default_rng(seed)
        return obs

    def act(self, env: gym.Env, obs: dict) -> np.ndarray:
        from .pusht_feedback import read_pusht_state

        return self.expert.target(*read_pusht_state(env)).astype(np.float32)

    def executed(self, action: np.ndarray) -> np.ndarray:
        if self.dart_std <= 0:
            return action
        noisy = action + self.rng.normal(0.0, self.dart_std, size=action.shape)
        return np.clip(noisy, 0.0, 512.0).astype(np.float32)


def _make_pusht(variant: str | None) -> gym.Env:
    import gym_pusht  # noqa: F401  (registers the env)

    env = gym.make(
        "gym_pusht/PushT-v0", obs_type="pixels_agent_pos", observation_width=96, observation_height=96
    )
    return wrap_variant(env, "pusht", variant)


def _pusht_frame(obs: dict, action: np.ndarray) -> dict[str, np.ndarray]:
    return {
        "observation.image": obs["pixels"],
        "observation.state": np.asarray(obs["agent_pos"], dtype=np.float32),
        "action": np.asarray(action, dtype=np.float32),
    }


_MOTORS_2 = {"motors": ["motor_0", "motor_1"]}
PUSHT = TaskSpec(
    name="pusht",
    fps=10,
    max_steps=300,
    robot_type="2d pointer",
    description=descriptions.PUSHT,
    features={
        "observation.image": {
            "dtype": "video",
            "shape": (96, 96, 3),
            "names": ["height", "width", "channel"],
        },
        "observation.state": {"dtype": "float32", "shape": (2,), "names": _MOTORS_2},
        "action": {"dtype": "float32", "shape": (2,), "names": _MOTORS_2},
    },
    make_env=_make_pusht,
    to_frame=_pusht_frame,
    # The smooth expert is the default: its targets are a function of the state, so a retrieval policy can
    # imitate it (benchmarks/imitability.py); the search planner's winner flips between near-identical states.
    expert=partial(PushTStateExpertDriver, expert="smooth"),
    other_drivers={
        "planner": PushTExpertDriver,
        "feedback": PushTStateExpertDriver,
        "feedback_dart": partial(PushTStateExpertDriver, dart_std=PUSHT_DART_STD),
        "smooth": partial(PushTStateExpertDriver, expert="smooth"),
        "smooth_dart": partial(PushTStateExpertDriver, expert="smooth", dart_std=PUSHT_DART_STD),
    },
)


# ------------------------------------------------------------------------------------------- Aloha
class AlohaExpertDriver(Driver):
    def reset(self, env: gym.Env, seed: int) -> dict:
        from .aloha_expert import plan_transfer_cube

        # The plan's cube pose is gym_aloha's own sample for this seed, so reset(seed) places it there.
        self.plan = plan_transfer_cube(seed)
        self.t = 0
        return super().reset(env, seed)

    def act(self, env: gym.Env, obs: dict) -> np.ndarray:
        action = self.plan.joint_actions[min(self.t, len(self.plan.joint_actions) - 1)]
        self.t += 1
        return np.asarray(action, dtype=np.float32)


def _make_aloha(variant: str | None, image_size: tuple[int, int] = (480, 640), **render: int) -> gym.Env:
    from ..envs.aloha_fast import make_aloha_env

    height, width = image_size  # rendered directly at this size; physics identical to the stock env
    env = make_aloha_env(
        "AlohaTransferCube-v0", cameras=("top",), observation_height=height, observation_width=width, **render
    )
    return wrap_variant(env, "aloha_transfer_cube", variant)


def _aloha_frame(obs: dict, action: np.ndarray) -> dict[str, np.ndarray]:
    return {
        "observation.images.top": obs["pixels"]["top"],
        "observation.state": np.asarray(obs["agent_pos"], dtype=np.float32),
        "action": np.asarray(action, dtype=np.float32),
    }


_ALOHA_JOINTS = [
    f"{side}_{joint}"
    for side in ("left", "right")
    for joint in ("waist", "shoulder", "elbow", "forearm_roll", "wrist_angle", "wrist_rotate", "gripper")
]
ALOHA_TRANSFER_CUBE = TaskSpec(
    name="aloha_transfer_cube",
    fps=50,
    max_steps=400,
    robot_type="aloha",
    description=descriptions.ALOHA["transfer_cube"],
    features={
        "observation.images.top": {
            "dtype": "video",
            "shape": (480, 640, 3),
            "names": ["height", "width", "channel"],
        },
        "observation.state": {"dtype": "float32", "shape": (14,), "names": {"motors": _ALOHA_JOINTS}},
        "action": {"dtype": "float32", "shape": (14,), "names": {"motors": _ALOHA_JOINTS}},
    },
    make_env=_make_aloha,
    to_frame=_aloha_frame,
    expert=AlohaExpertDriver,
    sized_image="observation.images.top",
    render_options=("shadow_size", "multisamples"),
)


# ------------------------------------------------------------------------------------------- Fetch
class FetchPushExpertDriver(Driver):
    """The recorder's driver around `FetchPushExpert` (reads the simulator state, not the pixels)."""

    def reset(self, env: gym.Env, seed: int) -> dict:
        obs = super().reset(env, seed)
        self.expert = FetchPushExpert()
        self.expert.reset(env)
        return obs

    def act(self, env: gym.Env, obs: dict) -> np.ndarray:
        return self.expert.act(env)


def _make_fetch(variant: str | None, **render: int) -> gym.Env:
    from ..envs.fetch import make_fetch_env  # noqa: PLC0415 (gymnasium-robotics loads only when used)

    return make_fetch_env(variant=variant, **render)


FETCH_PUSH = TaskSpec(
    name="fetch_push",
    fps=FETCH_FPS,
    max_steps=FETCH_MAX_STEPS,
    robot_type="fetch",
    description=descriptions.FETCH_PUSH,
    features=FETCH_FEATURES,
    make_env=_make_fetch,
    to_frame=fetch_frame,
    expert=FetchPushExpertDriver,
    render_options=("multisamples",),
)

TASKS: dict[str, TaskSpec] = {t.name: t for t in (PUSHT, ALOHA_TRANSFER_CUBE, FETCH_PUSH)}
DRIVERS = ("expert", "random")


def get_task(name: str, variant: str | None = None) -> TaskSpec:
    """The task spec; unknown task or variant names raise an error listing the valid ones."""
    # `metaworld/<task or group>[,<task>...]`: MetaWorld's scripted policies (demos/metaworld_expert.py)
    if name.startswith("metaworld/"):
        from .metaworld_expert import metaworld_task

        return metaworld_task(name, variant)
    if name not in TASKS:
        raise ValueError(f"Unknown task {name!r}; valid tasks: {sorted(TASKS)} or metaworld/<task>.")
    if variant is not None and variant not in VARIANTS.get(name, ()):
        raise ValueError(
            f"Unknown variant {variant!r} for {name}; valid variants: {list(VARIANTS.get(name, ()))}."
        )
    return TASKS[name]
