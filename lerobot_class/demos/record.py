"""Record LeRobotDatasets (v3) from scripted experts in the real simulators.

Features, names and fps match the public `lerobot/pusht` and `lerobot/aloha_sim_transfer_cube_*`
datasets, so a policy trained on a recording evaluates in LeRobot's stock `pusht` / `aloha` envs.
Deterministic per seed: episode k of a recording uses the k-th seed tried from `seed` on; an expert
episode that fails is dropped (and counted), never recorded. Every finished episode survives an
interruption (the dataset is finalised on the way out) and `record` resumes where it stopped.
"""

from __future__ import annotations

import json
import logging
import os
import signal
import tempfile
from collections.abc import Callable
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import gymnasium as gym
import numpy as np
from tqdm.auto import tqdm

logger = logging.getLogger(__name__)

SIDECAR = "meta/class_record.json"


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


class Driver:
    """Chooses the actions of one episode: `reset` the env for a seed, then `act` once per step."""

    keeps_failures = False  # experts drop failed episodes; the random driver keeps everything

    def reset(self, env: gym.Env, seed: int) -> dict:
        obs, _ = env.reset(seed=seed)
        return obs

    def act(self, env: gym.Env, obs: dict) -> np.ndarray:
        raise NotImplementedError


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
    def reset(self, env: gym.Env, seed: int) -> dict:
        from .pusht_expert import PushTExpert

        obs = super().reset(env, seed)
        self.expert = PushTExpert(env)
        self.expert.reset()
        return obs

    def act(self, env: gym.Env, obs: dict) -> np.ndarray:
        return np.asarray(self.expert.act(), dtype=np.float32)


def _make_pusht(variant: str | None) -> gym.Env:
    import gym_pusht  # noqa: F401  (registers the env)

    env = gym.make(
        "gym_pusht/PushT-v0", obs_type="pixels_agent_pos", observation_width=96, observation_height=96
    )
    return _wrap_variant(env, "pusht", variant)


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
    description="Push the T-shaped block onto the T-shaped target.",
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
    expert=PushTExpertDriver,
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


def _make_aloha(variant: str | None) -> gym.Env:
    from ..envs.aloha_fast import make_aloha_env

    return _wrap_variant(
        make_aloha_env("AlohaTransferCube-v0", cameras=("top",)), "aloha_transfer_cube", variant
    )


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
    description="Pick up the cube with the right arm and transfer it to the left arm.",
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
)

TASKS: dict[str, TaskSpec] = {t.name: t for t in (PUSHT, ALOHA_TRANSFER_CUBE)}
VARIANTS: dict[str, tuple[str, ...]] = {"pusht": ("rand_color",), "aloha_transfer_cube": ("dyn_cam",)}
DRIVERS = ("expert", "random")


def register_task(spec: TaskSpec, variants: tuple[str, ...] = ()) -> None:
    """Add a task (e.g. the gymnasium-robotics one, registered from its own module)."""
    TASKS[spec.name] = spec
    VARIANTS[spec.name] = variants


def _wrap_variant(env: gym.Env, task: str, variant: str | None) -> gym.Env:
    if variant is None:
        return env
    from ..envs.variants import wrap_variant

    return wrap_variant(env, task, variant)


def get_task(name: str, variant: str | None = None) -> TaskSpec:
    """The task spec; unknown task or variant names raise an error listing the valid ones."""
    _load_optional_tasks()
    if name not in TASKS:
        raise ValueError(f"Unknown task {name!r}; valid tasks: {sorted(TASKS)}.")
    if variant is not None and variant not in VARIANTS.get(name, ()):
        raise ValueError(
            f"Unknown variant {variant!r} for {name}; valid variants: {list(VARIANTS.get(name, ()))}."
        )
    return TASKS[name]


def _load_optional_tasks() -> None:
    try:  # the gymnasium-robotics task registers itself if its package is installed
        from ..envs import fetch  # noqa: F401
    except ImportError:
        pass


# ---------------------------------------------------------------------------------------- recording
@dataclass
class RecordState:
    """The sidecar that makes a recording resumable and refuses to mix two different recordings."""

    task: str
    variant: str | None
    driver: str
    seed: int
    max_steps: int
    next_seed: int = 0
    recorded: int = 0
    dropped: int = 0
    seeds: list[int] = field(default_factory=list)

    def same_recording(self, other: RecordState) -> bool:
        keys = ("task", "variant", "driver", "seed", "max_steps")
        return all(getattr(self, k) == getattr(other, k) for k in keys)


def _write_json_atomic(path: Path, payload: dict) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
    with os.fdopen(fd, "w") as f:
        json.dump(payload, f, indent=2)
    os.replace(tmp, path)


def _read_state(root: Path) -> RecordState | None:
    path = root / SIDECAR
    return RecordState(**json.loads(path.read_text())) if path.exists() else None


@dataclass
class RecordReport:
    root: Path
    recorded: int
    dropped: int
    success_rate: float


def record(
    task: str,
    root: str | Path,
    repo_id: str,
    num_episodes: int,
    seed: int = 0,
    variant: str | None = None,
    driver: str = "expert",
    max_steps: int | None = None,
    push_to_hub: bool = False,
    progress: bool = True,
) -> RecordReport:
    """Record (or resume recording) `num_episodes` successful episodes of `task` into `root`."""
    from lerobot.datasets import LeRobotDataset

    spec = get_task(task, variant)
    if driver not in DRIVERS:
        raise ValueError(f"Unknown driver {driver!r}; valid: {list(DRIVERS)}.")
    root = Path(root)
    wanted = RecordState(task, variant, driver, seed, max_steps or spec.max_steps, next_seed=seed)
    state = _read_state(root)
    if state is not None and not state.same_recording(wanted):
        raise FileExistsError(
            f"{root} holds a different recording ({asdict(state)}); refusing to mix it with {asdict(wanted)}. "
            "Choose another --root."
        )
    if state is None and root.exists() and any(root.iterdir()):
        raise FileExistsError(f"{root} exists and is not a recording of this tool; refusing to overwrite it.")

    if state is None:
        state = wanted
        dataset = LeRobotDataset.create(
            repo_id,
            fps=spec.fps,
            features=spec.features,
            root=root,
            robot_type=spec.robot_type,
            use_videos=True,
        )
        _write_json_atomic(root / SIDECAR, asdict(state))
    else:
        logger.info("Resuming %s: %d episodes recorded, next seed %d", root, state.recorded, state.next_seed)
        dataset = LeRobotDataset.resume(repo_id, root=root)

    env = spec.make_env(variant)
    episode_driver = spec.expert() if driver == "expert" else RandomWalkDriver()
    bar = tqdm(total=num_episodes, initial=state.recorded, desc=f"Recording {task}", disable=not progress)
    previous = signal.signal(signal.SIGTERM, _raise_keyboard_interrupt)
    try:
        while state.recorded < num_episodes:
            ep_seed = state.next_seed
            frames, success = _run_episode(env, episode_driver, spec, ep_seed, state.max_steps)
            state.next_seed += 1
            if success or episode_driver.keeps_failures:
                _save_episode(dataset, frames, spec.description)
                state.recorded += 1
                state.seeds.append(ep_seed)
                bar.update(1)
            else:
                state.dropped += 1
                logger.info("Expert failed on seed %d: episode dropped (%d so far)", ep_seed, state.dropped)
                if state.dropped > max_failures(num_episodes) and state.dropped > 4 * state.recorded:
                    raise RuntimeError(
                        f"The {task} expert failed {state.dropped} times ({state.recorded} successes): is "
                        f"max_steps={state.max_steps} long enough for the task? Finished episodes are kept."
                    )
            _write_json_atomic(root / SIDECAR, asdict(state))
    finally:
        signal.signal(signal.SIGTERM, previous)
        bar.close()
        dataset.finalize()
        env.close()
    tried = state.recorded + state.dropped
    report = RecordReport(root, state.recorded, state.dropped, state.recorded / max(tried, 1))
    write_dataset_card(root, repo_id, spec, state, report)
    if push_to_hub:
        LeRobotDataset(repo_id, root=root).push_to_hub()
    return report


def max_failures(num_episodes: int) -> int:
    """Dropped episodes tolerated before a recording gives up (an expert that cannot succeed)."""
    return max(20, 2 * num_episodes)


def _raise_keyboard_interrupt(signum: int, frame: Any) -> None:
    raise KeyboardInterrupt(f"signal {signum}")


def _run_episode(
    env: gym.Env, driver: Driver, spec: TaskSpec, seed: int, max_steps: int
) -> tuple[list[dict[str, np.ndarray]], bool]:
    obs = driver.reset(env, seed)
    frames, success = [], False
    for _ in range(max_steps):
        action = driver.act(env, obs)
        frames.append(spec.to_frame(obs, action))
        obs, _, terminated, truncated, info = env.step(action)
        success = bool(info.get("is_success", False))
        if success or terminated or truncated:
            break
    return frames, success


def _save_episode(dataset, frames: list[dict[str, np.ndarray]], task: str) -> None:
    """Add and save one whole episode; on failure (e.g. a full disk) its partial buffer is discarded."""
    try:
        for frame in frames:
            dataset.add_frame({**frame, "task": task})
        dataset.save_episode()
    except BaseException:
        dataset.clear_episode_buffer()
        raise


def write_dataset_card(
    root: Path, repo_id: str, spec: TaskSpec, state: RecordState, report: RecordReport
) -> None:
    """README.md in the dataset root: how the data was generated."""
    expert = (
        "random-walk driver (smoke-test data, not demonstrations)"
        if state.driver == "random"
        else (f"lerobot_class scripted {spec.name} expert")
    )
    text = f"""---
license: apache-2.0
task_categories: [robotics]
tags: [LeRobot, CLASS, {spec.name}{", " + state.variant if state.variant else ""}]
---
# {repo_id}

Recorded with `lerobot-class record --env {spec.name}{" --variant " + state.variant if state.variant else ""} \
--seed {state.seed} --num-episodes {state.recorded}` (lerobot_policy_class).

- task: {spec.description}
- expert: {expert}
- variant: {state.variant or "none (fixed)"}
- seeds: first seed {state.seed}, {state.recorded + state.dropped} seeds tried, seeds used: {state.seeds}
- episodes: {state.recorded} recorded, {state.dropped} dropped (expert failures)
- expert success rate: {report.success_rate:.1%}
- fps {spec.fps}, at most {state.max_steps} steps per episode; features: {sorted(spec.features)}
"""
    (root / "README.md").write_text(text)
