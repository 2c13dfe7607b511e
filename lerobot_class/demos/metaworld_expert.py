"""MetaWorld demonstrations from MetaWorld's own scripted policies, one dataset for one or many tasks.

`lerobot-class record --task=metaworld/push-v3` (or `metaworld/mt10`, `metaworld/push-v3,reach-v3`, a
LeRobot difficulty group such as `metaworld/easy`) drives each task's scripted policy (the class LeRobot's
TASK_POLICY_MAPPING names) in `FastMetaworldEnv`, i.e. LeRobot's own MetaWorld env rendered at the chosen
size. Features are what `lerobot-eval --env.type=metaworld` (or `metaworld_fast`) hands a policy after
`preprocess_observation`: `observation.image` (corner2, flipped as LeRobot flips it), `observation.state`
(4-D: hand xyz and gripper, `agent_pos`), a 4-D `action`, and the task string LeRobot sends (the task's
description). Episodes end where lerobot-eval's do: at the first success (LeRobot's env terminates there) or
after 500 steps; a failed one is dropped and counted by the recorder.

Several tasks: episode seed s runs task `tasks[s % len(tasks)]` (deterministic per seed, so a resumed
recording continues the same sequence), and each episode is tagged with its own task's description.
"""

from __future__ import annotations

import logging
from functools import partial
from typing import Any

import gymnasium as gym
import numpy as np

from ..envs.metaworld_fast import CAMERAS, FPS, MAX_STEPS, STOCK_IMAGE_SIZE, resolve_tasks
from .tasks import Driver, TaskSpec

logger = logging.getLogger(__name__)

PREFIX = "metaworld/"
VARIANTS = ("dyn_cam",)
STATE_NAMES = ["hand_x", "hand_y", "hand_z", "gripper"]
ACTION_NAMES = ["dx", "dy", "dz", "gripper"]


def features(image_size: tuple[int, int] = STOCK_IMAGE_SIZE) -> dict[str, dict]:
    """The recording's LeRobot features (the keys and shapes lerobot-eval's MetaWorld observation has)."""
    return {
        "observation.image": {
            "dtype": "video",
            "shape": (*image_size, 3),
            "names": ["height", "width", "channel"],
        },
        "observation.state": {"dtype": "float32", "shape": (4,), "names": {"motors": STATE_NAMES}},
        "action": {"dtype": "float32", "shape": (4,), "names": {"motors": ACTION_NAMES}},
    }


class MetaworldTasksEnv(gym.Env):
    """One `FastMetaworldEnv` per task; `reset(seed)` runs task `seed % n` and every observation carries
    that task's description under "task" (the recorder's per-episode task string)."""

    metadata = {"render_modes": ["rgb_array"], "render_fps": FPS}

    def __init__(self, tasks: list[str], **env_kwargs: Any):
        from ..envs.metaworld_fast import FastMetaworldEnv

        self.tasks = tasks
        self.envs = [FastMetaworldEnv(t, obs_type="pixels_agent_pos", **env_kwargs) for t in tasks]
        self.current = self.envs[0]
        self.observation_space, self.action_space = self.current.observation_space, self.current.action_space

    def task_for_seed(self, seed: int) -> str:
        return self.tasks[seed % len(self.tasks)]

    def _tagged(self, obs: dict) -> dict:
        return {**obs, "task": self.current.task_description}

    def reset(self, *, seed: int | None = None, options: dict | None = None) -> tuple[dict, dict]:
        self.current = self.envs[0 if seed is None else seed % len(self.envs)]
        obs, info = self.current.reset(seed=seed)
        return self._tagged(obs), info

    def step(self, action: np.ndarray) -> tuple[dict, float, bool, bool, dict]:
        obs, reward, terminated, truncated, info = self.current.step(action)
        return self._tagged(obs), reward, terminated, truncated, info

    def render(self) -> np.ndarray:
        return self.current.render()

    def close(self) -> None:
        for env in self.envs:
            env.close()


class MetaworldExpertDriver(Driver):
    """MetaWorld's scripted policy of the episode's task, on the raw 39-D state (never the pixels)."""

    def act(self, env: gym.Env, obs: dict) -> np.ndarray:
        return env.unwrapped.current.expert_action()


def _make_env(
    tasks: list[str], variant: str | None, image_size: tuple[int, int] = STOCK_IMAGE_SIZE, **render: int
) -> MetaworldTasksEnv:
    height, width = image_size
    camera = variant if variant in CAMERAS else None
    return MetaworldTasksEnv(
        tasks, observation_height=height, observation_width=width, camera=camera, **render
    )


def _frame(obs: dict, action: np.ndarray) -> dict[str, Any]:
    return {
        "observation.image": obs["pixels"],
        "observation.state": np.asarray(obs["agent_pos"], dtype=np.float32),
        "action": np.asarray(action, dtype=np.float32),
        "task": obs["task"],  # this episode's own task (save_episode keeps a frame's task)
    }


def metaworld_task(name: str, variant: str | None = None) -> TaskSpec:
    """The TaskSpec of `metaworld/<tasks>`; unknown tasks or variants raise an error listing valid names."""
    from lerobot.envs.metaworld import TASK_DESCRIPTIONS

    tasks = resolve_tasks(name.removeprefix(PREFIX))
    if variant is not None and variant not in VARIANTS:
        raise ValueError(f"Unknown variant {variant!r} for {name}; valid variants: {list(VARIANTS)}.")
    label = name.removeprefix(PREFIX).replace(",", "+").replace("/", "_")
    return TaskSpec(
        name=f"metaworld_{label}",
        fps=FPS,
        max_steps=MAX_STEPS,
        robot_type="sawyer",
        description="; ".join(dict.fromkeys(TASK_DESCRIPTIONS[t] for t in tasks)),
        features=features(),
        make_env=partial(_make_env, tasks),
        to_frame=_frame,
        expert=MetaworldExpertDriver,
        sized_image="observation.image",
        render_options=("shadow_size", "multisamples"),
    )
