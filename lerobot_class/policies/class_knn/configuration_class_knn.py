"""ClassKnnConfig: the CLASS policy (DTW pair cache -> soft-InfoNCE pretraining -> kNN action retrieval).

Defaults are the paper's shared values (Appendix C, Table "Shared hyperparameters for CLASS"). The values
the paper tunes per task are (Table "Task-specific hyperparameters for CLASS"; tau_nn homogeneous /
heterogeneous):

| task           | pair_quantile (Top K) | epochs | tau_nn        |
|----------------|-----------------------|--------|---------------|
| Square         | 0.025                 | 50     | 0.01 / 0.02   |
| Three-Stack    | 0.010                 | 10     | 0.01 / 0.02   |
| Aloha-Transfer | 0.025                 | 50     | 0.01 / 0.02   |
| LIBERO-Object  | 0.025                 | 50     | 0.01 / 0.02   |
| Push-T         | 0.015                 | 100    | 0.001 / 0.002 |
| real robot     | 0.025                 | 50     | 0.02          |

End-effector tasks with a 6-D rotation scale those dims by 0.5 before DTW (`dtw_scale`).
"""

from __future__ import annotations

from dataclasses import asdict, dataclass, field

import torch
from lerobot.configs import NormalizationMode, PreTrainedConfig
from lerobot.optim import OptimizerConfig
from lerobot.optim.schedulers import CosineAnnealingWithWarmupSchedulerConfig
from lerobot.utils.constants import ACTION, OBS_STATE

from ...pairs import ENGINES as PAIR_ENGINES
from ...pairs import MODES


@OptimizerConfig.register_subclass("lars")
@dataclass
class LarsConfig(OptimizerConfig):
    """LARS (layer-wise adaptive rate scaling), the paper's optimizer, via timm's implementation."""

    lr: float = 0.4
    momentum: float = 0.9
    weight_decay: float = 1e-6
    trust_coeff: float = 0.001
    eps: float = 1e-8
    grad_clip_norm: float = 0.5

    def build(self, params) -> torch.optim.Optimizer:
        from timm.optim import Lars

        kwargs = asdict(self)
        kwargs.pop("grad_clip_norm")
        return Lars(params, **kwargs)


PAIR_MODES = (*MODES, "online")  # the pair cache's build modes, or DTW per batch
RETRIEVAL_INDEXES = ("exact", "faiss")
#: Images by mean/std (ImageNet's unless the dataset's), state and actions min-max to [-1, 1] (the paper's DTW
#: compares min-max actions); class_mlp normalises the same way.
NORMALIZATION = {
    "VISUAL": NormalizationMode.MEAN_STD,
    "STATE": NormalizationMode.MIN_MAX,
    "ACTION": NormalizationMode.MIN_MAX,
}


@dataclass
class ClassEncoderConfig(PreTrainedConfig):
    """The CLASS encoder's fields, declared once for the policy types built on it (class_knn, class_mlp).

    Encoder:
        vision_backbone: a torchvision ResNet ("resnet18" in the paper).
        resnet_stages: residual stages of the backbone kept (4: the whole trunk, stride 32, the paper's; 3 drops
            the last: stride 16, a 2x finer keypoint grid at small CPU image sizes, and a cheaper step).
        pretrained_backbone_weights: torchvision weights to start from (None: random initialisation).
        use_group_norm: GroupNorm instead of BatchNorm in the backbone (the paper's choice; batch-free).
        spatial_softmax_num_keypoints: keypoints of the spatial softmax (2 features each, per camera).
        projection_dim: a learnt linear map from each camera's keypoint coordinates to `projection_dim`
            features, z (0: z is the keypoints themselves, as in the paper). Cosine retrieval over raw
            keypoints compares where things are in the image; the map can also express where they are
            relative to each other (a block to the gripper, a goal to the block), which the loss can then
            learn from the actions. 2 * spatial_softmax_num_keypoints loads into Diffusion Policy's `out`.
        resize_shape: (H, W) every camera is resized to before cropping (None: the dataset's size), e.g. a
            64x64 CPU preset.
        crop_ratio: side of the random (training) / center (acting) crop, as a fraction of the image.
        crop_shape: (H, W) of the crop; overrides `crop_ratio`.
        noise_std: std of the Gaussian noise added in training, in normalised pixel units.
        state_hidden_dim, state_feature_dim: the MLP over `observation.state` used when there is no camera.
        encoder_path: start the encoder from a CLASS encoder: an exported folder (`lerobot-class export`), a Hub
            repo id, or a class_knn / class_mlp checkpoint's `pretrained_model` folder (None: from
            `pretrained_backbone_weights`).
    """

    vision_backbone: str = "resnet18"
    resnet_stages: int = 4
    pretrained_backbone_weights: str | None = "ResNet18_Weights.IMAGENET1K_V1"
    use_group_norm: bool = True
    spatial_softmax_num_keypoints: int = 32
    projection_dim: int = 0
    resize_shape: tuple[int, int] | None = None
    crop_ratio: float = 0.9
    crop_shape: tuple[int, int] | None = None
    noise_std: float = 0.05
    state_hidden_dim: int = 256
    state_feature_dim: int = 64
    encoder_path: str | None = None


@PreTrainedConfig.register_subclass("class_knn")
@dataclass
class ClassKnnConfig(ClassEncoderConfig):
    """CLASS with non-parametric (kNN) evaluation. Every field, by stage (the encoder's are documented on
    `ClassEncoderConfig`, LeRobot's own, e.g. `device`, `use_amp`, `push_to_hub`, `repo_id`, on `PreTrainedConfig`):

    Acting:
        n_obs_steps: observations per decision; CLASS encodes the current frame only (1).
        chunk_size: actions per retrieved chunk (the bank stores each frame's next `chunk_size` actions).
        n_action_steps: actions of a chunk executed before the next retrieval (<= chunk_size).
        normalization_mapping: LeRobot normalisation per feature type (images mean/std, state and actions
            min/max; the DTW windows and the bank's chunks use the normalised actions).
    Pair cache:
        dtw_horizon: length of the future action window compared by DTW (the paper's 16).
        pair_quantile: global quantile K: the floor(K * P) closest of all P frame pairs are positives.
        dtw_scale: optional per-action-dimension factor applied before DTW (e.g. 0.5 on 6-D rotation dims).
        pair_mode: "exact" (the exact on-disk cache), "approximate" (an on-disk cache whose candidates
            come from an ANN index over the windows, exact DTW on them; for datasets of 100k+ frames; needs
            the `[index]` extra) or "online" (DTW of each batch on the fly, the threshold and CDF estimated
            from `online_sample_size` sampled frames; paper Appendix B).
        pair_engine: exact DTW engine of the cache: "auto" (torch on CUDA, else numba), "numba", "torch" or
            "aeon" (the reference, slow).
        pair_cache_dir: where the cache lives (default: `<dataset root>/class_pairs`).
        online_sample_size: frames sampled to estimate the online mode's threshold and CDF.
        pair_memory_size: the detached features of the last `pair_memory_size` training frames join each
            batch as extra positives and negatives of the loss (0: the batch alone, as the paper); lets a
            tight pair_quantile give most anchors a positive at a small batch. Needs a cache (not "online").
            Per process and not checkpointed: a resumed run refills it within pair_memory_size / batch steps.
    Pretraining (soft InfoNCE, LARS + cosine schedule, EMA of the encoder):
        temperature: InfoNCE temperature (0.05).
        optimizer_lr, optimizer_momentum, optimizer_weight_decay, optimizer_grad_clip_norm: LARS preset.
        scheduler_warmup_steps: linear warmup of the cosine schedule.
        use_ema, ema_power, ema_max_decay: the EMA copy of the encoder that builds the bank and acts.
        train_bf16: bf16 autocast of the pretraining forward/backward where bf16 is native (CUDA with bf16,
            a CPU with AVX512-BF16 / AMX / ARM BF16), fp32 elsewhere; the keypoints, the loss, the bank and
            acting stay fp32. An active lerobot-train autocast (`use_amp`) takes precedence.
        channels_last: NHWC input to the backbone (off by default: no gain measured on this CPU; for GPUs).
    Retrieval:
        k_nn: neighbours retrieved by cosine similarity (64).
        tau_nn: softmax temperature over the neighbours' cosine similarities.
        use_state_in_keys: append the normalised state to the bank's keys (and to the query).
        relative_actions: the bank holds each chunk relative to its own frame's `observation.state` (the first
            action_dim state dimensions), and a retrieved chunk is added to the query's state: a neighbour's
            motion replayed from where the robot is, not its absolute targets. For actions that are positions
            in the state's space (Push-T targets, joint targets). DTW pairs still compare absolute actions.
        retrieval_index: "exact" (a matrix product over the bank) or "faiss" (an IVF index, for huge banks).
        retrieval_nprobe: IVF lists searched with `retrieval_index="faiss"`.
    Bank:
        bank_size: rows (one per training frame); set from the dataset when a policy is built for training,
            read back from config.json when a checkpoint is loaded.
        bank_batch_size, bank_num_workers: batch size and DataLoader workers of the bank's encoding pass.
    Learning signal:
        heldout_fraction: at every checkpoint, the last `heldout_fraction` of episodes (at least one) are
            retrieved against a bank of the others; the kNN chunk error of the trained and of the untrained
            encoder goes to `heldout_retrieval.json` and the training log (0 disables it).
        tau_nn_from_heldout: at every checkpoint, set tau_nn to the temperature of the held-out sweep
            (tau_nn x 1/4 .. 2, around the run's starting tau_nn) with the lowest chunk error, so the saved
            checkpoint acts with it (needs heldout_fraction > 0; off: the configured tau_nn, as the paper).
    """

    n_obs_steps: int = 1
    chunk_size: int = 16
    n_action_steps: int = 16

    normalization_mapping: dict[str, NormalizationMode] = field(default_factory=lambda: dict(NORMALIZATION))

    # Pair cache.
    dtw_horizon: int = 16
    pair_quantile: float = 0.025
    dtw_scale: list[float] | None = None
    pair_mode: str = "exact"
    pair_engine: str = "auto"
    pair_cache_dir: str | None = None
    online_sample_size: int = 2048
    pair_memory_size: int = 0

    # Pretraining.
    temperature: float = 0.05
    optimizer_lr: float = 0.4
    optimizer_momentum: float = 0.9
    optimizer_weight_decay: float = 1e-6
    optimizer_grad_clip_norm: float = 0.5
    scheduler_warmup_steps: int = 500
    use_ema: bool = True
    ema_power: float = 0.75
    ema_max_decay: float = 0.9999
    train_bf16: bool = True
    channels_last: bool = False

    # Retrieval.
    k_nn: int = 64
    tau_nn: float = 0.01
    use_state_in_keys: bool = True
    relative_actions: bool = False
    retrieval_index: str = "exact"
    retrieval_nprobe: int = 16
    bank_size: int = 0
    bank_batch_size: int = 64
    bank_num_workers: int = 0
    heldout_fraction: float = 0.1
    tau_nn_from_heldout: bool = False

    def __post_init__(self) -> None:
        super().__post_init__()
        if not 0.0 < self.pair_quantile < 1.0:
            raise ValueError(f"pair_quantile must lie strictly between 0 and 1, got {self.pair_quantile}.")
        if self.pair_mode not in PAIR_MODES:
            raise ValueError(f"pair_mode must be one of {PAIR_MODES}, got {self.pair_mode!r}.")
        if self.pair_memory_size < 0:
            raise ValueError(
                f"pair_memory_size must be >= 0 (0 disables the memory), got {self.pair_memory_size}."
            )
        if self.pair_memory_size and self.pair_mode == "online":
            raise ValueError(
                "pair_memory_size needs the positives of a pair cache, which pair_mode='online' does not build: "
                "use pair_mode='exact' (or 'approximate'), or set pair_memory_size=0."
            )
        if self.n_action_steps > self.chunk_size:
            raise ValueError(
                f"n_action_steps ({self.n_action_steps}) cannot exceed chunk_size ({self.chunk_size})."
            )
        if not 0.0 < self.crop_ratio <= 1.0:
            raise ValueError(f"crop_ratio must be in (0, 1], got {self.crop_ratio}.")
        if self.k_nn < 1 or self.tau_nn <= 0 or self.temperature <= 0:
            raise ValueError("k_nn must be >= 1 and tau_nn, temperature > 0.")
        if self.tau_nn_from_heldout and self.heldout_fraction <= 0:
            raise ValueError(
                "tau_nn_from_heldout chooses tau_nn by the held-out retrieval error: set "
                "--policy.heldout_fraction > 0 (e.g. 0.1), or --policy.tau_nn_from_heldout=false."
            )
        if self.retrieval_index not in RETRIEVAL_INDEXES:
            raise ValueError(
                f"retrieval_index must be one of {RETRIEVAL_INDEXES}, got {self.retrieval_index!r}."
            )
        if self.pair_engine not in ("auto", *PAIR_ENGINES):
            raise ValueError(
                f"pair_engine must be one of {('auto', *PAIR_ENGINES)}, got {self.pair_engine!r}."
            )
        if self.n_obs_steps != 1:
            raise ValueError(
                f"CLASS encodes the current frame only: n_obs_steps must be 1, got {self.n_obs_steps}."
            )
        if self.dtw_horizon < 1 or self.chunk_size < 1 or self.n_action_steps < 1:
            raise ValueError("dtw_horizon, chunk_size and n_action_steps must be >= 1.")
        for name in ("resize_shape", "crop_shape"):
            value = getattr(self, name)
            if value is not None and (len(value) != 2 or min(value) < 1):
                raise ValueError(f"{name} must be (height, width) of positive ints, got {value!r}.")
        if not 0.0 <= self.heldout_fraction < 1.0:
            raise ValueError(
                f"heldout_fraction must lie in [0, 1) (0 disables the held-out metric), got "
                f"{self.heldout_fraction}."
            )
        if not isinstance(self.projection_dim, int) or self.projection_dim < 0:
            raise ValueError(
                f"projection_dim must be an int >= 0 (0: z is the keypoints), got {self.projection_dim!r}."
            )
        if not self.vision_backbone.startswith("resnet"):
            raise ValueError(f"vision_backbone must be a torchvision ResNet, got {self.vision_backbone!r}.")
        if self.resnet_stages not in (1, 2, 3, 4):
            raise ValueError(
                f"resnet_stages must be 1, 2, 3 or 4 (a ResNet has four), got {self.resnet_stages!r}."
            )
        for name in ("train_bf16", "channels_last"):
            if not isinstance(getattr(self, name), bool):
                raise ValueError(f"{name} must be true or false, got {getattr(self, name)!r}.")

    def get_optimizer_preset(self) -> LarsConfig:
        return LarsConfig(
            lr=self.optimizer_lr,
            momentum=self.optimizer_momentum,
            weight_decay=self.optimizer_weight_decay,
            grad_clip_norm=self.optimizer_grad_clip_norm,
        )

    def get_scheduler_preset(self) -> CosineAnnealingWithWarmupSchedulerConfig:
        return CosineAnnealingWithWarmupSchedulerConfig(num_warmup_steps=self.scheduler_warmup_steps)

    def validate_features(self) -> None:
        if self.action_feature is None:
            raise ValueError(
                f"CLASS needs an '{ACTION}' feature (it learns from action sequences), but the dataset provides "
                f"only {sorted(self.input_features)}. Record or convert the dataset with actions."
            )
        if not self.image_features and self.robot_state_feature is None:
            raise ValueError(
                "CLASS needs at least one camera ('observation.images.*') or 'observation.state'."
            )
        if self.relative_actions and self.state_dim < self.action_dim:
            raise ValueError(
                f"relative_actions adds each chunk to the first {self.action_dim} dimensions of "
                f"'{OBS_STATE}', but the dataset's state has {self.state_dim}. Use relative_actions=false, or "
                "a dataset whose state holds the positions the actions command."
            )
        shapes = {ft.shape for ft in self.image_features.values()}
        if len(shapes) > 1:
            raise ValueError(
                f"All cameras must share one shape (one shared encoder); got {dict(self.image_features)}. "
                "Set --policy.resize_shape=H,W ... or resize the dataset."
            )

    @property
    def image_shape(self) -> tuple[int, int, int]:
        """(C, H, W) that the backbone sees after resizing (before cropping)."""
        c, h, w = next(iter(self.image_features.values())).shape
        return (c, *self.resize_shape) if self.resize_shape else (c, h, w)

    @property
    def crop_hw(self) -> tuple[int, int]:
        """The crop the encoder sees: `crop_shape` if given, else `crop_ratio` of the (resized) image."""
        if self.crop_shape is not None:
            return tuple(self.crop_shape)
        _, h, w = self.image_shape
        return max(1, round(h * self.crop_ratio)), max(1, round(w * self.crop_ratio))

    @property
    def feature_dim(self) -> int:
        """Dimension of the encoder's output z (all cameras concatenated, or the state MLP)."""
        if self.image_features:
            return len(self.image_features) * (self.projection_dim or 2 * self.spatial_softmax_num_keypoints)
        return self.state_feature_dim

    @property
    def state_dim(self) -> int:
        return self.robot_state_feature.shape[0] if self.robot_state_feature is not None else 0

    @property
    def key_dim(self) -> int:
        """Dimension of the bank's keys: z, plus the normalised state when `use_state_in_keys`."""
        return self.feature_dim + (self.state_dim if self.use_state_in_keys else 0)

    @property
    def action_dim(self) -> int:
        return self.action_feature.shape[0]

    @property
    def observation_delta_indices(self) -> None:
        return None

    @property
    def action_delta_indices(self) -> list[int] | None:
        # Only the online mode compares the batch's own action windows.
        return list(range(self.dtw_horizon)) if self.pair_mode == "online" else None

    @property
    def reward_delta_indices(self) -> None:
        return None
