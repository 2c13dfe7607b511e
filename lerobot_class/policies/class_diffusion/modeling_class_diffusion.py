"""ClassDiffusionPolicy: LeRobot's DiffusionPolicy, reused as is, with its image encoder loaded from CLASS."""

# No `from __future__ import annotations`: generic LeRobot code reads `__init__`'s `config` annotation at
# runtime (issubclass), so it must be the class itself, not a string.
import logging
from typing import Any

from lerobot.policies.diffusion.modeling_diffusion import DiffusionPolicy

from ...data import check_video_files
from ...encoder_io import check_image_stats, read_encoder, weights_architecture
from ...hub import class_model_card, policy_card_loading
from ..class_knn.modeling_class_knn import checkpoint_config_errors
from .configuration_class_diffusion import ClassDiffusionConfig

logger = logging.getLogger(__name__)


def _encoder_expectations(config: ClassDiffusionConfig) -> dict[str, Any]:
    c, h, w = next(iter(config.image_features.values())).shape
    image_hw = tuple(config.resize_shape) if config.resize_shape else (h, w)
    return {
        "camera_keys": sorted(config.image_features),
        "image_shape": [c, h, w] if not config.resize_shape else [c, *image_hw],
        "crop_shape": list(config.crop_shape) if config.crop_shape else list(image_hw),
    }


class ClassDiffusionPolicy(DiffusionPolicy):
    config_class = ClassDiffusionConfig
    name = "class_diffusion"

    def __init__(self, config: ClassDiffusionConfig, **kwargs: Any):
        encoder = read_encoder(config.encoder_path) if config.encoder_path and config.image_features else None
        if encoder is not None:  # its spec sets the image pipeline before DiffusionPolicy builds it
            _, spec, _ = encoder
            if spec.resnet_stages != 4:
                raise ValueError(
                    f"{config.encoder_path} is {spec.architecture()}: Diffusion Policy's RGB encoder is the whole "
                    "ResNet trunk, so class_diffusion needs an encoder pretrained with --policy.resnet_stages=4."
                )
            dp_out_width = 2 * spec.spatial_softmax_num_keypoints  # the width of DiffusionRgbEncoder.out
            if spec.projection_dim not in (0, dp_out_width):
                raise ValueError(
                    f"{config.encoder_path} is {spec.architecture()}: Diffusion Policy's RGB encoder maps its "
                    f"{spec.spatial_softmax_num_keypoints} keypoints to {dp_out_width} features (its `out` layer), "
                    f"so class_diffusion needs an encoder pretrained with --policy.projection_dim=0 or {dp_out_width}."
                )
            if config.crop_shape is None and spec.crop_shape:
                config.crop_shape = spec.crop_shape
            if config.resize_shape is None and spec.resize_shape:
                config.resize_shape = spec.resize_shape
            config.spatial_softmax_num_keypoints = spec.spatial_softmax_num_keypoints
        if kwargs.get("dataset_meta") is not None:
            check_video_files(kwargs["dataset_meta"])  # a truncated video is named before training starts
        super().__init__(config, **kwargs)
        if encoder is not None:
            self._load_class_encoder(config, encoder, getattr(kwargs.get("dataset_meta"), "stats", None))

    def _load_class_encoder(
        self, config: ClassDiffusionConfig, encoder: tuple, dataset_stats: dict | None = None
    ) -> None:
        """Copy the CLASS `rgb.backbone` / `rgb.pool` (and `rgb.out`, with a projection) weights (`read_encoder`'s)
        into every Diffusion RGB encoder; without a projection, DP's `out` starts fresh."""
        state, spec, meta = encoder
        spec.check_inputs(_encoder_expectations(config), config.encoder_path)
        check_image_stats(meta, dataset_stats, config.encoder_path)
        rgb = {k.removeprefix("rgb."): v for k, v in state.items() if k.startswith("rgb.")}
        encoders = self.diffusion.rgb_encoder
        for rgb_encoder in encoders if hasattr(encoders, "__iter__") else [encoders]:
            missing, unexpected = rgb_encoder.load_state_dict(rgb, strict=False)
            if unexpected or any(
                not k.startswith(("out.", "resize", "center_crop", "maybe_random_crop")) for k in missing
            ):
                raise ValueError(
                    f"{config.encoder_path} does not fit Diffusion Policy's RGB encoder: it is "
                    f"{weights_architecture(state)}, this config builds {config.vision_backbone} "
                    f"(use_group_norm={config.use_group_norm}); set --policy.vision_backbone to the encoder's. "
                    f"Missing keys {missing[:5]}, unexpected keys {unexpected[:5]}."
                )
        logger.info("Diffusion RGB encoder initialised from the CLASS encoder %s", config.encoder_path)

    @classmethod
    def from_pretrained(cls, pretrained_name_or_path, **kwargs):
        """LeRobot's loading, with a clear error for a config.json from a newer version."""
        with checkpoint_config_errors(pretrained_name_or_path):
            return super().from_pretrained(pretrained_name_or_path, **kwargs)

    def get_optim_params(self) -> list[dict]:
        """Two groups: the pretrained image encoder at `encoder_lr`, everything else at the head's lr."""
        encoder_ids = (
            {id(p) for p in self.diffusion.rgb_encoder.parameters()} if self.config.image_features else set()
        )
        head = [p for p in self.diffusion.parameters() if id(p) not in encoder_ids]
        groups = [{"params": head}]
        if encoder_ids:
            groups.append(
                {"params": list(self.diffusion.rgb_encoder.parameters()), "lr": self.config.encoder_lr}
            )
        return groups

    def generate_model_card(self, dataset_repo_id, model_type, license, tags, cfg=None, dataset_meta=None):
        steps = getattr(cfg, "steps", None)
        return class_model_card(
            model_type, self.config, dataset_repo_id, steps, policy_card_loading(model_type), tags
        )
