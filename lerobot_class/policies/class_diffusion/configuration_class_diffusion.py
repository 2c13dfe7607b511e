"""ClassDiffusionConfig: LeRobot's Diffusion Policy fine-tuned on a CLASS-pretrained encoder (CLASS-DP).

Defaults are the paper's fine-tuning recipe (Appendix C): encoder lr 1e-5, head lr 1e-4, DDIM with 16
denoising steps, epsilon prediction, T_o 1, T_p 16, T_a 12; ResNet-18 with GroupNorm and a spatial
softmax, exactly the encoder CLASS pretrains, whose weights come from `encoder_path`.
"""

from __future__ import annotations

from dataclasses import dataclass

from lerobot.configs import PreTrainedConfig
from lerobot.policies.diffusion.configuration_diffusion import DiffusionConfig


@PreTrainedConfig.register_subclass("class_diffusion")
@dataclass
class ClassDiffusionConfig(DiffusionConfig):
    """Diffusion Policy whose image encoder starts from an exported CLASS encoder (`encoder_path`)."""

    encoder_path: str | None = None
    encoder_lr: float = 1e-5

    n_obs_steps: int = 1
    horizon: int = 16
    n_action_steps: int = 12
    noise_scheduler_type: str = "DDIM"
    num_inference_steps: int | None = 16
    prediction_type: str = "epsilon"
    optimizer_lr: float = 1e-4
    optimizer_weight_decay: float = 1e-6
    optimizer_betas: tuple = (0.9, 0.99)
    use_group_norm: bool = True
    # The CLASS encoder brings its own weights; LeRobot refuses GroupNorm on top of ImageNet weights.
    pretrained_backbone_weights: str | None = None
    crop_shape: tuple[int, int] | None = None  # None: taken from the CLASS encoder (or no crop)
