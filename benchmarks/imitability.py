"""The ceiling of a kNN policy: class_knn's retrieval over privileged simulator state instead of images.

For each task, record N demonstrations with the scripted expert (state only, no rendering), then roll out
the kNN policy whose keys are the true simulator state on fresh seeds never used for recording. Retrieval,
weighting and chunk execution are class_knn's own (`lerobot_class.retrieval.knn_action_chunk`, k_nn,
tau_nn, chunk_size / n_action_steps), so this bounds what any encoder can reach on the same demonstrations.

Keys: the state min-max normalised to [-1, 1] over the bank, each dimension mapped onto a circle
(cos, sin of pi/2 * x): every key has the same norm, so cosine similarity is the mean of cos(pi/2 * dx)
over dimensions, a monotone function of the per-dimension distances (an "ideal encoder" of the state).
Chunks: the next chunk_size actions (the episode's last action repeated past its end), min-max normalised,
as in the class_knn bank.

DART (`--dart`): the executed action is the expert's plus Gaussian noise, the recorded label is the
expert's clean action; only for experts that can label any state (the Push-T feedback and smooth experts, Aloha's
open-loop plan cannot).

Push-T's pose-error key (`--key error`, best with `--length-scale 150`): what the smooth expert acts on, in
pixels: the goal centroid minus the block centroid in the block's body axes, the angle error as an arc of
ANGLE_PX px per radian, and the agent in the block's frame. `--length-scale L` maps every dimension onto a
circle of angle x / L (one scale for all, in the task's units) instead of min-max per dimension, so cosine
similarity ranks neighbours by their distance in pixels: min-max made a block turn of one radian count as
much as ~225 px of travel.

FetchPush's relative key (`--tasks fetch_push --key relative`): the block minus the gripper and the goal minus
the block, what the expert acts on; the absolute key lists gripper, block and goal positions.

Mirror twins (`--mirror`, Push-T): the bank also holds every demonstration reflected across the goal's axis
(`lerobot_class.demos.pusht_mirror`, what `lerobot-class mirror` does to a dataset): 2N demonstrations from N
recordings.

    python benchmarks/imitability.py                      # the README table
    python benchmarks/imitability.py --quick              # seconds: a smoke run
    python benchmarks/imitability.py --tasks pusht --pusht-experts feedback --demos 50 --dart 0,4
"""

from __future__ import annotations

import argparse
import time
import warnings
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
import torch

from lerobot_class.retrieval import knn_action_chunk

warnings.filterwarnings("ignore")
FRESH_SEED_OFFSET = 100_000  # evaluation seeds are far from the recording seeds
ANGLE_PX = 100.0  # the pose-error key counts a block turn of 1 rad as 100 px (about the T's size)


# ------------------------------------------------------------------------------------------ tasks
class StateTask:
    """A simulator without rendering: reset(seed) -> key, step(action) -> (key, reward, success)."""

    name: str
    max_steps: int
    reward_scale: float = 1.0  # best reward / reward_scale is reported (in [0, 1])

    def reset(self, seed: int) -> np.ndarray:
        raise NotImplementedError

    def step(self, action: np.ndarray) -> tuple[np.ndarray, float, bool]:
        raise NotImplementedError

    def expert_action(self) -> np.ndarray:
        """The expert's (clean) action in the current state."""
        raise NotImplementedError

    markov_expert = False  # True: the expert can label states it did not reach itself (DART)

    def features(self, keys: np.ndarray) -> np.ndarray:
        """The bank's key features of stored states: the states themselves unless a task's key says otherwise."""
        return keys


class PushTTask(StateTask):
    name, max_steps = "pusht", 300

    def __init__(self, expert: str = "feedback", key: str = "absolute"):
        import gym_pusht  # noqa: F401
        import gymnasium as gym

        self.env = gym.make("gym_pusht/PushT-v0", obs_type="state")
        self.expert_name = expert
        self.markov_expert = expert in ("feedback", "smooth")
        self.name = f"pusht ({expert})" if key == "absolute" else f"pusht ({expert}, {key} key)"
        self.key = key

    @property
    def state(self) -> str:
        """What `_key` stores: the absolute state, or (`relative`, `error`) the block pose + the agent in its
        frame, which `features` maps to the error key."""
        return "absolute" if self.key == "absolute" else "relative"

    def _key(self) -> np.ndarray:
        from lerobot_class.demos.pusht_feedback import read_pusht_state

        agent, pose = read_pusht_state(self.env)
        c, s = np.cos(pose[2]), np.sin(pose[2])
        if self.state == "relative":  # the agent in the block's frame: where it touches, whatever the pose
            d = agent - pose[:2]
            return np.array([*pose[:2], c, s, c * d[0] + s * d[1], -s * d[0] + c * d[1]])
        return np.array([*agent, *pose[:2], c, s])

    def features(self, keys: np.ndarray) -> np.ndarray:
        """The bank's key features of stored states (N, 6): the states themselves, or (`error`) the pose error
        in the block's body axes (px), the angle error x ANGLE_PX and the agent in the block's frame (N, 5)."""
        if self.key != "error":
            return keys
        from lerobot_class.demos.pusht_smooth import body_error

        e_t, e_r = body_error(np.concatenate([keys[:, :2], np.arctan2(keys[:, 3:4], keys[:, 2:3])], axis=1))
        return np.concatenate([e_t, ANGLE_PX * e_r[:, None], keys[:, 4:6]], axis=1)

    def agent_and_angle(self, keys: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """World agent xy (N, 2) and block angle (N,) from stored states of any key mode."""
        if self.state == "relative":  # block xy, cos, sin, agent in the block frame
            c, s, d = keys[:, 2], keys[:, 3], keys[:, 4:6]
            agent = keys[:, :2] + np.stack([c * d[:, 0] - s * d[:, 1], s * d[:, 0] + c * d[:, 1]], 1)
        else:  # agent xy, block xy, cos, sin
            agent, c, s = keys[:, :2], keys[:, 4], keys[:, 5]
        return agent, np.arctan2(s, c)

    def mirror_keys(self, keys: np.ndarray) -> np.ndarray:
        """Stored states (N, 6) of the mirror-twin states (`lerobot_class.demos.pusht_mirror`), any key mode."""
        from lerobot_class.demos.pusht_mirror import mirror_points

        relative = self.state == "relative"
        c, s = keys[:, 2 if relative else 4], keys[:, 3 if relative else 5]
        turned = np.stack([s, c], 1)  # cos, sin of pi/2 - theta
        if relative:  # block xy, cos, sin, agent (u, v) in the block frame -> (-u, v)
            return np.concatenate([mirror_points(keys[:, :2]), turned, -keys[:, 4:5], keys[:, 5:6]], 1)
        return np.concatenate([mirror_points(keys[:, :2]), mirror_points(keys[:, 2:4]), turned], 1)

    def chunk_frame(self, mode: str) -> ChunkFrame | None:
        """`agent`: targets relative to the agent; `block`: that, turned into the block's frame; else None."""
        if mode == "absolute":
            return None

        def frame(keys: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
            agent, angle = self.agent_and_angle(keys)
            if mode == "agent":
                return agent, np.broadcast_to(np.eye(2), (len(keys), 2, 2))
            c, s = np.cos(angle), np.sin(angle)
            return agent, np.stack([np.stack([c, -s], -1), np.stack([s, c], -1)], -2)

        return frame

    def reset(self, seed: int) -> np.ndarray:
        self.env.reset(seed=seed)
        if self.markov_expert:
            from lerobot_class.demos.tasks import pusht_state_expert

            self.expert = pusht_state_expert(self.expert_name)
        else:
            from lerobot_class.demos.pusht_expert import PushTExpert

            self.expert = PushTExpert(self.env)
            self.expert.reset()
        return self._key()

    def step(self, action: np.ndarray) -> tuple[np.ndarray, float, bool]:
        _, _, _, _, info = self.env.step(np.asarray(action, dtype=np.float32))
        return self._key(), float(info["coverage"]), bool(info["is_success"])

    def expert_action(self) -> np.ndarray:
        if self.markov_expert:
            from lerobot_class.demos.pusht_feedback import read_pusht_state

            return self.expert.target(*read_pusht_state(self.env))
        return np.asarray(self.expert.act(), dtype=np.float64)


class AlohaTask(StateTask):
    """gym_aloha's joint-space transfer-cube physics without cameras; key = 14 joints + cube xyz."""

    name, max_steps, reward_scale = "aloha_transfer_cube", 400, 4.0

    def __init__(self):
        from dm_control import mujoco
        from dm_control.rl import control
        from gym_aloha.constants import ASSETS_DIR, DT
        from gym_aloha.tasks.sim import TransferCubeTask

        class _NoCameras(TransferCubeTask):
            def get_observation(self, physics):
                return {"qpos": self.get_qpos(physics)}

        physics = mujoco.Physics.from_xml_path(str(ASSETS_DIR / "bimanual_viperx_transfer_cube.xml"))
        self.env = control.Environment(
            physics, _NoCameras(), float("inf"), control_timestep=DT, n_sub_steps=None, flat_observation=False
        )

    def _key(self, qpos: np.ndarray) -> np.ndarray:
        cube = self.env.physics.named.data.qpos["red_box_joint"][:3]
        return np.concatenate([qpos, cube])

    def reset(self, seed: int) -> np.ndarray:
        from gym_aloha.tasks.sim import BOX_POSE
        from gym_aloha.utils import sample_box_pose

        from lerobot_class.demos.aloha_expert import plan_transfer_cube

        BOX_POSE[0] = sample_box_pose(seed)
        self.plan = plan_transfer_cube(seed) if self._need_plan else None
        self.t = 0
        return self._key(self.env.reset().observation["qpos"])

    _need_plan = True

    def step(self, action: np.ndarray) -> tuple[np.ndarray, float, bool]:
        ts = self.env.step(np.asarray(action, dtype=np.float64))
        self.t += 1
        return self._key(ts.observation["qpos"]), float(ts.reward), ts.reward == 4

    def expert_action(self) -> np.ndarray:
        acts = self.plan.joint_actions
        return np.asarray(acts[min(self.t, len(acts) - 1)], dtype=np.float64)


class FetchPushTask(StateTask):
    """gymnasium-robotics FetchPush-v4 without rendering; stored state = gripper xyz, block xyz, goal xy.

    `key="relative"`: what the expert acts on, the block minus the gripper (xyz) and the goal minus the block
    (xy), in metres; a kNN over it matches neighbours wherever on the table they were.
    """

    name, max_steps = "fetch_push", 50
    markov_expert = True

    def __init__(self, key: str = "absolute"):
        if key not in ("absolute", "relative"):
            raise ValueError(f"FetchPush keys: absolute or relative, got {key!r}.")
        self.key = key
        self.name = "fetch_push" if key == "absolute" else "fetch_push (relative key)"
        import gymnasium as gym

        from lerobot_class.demos.fetch_expert import FetchPushExpert
        from lerobot_class.envs.fetch import TASK_ID, import_robotics

        import_robotics()
        self.env = gym.make(TASK_ID, max_episode_steps=self.max_steps)
        self.expert = FetchPushExpert()

    def _key(self, obs: dict) -> np.ndarray:
        return np.concatenate([obs["observation"][:6], obs["desired_goal"][:2]])

    def features(self, keys: np.ndarray) -> np.ndarray:
        if self.key == "absolute":
            return keys
        return np.concatenate([keys[:, 3:6] - keys[:, 0:3], keys[:, 6:8] - keys[:, 3:5]], axis=1)

    def reset(self, seed: int) -> np.ndarray:
        obs, _ = self.env.reset(seed=seed)
        self.expert.reset(self.env)
        return self._key(obs)

    def step(self, action: np.ndarray) -> tuple[np.ndarray, float, bool]:
        obs, _, _, _, info = self.env.step(np.asarray(action, dtype=np.float32))
        success = bool(info["is_success"])
        return self._key(obs), float(success), success

    def expert_action(self) -> np.ndarray:
        return np.asarray(self.expert.act(self.env), dtype=np.float64)


class MetaWorldTask(StateTask):
    """LeRobot's MetaWorld tasks without rendering; one bank over all of them. Key: MetaWorld's 39-D state (hand,
    gripper, object poses, the previous frame's, goal) and a one-hot of the task (the scene tells the image
    methods which task they are in). Episode seed s runs task s % n, as the recorder does; `eval_task` pins one.
    The expert is MetaWorld's scripted policy of the task (a function of the state: it labels any state).
    """

    name, max_steps = "metaworld", 500
    markov_expert = True

    def __init__(self, tasks: str):
        from lerobot_class.envs.metaworld_fast import FastMetaworldEnv, resolve_tasks

        self.tasks = resolve_tasks(tasks.removeprefix("metaworld/"))
        self.name = "metaworld/" + ",".join(self.tasks)
        self.envs = [FastMetaworldEnv(t) for t in self.tasks]
        for env in self.envs:
            env._ensure_env()  # LeRobot's MT1 setup; only its physics is stepped here (no frame is rendered)
        self.eval_task: str | None = None
        self.index, self.obs = 0, np.zeros(39)

    def _key(self) -> np.ndarray:
        return np.concatenate([self.obs, np.eye(len(self.tasks))[self.index]])

    def reset(self, seed: int) -> np.ndarray:
        self.index = self.tasks.index(self.eval_task) if self.eval_task else seed % len(self.tasks)
        sim = self.envs[self.index]._env
        sim.seed(seed)  # as LeRobot's MetaworldEnv.reset seeds it
        self.obs, _ = sim.reset(seed=seed)
        return self._key()

    def step(self, action: np.ndarray) -> tuple[np.ndarray, float, bool]:
        action = np.clip(np.asarray(action, dtype=np.float64), -1.0, 1.0)
        self.obs, _, _, _, info = self.envs[self.index]._env.step(action)
        success = bool(info.get("success", 0))
        return self._key(), float(success), success

    def expert_action(self) -> np.ndarray:
        return np.asarray(self.envs[self.index].expert_policy.get_action(self.obs), dtype=np.float64)


def make_task(name: str, expert: str | None = None, key: str = "absolute") -> StateTask:
    if name.startswith("metaworld/"):
        return MetaWorldTask(name)
    if name == "pusht":
        return PushTTask(expert or "feedback", key=key)
    if name == "aloha_transfer_cube":
        return AlohaTask()
    if name == "fetch_push":
        return FetchPushTask(key)
    raise ValueError(f"Unknown task {name!r}; valid: pusht, aloha_transfer_cube, fetch_push.")


# -------------------------------------------------------------------------------------- recording
@dataclass
class Demos:
    keys: list[np.ndarray]  # per episode (T, D)
    actions: list[np.ndarray]  # per episode (T, A): the expert's clean labels
    tried: int
    seconds: float

    @property
    def expert_success(self) -> float:
        return len(self.keys) / max(self.tried, 1)

    def with_mirror_twins(self, task: PushTTask) -> Demos:
        """Each demonstration followed by its Push-T mirror twin (the same `tried`: nothing new was recorded)."""
        from lerobot_class.demos.pusht_mirror import mirror_points

        keys, actions = [], []
        for k, a in zip(self.keys, self.actions, strict=True):
            keys += [k, task.mirror_keys(k)]
            actions += [a, mirror_points(a)]
        return Demos(keys, actions, self.tried, self.seconds)


def record_demos(task: StateTask, n: int, dart: float, seed: int = 0, max_tries: int | None = None) -> Demos:
    """The first n successful expert episodes from `seed` on (failures are dropped, as the recorder does)."""
    rng = np.random.default_rng(seed)
    keys, actions, tried, t0 = [], [], 0, time.perf_counter()
    s = seed
    max_tries = max_tries or 3 * n + 10
    while len(keys) < n and tried < max_tries:
        key = task.reset(s)
        ep_keys, ep_actions, success = [], [], False
        for _ in range(task.max_steps):
            clean = task.expert_action()
            executed = clean + rng.normal(0.0, dart, size=clean.shape) if dart > 0 else clean
            ep_keys.append(key)
            ep_actions.append(clean)
            key, _, success = task.step(executed)
            if success:
                break
        tried += 1
        s += 1
        if success:
            keys.append(np.array(ep_keys))
            actions.append(np.array(ep_actions))
    return Demos(keys, actions, tried, time.perf_counter() - t0)


# ---------------------------------------------------------------------------------------- the bank
def _minmax(x: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    lo, hi = x.min(0), x.max(0)
    return lo, np.where(hi - lo > 1e-12, hi - lo, 1.0)


def circle_keys(x: np.ndarray, lo: np.ndarray, span: np.ndarray) -> np.ndarray:
    """State -> [-1, 1] (min-max) -> each dimension onto a circle; all keys share one norm."""
    z = np.clip(2.0 * (x - lo) / span - 1.0, -1.5, 1.5) * (np.pi / 2)
    return np.concatenate([np.cos(z), np.sin(z)], axis=-1)


def scaled_circle_keys(x: np.ndarray, length: float) -> np.ndarray:
    """Each dimension onto a circle at angle x / length: one scale for all dimensions, in the state's units.

    Cosine similarity is then the mean of cos(dx / length), which ranks neighbours like the Euclidean
    distance while dx << length (and stays one-to-one while a dimension's range is under 2 pi length).
    """
    z = x / length
    return np.concatenate([np.cos(z), np.sin(z)], axis=-1)


def action_chunks(actions: list[np.ndarray], chunk: int) -> np.ndarray:
    """(N, chunk, A): each frame's next `chunk` actions, the episode's last action repeated past its end."""
    out = []
    for a in actions:
        idx = np.minimum(np.arange(len(a))[:, None] + np.arange(chunk)[None], len(a) - 1)
        out.append(a[idx])
    return np.concatenate(out)


ChunkFrame = Callable[
    [np.ndarray], tuple[np.ndarray, np.ndarray]
]  # states (N, D) -> origins (N, A), R (N, A, A)


@dataclass
class OracleBank:
    keys: torch.Tensor
    chunks: torch.Tensor  # normalised to [-1, 1]
    key_lo: np.ndarray
    key_span: np.ndarray
    act_lo: np.ndarray
    act_span: np.ndarray
    frame: ChunkFrame | None = (
        None  # chunks stored as R^T (a - origin) of their frame, mapped back when acting
    )
    features: Callable[[np.ndarray], np.ndarray] | None = None  # stored states -> key features
    length_scale: float | None = None  # None: min-max circle keys; else `scaled_circle_keys`

    def embed(self, states: np.ndarray) -> np.ndarray:
        """Stored states (N, D) -> unit-norm-equal keys, as the bank was built."""
        return self._circle(self.features(states) if self.features is not None else states)

    def _circle(self, x: np.ndarray) -> np.ndarray:
        if self.length_scale is not None:
            return scaled_circle_keys(x, self.length_scale)
        return circle_keys(x, self.key_lo, self.key_span)

    @classmethod
    def build(
        cls,
        demos: Demos,
        chunk: int,
        frame: ChunkFrame | None = None,
        features: Callable[[np.ndarray], np.ndarray] | None = None,
        length_scale: float | None = None,
    ) -> OracleBank:
        states = np.concatenate(demos.keys)
        x = features(states) if features is not None else states
        key_lo, key_span = _minmax(x)
        raw = action_chunks(demos.actions, chunk)
        if frame is not None:
            origin, rot = frame(states)
            raw = np.einsum("nji,ncj->nci", rot, raw - origin[:, None])
        act_lo, act_span = _minmax(raw.reshape(-1, raw.shape[-1]))
        chunks = 2.0 * (raw - act_lo) / act_span - 1.0
        bank = cls(
            torch.empty(0), torch.from_numpy(chunks), key_lo, key_span, act_lo, act_span, frame, features,
            length_scale,
        )  # fmt: skip
        bank.keys = torch.from_numpy(bank._circle(x))
        return bank

    def act(self, state: np.ndarray, k: int, tau: float) -> np.ndarray:
        """class_knn's retrieval on the state key; returns the unnormalised chunk (T, A)."""
        query = torch.from_numpy(self.embed(state[None]))
        chunk = knn_action_chunk(query, self.keys, self.chunks, k, tau)[0].numpy()
        chunk = (chunk + 1.0) / 2.0 * self.act_span + self.act_lo
        if self.frame is not None:
            origin, rot = self.frame(state[None])
            chunk = origin[0] + chunk @ rot[0].T
        return chunk


def evaluate_oracle(
    task: StateTask,
    bank: OracleBank,
    episodes: int,
    k: int,
    tau: float,
    n_action_steps: int,
    first_seed: int = FRESH_SEED_OFFSET,
) -> tuple[float, float]:
    """(success rate, mean per-episode best reward / reward_scale) on fresh seeds first_seed, first_seed + 1, ..."""
    task._need_plan = False  # the oracle never asks the expert
    successes, best = 0, []
    try:
        for e in range(episodes):
            key = task.reset(first_seed + e)
            top, success, t = 0.0, False, 0
            while t < task.max_steps and not success:
                for action in bank.act(key, k, tau)[:n_action_steps]:
                    key, reward, success = task.step(action)
                    top, t = max(top, reward), t + 1
                    if success or t >= task.max_steps:
                        break
            successes += success
            best.append(top / task.reward_scale)
    finally:
        task._need_plan = True
    return successes / episodes, float(np.mean(best))


# -------------------------------------------------------------------------------------------- main
DEFAULT_DEMOS = {"pusht": (12, 50, 206), "aloha_transfer_cube": (25, 50, 100), "fetch_push": (25, 50, 100)}


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--tasks", default="pusht,aloha_transfer_cube,fetch_push")
    p.add_argument("--pusht-experts", default="smooth,feedback,planner")
    p.add_argument("--demos", default=None, help="comma list of N (default: per task)")
    p.add_argument("--dart", default="0", help="comma list of executed-action noise std (task units)")
    p.add_argument("--eval-episodes", type=int, default=50)
    p.add_argument("--k", type=int, default=64)
    p.add_argument("--tau", type=float, default=0.01)
    p.add_argument("--chunk", type=int, default=16)
    p.add_argument("--n-action-steps", type=int, default=16)
    p.add_argument("--quick", action="store_true", help="a seconds-long smoke run")
    p.add_argument("--key", default="absolute", choices=("absolute", "relative", "error"),
                   help="Push-T key: absolute state, the block pose + the agent in the block's frame, or the "
                        "block's pose error in its own axes + the agent in the block's frame; FetchPush "
                        "(absolute or relative): block - gripper xyz and goal - block xy")  # fmt: skip
    p.add_argument("--length-scale", type=float, default=None,
                   help="keys on circles of angle x / L (task units, e.g. 150 px) instead of min-max")  # fmt: skip
    p.add_argument("--chunks", default="absolute", choices=("absolute", "agent", "block"),
                   help="Push-T chunks: absolute targets, relative to the agent, or that in the block's frame")  # fmt: skip
    p.add_argument("--mirror", action="store_true",
                   help="Push-T: the bank also holds each demonstration's mirror twin (2N demonstrations)")  # fmt: skip
    args = p.parse_args()
    torch.set_num_threads(1)
    darts = [float(x) for x in args.dart.split(",")]
    rows = []
    print(
        "| task (expert) | demos | DART std | expert success | record s | oracle-kNN success | mean best reward |"
    )
    print("|---|---:|---:|---:|---:|---:|---:|")
    for task_name in args.tasks.split(","):
        experts = args.pusht_experts.split(",") if task_name == "pusht" else [None]
        sizes = (
            [int(x) for x in args.demos.split(",")]
            if args.demos
            else list(DEFAULT_DEMOS.get(task_name, (25,)))
        )
        if args.quick:
            sizes, episodes = [2], 2
        else:
            episodes = args.eval_episodes
        for expert in experts:
            task = make_task(task_name, expert, args.key)
            frame = task.chunk_frame(args.chunks) if isinstance(task, PushTTask) else None
            for dart in darts:
                if dart > 0 and not task.markov_expert:
                    continue
                demos = record_demos(task, max(sizes), dart)
                for n in sizes:
                    sub = Demos(demos.keys[:n], demos.actions[:n], demos.tried, demos.seconds)
                    if args.mirror and isinstance(task, PushTTask):
                        sub = sub.with_mirror_twins(task)
                    bank = OracleBank.build(sub, args.chunk, frame, task.features, args.length_scale)
                    success, reward = evaluate_oracle(
                        task, bank, episodes, args.k, args.tau, args.n_action_steps
                    )
                    row = (
                        task.name
                        + (" + mirror twins" if args.mirror and isinstance(task, PushTTask) else ""),
                        len(sub.keys),
                        dart,
                        demos.expert_success,
                        demos.seconds,
                        success,
                        reward,
                    )
                    rows.append(row)
                    print(
                        f"| {row[0]} | {row[1]} | {row[2]:g} | {row[3]:.0%} | {row[4]:.0f} | {row[5]:.0%} | "
                        f"{row[6]:.3f} |",
                        flush=True,
                    )
    print(
        f"\nk_nn={args.k}, tau_nn={args.tau}, chunk={args.chunk}, n_action_steps={args.n_action_steps}, "
        f"Push-T key {args.key}, chunks {args.chunks}, "
        f"keys {'min-max' if args.length_scale is None else f'on one length scale {args.length_scale:g}'}, "
        f"{episodes} fresh evaluation seeds from {FRESH_SEED_OFFSET}; expert success over the seeds tried."
    )


if __name__ == "__main__":
    main()
