"""Pre/post-processing of class_diffusion: exactly Diffusion Policy's."""

from lerobot.policies.diffusion.processor_diffusion import (
    make_diffusion_pre_post_processors as make_class_diffusion_pre_post_processors,
)

__all__ = ["make_class_diffusion_pre_post_processors"]
