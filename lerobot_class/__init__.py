"""lerobot_class: CLASS (Contrastive Learning via Action Sequence Supervision) for LeRobot.

Importing the package registers the `class_knn` and `class_diffusion` policy types (and the LARS optimizer) with LeRobot.
"""

from .configuration_class_knn import ClassKnnConfig, LarsConfig
from .envs import configs as _env_configs  # noqa: F401  (registers the --env.type names)

try:  # CLASS-DP needs LeRobot's diffusion extra (diffusers)
    from .configuration_class_diffusion import ClassDiffusionConfig
except ImportError:  # pragma: no cover
    ClassDiffusionConfig = None

__all__ = ["ClassDiffusionConfig", "ClassKnnConfig", "LarsConfig"]
__version__ = "0.1.0"
