"""`--teleop.type=fetch_push_expert`: the config of the scripted FetchPush expert as a teleoperator (light)."""

from __future__ import annotations

from dataclasses import dataclass

from lerobot.teleoperators.config import TeleoperatorConfig

from .config_fetch_push_sim import DEFAULT_SIM_ID


@TeleoperatorConfig.register_subclass("fetch_push_expert")
@dataclass(kw_only=True)
class FetchPushExpertTeleopConfig(TeleoperatorConfig):
    """The scripted expert of `lerobot_class.demos.fetch_expert`, reading the state of a `fetch_push_sim` robot."""

    #: the `--robot.sim_id` of the simulated robot it drives (both default to the same name)
    sim_id: str = DEFAULT_SIM_ID
