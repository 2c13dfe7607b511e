"""lerobot_class: CLASS (Contrastive Learning via Action Sequence Supervision) for LeRobot.

Importing the package registers the `class_knn`, `class_diffusion` and `class_mlp` policy types (and the LARS
optimizer) with LeRobot, the `--env.type` names of our simulator variants, and the simulated FetchPush robot
(`--robot.type=fetch_push_sim`) with its scripted expert (`--teleop.type=fetch_push_expert`).
"""

from . import log_filters as _log_filters
from .envs import configs as _env_configs  # noqa: F401  (registers the --env.type names)
from .policies.class_diffusion import ClassDiffusionConfig
from .policies.class_knn import ClassKnnConfig, LarsConfig
from .policies.class_mlp import ClassMlpConfig
from .robots import FetchPushExpertTeleopConfig, FetchPushSimConfig  # --robot.type, --teleop.type (configs)

__all__ = [
    "ClassDiffusionConfig",
    "ClassKnnConfig",
    "ClassMlpConfig",
    "LarsConfig",
    "FetchPushSimConfig",
    "FetchPushExpertTeleopConfig",
]
__version__ = "0.1.0"

_log_filters.install()  # LeRobot's torchcodec fallback as one line (imported before LeRobot parses a config)
