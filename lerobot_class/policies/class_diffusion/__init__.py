"""`class_diffusion`: LeRobot's Diffusion Policy fine-tuned on top of a pretrained CLASS encoder.

Only the config is imported here (that is what registers the type); LeRobot's factory finds
`modeling_class_diffusion.ClassDiffusionPolicy` and `processor_class_diffusion` by its naming convention.
"""

from .configuration_class_diffusion import ClassDiffusionConfig

__all__ = ["ClassDiffusionConfig"]
