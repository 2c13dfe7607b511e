"""Observation encoders of CLASS: ResNet + GroupNorm + spatial softmax per camera, or an MLP on the state.

The vision encoder's submodules are named `backbone` and `pool` exactly as in LeRobot's
`DiffusionRgbEncoder`, so a CLASS-pretrained encoder loads straight into Diffusion Policy (CLASS-DP).
"""

from __future__ import annotations

import contextlib
import copy
import functools
import logging
from pathlib import Path
from typing import TYPE_CHECKING

import torch
import torch.nn.functional as F  # noqa: N812
import torchvision
from lerobot.policies.diffusion.modeling_diffusion import SpatialSoftmax, _replace_submodules
from lerobot.policies.utils import get_output_shape
from lerobot.utils.constants import OBS_STATE
from torch import Tensor, nn

from .small_map_conv import SmallMapConv2d

if TYPE_CHECKING:  # the stage modules take a config, they do not depend on the policy package
    from .policies.class_knn.configuration_class_knn import ClassKnnConfig

logger = logging.getLogger(__name__)


CPU_BF16_FLAGS = ("avx512_bf16", "amx_bf16", "bf16")  # x86 AVX512-BF16 / AMX, aarch64 BF16 (e.g. Graviton3)


@functools.cache
def _cpu_flags() -> frozenset[str]:
    """The CPU's feature flags: PyTorch's own cpuinfo where this torch has it, else /proc/cpuinfo."""
    get_capabilities = getattr(torch.cpu, "get_capabilities", None)
    if get_capabilities is not None:
        try:
            return frozenset(k for k, v in get_capabilities().items() if v is True)
        except Exception:  # noqa: BLE001 (an old or unusual build: fall back to the kernel's view)
            pass
    try:
        text = Path("/proc/cpuinfo").read_text()
    except OSError:
        return frozenset()
    flags: set[str] = set()
    for line in text.splitlines():
        if line.startswith(("flags", "Features")):
            flags.update(line.split(":", 1)[1].split())
    return frozenset(flags)


def bf16_autocast_support(device: torch.device | str) -> tuple[bool, str]:
    """Whether bf16 autocast speeds training up on `device`, and why (for the log).

    Only native bf16 counts: CUDA devices that support it, CPUs with bf16 instructions through oneDNN. On a
    CPU without them PyTorch emulates bf16, which is slower than fp32.
    """
    device = torch.device(device)
    if device.type == "cuda":
        ok = torch.cuda.is_available() and torch.cuda.is_bf16_supported()
        return ok, "CUDA bf16" if ok else "this CUDA device has no bf16"
    if device.type == "cpu":
        if not torch.backends.mkldnn.is_available():
            return False, "this torch build has no oneDNN (mkldnn)"
        native = sorted(set(CPU_BF16_FLAGS) & _cpu_flags())
        if native:
            return True, f"CPU with native bf16 ({', '.join(native)})"
        return False, "this CPU has no native bf16 (no avx512_bf16 / amx_bf16 / bf16 flag)"
    return False, f"bf16 autocast is not used on {device.type!r}"


_logged_choices: set[str] = set()


def _log_once(message: str) -> None:
    if message not in _logged_choices:
        _logged_choices.add(message)
        logger.info(message)


def training_autocast(enabled: bool, device: torch.device | str) -> contextlib.AbstractContextManager:
    """The context of the pretraining forward: bf16 autocast when `enabled` and supported, else a no-op.

    An autocast already active on the device (lerobot-train's `--policy.use_amp=true`, i.e. accelerate's
    mixed precision) is left in charge: nesting ours would silently override its dtype.
    """
    device = torch.device(device)
    if torch.is_autocast_enabled(device.type):
        dtype = torch.get_autocast_dtype(device.type)
        _log_once(f"class_knn training precision: the caller's {dtype} autocast on {device.type} (use_amp).")
        return contextlib.nullcontext()
    if not enabled:
        _log_once("class_knn training precision: fp32 (train_bf16=false).")
        return contextlib.nullcontext()
    ok, why = bf16_autocast_support(device)
    if not ok:
        _log_once(f"class_knn training precision: fp32, train_bf16 skipped: {why}.")
        return contextlib.nullcontext()
    _log_once(
        f"class_knn training precision: bf16 autocast ({why}); the loss, the bank and acting stay fp32."
    )
    return torch.autocast(device.type, dtype=torch.bfloat16)


def build_resnet_trunk(
    backbone: str, weights: str | None, use_group_norm: bool, stages: int = 4
) -> nn.Sequential:
    """A torchvision ResNet's stem and first `stages` residual stages (no pooling/classifier), BatchNorm
    swapped for GroupNorm.

    Unlike LeRobot's Diffusion encoder, GroupNorm is allowed on top of ImageNet weights: the paper (and
    Diffusion Policy's reference code) keep the ImageNet convolutions and start the norms fresh. The
    convolutions become SmallMapConv2d (same parameters and keys): bf16 CPU training's weight gradients on
    layer4's tiny maps then run as one GEMM, several times faster than oneDNN's kernel there.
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
    trunk = nn.Sequential(*list(model.children())[: 4 + stages])  # conv1, bn1, relu, maxpool, layer1..
    if use_group_norm:
        trunk = _replace_submodules(
            root_module=trunk,
            predicate=lambda m: isinstance(m, nn.BatchNorm2d),
            func=lambda m: nn.GroupNorm(num_groups=m.num_features // 16, num_channels=m.num_features),
        )
    return _replace_submodules(  # the same parameters and keys (from_conv shares them)
        root_module=trunk, predicate=lambda m: type(m) is nn.Conv2d, func=SmallMapConv2d.from_conv
    )


def random_crop_offsets(
    n: int, image_hw: tuple[int, int], crop_hw: tuple[int, int], device: torch.device | str = "cpu"
) -> Tensor:
    """(n, 2) independent uniform (top, left) offsets, each over its full valid range [0, H - h] x [0, W - w].

    Drawn in one call (as torchvision's RandomCrop would draw them one sample at a time).
    """
    (height, width), (h, w) = image_hw, crop_hw
    if h > height or w > width:
        raise ValueError(
            f"Crop {crop_hw} is larger than the image {image_hw}: lower --policy.crop_ratio or set "
            "--policy.crop_shape to at most the (resized) image size."
        )
    span = torch.tensor([height - h + 1, width - w + 1], device=device)
    offsets = (torch.rand(n, 2, device=device) * span).long()
    return torch.minimum(offsets, span - 1)  # rand() < 1, but guard the float rounding at the top end


def batched_crop(x: Tensor, offsets: Tensor, crop_hw: tuple[int, int]) -> Tensor:
    """(N, C, H, W) -> (N, C, h, w): sample k cropped at `offsets[k] = (top, left)`, one gather for all samples.

    Replaces a Python loop of per-sample slices, whose per-call overhead showed at training batch sizes.
    """
    n, c = x.shape[:2]
    h, w = crop_hw
    dev = x.device
    offsets = offsets.to(dev)
    rows = offsets[:, 0, None] + torch.arange(h, device=dev)  # (N, h)
    cols = offsets[:, 1, None] + torch.arange(w, device=dev)  # (N, w)
    samples = torch.arange(n, device=dev)[:, None, None, None]
    channels = torch.arange(c, device=dev)[None, :, None, None]
    return x[samples, channels, rows[:, None, :, None], cols[:, None, None, :]]


class ImageAugment(nn.Module):
    """Resize to the trained size if needed, then random crop + Gaussian noise in training, center crop otherwise."""

    def __init__(
        self, image_hw: tuple[int, int], resize_shape: tuple[int, int] | None, crop_shape, noise_std
    ):
        super().__init__()
        self.image_hw = tuple(image_hw)
        self.target_hw = tuple(resize_shape or image_hw)
        self.crop_hw = tuple(crop_shape)
        self._warned_size = False
        self.do_crop = self.crop_hw != self.target_hw
        self.center_crop = torchvision.transforms.CenterCrop(crop_shape)
        self.noise_std = noise_std

    def random_crop(self, x: Tensor) -> Tensor:
        """One independent crop offset per sample (as a per-sample torchvision RandomCrop), batched."""
        offsets = random_crop_offsets(x.shape[0], tuple(x.shape[-2:]), self.crop_hw, device=x.device)
        return batched_crop(x, offsets, self.crop_hw)

    def forward(self, x: Tensor, augment: bool) -> Tensor:
        if not augment and tuple(x.shape[-2:]) != self.image_hw and not self._warned_size:
            self._warned_size = True
            logger.warning(
                "Camera frames arrive at %dx%d but the policy was trained on %dx%d frames; they are resized, "
                "which blurs them differently than the training data. Render at the training size for the "
                "best match (lerobot-eval: --env.observation_height=%d --env.observation_width=%d).",
                *x.shape[-2:], *self.image_hw, *self.image_hw,
            )  # fmt: skip
        if tuple(x.shape[-2:]) != self.target_hw:
            # resize_shape, or an env rendering at another resolution than the training data (e.g. LeRobot's
            # pusht env renders 384x384 where lerobot/pusht holds 96x96): bring it to the trained size.
            x = F.interpolate(x, size=self.target_hw, mode="bilinear", antialias=True, align_corners=False)
        if self.do_crop:
            x = self.random_crop(x) if augment else self.center_crop(x)
        if augment and self.noise_std > 0:
            x = x + self.noise_std * torch.randn_like(x)
        return x


class RgbEncoder(nn.Module):
    """One camera image -> spatial-softmax keypoints, (B, C, H, W) -> (B, 2 * num_keypoints), or their linear
    projection (B, projection_dim) (`out`, named as Diffusion Policy's, so it loads there)."""

    def __init__(self, config: ClassKnnConfig):
        super().__init__()
        weights = None if config.encoder_path else config.pretrained_backbone_weights
        self.backbone = build_resnet_trunk(
            config.vision_backbone, weights, config.use_group_norm, config.resnet_stages
        )
        c = config.image_shape[0]
        feature_map_shape = get_output_shape(self.backbone, (1, c, *config.crop_hw))[1:]
        if tuple(feature_map_shape[-2:]) == (1, 1):
            # A softmax over one location puts every keypoint at the same place for every image: the features
            # would be a constant, the loss would have no gradient and the kNN would retrieve at random.
            raise ValueError(
                f"The {config.crop_hw[0]}x{config.crop_hw[1]} crop leaves the {config.resnet_stages}-stage "
                "ResNet trunk a 1x1 feature map, so the spatial-softmax keypoints are the same for every image. "
                "Use a larger --policy.resize_shape (or --policy.crop_shape), or fewer --policy.resnet_stages."
            )
        self.pool = SpatialSoftmax(feature_map_shape, num_kp=config.spatial_softmax_num_keypoints)
        # Optional: a linear map of the keypoints, which can express their differences (cosine over raw keypoints
        # compares absolute image positions only).
        keypoint_dim = 2 * config.spatial_softmax_num_keypoints
        self.out = nn.Linear(keypoint_dim, config.projection_dim) if config.projection_dim else None
        # NHWC input: oneDNN and tensor cores then run NHWC convolutions. The weights stay contiguous, so every
        # optimizer's state (momentum buffers follow the weights' layout) can be saved to safetensors.
        self.channels_last = config.channels_last

    def forward(self, x: Tensor) -> Tensor:
        if self.channels_last:
            x = x.contiguous(memory_format=torch.channels_last)
        features = self.backbone(x)
        # Keypoints in fp32 even under bf16 autocast: their softmax-weighted coordinates are z itself, and bf16
        # (8 bits of mantissa) would quantise them to ~0.5 % of the image. The pool is a small share of the cost.
        with torch.autocast(features.device.type, enabled=False):
            keypoints = torch.flatten(self.pool(features.float()), start_dim=1)
            return keypoints if self.out is None else self.out(keypoints)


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
