"""The FetchPush simulator as a LeRobot `Robot`: `lerobot-rollout` and `lerobot-record` drive it as a real arm.

Why: deploying class_knn the LeRobot way (`lerobot-rollout --robot.type=...`) and recording demonstrations
with LeRobot's own recorder, on a machine without an arm. The simulator is the project's FetchPush image env
(`lerobot_class.envs.fetch`), so frames, state and actions are those of the project's recordings.

Features follow LeRobot's hardware naming, which `lerobot-rollout` relies on: a camera `<camera_key>` ->
`observation.images.<camera_key>`, scalar state `grip_x.pos` ... -> `observation.state`, scalar actions
`dx.vel` ... -> `action` (the rollout keeps only `.pos` / `.vel` scalars). Shapes, dtypes and the order of the
values are those of `FETCH_FEATURES` (the recorder's); a policy trained on the recorder's datasets (image key
`observation.image`) is deployed with `--rename_map='{"observation.images.front": "observation.image"}'`.

Episodes: LeRobot's loops know no episode ends (they run for wall-clock seconds), so the robot keeps its own:
episode `i` since connect is the env reset with `config.seed + i` (lerobot-eval's seeding) and lasts
`episode_steps` actions. It then starts the next one at once (`auto_reset=True`), or holds its final state,
ignoring actions, until LeRobot's between-episode "return to initial position" (a `send_action` of the
observation's `.pos` keys), which starts the next seed (`auto_reset=False`: one dataset episode = one simulator
episode). Every finished episode is logged with its success, kept in `episode_results` and, with
`results_path`, appended to a JSON-lines file: LeRobot records no success of its own.
"""

from __future__ import annotations

import json
import logging
from typing import Any

import numpy as np
from lerobot.robots.robot import Robot
from lerobot.utils.decorators import check_if_already_connected, check_if_not_connected

from ..envs.fetch import ACTION_NAMES, STATE_NAMES, make_fetch_env
from .config_fetch_push_sim import FetchPushSimConfig

logger = logging.getLogger(__name__)

STATE_KEYS = [f"{name}.pos" for name in STATE_NAMES]
ACTION_KEYS = [f"{name}.vel" for name in ACTION_NAMES]  # end-effector / gripper deltas per step

# Connected simulators by `sim_id`: how `FetchPushExpertTeleop` reaches the state of the robot it drives.
# LeRobot builds the robot and the teleoperator separately from their configs and hands neither to the
# other, so a name shared by both configs (default: the same) is the one link that needs no LeRobot change.
_CONNECTED: dict[str, FetchPushSim] = {}


def connected_sim(sim_id: str) -> FetchPushSim:
    """The connected `FetchPushSim` registered under `sim_id` (raises if none is connected)."""
    sim = _CONNECTED.get(sim_id)
    if sim is None:
        raise RuntimeError(
            f"No connected fetch_push_sim robot with sim_id={sim_id!r} in this process "
            f"(connected: {sorted(_CONNECTED)}): the expert teleoperator drives a simulated robot only."
        )
    return sim


class FetchPushSim(Robot):
    """FetchPush in MuJoCo, seeded episode by episode; see the module docstring for features and episodes."""

    config_class = FetchPushSimConfig
    name = "fetch_push_sim"

    def __init__(self, config: FetchPushSimConfig):
        super().__init__(config)
        self.config = config
        self.env = None
        self.episode_index = 0  # episodes started since connect: the current one's seed is seed + index
        self.episode_step = 0
        self.is_success = False  # whether the current episode has reached the goal
        self.episode_done = False  # the current episode is over and (auto_reset=False) held
        self.episode_results: list[dict[str, Any]] = []
        self._obs: dict[str, np.ndarray] | None = None

    @property
    def observation_features(self) -> dict[str, type | tuple]:
        size = self.config.image_size
        return {**dict.fromkeys(STATE_KEYS, float), self.config.camera_key: (size, size, 3)}

    @property
    def action_features(self) -> dict[str, type]:
        return dict.fromkeys(ACTION_KEYS, float)

    @property
    def cameras(self) -> dict[str, str]:
        """The simulated camera (LeRobot sizes its image-writer threads by `len(robot.cameras)`)."""
        return {self.config.camera_key: "mujoco"}

    @property
    def is_connected(self) -> bool:
        return self.env is not None

    @property
    def is_calibrated(self) -> bool:
        return True

    @property
    def seed(self) -> int:
        """The reset seed of the current episode."""
        return self.config.seed + self.episode_index

    @check_if_already_connected
    def connect(self, calibrate: bool = True) -> None:
        """Make the env and reset it with `config.seed` (episode 0)."""
        if self.config.sim_id in _CONNECTED:
            raise RuntimeError(f"A fetch_push_sim with sim_id={self.config.sim_id!r} is already connected")
        render = {} if self.config.multisamples is None else {"multisamples": self.config.multisamples}
        self.env = make_fetch_env(
            variant=self.config.variant,
            image_size=self.config.image_size,
            max_episode_steps=self.config.episode_steps,
            **render,
        )
        self.episode_index, self.episode_results = 0, []
        self._begin_episode()
        _CONNECTED[self.config.sim_id] = self
        self.configure()
        logger.info("%s connected (seed %d, variant %s)", self, self.config.seed, self.config.variant)

    def calibrate(self) -> None:
        """Nothing to calibrate in simulation."""

    def configure(self) -> None:
        """Nothing to configure in simulation."""

    def _begin_episode(self) -> None:
        obs, _ = self.env.reset(seed=self.seed)
        self._obs = obs
        self.episode_step, self.is_success, self.episode_done = 0, False, False

    def _finish_episode(self, complete: bool) -> None:
        result = {
            "episode": self.episode_index,
            "seed": self.seed,
            "success": self.is_success,
            "steps": self.episode_step,
            "complete": complete,
        }
        self.episode_results.append(result)
        logger.info(
            "fetch_push_sim episode %d (seed %d): success=%s after %d steps%s",
            self.episode_index,
            self.seed,
            self.is_success,
            self.episode_step,
            "" if complete else " (cut short)",
        )
        if self.config.results_path is not None:
            self.config.results_path.parent.mkdir(parents=True, exist_ok=True)
            with open(self.config.results_path, "a") as f:
                f.write(json.dumps(result) + "\n")
        self.episode_done = True

    def _next_episode(self) -> None:
        self.episode_index += 1
        self._begin_episode()

    @check_if_not_connected
    def get_observation(self) -> dict[str, Any]:
        obs = self._obs
        state = {key: float(v) for key, v in zip(STATE_KEYS, obs["agent_pos"], strict=True)}
        return {**state, self.config.camera_key: obs["pixels"]}

    @check_if_not_connected
    def send_action(self, action: dict[str, Any]) -> dict[str, Any]:
        """Step the simulator once with the `.vel` action (clipped to [-1, 1]); see the module docstring for
        episode ends and the `.pos` "return to initial position" command."""
        if set(ACTION_KEYS) <= set(action):
            values = np.clip(np.array([action[k] for k in ACTION_KEYS], dtype=np.float32), -1.0, 1.0)
            sent = {k: float(v) for k, v in zip(ACTION_KEYS, values, strict=True)}
            if self.episode_done:  # held until the next episode starts: the arm does not move
                return sent
            self._obs, _, terminated, truncated, info = self.env.step(values)
            self.episode_step += 1
            self.is_success = self.is_success or bool(info.get("is_success", False))
            ended = terminated or truncated or self.episode_step >= self.config.episode_steps
            if ended or (self.config.end_on_success and self.is_success):
                self._finish_episode(complete=True)
                if self.config.auto_reset:
                    self._next_episode()
            return sent
        if action and set(action) <= set(STATE_KEYS):
            # LeRobot's "return to initial position": in simulation, the start of the next seeded episode.
            if self.episode_step > 0:
                if not self.episode_done:
                    self._finish_episode(complete=False)
                self._next_episode()
            return dict(action)
        raise ValueError(f"Unexpected action keys {sorted(action)}; expected {ACTION_KEYS}")

    @check_if_not_connected
    def disconnect(self) -> None:
        """Close the env; an episode in progress is recorded as cut short."""
        if self.episode_step > 0 and not self.episode_done:
            self._finish_episode(complete=False)
        _CONNECTED.pop(self.config.sim_id, None)
        self.env.close()
        self.env = None
        logger.info("%s disconnected", self)
