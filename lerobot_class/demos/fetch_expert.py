"""The scripted FetchPush expert and the LeRobot features of a FetchPush recording.

The expert reads the simulator state (gripper, block, goal) from `env.unwrapped`, never the pixels, so the same
expert drives the image env of `lerobot_class.envs.fetch` and the state-only env of the imitability benchmark.
"""

from __future__ import annotations

import gymnasium as gym
import numpy as np

from ..envs.fetch import ACTION_NAMES, IMAGE_SIZE, STATE_NAMES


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


def fetch_frame(obs: dict, action: np.ndarray) -> dict[str, np.ndarray]:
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
