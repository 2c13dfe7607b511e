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
    """Diffusion Policy whose image encoder starts from an exported CLASS encoder (`encoder_path`).

    Fields of our own (every other field is `DiffusionConfig`'s, documented there):
        encoder_path: the exported CLASS encoder (a local folder or a Hub repo id) whose `rgb.backbone` /
            `rgb.pool` weights initialise every Diffusion RGB encoder; its crop, resize and keypoints are
            adopted when not set here.
        encoder_lr: learning rate of the pretrained image encoder (the head trains at `optimizer_lr`).
    Defaults changed to the paper's recipe:
        n_obs_steps, horizon, n_action_steps: T_o 1, T_p 16, T_a 12.
        noise_scheduler_type, num_inference_steps, prediction_type: DDIM, 16 steps, epsilon.
        optimizer_lr, optimizer_weight_decay, optimizer_betas: the head's AdamW (1e-4, 1e-6, (0.9, 0.99)).
        use_group_norm: GroupNorm, as the CLASS encoder.
        pretrained_backbone_weights: None (the CLASS encoder brings its weights; LeRobot refuses GroupNorm
            on top of ImageNet weights).
        crop_shape: None: taken from the CLASS encoder (or no crop without one).
    """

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
    pretrained_backbone_weights: str | None = None
    crop_shape: tuple[int, int] | None = None

    def __post_init__(self) -> None:
        super().__post_init__()
        if self.encoder_lr < 0:
            raise ValueError(f"encoder_lr must be >= 0 (0 freezes the CLASS encoder), got {self.encoder_lr}.")
