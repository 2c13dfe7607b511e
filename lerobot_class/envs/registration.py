"""Gymnasium ids of the project's envs (imported by LeRobot's env factory through `package_name`)."""

from __future__ import annotations

from typing import Any

import gymnasium as gym

from .fetch import register_fetch_envs

PUSHT_RAND_COLOR_ID = "lerobot_class/PushTRandColor-v0"
ALOHA_DYN_CAM_ID = "lerobot_class/AlohaTransferCubeDynCam-v0"
METAWORLD_FAST_ID = "lerobot_class/MetaworldFast-v0"  # kwargs: task="push-v3", observation_height, ...
METAWORLD_DYN_CAM_ID = "lerobot_class/MetaworldDynCam-v0"


def make_pusht_rand_color(**kwargs: Any) -> gym.Env:
    import gym_pusht  # noqa: F401

    from .variants import PushTRandColor

    kwargs.setdefault("obs_type", "pixels_agent_pos")
    return PushTRandColor(gym.make("gym_pusht/PushT-v0", **kwargs))


def make_aloha_dyn_cam(**kwargs: Any) -> gym.Env:
    from .aloha_fast import make_aloha_env
    from .variants import RotatingCamera

    obs_type = kwargs.pop("obs_type", "pixels_agent_pos")
    return RotatingCamera(
        make_aloha_env("AlohaTransferCube-v0", cameras=("top",), obs_type=obs_type, **kwargs)
    )


def register_envs() -> None:
    """Register every project env id (idempotent)."""
    from .aloha_fast import register_fast_aloha_envs

    register_fast_aloha_envs()
    for env_id, entry in (
        (PUSHT_RAND_COLOR_ID, make_pusht_rand_color),
        (ALOHA_DYN_CAM_ID, make_aloha_dyn_cam),
    ):
        if env_id not in gym.registry:
            gym.register(id=env_id, entry_point=entry)
    for env_id, camera in ((METAWORLD_FAST_ID, None), (METAWORLD_DYN_CAM_ID, "dyn_cam")):
        if env_id not in gym.registry:  # metaworld itself is imported only when one is made
            gym.register(
                id=env_id,
                entry_point="lerobot_class.envs.metaworld_fast:make_metaworld_env",
                kwargs={"camera": camera},
                disable_env_checker=True,
                order_enforce=False,
            )
    register_fetch_envs()  # gymnasium-robotics itself is imported only when a Fetch env is made


register_envs()
