"""Record LeRobotDatasets (v3) from scripted experts in the real simulators.

Features, names and fps match the public `lerobot/pusht` and `lerobot/aloha_sim_transfer_cube_*`
datasets, so a policy trained on a recording evaluates in LeRobot's stock `pusht` / `aloha` envs.
Deterministic per seed: episode k of a recording uses the k-th seed tried from `seed` on; an expert
episode that fails is dropped (and counted), never recorded. Each episode is durable (data, video and
episode metadata closed and fsynced) before it is counted, so a recording killed at any moment (even with
SIGKILL) keeps every finished episode, and running the same `record` again drops the torn remains of the
one in flight and resumes.
"""

from __future__ import annotations

import json
import logging
import os
import shutil
import signal
from collections.abc import Callable
from concurrent.futures import Future, ThreadPoolExecutor
from dataclasses import asdict, dataclass, field, replace
from functools import partial
from pathlib import Path
from typing import Any

import gymnasium as gym
import numpy as np
from tqdm.auto import tqdm

from ..atomic import (
    atomic_folder,
    clean_abandoned,
    fsync_dir,
    fsync_tree,
    write_json,
    write_text,
)
from ..envs import descriptions
from ..envs.fetch import FPS as FETCH_FPS
from ..envs.fetch import MAX_STEPS as FETCH_MAX_STEPS
from ..envs.variants import VARIANTS, wrap_variant
from .fetch_expert import FEATURES as FETCH_FEATURES
from .fetch_expert import FetchPushExpert, fetch_frame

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


# ---------------------------------------------------------------------------------------- recording
# Durability: an episode counts as recorded only once LeRobot has closed its data file, its video and its row
# of meta/episodes (the dataset is finalised after every episode; the next one is appended by
# `LeRobotDataset.resume`, into new files). A run killed at any moment leaves its finished episodes intact
# plus at most a torn tail (files of the in-flight episode), which the next run detects and drops.
COMMITTED = "meta/class_record_committed.json"  # info.json + stats.json as of the last durable episode


class RecordingNotResumableError(RuntimeError):
    """A recording root whose durable episodes cannot be trusted; the message names the root and the problem."""


@dataclass
class RecordState:
    """The sidecar that makes a recording resumable and refuses to mix two different recordings.

    `next_seed` is the seed of the episode being attempted; it only advances once that episode is durable
    (or dropped), so a resumed recording tries exactly the seeds an uninterrupted one would.
    """

    task: str
    variant: str | None
    driver: str
    seed: int
    max_steps: int
    next_seed: int = 0
    recorded: int = 0
    dropped: int = 0
    seeds: list[int] = field(default_factory=list)
    image_size: list[int] | None = None  # [height, width] of a sized camera; None for fixed-size tasks
    video: bool = True  # cameras as AV1 video (False: PNG images in the parquet files)
    render: dict[str, int] = field(default_factory=dict)  # render-only env settings (evaluate with the same)

    def same_recording(self, other: RecordState) -> bool:
        keys = ("task", "variant", "driver", "seed", "max_steps", "image_size", "video", "render")
        return all(getattr(self, k) == getattr(other, k) for k in keys)


def _read_state(root: Path) -> RecordState | None:
    path = root / SIDECAR
    if not path.exists():
        return None
    try:
        return RecordState(**json.loads(path.read_text()))
    except (ValueError, TypeError) as err:
        raise RecordingNotResumableError(
            f"{root} cannot be resumed: its recording sidecar {path} is unreadable ({err}). "
            "Delete the root or choose another --dataset.root."
        ) from err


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
    image_size: tuple[int, int] | None = None,
    video: bool = True,
    render: dict[str, int] | None = None,
    overlap: bool = True,
) -> RecordReport:
    """Record (or resume recording) `num_episodes` successful episodes of `task` into `root`.

    `video=False` stores the camera frames as PNG images instead of AV1 video (faster to train from on a CPU).

    `image_size` (height, width) renders the task's camera directly at that size (Aloha: e.g. (120, 160)
    for CPU experiments, same physics); None keeps the task's default. A resume must use the same size.
    `render` sets render-only env options (Aloha: {"shadow_size": 0, "multisamples": 0} renders ~4x faster
    on a CPU, a flatter image; Fetch: {"multisamples": 0}, ~2x); evaluate with the same
    (`--env.shadow_size=0 --env.multisamples=0`).

    `overlap` simulates the next episode while this one is written: the same dataset, 1.48x as fast for
    FetchPush and 1.22x for Push-T on 2 cores (Aloha 1.03x: its writing is small beside its simulation);
    False simulates one at a time (the baseline of `benchmarks/record_speed.py`).

    Each episode is durable before it is counted, so the same call after a crash or a kill resumes: it keeps
    every finished episode, drops the torn remains of the one in flight and records it again (same seed).
    """
    from lerobot.datasets import LeRobotDataset

    # MuJoCo tasks (Aloha, Fetch) render headless unless the caller chose a backend: without one, dm_control
    # picks a display backend and fails with an opaque "gladLoadGL error" on a machine without a display.
    os.environ.setdefault("MUJOCO_GL", "egl")
    default_spec = get_task(task, variant)
    render = {k: v for k, v in (render or {}).items() if v is not None}
    spec = default_spec.with_image_size(image_size).with_render(render)
    if not video:
        spec = spec.with_frames_as_images()
    if driver not in DRIVERS and driver not in spec.other_drivers:
        raise ValueError(f"Unknown driver {driver!r}; valid: {[*DRIVERS, *spec.other_drivers]}.")
    # The env first: one that refuses its settings leaves no root behind.
    sim = _Simulator(partial(spec.make_env, variant))
    root = Path(root)
    wanted = RecordState(task, variant, driver, seed, max_steps or spec.max_steps, next_seed=seed)
    wanted.image_size = None if spec.image_size is None else list(spec.image_size)
    wanted.video = video
    wanted.render = {k: int(v) for k, v in render.items()}  # plain ints (the env took them) for the sidecar
    try:
        state = _open_root(root, repo_id, spec, wanted, default_spec.image_size)
    except BaseException:
        sim.close()
        raise
    drivers = {"expert": spec.expert, "random": RandomWalkDriver, **spec.other_drivers}
    episode_driver = drivers[driver]()
    simulate = partial(sim.episode, episode_driver, spec, max_steps=state.max_steps)
    bar = tqdm(total=num_episodes, initial=state.recorded, desc=f"Recording {task}", disable=not progress)
    previous = signal.signal(signal.SIGTERM, _raise_keyboard_interrupt)
    dataset = ahead = None
    try:
        while state.recorded < num_episodes:
            ep_seed = state.next_seed
            frames, success = (ahead or simulate(ep_seed)).result()
            kept = success or episode_driver.keeps_failures
            more = state.recorded + kept < num_episodes
            ahead = simulate(ep_seed + 1) if overlap and more else None
            if kept:
                dataset = _open_writer(repo_id, root)
                _commit_episode(dataset, frames, spec.description)
                dataset = None
                _snapshot_committed(root)
                state.recorded += 1
                state.seeds.append(ep_seed)
                logger.info("Episode %d recorded (seed %d), durable", state.recorded - 1, ep_seed)
                bar.update(1)
            else:
                state.dropped += 1
                logger.info("Expert failed on seed %d: episode dropped (%d so far)", ep_seed, state.dropped)
            state.next_seed = ep_seed + 1
            write_json(root / SIDECAR, asdict(state))
            if state.dropped > max_failures(num_episodes) and state.dropped > 4 * state.recorded:
                raise RuntimeError(
                    f"The {task} expert failed {state.dropped} times ({state.recorded} successes): is "
                    f"max_steps={state.max_steps} long enough for the task? Finished episodes are kept."
                )
    finally:
        signal.signal(signal.SIGTERM, previous)
        bar.close()
        if ahead is not None:
            ahead.cancel()  # an episode past the last one needed, or one after a failure: never written
        if dataset is not None:  # a save that failed (e.g. a full disk): close, then drop its remains
            dataset.finalize()
            try:
                _drop_torn_tail(root, _durable_episodes(root))
            except Exception as err:  # best effort: the next run drops the tail as well
                logger.warning("Could not yet drop the failed episode's files in %s: %s", root, err)
        sim.close()
    tried = state.recorded + state.dropped
    report = RecordReport(root, state.recorded, state.dropped, state.recorded / max(tried, 1))
    card_kwargs = write_dataset_card(root, repo_id, spec, state, report)
    if push_to_hub:
        LeRobotDataset(repo_id, root=root).push_to_hub(**card_kwargs)  # our card, not LeRobot's default
    return report


class _Simulator:
    """A task's env on a thread of its own, running whole episodes there in the order they are asked for.

    Why a thread: much of rendering and of LeRobot's PNG/AV1 encoding runs in C outside the GIL, so on 2 cores
    the next episode simulates while the writer saves this one (`benchmarks/record_speed.py`). Everything the
    env does (made, stepped, rendered, closed) happens on that thread: a GL context is current on one thread
    only, so the envs' `close` frees theirs (Aloha's included) on the thread that rendered with it.
    """

    def __init__(self, make_env: Callable[[], gym.Env]):
        self._thread = ThreadPoolExecutor(max_workers=1, thread_name_prefix="record-sim")
        try:
            self._env = self._thread.submit(make_env).result()
        except BaseException:
            self._thread.shutdown()
            raise

    def episode(self, driver: Driver, spec: TaskSpec, seed: int, max_steps: int) -> Future:
        """`_run_episode` of `seed` on the env's thread; a Future of (frames, success)."""
        return self._thread.submit(_run_episode, self._env, driver, spec, seed, max_steps)

    def close(self) -> None:
        """Close the env on its thread (after any episode still running there), then stop the thread."""
        try:
            self._thread.submit(self._env.close).result()
        finally:
            self._thread.shutdown(cancel_futures=True)


def _open_root(
    root: Path, repo_id: str, spec: TaskSpec, wanted: RecordState, default_size: tuple[int, int] | None
) -> RecordState:
    """The recording state of `root`: a new root started for `wanted`, or the same recording resumed."""
    clean_abandoned(root)  # the half-built root of a run killed while starting
    state = _read_state(root)
    if state is not None and state.image_size is None and default_size is not None:
        state.image_size = list(default_size)  # a sidecar from before sizes: the default size
    if state is not None and not state.same_recording(wanted):
        raise FileExistsError(
            f"{root} holds a different recording ({asdict(state)}); refusing to mix it with {asdict(wanted)}. "
            "Choose another --dataset.root."
        )
    if state is None and root.exists() and any(root.iterdir()):
        raise FileExistsError(f"{root} exists and is not a recording of this tool; refusing to overwrite it.")
    if state is None:
        _start_root(root, repo_id, spec, wanted)
        return wanted
    if recover_recording(root, state) == 0:
        logger.info("%s holds no durable episode yet: starting it again at seed %d", root, state.next_seed)
        _start_root(root, repo_id, spec, state)
    else:
        logger.info("Resuming %s: %d episodes recorded, next seed %d", root, state.recorded, state.next_seed)
        _snapshot_committed(root)
    return state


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
        frames.append(spec.to_frame(obs, action))  # the label is the driver's clean action
        obs, _, terminated, truncated, info = env.step(driver.executed(action))
        success = bool(info.get("is_success", False))
        if success or terminated or truncated:
            break
    return frames, success


def save_episode(dataset, frames: list[dict[str, np.ndarray]], task: str) -> None:
    """Add and save one whole episode; on failure (e.g. a full disk) its partial buffer is discarded."""
    try:
        for frame in frames:
            dataset.add_frame({"task": task, **frame})  # a frame's own task (multi-task MetaWorld) wins
        dataset.save_episode()
    except BaseException:
        dataset.clear_episode_buffer()
        # An episode row LeRobot buffered before the failure must not be written by finalize().
        getattr(dataset.meta, "_metadata_buffer", []).clear()
        raise
    finally:
        restore_normal_scheduling()


def restore_normal_scheduling() -> None:
    """Undo the real-time priority that the AV1 encoder gives the calling thread when run as root.

    PyAV's SVT-AV1 raises its threads to SCHED_FIFO 99 where it may (root, CAP_SYS_NICE). The thread that
    encoded keeps it, and every process it starts inherits it: on a 2-core machine two such processes
    starve everything else, a later lerobot-train included. Back to SCHED_OTHER after each encode.
    """
    if hasattr(os, "sched_getscheduler") and os.sched_getscheduler(0) != os.SCHED_OTHER:
        logger.debug("Resetting the real-time scheduling the video encoder set")
        os.sched_setscheduler(0, os.SCHED_OTHER, os.sched_param(0))


def _commit_episode(dataset, frames: list[dict[str, np.ndarray]], task: str) -> None:
    """Save one episode and make it durable: finalize() closes its data file and writes its meta/episodes row
    (the commit point: that row is written last), then everything it wrote is fsynced."""
    save_episode(dataset, frames, task)
    dataset.finalize()
    meta, root = dataset.meta, Path(dataset.root)
    ep = {k: (v[0] if isinstance(v, list) else v) for k, v in (meta.latest_episode or {}).items()}
    paths = [root / INFO_JSON, root / STATS_JSON, root / TASKS_PARQUET]
    if ep:
        paths.append(
            root / meta.data_path.format(chunk_index=ep["data/chunk_index"], file_index=ep["data/file_index"])
        )
        paths.append(
            root
            / EPISODES_PARQUET.format(
                chunk_index=ep["meta/episodes/chunk_index"], file_index=ep["meta/episodes/file_index"]
            )
        )
        for key in meta.video_keys:
            paths.append(
                root
                / meta.video_path.format(
                    video_key=key,
                    chunk_index=ep[f"videos/{key}/chunk_index"],
                    file_index=ep[f"videos/{key}/file_index"],
                )
            )
    for path in paths:
        if path.exists():
            fsync_tree(path)
            fsync_dir(path.parent)


INFO_JSON, STATS_JSON, TASKS_PARQUET = "meta/info.json", "meta/stats.json", "meta/tasks.parquet"
EPISODES_PARQUET = "meta/episodes/chunk-{chunk_index:03d}/file-{file_index:03d}.parquet"


def _open_writer(repo_id: str, root: Path):
    """`LeRobotDataset.resume` for appending one episode, in O(1) of the episodes already recorded.

    LeRobot's writer appends after `meta.episodes[-1]` only (new data, video and episodes files), but
    `resume` reads every earlier episodes file: ~5 ms per episode recorded, on every reopen. So the metadata
    loads just the last episodes file here; the object is only written through, then finalised and dropped.
    """
    import datasets
    import pyarrow.parquet as pq
    from datasets.fingerprint import generate_random_fingerprint
    from datasets.table import InMemoryTable
    from lerobot.datasets import LeRobotDataset, dataset_metadata

    full = getattr(dataset_metadata, "load_episodes", None)

    def last_file_only(local_dir: Path):
        files = sorted((Path(local_dir) / "meta" / "episodes").glob("chunk-*/file-*.parquet"))
        table = pq.read_table(files[-1])
        table = table.select([c for c in table.column_names if not c.startswith("stats/")])
        # In memory (no Arrow cache files written), and a fingerprint given: `datasets` would otherwise hash
        # the table with dill on every open, ~0.2 s an episode (a quarter of a FetchPush recording).
        return datasets.Dataset(InMemoryTable(table), fingerprint=generate_random_fingerprint())

    if full is None:  # another LeRobot layout: the plain (slower) resume
        return LeRobotDataset.resume(repo_id, root=root, video_backend="pyav")
    dataset_metadata.load_episodes = last_file_only
    try:  # pyav: a writer never decodes, and naming it skips LeRobot's torchcodec probe on every open
        return LeRobotDataset.resume(repo_id, root=root, video_backend="pyav")
    finally:
        dataset_metadata.load_episodes = full


def _start_root(root: Path, repo_id: str, spec: TaskSpec, state: RecordState) -> None:
    """An empty dataset + sidecar, built beside `root` and swapped in whole (a kill leaves no half root)."""
    from lerobot.datasets import LeRobotDataset

    with atomic_folder(root, create=False) as tmp:
        dataset = LeRobotDataset.create(
            repo_id,
            fps=spec.fps,
            features=spec.features,
            root=tmp,
            robot_type=spec.robot_type,
            use_videos=any(f.get("dtype") == "video" for f in spec.features.values()),
        )
        dataset.finalize()
        write_json(tmp / SIDECAR, asdict(state))


def _snapshot_committed(root: Path) -> None:
    """Keep info.json + stats.json as of the last durable episode: LeRobot rewrites both in place while saving
    the next one, and a kill then can leave them torn or counting an episode that never became durable."""
    write_json(
        root / COMMITTED,
        {
            "info": json.loads((root / INFO_JSON).read_text()),
            "stats": json.loads((root / STATS_JSON).read_text()),
        },
    )


def _not_resumable(root: Path, what: str) -> RecordingNotResumableError:
    return RecordingNotResumableError(
        f"{root} cannot be resumed: {what}. Its intact episodes cannot be told apart from damaged ones; "
        "delete the root (or choose another --dataset.root) and record again."
    )


def _durable_episodes(root: Path) -> list[dict]:
    """The rows of meta/episodes, in order, from its readable files; a torn last file is a tail (ignored)."""
    import pyarrow.parquet as pq

    files = sorted((root / "meta" / "episodes").glob("chunk-*/file-*.parquet"))
    rows: list[dict] = []
    torn: Path | None = None
    for path in files:
        try:
            names = [n for n in pq.read_schema(path).names if not n.startswith("stats/")]
            table = pq.read_table(path, columns=names)
        except Exception as err:  # no footer (killed while writing), truncated...
            if torn is None:
                torn = path
                logger.debug("Unreadable episodes file %s: %s", path, err)
                continue
        if torn is not None:
            raise _not_resumable(
                root, f"{torn.relative_to(root)} is unreadable but later episode files exist"
            )
        rows.extend(table.to_pylist())
    for k, row in enumerate(rows):
        start = rows[k - 1]["dataset_to_index"] if k else 0
        if row["episode_index"] != k or row["dataset_from_index"] != start:
            raise _not_resumable(
                root,
                f"meta/episodes is not a contiguous run of episodes (row {k}: episode {row['episode_index']}, "
                f"frames from {row['dataset_from_index']}, expected episode {k} from {start})",
            )
    return rows


def _episode_files(root: Path, rows: list[dict]) -> tuple[dict[Path, int], dict[Path, float], set[Path]]:
    """(data file -> frames, video file -> seconds, episodes files) that the durable rows refer to."""
    info = json.loads((root / INFO_JSON).read_text()) if (root / INFO_JSON).exists() else {}
    data_tpl = info.get("data_path", "data/chunk-{chunk_index:03d}/file-{file_index:03d}.parquet")
    video_tpl = info.get("video_path", "videos/{video_key}/chunk-{chunk_index:03d}/file-{file_index:03d}.mp4")
    video_keys = [
        k[len("videos/") : -len("/chunk_index")]
        for k in (rows[0] if rows else {})
        if k.startswith("videos/") and k.endswith("/chunk_index")
    ]
    data: dict[Path, int] = {}
    videos: dict[Path, float] = {}
    episodes: set[Path] = set()
    for row in rows:
        path = root / data_tpl.format(chunk_index=row["data/chunk_index"], file_index=row["data/file_index"])
        data[path] = data.get(path, 0) + row["length"]
        episodes.add(
            root
            / EPISODES_PARQUET.format(
                chunk_index=row["meta/episodes/chunk_index"], file_index=row["meta/episodes/file_index"]
            )
        )
        for key in video_keys:
            path = root / video_tpl.format(
                video_key=key,
                chunk_index=row[f"videos/{key}/chunk_index"],
                file_index=row[f"videos/{key}/file_index"],
            )
            videos[path] = max(videos.get(path, 0.0), row[f"videos/{key}/to_timestamp"])
    return data, videos, episodes


def _check_episode_files(root: Path, rows: list[dict], fps: float) -> None:
    """Every durable episode's data and video files exist and hold its frames; else not resumable."""
    import pyarrow.parquet as pq
    from lerobot.datasets.video_utils import get_video_duration_in_s

    data, videos, _ = _episode_files(root, rows)
    for path, frames in data.items():
        try:
            stored = pq.ParquetFile(path).metadata.num_rows
        except Exception as err:
            raise _not_resumable(
                root, f"the data file {path.relative_to(root)} is missing or unreadable ({err})"
            ) from err
        if stored != frames:
            raise _not_resumable(
                root, f"{path.relative_to(root)} holds {stored} frames, its episodes {frames}"
            )
    for path, seconds in videos.items():
        try:
            duration = get_video_duration_in_s(path)
        except Exception as err:
            raise _not_resumable(
                root, f"the video {path.relative_to(root)} is missing or unreadable ({err})"
            ) from err
        if duration + 1.5 / fps < seconds:
            raise _not_resumable(
                root, f"{path.relative_to(root)} lasts {duration:.2f} s, its episodes {seconds:.2f} s"
            )


def _drop_torn_tail(root: Path, rows: list[dict]) -> list[Path]:
    """Delete what the durable episodes do not refer to (the in-flight episode's files); returns them."""
    data, videos, episodes = _episode_files(root, rows)
    keep = set(data) | set(videos) | episodes
    torn = [
        p
        for pattern in ("data/**/*.parquet", "videos/**/*.mp4", "meta/episodes/**/*.parquet")
        for p in root.glob(pattern)
        if p not in keep
    ]
    if any(p.is_file() for p in (root / "images").rglob("*")):  # frames staged for a video (LeRobot
        torn.append(root / "images")  # leaves the empty folders behind after every episode)
    torn += [p for p in root.iterdir() if p.is_dir() and p.name.startswith("tmp")]  # LeRobot's encoding dirs
    for path in torn:
        logger.warning("Dropping %s: left by an episode that never became durable", path.relative_to(root))
        if path.is_dir():
            shutil.rmtree(path)
        else:
            path.unlink()
    if torn:
        fsync_dir(root)
    return torn


def recover_recording(root: str | Path, state: RecordState) -> int:
    """Make `root` hold exactly its durable episodes and bring `state` in line; returns their number.

    The dataset's own metadata is the truth: the episodes listed by readable meta/episodes files whose data
    and videos are complete. Files of an episode that never became durable are deleted, info.json / stats.json
    restored to the last durable episode, and an episode that became durable just before the kill (while the
    sidecar still lagged) is counted. Raises RecordingNotResumableError, naming the root and the problem, when
    the durable part itself is damaged or does not match the sidecar.
    """
    root = Path(root)
    rows = _durable_episodes(root)
    n = len(rows)
    if n not in (state.recorded, state.recorded + 1):
        raise _not_resumable(
            root,
            f"its sidecar counts {state.recorded} recorded episodes but the dataset's durable metadata "
            f"(meta/episodes) lists {n} (a recording killed before lerobot_class made each episode durable?)",
        )
    if n == 0:
        return 0
    try:
        info = json.loads((root / INFO_JSON).read_text())
        json.loads((root / STATS_JSON).read_text())
    except (OSError, ValueError):
        info = None
    if (
        info is None
        or info.get("total_episodes") != n
        or info.get("total_frames") != rows[-1]["dataset_to_index"]
    ):
        try:
            snapshot = json.loads((root / COMMITTED).read_text())
        except (OSError, ValueError):
            snapshot = {}
        snap_info = snapshot.get("info", {})
        if (
            snap_info.get("total_episodes") != n
            or snap_info.get("total_frames") != rows[-1]["dataset_to_index"]
        ):
            raise _not_resumable(
                root, f"meta/info.json does not describe its {n} durable episodes, and no snapshot does"
            )
        logger.warning("Restoring %s and %s to the last durable episode", INFO_JSON, STATS_JSON)
        write_json(root / INFO_JSON, snap_info, indent=4)
        write_json(root / STATS_JSON, snapshot["stats"], indent=4)
        info = snap_info
    _check_episode_files(root, rows, float(info.get("fps", 1)))
    _drop_torn_tail(root, rows)
    if n == state.recorded + 1:  # durable just before the kill; its seed is the one being attempted
        state.seeds.append(state.next_seed)
        state.recorded, state.next_seed = n, state.next_seed + 1
    write_json(root / SIDECAR, asdict(state))
    return n


def dataset_card_kwargs(repo_id: str, spec: TaskSpec, state: RecordState, report: RecordReport) -> dict:
    """Our description and tags, as keyword arguments of LeRobot's `create_lerobot_dataset_card`.

    `LeRobotDataset.push_to_hub(**these)` rebuilds the Hub card from them, so a push keeps our text.
    """
    expert = (
        "random-walk driver (smoke-test data, not demonstrations)"
        if state.driver == "random"
        else (f"lerobot_class scripted {spec.name} expert")
    )
    variant_flag = " --variant=" + state.variant if state.variant else ""
    description = f"""Recorded with `lerobot-class record --task={state.task}{variant_flag} --seed={state.seed} \
--dataset.num_episodes={state.recorded}` (lerobot_policy_class), for CLASS (Contrastive Learning via Action Sequence \
Supervision).

- task: {spec.description}
- expert: {expert}
- variant: {state.variant or "none (fixed)"}
- seeds: first seed {state.seed}, {state.recorded + state.dropped} seeds tried, seeds used: {state.seeds}
- episodes: {state.recorded} recorded, {state.dropped} dropped (expert failures)
- expert success rate: {report.success_rate:.1%}
- fps {spec.fps}, at most {state.max_steps} steps per episode; features: {sorted(spec.features)}
"""
    tags = ["CLASS", spec.name, *([state.variant] if state.variant else [])]
    return {"tags": tags, "license": "apache-2.0", "dataset_description": description}


def write_dataset_card(
    root: Path, repo_id: str, spec: TaskSpec, state: RecordState, report: RecordReport
) -> dict:
    """README.md in the dataset root, built by LeRobot's own card function; returns its keyword arguments.

    Built exactly as `LeRobotDataset.push_to_hub` builds the card it uploads (same template, same
    `meta/info.json`), so the local README and the pushed one are the same text.
    """
    from lerobot.datasets import LeRobotDatasetMetadata
    from lerobot.datasets.utils import create_lerobot_dataset_card

    kwargs = dataset_card_kwargs(repo_id, spec, state, report)
    meta = LeRobotDatasetMetadata(repo_id, root=root)
    card = create_lerobot_dataset_card(dataset_info=meta.info, repo_id=repo_id, **kwargs)
    write_text(Path(root) / "README.md", str(card))
    return kwargs
