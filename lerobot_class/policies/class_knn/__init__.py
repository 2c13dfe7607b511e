"""`class_knn`: the CLASS encoder trained contrastively, acting by retrieval from a bank of training frames.

Only the config is imported here (that is what registers the type); LeRobot's factory finds
`modeling_class_knn.ClassKnnPolicy` and `processor_class_knn` by its naming convention.
"""

from .configuration_class_knn import ClassKnnConfig, LarsConfig

__all__ = ["ClassKnnConfig", "LarsConfig"]
