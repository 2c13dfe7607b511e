"""The scripted FetchPush expert as a LeRobot `Teleoperator`: `lerobot-record` records its demonstrations.

Why: the project's recorder (`lerobot-class record`) and LeRobot's (`lerobot-record --robot.type=fetch_push_sim
--teleop.type=fetch_push_expert`) then record the same expert, the second through LeRobot's own loop, features
and dataset writer, as a real-arm user would.

The expert acts on the simulator state (gripper, block, goal), which a teleoperator is never handed: it finds
the connected `fetch_push_sim` robot of this process by the `sim_id` both configs share (see
`fetch_push_sim._CONNECTED`), looked up at every `get_action`, since `lerobot-record` connects the teleoperator
before the robot.
"""

from __future__ import annotations

import logging
from typing import Any

from lerobot.teleoperators.teleoperator import Teleoperator
from lerobot.utils.decorators import check_if_already_connected, check_if_not_connected

from ..demos.fetch_expert import FetchPushExpert
from .config_expert_teleop import FetchPushExpertTeleopConfig
from .fetch_push_sim import ACTION_KEYS, connected_sim

logger = logging.getLogger(__name__)


class FetchPushExpertTeleop(Teleoperator):
    """`FetchPushExpert` reading the `fetch_push_sim` robot named by `config.sim_id`; restarts per episode."""

    config_class = FetchPushExpertTeleopConfig
    name = "fetch_push_expert"

    def __init__(self, config: FetchPushExpertTeleopConfig):
        super().__init__(config)
        self.config = config
        self._connected = False
        self._expert = FetchPushExpert()
        self._episode: tuple[int, int] | None = None  # (robot object id, episode index) the expert is in

    @property
    def action_features(self) -> dict[str, type]:
        return dict.fromkeys(ACTION_KEYS, float)

    @property
    def feedback_features(self) -> dict:
        return {}

    @property
    def is_connected(self) -> bool:
        return self._connected

    @property
    def is_calibrated(self) -> bool:
        return True

    @check_if_already_connected
    def connect(self, calibrate: bool = True) -> None:
        """Nothing to open: the simulator is found at the first `get_action` (the robot may connect later)."""
        self._connected = True

    def calibrate(self) -> None:
        """Nothing to calibrate."""

    def configure(self) -> None:
        """Nothing to configure."""

    @check_if_not_connected
    def get_action(self) -> dict[str, Any]:
        """The expert's action for the simulator's current state (its phase restarts with each episode)."""
        sim = connected_sim(self.config.sim_id)
        episode = (id(sim), sim.episode_index)
        if episode != self._episode:
            self._expert.reset(sim.env)
            self._episode = episode
        action = self._expert.act(sim.env)
        return {key: float(v) for key, v in zip(ACTION_KEYS, action, strict=True)}

    def send_feedback(self, feedback: dict[str, Any]) -> None:
        """The expert takes no feedback."""

    @check_if_not_connected
    def disconnect(self) -> None:
        self._connected = False
