"""A CLASS encoder on disk: what it was built for (`EncoderSpec`), and how to find, check and load one.

An exported encoder is a folder with `encoder_config.json` (format, version, spec, the camera images'
mean/std it was trained with, training info) and `model.safetensors` (the EMA encoder's weights, keys
`rgb.backbone.*` / `rgb.pool.*` or `state.*`). Both policies and the CLI read encoders through this module
only; `export.py` writes them.
"""

from __future__ import annotations

import json
import logging
from dataclasses import MISSING, asdict, dataclass, fields
from pathlib import Path
from typing import Any

import numpy as np
import torch
from lerobot.configs import FeatureType, PolicyFeature
from lerobot.utils.constants import IMAGENET_STATS
from safetensors.torch import load_file

from .encoder import ObservationEncoder
from .policies.class_knn.configuration_class_knn import ClassKnnConfig

logger = logging.getLogger(__name__)

ENCODER_CONFIG = "encoder_config.json"
ENCODER_WEIGHTS = "model.safetensors"
FORMAT_VERSION = 1

# Blocks per ResNet stage (layer1..layer4) and whether they are bottlenecks -> torchvision's name.
RESNETS = {
    ((2, 2, 2, 2), False): "resnet18",
    ((3, 4, 6, 3), False): "resnet34",
    ((3, 4, 6, 3), True): "resnet50",
    ((3, 4, 23, 3), True): "resnet101",
    ((3, 8, 36, 3), True): "resnet152",
}
INPUT_FIELDS = ("camera_keys", "image_shape", "resize_shape", "crop_shape")
VISION_FIELDS = (
    "vision_backbone", "resnet_stages", "use_group_norm", "spatial_softmax_num_keypoints", "projection_dim",
)  # fmt: skip
STATE_FIELDS = ("state_dim", "state_hidden_dim", "state_feature_dim")


@dataclass(frozen=True)
class EncoderSpec:
    """What an encoder was built for: its inputs and its architecture, compared against whoever loads it."""

    camera_keys: tuple[str, ...]
    image_shape: tuple[int, ...] | None
    resize_shape: tuple[int, ...] | None
    crop_shape: tuple[int, ...] | None
    vision_backbone: str
    resnet_stages: int
    use_group_norm: bool
    spatial_softmax_num_keypoints: int
    projection_dim: int
    state_dim: int
    state_hidden_dim: int
    state_feature_dim: int
    feature_dim: int
    image_normalization: str = "mean_std (LeRobot's ImageNet stats by default)"

    @classmethod
    def of(cls, config: ClassKnnConfig) -> EncoderSpec:
        """The spec of the encoder a class_knn config builds (its input features must be set)."""
        images = bool(config.image_features)
        return cls(
            camera_keys=tuple(sorted(config.image_features)),
            image_shape=tuple(config.image_shape) if images else None,
            resize_shape=tuple(config.resize_shape) if config.resize_shape else None,
            crop_shape=tuple(config.crop_hw) if images else None,
            vision_backbone=config.vision_backbone,
            resnet_stages=config.resnet_stages,
            use_group_norm=config.use_group_norm,
            spatial_softmax_num_keypoints=config.spatial_softmax_num_keypoints,
            projection_dim=config.projection_dim,
            state_dim=config.state_dim,
            state_hidden_dim=config.state_hidden_dim,
            state_feature_dim=config.state_feature_dim,
            feature_dim=config.feature_dim,
        )

    @classmethod
    def from_json(cls, spec: dict[str, Any]) -> EncoderSpec:
        """The spec as stored in encoder_config.json (lists for tuples; unknown keys ignored)."""
        known = {f.name for f in fields(cls)}
        values = {k: tuple(v) if isinstance(v, list) else v for k, v in spec.items() if k in known}
        missing = sorted(f.name for f in fields(cls) if f.name not in values and f.default is MISSING)
        if missing:
            raise ValueError(
                f"This encoder_config.json's spec lacks {missing}: it was not written by `lerobot-class export` "
                "of this version. Export the encoder again from its checkpoint."
            )
        return cls(**values)

    def to_json(self) -> dict[str, Any]:
        return {k: list(v) if isinstance(v, tuple) else v for k, v in asdict(self).items()}

    def config_fields(self) -> dict[str, Any]:
        """The class_knn config fields that rebuild this encoder's architecture and input size."""
        return {
            "vision_backbone": self.vision_backbone,
            "resnet_stages": self.resnet_stages,
            "use_group_norm": self.use_group_norm,
            "spatial_softmax_num_keypoints": self.spatial_softmax_num_keypoints,
            "projection_dim": self.projection_dim,
            "resize_shape": self.resize_shape,
            "crop_shape": self.crop_shape,
            "state_hidden_dim": self.state_hidden_dim,
            "state_feature_dim": self.state_feature_dim,
        }

    def architecture(self) -> str:
        if self.camera_keys:
            norm = "GroupNorm" if self.use_group_norm else "BatchNorm"
            stages = "" if self.resnet_stages == 4 else f", {self.resnet_stages} of 4 stages"
            projection = f" -> linear {self.projection_dim}" if self.projection_dim else ""
            keypoints = f"{self.spatial_softmax_num_keypoints} keypoints{projection}"
            return f"{self.vision_backbone} ({norm}{stages}, {keypoints})"
        return f"a state MLP ({self.state_dim} -> {self.state_hidden_dim} -> {self.state_feature_dim})"

    def check_inputs(self, expected: dict[str, Any], source: str | Path) -> None:
        """Refuse a dataset/config whose cameras or image sizes (any of INPUT_FIELDS in `expected`) differ."""
        for key in INPUT_FIELDS:
            if key not in expected:
                continue
            ours = getattr(self, key)
            theirs = tuple(expected[key]) if isinstance(expected[key], list | tuple) else expected[key]
            if ours != theirs:
                raise ValueError(
                    f"The CLASS encoder {source} was built for {key}={_listed(ours)}, but this dataset/config "
                    f"has {key}={_listed(theirs)}. Use a matching dataset, or set --policy.resize_shape to the "
                    "encoder's."
                )

    def check_architecture(self, wanted: EncoderSpec, source: str | Path) -> None:
        """Refuse an encoder of another architecture than `wanted`, naming both and the flags that match."""
        names = VISION_FIELDS if wanted.camera_keys else STATE_FIELDS
        differ = [k for k in names if getattr(self, k) != getattr(wanted, k)]
        if differ:
            flags = " ".join(f"--policy.{k}={getattr(self, k)}" for k in differ if k != "state_dim")
            raise ValueError(
                f"The CLASS encoder {source} is {self.architecture()}, but this config builds "
                f"{wanted.architecture()}. Build the matching architecture ({flags or 'a dataset with its state'}), "
                "or use an encoder exported for this one."
            )


def _listed(value: Any) -> Any:
    return list(value) if isinstance(value, tuple) else value


def check_encoder_folder(folder: str | Path) -> dict[str, Any]:
    """The encoder_config.json of a complete exported encoder folder; errors if it is not one."""
    folder = Path(folder)
    cfg_path = folder / ENCODER_CONFIG
    if not cfg_path.exists() or not (folder / ENCODER_WEIGHTS).exists():
        raise ValueError(
            f"{folder} is not a CLASS encoder: expected {ENCODER_CONFIG} and {ENCODER_WEIGHTS} (export one with "
            "`lerobot-class export`), or a class_knn / class_mlp checkpoint's pretrained_model folder."
        )
    meta = json.loads(cfg_path.read_text())
    if meta.get("format") != "class_encoder":
        raise ValueError(
            f"{folder} is not a CLASS encoder ({ENCODER_CONFIG} has format {meta.get('format')!r})."
        )
    version = meta.get("version")
    if not isinstance(version, int) or version > FORMAT_VERSION:
        raise ValueError(
            f"{folder} holds a CLASS encoder of format version {version!r}, written by a newer "
            f"lerobot_policy_class; this one reads versions up to {FORMAT_VERSION}. Upgrade with "
            "`pip install -U lerobot_policy_class`."
        )
    return meta


def resolve_encoder(path_or_repo: str | Path) -> Path:
    """A local folder as is; otherwise a Hub repo id downloaded into the local cache."""
    if Path(path_or_repo).exists():
        return Path(path_or_repo)
    text = str(path_or_repo)
    if text.startswith(("/", "./", "../", "~")) or text.count("/") > 1:  # a path, not a Hub repo id
        raise ValueError(
            f"The CLASS encoder {text} does not exist. Give an exported encoder folder (`lerobot-class export`), "
            "a class_knn / class_mlp checkpoint's pretrained_model folder, or a Hub repo id."
        )
    from huggingface_hub import snapshot_download  # noqa: PLC0415 (network path only)

    try:
        return Path(
            snapshot_download(
                repo_id=str(path_or_repo), allow_patterns=[ENCODER_CONFIG, ENCODER_WEIGHTS, "*.md"]
            )
        )
    except Exception as err:
        raise RuntimeError(
            f"Could not fetch the CLASS encoder {str(path_or_repo)!r}: not a local folder, and the Hub repo could "
            f"not be reached ({type(err).__name__}: {err})."
        ) from err


def read_encoder(path_or_repo: str | Path) -> tuple[dict[str, torch.Tensor], EncoderSpec, dict[str, Any]]:
    """(weights, spec, whole encoder_config.json) of an exported encoder folder or Hub repo; or, read in
    memory as `lerobot-class export` would write it, of the acting encoder of a class_knn / class_mlp
    checkpoint folder (a lerobot-train `pretrained_model`, or the checkpoint folder holding one)."""
    folder = resolve_encoder(path_or_repo)
    if not (folder / ENCODER_CONFIG).exists() and (folder / "pretrained_model" / "config.json").exists():
        folder = folder / "pretrained_model"
    if not (folder / ENCODER_CONFIG).exists() and (folder / "config.json").exists():
        from .export import checkpoint_encoder  # noqa: PLC0415 (export imports the policies, which import us)

        return checkpoint_encoder(folder)
    meta = check_encoder_folder(folder)
    return load_file(str(folder / ENCODER_WEIGHTS)), EncoderSpec.from_json(meta["spec"]), meta


def weights_architecture(state: dict[str, torch.Tensor]) -> str:
    """What encoder a state dict's keys describe (e.g. "resnet34 (GroupNorm)"), read from the weights alone."""
    stages: dict[int, set[int]] = {}
    for key in state:
        parts = key.split(".")
        if (
            key.startswith("rgb.backbone.")
            and len(parts) > 4
            and parts[2] in ("4", "5", "6", "7")
            and parts[3].isdigit()
        ):
            stages.setdefault(int(parts[2]), set()).add(int(parts[3]))
    if not stages:
        return "a state MLP" if any(k.startswith("state.") for k in state) else "no known CLASS encoder"
    blocks = tuple(len(stages[i]) for i in (4, 5, 6, 7) if i in stages)
    bottleneck = any(k.startswith("rgb.backbone.") and ".conv3." in k for k in state)
    names = [n for (full, neck), n in RESNETS.items() if full[: len(blocks)] == blocks and neck == bottleneck]
    name = names[0] if len(names) == 1 else f"a ResNet with {blocks} blocks per stage"
    norm = "BatchNorm" if any(k.endswith("running_mean") for k in state) else "GroupNorm"
    stages_kept = "" if len(blocks) == 4 else f", {len(blocks)} of 4 stages"
    out = state.get("rgb.out.weight")
    projection = "" if out is None else f", keypoints -> linear {out.shape[0]}"
    return f"{name} ({norm}{stages_kept}{projection})"


def encoder_image_stats(meta: dict[str, Any]) -> dict[str, dict[str, list]]:
    """Per camera key, the mean/std its images were normalised with in training (encoder_config.json's
    `image_stats`). Encoders exported without them get LeRobot's ImageNet statistics, what lerobot-train
    normalises camera images with unless `--dataset.use_imagenet_stats=false`."""
    saved = meta.get("image_stats") or {}
    cameras = meta["spec"]["camera_keys"]
    return {k: saved.get(k) or {n: list(v) for n, v in IMAGENET_STATS.items()} for k in cameras}


def _flat(values: Any) -> np.ndarray:
    return np.asarray(values, dtype=np.float64).reshape(-1)


def check_image_stats(meta: dict[str, Any], dataset_stats: dict | None, source: str | Path) -> None:
    """Warn where the dataset's camera mean/std (what this run's preprocessor will use) are not the ones the
    encoder was trained with: its features would then be those of images it never saw."""
    for camera, trained in encoder_image_stats(meta).items():
        given = (dataset_stats or {}).get(camera, {})
        if not ("mean" in given and "std" in given) or all(
            np.allclose(_flat(given[n]), _flat(trained[n]), atol=1e-4) for n in ("mean", "std")
        ):
            continue
        logger.warning(
            "%s was trained on %s images normalised with mean %s / std %s, but this run normalises them "
            "with mean %s / std %s: its features will be off. Train with the encoder's setting (lerobot-train's "
            "default --dataset.use_imagenet_stats=true gives ImageNet's, false the dataset's own).",
            source, camera, *(np.round(_flat(d[n]), 3) for d in (trained, given) for n in ("mean", "std")),
        )  # fmt: skip


def load_encoder_weights(
    encoder: torch.nn.Module,
    path_or_repo: str | Path,
    config: ClassKnnConfig,
    dataset_stats: dict | None = None,
) -> None:
    """Load an exported encoder into a freshly built ObservationEncoder of `config`.

    An encoder of another architecture is refused by name (both architectures and the flags that match),
    whether its encoder_config.json says so or only its weights do. Given the run's `dataset_stats`, camera
    statistics other than the encoder's training ones are warned about (`check_image_stats`).
    """
    wanted = EncoderSpec.of(config)
    state, spec, meta = read_encoder(path_or_repo)
    check_image_stats(meta, dataset_stats, path_or_repo)
    spec.check_inputs(wanted.to_json(), path_or_repo)
    spec.check_architecture(wanted, path_or_repo)
    try:
        encoder.load_state_dict(state, strict=True)
    except RuntimeError as err:
        raise ValueError(
            f"The weights in {path_or_repo} belong to another architecture: they are "
            f"{weights_architecture(state)}, while its {ENCODER_CONFIG} and this config say "
            f"{wanted.architecture()}. The folder is inconsistent: re-export it with `lerobot-class export`."
        ) from err
    logger.info("Loaded CLASS encoder weights from %s", path_or_repo)


def load_encoder(path_or_repo: str | Path) -> tuple[torch.nn.Module, dict[str, Any]]:
    """The exported encoder as a module (eval mode), with its encoder_config."""
    state, spec, meta = read_encoder(path_or_repo)
    inputs = {k: PolicyFeature(FeatureType.VISUAL, tuple(spec.image_shape)) for k in spec.camera_keys}
    if spec.state_dim:
        inputs["observation.state"] = PolicyFeature(FeatureType.STATE, (spec.state_dim,))
    cfg = ClassKnnConfig(pretrained_backbone_weights=None, **spec.config_fields())
    cfg.input_features = inputs
    encoder = ObservationEncoder(cfg)
    encoder.load_state_dict(state, strict=True)
    return encoder.eval(), meta
