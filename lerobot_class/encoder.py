"""Observation encoders of CLASS: ResNet + GroupNorm + spatial softmax per camera, or an MLP on the state.

The vision encoder's submodules are named `backbone` and `pool` exactly as in LeRobot's
`DiffusionRgbEncoder`, so a CLASS-pretrained encoder loads straight into Diffusion Policy (CLASS-DP).
"""

from __future__ import annotations

import copy
import logging

import torch
import torch.nn.functional as F  # noqa: N812
import torchvision
from lerobot.policies.diffusion.modeling_diffusion import SpatialSoftmax, _replace_submodules
from lerobot.policies.utils import get_output_shape
from lerobot.utils.constants import OBS_STATE
from torch import Tensor, nn

from .configuration_class_knn import ClassKnnConfig

logger = logging.getLogger(__name__)


def build_resnet_trunk(backbone: str, weights: str | None, use_group_norm: bool) -> nn.Sequential:
    """A torchvision ResNet without its pooling/classifier, BatchNorm swapped for GroupNorm.

    Unlike LeRobot's Diffusion encoder, GroupNorm is allowed on top of ImageNet weights: the paper (and
    Diffusion Policy's reference code) keep the ImageNet convolutions and start the norms fresh.
    """
    try:
        model = getattr(torchvision.models, backbone)(weights=weights)
    except Exception as err:  # torchvision raises URLError / RuntimeError when it cannot download
        if weights is None:
            raise
        raise RuntimeError(
            f"Could not load the pretrained backbone weights {weights!r} ({type(err).__name__}: {err}). "
            "Without network access, pass --policy.pretrained_backbone_weights=null to start from random "
            "weights (or pre-populate the torch hub cache)."
        ) from err
    trunk = nn.Sequential(*list(model.children())[:-2])
    if use_group_norm:
        trunk = _replace_submodules(
            root_module=trunk,
            predicate=lambda m: isinstance(m, nn.BatchNorm2d),
            func=lambda m: nn.GroupNorm(num_groups=m.num_features // 16, num_channels=m.num_features),
        )
    return trunk


class ImageAugment(nn.Module):
    """Resize to the trained size if needed, then random crop + Gaussian noise in training, center crop otherwise."""

    def __init__(
        self, image_hw: tuple[int, int], resize_shape: tuple[int, int] | None, crop_shape, noise_std
    ):
        super().__init__()
        self.target_hw = tuple(resize_shape or image_hw)
        self.do_crop = tuple(crop_shape) != self.target_hw
        self.random_crop = torchvision.transforms.RandomCrop(crop_shape)
        self.center_crop = torchvision.transforms.CenterCrop(crop_shape)
        self.noise_std = noise_std

    def forward(self, x: Tensor, augment: bool) -> Tensor:
        if tuple(x.shape[-2:]) != self.target_hw:
            # resize_shape, or an env rendering at another resolution than the training data (e.g. LeRobot's
            # pusht env renders 384x384 where lerobot/pusht holds 96x96): bring it to the trained size.
            x = F.interpolate(x, size=self.target_hw, mode="bilinear", antialias=True, align_corners=False)
        if self.do_crop:
            # One crop offset per sample (torchvision's RandomCrop draws one per call).
            x = torch.stack([self.random_crop(img) for img in x]) if augment else self.center_crop(x)
        if augment and self.noise_std > 0:
            x = x + self.noise_std * torch.randn_like(x)
        return x


class RgbEncoder(nn.Module):
    """One camera image -> spatial-softmax keypoints, (B, C, H, W) -> (B, 2 * num_keypoints)."""

    def __init__(self, config: ClassKnnConfig):
        super().__init__()
        weights = None if config.encoder_path else config.pretrained_backbone_weights
        self.backbone = build_resnet_trunk(config.vision_backbone, weights, config.use_group_norm)
        c = config.image_shape[0]
        feature_map_shape = get_output_shape(self.backbone, (1, c, *config.crop_hw))[1:]
        self.pool = SpatialSoftmax(feature_map_shape, num_kp=config.spatial_softmax_num_keypoints)

    def forward(self, x: Tensor) -> Tensor:
        return torch.flatten(self.pool(self.backbone(x)), start_dim=1)


class StateEncoder(nn.Module):
    """For datasets without cameras: a small MLP over the normalised state."""

    def __init__(self, state_dim: int, hidden_dim: int, out_dim: int):
        super().__init__()
        self.net = nn.Sequential(
            nn.Linear(state_dim, hidden_dim),
            nn.GELU(),
            nn.Linear(hidden_dim, hidden_dim),
            nn.GELU(),
            nn.Linear(hidden_dim, out_dim),
        )

    def forward(self, x: Tensor) -> Tensor:
        return self.net(x)


class ObservationEncoder(nn.Module):
    """A preprocessed observation batch -> z (B, feature_dim): all cameras' keypoints concatenated.

    All cameras share one encoder (the paper uses a single global view; shared weights keep the
    exported encoder camera-agnostic). Without cameras, z is the state MLP's output.
    """

    def __init__(self, config: ClassKnnConfig):
        super().__init__()
        self.camera_keys = list(config.image_features)
        if self.camera_keys:
            image_hw = tuple(next(iter(config.image_features.values())).shape[1:])
            self.augment = ImageAugment(image_hw, config.resize_shape, config.crop_hw, config.noise_std)
            self.rgb = RgbEncoder(config)
        else:
            self.state = StateEncoder(config.state_dim, config.state_hidden_dim, config.state_feature_dim)
            self.noise_std = config.noise_std

    def forward(self, batch: dict[str, Tensor], augment: bool = False) -> Tensor:
        if not self.camera_keys:
            x = batch[OBS_STATE]
            if augment and self.noise_std > 0:
                x = x + self.noise_std * torch.randn_like(x)
            return self.state(x)
        b = batch[self.camera_keys[0]].shape[0]
        images = torch.cat([batch[k] for k in self.camera_keys])  # (n_cam * B, C, H, W)
        feats = self.rgb(self.augment(images, augment))
        return feats.view(len(self.camera_keys), b, -1).transpose(0, 1).reshape(b, -1)


def ema_decay(step: int, power: float, max_decay: float) -> float:
    """Warm-up EMA decay 1 - (1 + step)^-power (Diffusion Policy / diffusers' schedule, inv_gamma 1)."""
    if step <= 0:
        return 0.0
    return min(max_decay, max(0.0, 1.0 - (1.0 + step) ** -power))


class EmaCopy(nn.Module):
    """A frozen copy of a module tracking its exponential moving average; used for every non-gradient use."""

    def __init__(self, module: nn.Module, power: float, max_decay: float):
        super().__init__()
        self.module = copy.deepcopy(module).requires_grad_(False).eval()
        self.power, self.max_decay = power, max_decay
        self.register_buffer("step", torch.zeros((), dtype=torch.long))

    def train(self, mode: bool = True) -> EmaCopy:
        super().train(mode)
        self.module.eval()  # the copy never augments
        return self

    @torch.no_grad()
    def update(self, source: nn.Module) -> None:
        decay = ema_decay(int(self.step), self.power, self.max_decay)
        ema_params = list(self.module.parameters())
        src_params = list(source.parameters())
        torch._foreach_lerp_(ema_params, src_params, 1.0 - decay)
        for dst, src in zip(self.module.buffers(), source.buffers(), strict=True):
            dst.copy_(src)
        self.step += 1

    def forward(self, *args, **kwargs):
        return self.module(*args, **kwargs)
