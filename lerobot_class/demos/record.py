"""Record LeRobotDatasets (v3) from scripted experts in the real simulators.

Features, names and fps match the public `lerobot/pusht` and `lerobot/aloha_sim_transfer_cube_*`
datasets, so a policy trained on a recording evaluates in LeRobot's stock `pusht` / `aloha` envs.
Deterministic per seed: episode k of a recording uses the k-th seed tried from `seed` on; an expert
episode that fails is dropped (and counted), never recorded. Each episode is durable (data, video and
episode metadata closed and fsynced) before it is counted, so a recording killed at any moment (even with
SIGKILL) keeps every finished episode, and running the same `record` again drops the torn remains of the
one in flight and resumes. The tasks and their drivers are in `tasks.py`, crash recovery in `recovery.py`, the
dataset card in `card.py`; this module is the recording loop.
"""

from __future__ import annotations

import logging
import os
import signal
from collections.abc import Callable
from concurrent.futures import Future, ThreadPoolExecutor
from dataclasses import asdict
from functools import partial
from pathlib import Path
from typing import Any

import gymnasium as gym
import numpy as np
from tqdm.auto import tqdm

from ..atomic import atomic_folder, clean_abandoned, fsync_dir, fsync_tree, write_json
from .card import RecordReport, write_dataset_card
from .recovery import (
    EPISODES_PARQUET,
    INFO_JSON,
    SIDECAR,
    STATS_JSON,
    TASKS_PARQUET,
    RecordState,
    drop_torn_tail,
    durable_episodes,
    read_state,
    recover_recording,
    snapshot_committed,
)
from .tasks import DRIVERS, Driver, RandomWalkDriver, TaskSpec, get_task

logger = logging.getLogger(__name__)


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
                snapshot_committed(root)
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
                drop_torn_tail(root, durable_episodes(root))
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
    state = read_state(root)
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
        snapshot_committed(root)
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
