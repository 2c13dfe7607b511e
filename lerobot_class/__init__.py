"""lerobot_class: CLASS (Contrastive Learning via Action Sequence Supervision) for LeRobot.

Importing the package registers the `class_knn` policy type (and the LARS optimizer) with LeRobot.
"""

from .configuration_class_knn import ClassKnnConfig, LarsConfig

__all__ = ["ClassKnnConfig", "LarsConfig"]
__version__ = "0.1.0"
