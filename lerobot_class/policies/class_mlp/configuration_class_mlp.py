"""ClassMlpConfig: the paper's "MLP" policy, a one-pass regression head on the CLASS image encoder.

The head is the CNN Diffusion Policy's conditional 1-D U-Net (LeRobot's `DiffusionConditionalUnet1d`, reused),
whose input sequence is a learned (horizon, action_dim) parameter instead of noisy actions and whose timestep
is a constant: one forward pass regresses the normalised action chunk (paper Appendix C, "Policy Learning";
reference code `CLASS/model/unet1d.py`, Unet1D). Defaults are the paper's shared policy hyperparameters
(Table "Shared policy hyperparameters for MLP and DP") and the reference fine-tuning recipe
(`configs/square_ph_mlp_abs.yaml`): AdamW, head lr 1e-4, encoder lr 1e-5, weight decay 1e-6, betas
(0.9, 0.99), gradient clip 0.5, cosine schedule with 500 warm-up steps, EMA power 0.75, T_o 1, T_p 16, T_a 12.
"""

from __future__ import annotations

import inspect
from dataclasses import dataclass, field

from lerobot.configs import NormalizationMode, PreTrainedConfig
from lerobot.optim import AdamWConfig
from lerobot.optim.schedulers import CosineAnnealingWithWarmupSchedulerConfig

from ..class_knn.configuration_class_knn import NORMALIZATION, ClassEncoderConfig, ClassKnnConfig

# The fields of the CLASS encoder: `encoder_config()` hands them to the class_knn encoder code; an
# `encoder_path`'s spec overwrites those of its architecture and image size (EncoderSpec.config_fields()).
ENCODER_FIELDS = tuple(inspect.get_annotations(ClassEncoderConfig))


@PreTrainedConfig.register_subclass("class_mlp")
@dataclass
class ClassMlpConfig(ClassEncoderConfig):
    """A CLASS encoder (ResNet + GroupNorm + spatial softmax; or an MLP on the state without cameras) feeding a
    U-Net that regresses the action chunk in one pass. Every field (the encoder's are documented on
    `ClassEncoderConfig`, LeRobot's own, e.g. `device`, `use_amp`, `push_to_hub`, on `PreTrainedConfig`):

    Acting:
        n_obs_steps: observations per decision; the CLASS encoder reads the current frame only (1).
        horizon: actions predicted per forward pass (T_p); a multiple of 2^(len(down_dims) - 1).
        n_action_steps: actions of a chunk executed before the next prediction (T_a <= horizon).
        normalization_mapping: LeRobot normalisation per feature type (images mean/std, state and actions
            min/max to [-1, 1], as class_knn; the head regresses the normalised actions).
    Head (the U-Net of LeRobot's Diffusion Policy):
        down_dims, kernel_size, n_groups, use_film_scale_modulation: the U-Net's channel widths per level,
            1-D kernel, GroupNorm groups and FiLM with a scale as well as a bias (the reference's FiLM).
        diffusion_step_embed_dim: width of the U-Net's timestep embedding. The timestep is the constant 0, so
            the embedding is only a learned bias of the FiLM conditioning (the reference has none): kept small.
        do_mask_loss_for_padding: leave out of the loss the actions LeRobot pads past an episode's end
            (`action_is_pad`), as Diffusion Policy does.
    Encoder (ClassEncoderConfig's fields; an `encoder_path`'s architecture and image size overwrite those):
        freeze_encoder: keep the encoder's weights fixed (no gradient, no optimizer group, eval mode, centre
            crop, no noise) and compute each training frame's features once, cached in memory by the batch's
            frame `index`; only the head trains. Assumes a frame's image is the same every time it is drawn
            (no `--dataset.image_transforms`).
        pretrained_backbone_weights: None (random initialisation) here, so that the encoder without an
            `encoder_path` is behaviour cloning from scratch; the paper's "ImageNet" baselines use
            "ResNet18_Weights.IMAGENET1K_V1".
    Optimisation (two AdamW parameter groups; the cosine schedule scales both):
        optimizer_lr: the head's learning rate (1e-4).
        encoder_lr: the encoder's learning rate (1e-5: a lower rate keeps the pretrained representation).
        optimizer_betas, optimizer_eps, optimizer_weight_decay, optimizer_grad_clip_norm: AdamW and gradient
            clipping (0.5, the paper's).
        scheduler_warmup_steps: linear warm-up of the cosine schedule.
        use_ema, ema_power, ema_max_decay: an EMA copy of the whole model (encoder and head), updated after
            every optimizer step, acts and is exported; both copies are saved, so training resumes exactly.
    """

    n_obs_steps: int = 1
    horizon: int = 16
    n_action_steps: int = 12

    normalization_mapping: dict[str, NormalizationMode] = field(default_factory=lambda: dict(NORMALIZATION))

    # Head.
    down_dims: tuple[int, ...] = (256, 512, 1024)
    kernel_size: int = 5
    n_groups: int = 8
    use_film_scale_modulation: bool = True
    diffusion_step_embed_dim: int = 16
    do_mask_loss_for_padding: bool = True

    # Encoder (the rest: ClassEncoderConfig).
    freeze_encoder: bool = False
    pretrained_backbone_weights: str | None = None

    # Optimisation.
    optimizer_lr: float = 1e-4
    encoder_lr: float = 1e-5
    optimizer_betas: tuple[float, float] = (0.9, 0.99)
    optimizer_eps: float = 1e-8
    optimizer_weight_decay: float = 1e-6
    optimizer_grad_clip_norm: float = 0.5
    scheduler_warmup_steps: int = 500
    use_ema: bool = True
    ema_power: float = 0.75
    ema_max_decay: float = 0.9999

    def __post_init__(self) -> None:
        super().__post_init__()
        if self.n_obs_steps != 1:
            raise ValueError(
                f"The CLASS encoder reads the current frame only: n_obs_steps must be 1, got {self.n_obs_steps}."
            )
        if self.horizon < 1 or not 1 <= self.n_action_steps <= self.horizon:
            raise ValueError(f"Need 1 <= n_action_steps ({self.n_action_steps}) <= horizon ({self.horizon}).")
        factor = 2 ** (len(self.down_dims) - 1)
        if self.horizon % factor:
            raise ValueError(
                f"The U-Net halves the sequence {len(self.down_dims) - 1} times (down_dims={list(self.down_dims)}): "
                f"horizon must be a multiple of {factor}, got {self.horizon}."
            )
        bad = [d for d in self.down_dims if d < 1 or d % self.n_groups]
        if not self.down_dims or bad:
            raise ValueError(
                f"Every down_dims width must be a positive multiple of n_groups={self.n_groups} (GroupNorm), "
                f"got {list(self.down_dims)}."
            )
        if self.diffusion_step_embed_dim < 4 or self.diffusion_step_embed_dim % 2:
            raise ValueError(
                f"diffusion_step_embed_dim must be an even int >= 4, got {self.diffusion_step_embed_dim}."
            )
        if self.optimizer_lr < 0 or self.encoder_lr < 0:
            raise ValueError("optimizer_lr and encoder_lr must be >= 0.")
        if not isinstance(self.freeze_encoder, bool):
            raise ValueError(f"freeze_encoder must be true or false, got {self.freeze_encoder!r}.")
        self.encoder_config()  # the encoder fields are validated by class_knn's own checks

    def encoder_config(self) -> ClassKnnConfig:
        """A class_knn config with this config's encoder fields and features: what the shared CLASS encoder
        code (ObservationEncoder, EncoderSpec, load_encoder_weights) is built and checked from."""
        cfg = ClassKnnConfig(device="cpu", push_to_hub=False, **{k: getattr(self, k) for k in ENCODER_FIELDS})
        cfg.input_features = dict(self.input_features or {})
        cfg.output_features = dict(self.output_features or {})
        return cfg

    def get_optimizer_preset(self) -> AdamWConfig:
        return AdamWConfig(
            lr=self.optimizer_lr,
            betas=tuple(self.optimizer_betas),
            eps=self.optimizer_eps,
            weight_decay=self.optimizer_weight_decay,
            grad_clip_norm=self.optimizer_grad_clip_norm,
        )

    def get_scheduler_preset(self) -> CosineAnnealingWithWarmupSchedulerConfig:
        return CosineAnnealingWithWarmupSchedulerConfig(num_warmup_steps=self.scheduler_warmup_steps)

    def validate_features(self) -> None:
        self.encoder_config().validate_features()  # an action; a camera or a state; one camera shape

    @property
    def action_dim(self) -> int:
        return self.action_feature.shape[0]

    @property
    def state_dim(self) -> int:
        return self.robot_state_feature.shape[0] if self.robot_state_feature is not None else 0

    @property
    def env_state_dim(self) -> int:
        return self.env_state_feature.shape[0] if self.env_state_feature is not None else 0

    @property
    def global_cond_dim(self) -> int:
        """Width of the U-Net's conditioning: the encoder's features, the state and the environment state."""
        return self.encoder_config().feature_dim + self.state_dim + self.env_state_dim

    @property
    def observation_delta_indices(self) -> None:
        return None

    @property
    def action_delta_indices(self) -> list[int]:
        return list(range(self.horizon))

    @property
    def reward_delta_indices(self) -> None:
        return None
