"""LeRobot env configs of the project's envs: `lerobot-eval --env.type=<name>` once the plugin is installed.

| `--env.type`       | what                                                                    |
|--------------------|-------------------------------------------------------------------------|
| `pusht_rand_color` | Push-T, per-episode random colours (paper Rand-Color), 96x96            |
| `aloha_fast`       | Aloha (`--env.task`), stock physics and pixels, renders only `top`      |
| `aloha_dyn_cam`    | Aloha transfer cube, top view rotating per step (paper Dyn-Cam)         |
"""

from __future__ import annotations

from dataclasses import dataclass

from lerobot.envs.configs import AlohaEnv, EnvConfig, PushtEnv

_PACKAGE = "lerobot_class.envs.registration"  # importing it registers the gym ids


@EnvConfig.register_subclass("pusht_rand_color")
@dataclass
class PushtRandColorEnv(PushtEnv):
    observation_height: int = 96
    observation_width: int = 96

    @property
    def package_name(self) -> str:
        return _PACKAGE

    @property
    def gym_id(self) -> str:
        from .registration import PUSHT_RAND_COLOR_ID

        return PUSHT_RAND_COLOR_ID


@EnvConfig.register_subclass("aloha_fast")
@dataclass
class AlohaFastEnv(AlohaEnv):
    """Stock gym_aloha rendering only the camera the policy consumes (top): same pixels, ~3x the steps/s."""

    task: str | None = "AlohaTransferCube-v0"

    @property
    def package_name(self) -> str:
        return _PACKAGE

    @property
    def gym_id(self) -> str:
        from .aloha_fast import FAST_ENV_IDS

        if self.task not in FAST_ENV_IDS:
            raise ValueError(f"aloha_fast supports --env.task in {sorted(FAST_ENV_IDS)}, got {self.task!r}.")
        return FAST_ENV_IDS[self.task]


@EnvConfig.register_subclass("aloha_dyn_cam")
@dataclass
class AlohaDynCamEnv(AlohaEnv):
    task: str | None = "AlohaTransferCube-v0"

    @property
    def package_name(self) -> str:
        return _PACKAGE

    @property
    def gym_id(self) -> str:
        from .registration import ALOHA_DYN_CAM_ID

        if self.task != "AlohaTransferCube-v0":
            raise ValueError(f"aloha_dyn_cam supports only AlohaTransferCube-v0, got {self.task!r}.")
        return ALOHA_DYN_CAM_ID
