"""LeRobot env configs of the project's envs: `lerobot-eval --env.type=<name>` once the plugin is installed.

| `--env.type`       | what                                                                    |
|--------------------|-------------------------------------------------------------------------|
| `pusht_rand_color` | Push-T, per-episode random colours (paper Rand-Color), 96x96            |
| `aloha_fast`       | Aloha (`--env.task`), stock physics and pixels, renders only `top`      |
| `aloha_dyn_cam`    | Aloha transfer cube, top view rotating per step (paper Dyn-Cam)         |
| `fetch_push`       | gymnasium-robotics FetchPush, 96x96 image (the `robotics` extra)        |
| `fetch_push_dyn_cam` | FetchPush, camera moving on a sphere around the table (Dyn-Cam)       |
| `metaworld_fast`   | LeRobot's MetaWorld (`--env.task` list), corner2 rendered at any size    |
| `metaworld_dyn_cam` | the same, corner2 moving on a sphere around the table (Dyn-Cam)        |

Both Aloha types render `top` directly at `--env.observation_height` x `--env.observation_width`
(default 480x640, e.g. 120x160 for CPU runs) and their policy features follow that size;
`--env.shadow_size=0 --env.multisamples=0` drop shadows and anti-aliasing (~4x faster on a CPU).
`fetch_push` takes `--env.multisamples=0` too (no anti-aliasing: ~2x faster frames on a CPU).
"""

from __future__ import annotations

import importlib
from dataclasses import dataclass, field

from lerobot.configs import FeatureType, PolicyFeature
from lerobot.envs.configs import AlohaEnv, EnvConfig, MetaworldEnv, PushtEnv, _make_vec_env_cls
from lerobot.utils.constants import ACTION, OBS_IMAGE, OBS_STATE

_PACKAGE = "lerobot_class.envs.registration"  # importing it registers the gym ids


class _ProjectEnv:
    """Env types whose gym ids the plugin registers (`registration.py`), one id per supported task."""

    @staticmethod
    def gym_ids() -> dict[str, str]:
        raise NotImplementedError

    @property
    def package_name(self) -> str:
        return _PACKAGE

    @property
    def gym_id(self) -> str:
        # LeRobot's async eval workers are fresh forkserver interpreters that call this before gym.make:
        # importing the package here registers the ids there too.
        importlib.import_module(self.package_name)
        ids = self.gym_ids()
        if self.task not in ids:
            raise ValueError(
                f"--env.type={self.type} supports --env.task in {sorted(ids)}, got {self.task!r}."
            )
        return ids[self.task]


@EnvConfig.register_subclass("pusht_rand_color")
@dataclass
class PushtRandColorEnv(_ProjectEnv, PushtEnv):
    observation_height: int = 96
    observation_width: int = 96

    @staticmethod
    def gym_ids() -> dict[str, str]:
        from .registration import PUSHT_RAND_COLOR_ID

        return {"PushT-v0": PUSHT_RAND_COLOR_ID}


@dataclass
class _SizedAloha:
    """Passes LeRobot's `observation_height/width` to the env (stock `aloha` leaves them out of gym_kwargs),
    and the render-only settings a dataset was recorded with (`record --shadow_size/--multisamples`).
    """

    # Shadow map size (None: scaled with the image; 0: no shadows) and anti-aliasing samples (None: the
    # stock 4; 0: none). Both 0 render ~4x faster on a CPU, as a flatter image: use what the data used.
    shadow_size: int | None = None
    multisamples: int | None = None

    @property
    def gym_kwargs(self) -> dict:
        render = {"shadow_size": self.shadow_size, "multisamples": self.multisamples}
        return {
            **super().gym_kwargs,  # type: ignore[misc]
            "observation_height": self.observation_height,  # type: ignore[attr-defined]
            "observation_width": self.observation_width,  # type: ignore[attr-defined]
            **{k: v for k, v in render.items() if v is not None},
        }


@EnvConfig.register_subclass("aloha_fast")
@dataclass
class AlohaFastEnv(_SizedAloha, _ProjectEnv, AlohaEnv):
    """Stock gym_aloha rendering only the camera the policy consumes (top): same physics, ~3x the steps/s.

    At the default 480x640 the pixels equal the stock env's; `observation_height/width` render smaller.
    """

    task: str | None = "AlohaTransferCube-v0"

    @staticmethod
    def gym_ids() -> dict[str, str]:
        from .aloha_fast import FAST_ENV_IDS

        return FAST_ENV_IDS


@EnvConfig.register_subclass("aloha_dyn_cam")
@dataclass
class AlohaDynCamEnv(_SizedAloha, _ProjectEnv, AlohaEnv):
    task: str | None = "AlohaTransferCube-v0"

    @staticmethod
    def gym_ids() -> dict[str, str]:
        from .registration import ALOHA_DYN_CAM_ID

        return {"AlohaTransferCube-v0": ALOHA_DYN_CAM_ID}


@EnvConfig.register_subclass("fetch_push")
@dataclass
class FetchPushEnv(_ProjectEnv, EnvConfig):
    """gymnasium-robotics FetchPush with a 96x96 image."""

    task: str | None = "FetchPush-v4"
    fps: int = 25
    episode_length: int = 50
    features: dict[str, PolicyFeature] = field(
        default_factory=lambda: {
            ACTION: PolicyFeature(type=FeatureType.ACTION, shape=(4,)),
            "agent_pos": PolicyFeature(type=FeatureType.STATE, shape=(5,)),
            "pixels": PolicyFeature(type=FeatureType.VISUAL, shape=(96, 96, 3)),
        }
    )
    features_map: dict[str, str] = field(
        default_factory=lambda: {ACTION: ACTION, "agent_pos": OBS_STATE, "pixels": OBS_IMAGE}
    )

    # Anti-aliasing samples of the camera (None: MuJoCo's 4; 0: none, ~2x faster on a CPU): a render-only
    # setting, so evaluate with the one the data was recorded with (`record --multisamples`).
    multisamples: int | None = None

    @staticmethod
    def gym_ids() -> dict[str, str]:
        return {"FetchPush-v4": "lerobot_class/FetchPushImage-v0"}

    @property
    def gym_kwargs(self) -> dict:
        render = {} if self.multisamples is None else {"multisamples": self.multisamples}
        return {"max_episode_steps": self.episode_length, **render}


@EnvConfig.register_subclass("fetch_push_dyn_cam")
@dataclass
class FetchPushDynCamEnv(FetchPushEnv):
    """FetchPush seen by a camera moving on a sphere around the table (paper Dyn-Cam, Appendix E.1)."""

    @staticmethod
    def gym_ids() -> dict[str, str]:
        return {"FetchPush-v4": "lerobot_class/FetchPushImageDynCam-v0"}


@EnvConfig.register_subclass("metaworld_fast")
@dataclass
class MetaworldFastEnv(MetaworldEnv):
    """LeRobot's `metaworld` env (same tasks, task lists, physics, success and per-task eval results) rendering
    corner2 directly at `observation_height` x `observation_width` (stock 480x480; e.g. 96x96 on a CPU)."""

    task: str = "push-v3"
    # The horizon LeRobot's MetaWorld env really runs (its `_max_episode_steps`; the stock config's 400 is unread).
    episode_length: int = 500
    observation_height: int = 480
    observation_width: int = 480
    # None: the fixed corner2 camera; "dyn_cam": corner2 moving on a sphere around the table (paper Dyn-Cam).
    camera: str | None = None
    # Render-only settings (None: stock; 0: no shadows / no anti-aliasing, ~3x faster on a CPU, flatter look).
    shadow_size: int | None = None
    multisamples: int | None = None

    def __post_init__(self) -> None:
        super().__post_init__()
        shape = (self.observation_height, self.observation_width, 3)
        for key in ("top", "pixels/top"):
            if key in self.features:
                self.features[key] = PolicyFeature(type=FeatureType.VISUAL, shape=shape)

    @property
    def gym_kwargs(self) -> dict:
        render = {"shadow_size": self.shadow_size, "multisamples": self.multisamples}
        return {
            **super().gym_kwargs,
            "observation_height": self.observation_height,
            "observation_width": self.observation_width,
            "episode_length": self.episode_length,
            "camera": self.camera,
            **{k: v for k, v in render.items() if v is not None},
        }

    def create_envs(self, n_envs: int, use_async_envs: bool = False):
        from .metaworld_fast import create_fast_metaworld_envs

        env_cls = _make_vec_env_cls(use_async_envs, n_envs)
        return create_fast_metaworld_envs(self.task, n_envs, self.gym_kwargs, env_cls)


@EnvConfig.register_subclass("metaworld_dyn_cam")
@dataclass
class MetaworldDynCamEnv(MetaworldFastEnv):
    """`metaworld_fast` seen by corner2 moving on a sphere around the table (paper Dyn-Cam, Appendix E)."""

    camera: str | None = "dyn_cam"
