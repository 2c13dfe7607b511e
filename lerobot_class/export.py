"""Standalone CLASS encoders: export from a class_knn checkpoint, load from a folder or the Hub.

An exported encoder is a folder with `encoder_config.json` (what it expects: cameras, image size, crop,
normalisation), `model.safetensors` (the EMA encoder's weights, keys `rgb.backbone.*` / `rgb.pool.*` or
`state.*`) and a model card. Everything is written to a temporary folder and moved into place whole.
"""

from __future__ import annotations

import json
import logging
from pathlib import Path
from typing import Any

import torch
from safetensors.torch import load_file, save_file

from .atomic import atomic_folder

logger = logging.getLogger(__name__)

ENCODER_CONFIG = "encoder_config.json"
ENCODER_WEIGHTS = "model.safetensors"
FORMAT_VERSION = 1


def encoder_spec(config: Any) -> dict[str, Any]:
    """What an encoder was built for; compared against the dataset of whoever loads it."""
    return {
        "camera_keys": sorted(config.image_features),
        "image_shape": list(config.image_shape) if config.image_features else None,
        "resize_shape": list(config.resize_shape) if config.resize_shape else None,
        "crop_shape": list(config.crop_hw) if config.image_features else None,
        "vision_backbone": config.vision_backbone,
        "use_group_norm": config.use_group_norm,
        "spatial_softmax_num_keypoints": config.spatial_softmax_num_keypoints,
        "state_dim": config.state_dim,
        "state_hidden_dim": config.state_hidden_dim,
        "state_feature_dim": config.state_feature_dim,
        "feature_dim": config.feature_dim,
        "image_normalization": "mean_std (LeRobot's ImageNet stats by default)",
    }


def _train_info(policy_path: Path) -> dict[str, Any]:
    """Dataset and steps from the lerobot-train checkpoint beside the policy folder, when present."""
    for candidate in (policy_path / "train_config.json", policy_path.parent / "train_config.json"):
        if candidate.exists():
            cfg = json.loads(candidate.read_text())
            return {"dataset": cfg.get("dataset", {}).get("repo_id"), "steps": cfg.get("steps")}
    return {"dataset": None, "steps": None}


def export_encoder(
    policy_path: str | Path, output: str | Path, push_to_hub: bool = False, repo_id: str | None = None
) -> Path:
    """Write the acting (EMA) encoder of a class_knn checkpoint as a standalone folder; optionally push it."""
    from .hub import PIP_INSTALL, class_model_card
    from .modeling_class_knn import ClassKnnPolicy

    policy_path, output = Path(policy_path), Path(output)
    policy = ClassKnnPolicy.from_pretrained(str(policy_path), require_bank=False)
    encoder = policy.ema.module if policy.ema is not None else policy.encoder
    info = _train_info(policy_path)
    steps = int(policy.ema.step) if policy.ema is not None else info["steps"]
    meta = {
        "format": "class_encoder",
        "version": FORMAT_VERSION,
        "spec": encoder_spec(policy.config),
        "training": {"dataset": info["dataset"], "steps": steps, "settings": _jsonable(policy.config)},
    }
    how = (
        f"```bash\n{PIP_INSTALL}\n"
        "lerobot-train --policy.type=class_knn --policy.encoder_path=<this repo> --dataset.repo_id=...\n"
        "lerobot-train --policy.type=class_diffusion --policy.encoder_path=<this repo> --dataset.repo_id=...\n"
        "```\n\n```python\nfrom lerobot_class.export import load_encoder\n"
        "encoder, meta = load_encoder('<this repo or folder>')  # (B, C, H, W) normalised images -> features\n```"
    )
    card = class_model_card("class-encoder", policy.config, info["dataset"], steps, how_to_load=how)

    with atomic_folder(output) as tmp:  # a killed export leaves the old folder (or none), never half a one
        state = {k: v.detach().cpu().contiguous() for k, v in encoder.state_dict().items()}
        save_file(state, str(tmp / ENCODER_WEIGHTS))
        (tmp / ENCODER_CONFIG).write_text(json.dumps(meta, indent=2))
        card.save(str(tmp / "README.md"))
    if push_to_hub:
        push_encoder(output, repo_id)
    return output


def _jsonable(config: Any) -> dict[str, Any]:
    from .hub import training_settings

    return json.loads(json.dumps(training_settings(config), default=str))


def push_encoder(folder: str | Path, repo_id: str | None) -> str:
    """Upload an exported encoder folder (already complete locally) to the Hub."""
    from huggingface_hub import HfApi

    if not repo_id:
        raise ValueError("--repo-id is required with --push-to-hub.")
    check_encoder_folder(folder)
    try:
        api = HfApi()
        api.create_repo(repo_id=repo_id, exist_ok=True)
        info = api.upload_folder(
            repo_id=repo_id, folder_path=str(folder), commit_message="Upload CLASS encoder"
        )
    except Exception as err:
        raise RuntimeError(
            f"Could not push the encoder to the Hub repo {repo_id!r} ({type(err).__name__}: {err}). "
            f"The exported folder {folder} is complete; push it again once the Hub is reachable."
        ) from err
    return str(info)


def check_encoder_folder(folder: str | Path) -> dict[str, Any]:
    """The encoder_config.json of a complete exported encoder folder; errors if it is not one."""
    folder = Path(folder)
    cfg_path = folder / ENCODER_CONFIG
    if not cfg_path.exists() or not (folder / ENCODER_WEIGHTS).exists():
        raise ValueError(
            f"{folder} is not a CLASS encoder: expected {ENCODER_CONFIG} and {ENCODER_WEIGHTS} "
            "(export one with `lerobot-class export`)."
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


def _resolve(path_or_repo: str | Path) -> Path:
    """A local folder as is; otherwise a Hub repo id downloaded into the local cache."""
    if Path(path_or_repo).exists():
        return Path(path_or_repo)
    from huggingface_hub import snapshot_download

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


def encoder_state(path_or_repo: str | Path, expected: dict[str, Any] | None = None) -> tuple[dict, dict]:
    """(weights, encoder_config) of an exported encoder, checked against the `expected` spec if given."""
    folder = _resolve(path_or_repo)
    meta = check_encoder_folder(folder)
    if expected is not None:
        spec = meta["spec"]
        for key in ("camera_keys", "image_shape", "resize_shape", "crop_shape"):
            if key in expected and spec.get(key) != expected[key]:
                raise ValueError(
                    f"The CLASS encoder {path_or_repo} was built for {key}={spec.get(key)}, but this dataset/"
                    f"config has {key}={expected[key]}. Use a matching dataset, or set --policy.resize_shape "
                    "to the encoder's."
                )
    return load_file(str(folder / ENCODER_WEIGHTS)), meta


# Blocks per ResNet stage (layer1..layer4) and whether they are bottlenecks -> torchvision's name.
RESNETS = {
    ((2, 2, 2, 2), False): "resnet18",
    ((3, 4, 6, 3), False): "resnet34",
    ((3, 4, 6, 3), True): "resnet50",
    ((3, 4, 23, 3), True): "resnet101",
    ((3, 8, 36, 3), True): "resnet152",
}
VISION_FIELDS = ("vision_backbone", "use_group_norm", "spatial_softmax_num_keypoints")
STATE_FIELDS = ("state_dim", "state_hidden_dim", "state_feature_dim")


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
    blocks = tuple(len(stages.get(i, ())) for i in (4, 5, 6, 7))
    bottleneck = any(k.startswith("rgb.backbone.") and ".conv3." in k for k in state)
    name = RESNETS.get((blocks, bottleneck), f"a ResNet with {blocks} blocks per stage")
    norm = "BatchNorm" if any(k.endswith("running_mean") for k in state) else "GroupNorm"
    return f"{name} ({norm})"


def _architecture(spec: dict[str, Any]) -> str:
    if spec.get("camera_keys"):
        norm = "GroupNorm" if spec.get("use_group_norm") else "BatchNorm"
        return (
            f"{spec.get('vision_backbone')} ({norm}, {spec.get('spatial_softmax_num_keypoints')} keypoints)"
        )
    return f"a state MLP ({spec.get('state_dim')} -> {spec.get('state_hidden_dim')} -> {spec.get('state_feature_dim')})"


def load_encoder_weights(encoder: torch.nn.Module, path_or_repo: str | Path, config: Any) -> None:
    """Load an exported encoder into a freshly built ObservationEncoder of `config`.

    An encoder of another architecture is refused by name (both architectures and the flags that match),
    whether its encoder_config.json says so or only its weights do.
    """
    spec = encoder_spec(config)
    state, meta = encoder_state(path_or_repo, expected=spec)
    theirs = meta["spec"]
    fields = VISION_FIELDS if spec["camera_keys"] else STATE_FIELDS
    differ = [k for k in fields if theirs.get(k) != spec[k]]
    if differ:
        flags = " ".join(f"--policy.{k}={theirs.get(k)}" for k in differ if k != "state_dim")
        raise ValueError(
            f"The CLASS encoder {path_or_repo} is {_architecture(theirs)}, but this config builds "
            f"{_architecture(spec)}. Build the matching architecture ({flags or 'a dataset with its state'}), "
            "or use an encoder exported for this one."
        )
    try:
        encoder.load_state_dict(state, strict=True)
    except RuntimeError as err:
        raise ValueError(
            f"The weights in {path_or_repo} belong to another architecture: they are "
            f"{weights_architecture(state)}, while its {ENCODER_CONFIG} and this config say "
            f"{_architecture(spec)}. The folder is inconsistent: re-export it with `lerobot-class export`."
        ) from err
    logger.info("Loaded CLASS encoder weights from %s", path_or_repo)


def load_encoder(path_or_repo: str | Path) -> tuple[torch.nn.Module, dict[str, Any]]:
    """The exported encoder as a module (eval mode), with its encoder_config."""
    from lerobot.configs import FeatureType, PolicyFeature

    from .configuration_class_knn import ClassKnnConfig
    from .encoder import ObservationEncoder

    state, meta = encoder_state(path_or_repo)
    spec = meta["spec"]
    inputs = {k: PolicyFeature(FeatureType.VISUAL, tuple(spec["image_shape"])) for k in spec["camera_keys"]}
    if spec["state_dim"]:
        inputs["observation.state"] = PolicyFeature(FeatureType.STATE, (spec["state_dim"],))
    cfg = ClassKnnConfig(
        pretrained_backbone_weights=None,
        vision_backbone=spec["vision_backbone"],
        use_group_norm=spec["use_group_norm"],
        spatial_softmax_num_keypoints=spec["spatial_softmax_num_keypoints"],
        resize_shape=tuple(spec["resize_shape"]) if spec["resize_shape"] else None,
        state_hidden_dim=spec["state_hidden_dim"],
        state_feature_dim=spec["state_feature_dim"],
    )
    cfg.input_features = inputs
    if spec["crop_shape"]:
        cfg.crop_shape = tuple(spec["crop_shape"])
    encoder = ObservationEncoder(cfg)
    encoder.load_state_dict(state, strict=True)
    return encoder.eval(), meta


def encoder_config_fields(path_or_repo: str | Path) -> dict[str, Any]:
    """The class_knn config fields that rebuild an exported encoder's architecture and input size."""
    _, meta = encoder_state(path_or_repo)
    spec = meta["spec"]
    return {
        "vision_backbone": spec["vision_backbone"],
        "use_group_norm": spec["use_group_norm"],
        "spatial_softmax_num_keypoints": spec["spatial_softmax_num_keypoints"],
        "resize_shape": tuple(spec["resize_shape"]) if spec["resize_shape"] else None,
        "crop_shape": tuple(spec["crop_shape"]) if spec["crop_shape"] else None,
        "state_hidden_dim": spec["state_hidden_dim"],
        "state_feature_dim": spec["state_feature_dim"],
    }
