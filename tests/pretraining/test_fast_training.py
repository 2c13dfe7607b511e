"""Fast CPU pretraining: batched random crop, channels_last, bf16 autocast (train_bf16), small-map weight
gradients of the training step."""

from __future__ import annotations

import copy
from pathlib import Path

import pytest
import torch
import torch.nn.functional as F  # noqa: N812
from conftest import preprocessed_batch, tiny_config

from lerobot_class.encoder import (
    ImageAugment,
    batched_crop,
    bf16_autocast_support,
    build_resnet_trunk,
    random_crop_offsets,
)
from lerobot_class.policies.class_knn.modeling_class_knn import ClassKnnPolicy
from lerobot_class.small_map_conv import DEFAULT_MAX_OUTPUT_AREA, SmallMapConv2d, conv_weight_grad_gemm


def literal_crops(x: torch.Tensor, offsets: torch.Tensor, crop_hw: tuple[int, int]) -> torch.Tensor:
    """The reference: one plain slice per sample."""
    h, w = crop_hw
    return torch.stack(
        [img[:, t : t + h, s : s + w] for img, (t, s) in zip(x, offsets.tolist(), strict=True)]
    )


# ------------------------------------------------------------------------------------------------ crop
@pytest.mark.parametrize("crop_hw", [(7, 5), (12, 10), (1, 1)])
def test_batched_crop_equals_per_sample_slices(crop_hw):
    gen = torch.Generator().manual_seed(0)
    x = torch.randn(6, 3, 12, 10, generator=gen)
    offsets = torch.stack(
        [
            torch.randint(0, 12 - crop_hw[0] + 1, (6,), generator=gen),
            torch.randint(0, 10 - crop_hw[1] + 1, (6,), generator=gen),
        ],
        dim=1,
    )
    out = batched_crop(x, offsets, crop_hw)
    assert out.shape == (6, 3, *crop_hw)
    torch.testing.assert_close(out, literal_crops(x, offsets, crop_hw), rtol=0, atol=0)


def test_batched_crop_of_channels_last_input():
    x = torch.randn(4, 3, 9, 9).contiguous(memory_format=torch.channels_last)
    offsets = torch.tensor([[0, 0], [2, 1], [1, 2], [2, 2]])
    torch.testing.assert_close(batched_crop(x, offsets, (7, 7)), literal_crops(x, offsets, (7, 7)))


def test_crop_offsets_cover_the_full_valid_range_uniformly():
    torch.manual_seed(0)
    offsets = random_crop_offsets(40_000, (10, 9), (7, 9))
    assert offsets.shape == (40_000, 2) and offsets.dtype == torch.long
    tops, lefts = offsets[:, 0], offsets[:, 1]
    assert set(tops.tolist()) == {0, 1, 2, 3}  # H - h = 3, both ends included
    assert set(lefts.tolist()) == {0}  # crop as wide as the image
    counts = torch.bincount(tops, minlength=4).float() / len(tops)
    torch.testing.assert_close(counts, torch.full((4,), 0.25), atol=0.01, rtol=0)


def test_crop_larger_than_image_is_a_clear_error():
    with pytest.raises(ValueError, match="crop_ratio"):
        random_crop_offsets(2, (8, 8), (9, 8))


def test_augment_random_crop_is_the_batched_crop_at_its_drawn_offsets():
    aug = ImageAugment((16, 16), None, (12, 12), noise_std=0.0)
    x = torch.randn(5, 3, 16, 16)
    torch.manual_seed(3)
    expected_offsets = random_crop_offsets(5, (16, 16), (12, 12))
    torch.manual_seed(3)
    out = aug(x, augment=True)
    torch.testing.assert_close(out, literal_crops(x, expected_offsets, (12, 12)), rtol=0, atol=0)
    # Evaluation keeps the center crop.
    torch.testing.assert_close(aug(x, augment=False), x[:, :, 2:14, 2:14], rtol=0, atol=0)


def test_acting_frames_of_another_size_are_resized_with_one_warning(caplog):
    """An env rendering at another size than the training frames still works (resized), and says so once."""
    aug = ImageAugment((16, 16), None, (12, 12), noise_std=0.0)
    with caplog.at_level("WARNING", logger="lerobot_class.encoder"):
        out = aug(torch.rand(2, 3, 32, 32), augment=False)
        aug(torch.rand(2, 3, 32, 32), augment=False)
        aug(torch.rand(2, 3, 16, 16), augment=False)  # the training size: nothing to say
    assert out.shape == (2, 3, 12, 12)
    warnings = [r.getMessage() for r in caplog.records if r.levelname == "WARNING"]
    assert len(warnings) == 1 and "32x32" in warnings[0] and "--env.observation_height=16" in warnings[0]


# -------------------------------------------------------------------------------------------- bf16
def cpuinfo_has_native_bf16() -> bool | None:
    """Independent reference: the kernel's CPU flags (None where /proc/cpuinfo is missing)."""
    path = Path("/proc/cpuinfo")
    if not path.exists():
        return None
    flags = set()
    for line in path.read_text().splitlines():
        if line.startswith(("flags", "Features")):
            flags.update(line.split(":", 1)[1].split())
    return bool(flags & {"avx512_bf16", "amx_bf16", "bf16"})


def test_bf16_support_matches_the_cpu_flags():
    expected = cpuinfo_has_native_bf16()
    if expected is None:
        pytest.skip("no /proc/cpuinfo to compare with")
    supported, why = bf16_autocast_support("cpu")
    assert supported == (expected and torch.backends.mkldnn.is_available()), why
    assert bf16_autocast_support("meta")[0] is False


@pytest.fixture(scope="module")
def make_policy(pusht_meta):
    def build(seed: int = 0, **overrides) -> ClassKnnPolicy:
        torch.manual_seed(seed)
        cfg = tiny_config(pusht_meta, **overrides)
        return ClassKnnPolicy(cfg, dataset_stats=pusht_meta.stats, dataset_meta=pusht_meta)

    return build


@pytest.fixture(scope="module")
def batch(pusht_dataset, make_policy):
    repo_id, root = pusht_dataset
    return preprocessed_batch(repo_id, root, make_policy(), n=16)


def record_backbone(policy: ClassKnnPolicy) -> dict:
    """Captures, at the backbone, whether autocast is on, the output dtype and the input memory format."""
    seen: dict = {}

    def hook(module, args, output):
        seen["autocast"] = torch.is_autocast_enabled("cpu")
        seen["dtype"] = output.dtype
        seen["input_channels_last"] = args[0].is_contiguous(memory_format=torch.channels_last)

    policy.encoder.rgb.backbone.register_forward_hook(hook)
    return seen


@pytest.mark.parametrize("train_bf16", [True, False])
def test_forward_autocasts_in_bf16_only_when_on_and_supported(make_policy, batch, train_bf16):
    policy = make_policy(train_bf16=train_bf16)
    seen = record_backbone(policy)
    policy.train()
    loss, out = policy.forward(batch)
    expected = train_bf16 and bf16_autocast_support("cpu")[0]
    assert seen["autocast"] is expected
    assert seen["dtype"] == (torch.bfloat16 if expected else torch.float32)
    assert loss.dtype == torch.float32 and torch.isfinite(loss)  # the loss is computed in fp32
    assert not torch.is_autocast_enabled("cpu")  # nothing leaks out of forward


def test_an_outer_autocast_is_left_in_charge(make_policy, batch):
    """lerobot-train's use_amp wraps forward in accelerate's autocast: train_bf16 must not override it."""
    policy = make_policy(train_bf16=True)
    seen = record_backbone(policy)
    with torch.autocast("cpu", dtype=torch.float16):
        loss, _ = policy.forward(batch)
    assert seen["dtype"] == torch.float16
    assert loss.dtype == torch.float32


def test_bf16_loss_matches_fp32_on_the_same_weights(make_policy, batch):
    """Same weights, same batch, no augmentation: bf16 autocast gives the fp32 loss up to rounding."""
    losses = {}
    for train_bf16 in (False, True):
        policy = make_policy(seed=1, train_bf16=train_bf16).eval()
        losses[train_bf16] = policy.forward(batch)[0].item()
    if not bf16_autocast_support("cpu")[0]:
        assert losses[True] == losses[False]
    assert losses[True] == pytest.approx(losses[False], rel=0.02)


def test_embed_stays_fp32_whatever_train_bf16(make_policy, batch):
    keys = [make_policy(seed=2, train_bf16=flag).eval().embed(batch) for flag in (False, True)]
    assert keys[0].dtype == keys[1].dtype == torch.float32
    torch.testing.assert_close(keys[0], keys[1], rtol=0, atol=0)


def test_short_bf16_training_run_lowers_the_loss(make_policy, batch):
    """A few real steps (forward, backward, clipped LARS step, EMA update) on one batch, bf16 on."""
    policy = make_policy(seed=3, train_bf16=True, noise_std=0.0)
    preset = policy.config.get_optimizer_preset()
    preset.lr = 0.05
    optimizer = preset.build(policy.get_optim_params())
    first = policy.eval().forward(batch)[0].item()
    policy.train()
    for _ in range(8):
        loss, _ = policy.forward(batch)
        loss.backward()
        torch.nn.utils.clip_grad_norm_(policy.parameters(), preset.grad_clip_norm)
        optimizer.step()
        optimizer.zero_grad()
        policy.update()
        assert torch.isfinite(loss)
    last = policy.eval().forward(batch)[0].item()
    assert last < first
    ema = [p for p in policy.ema.parameters()]
    assert all(p.dtype == torch.float32 and torch.isfinite(p).all() for p in ema)


# ---------------------------------------------------------------------------------------- channels_last
@pytest.mark.parametrize("channels_last", [True, False])
def test_channels_last_is_applied_to_the_backbone_input(make_policy, batch, channels_last):
    policy = make_policy(channels_last=channels_last, train_bf16=False)
    seen = record_backbone(policy)
    policy.train().forward(batch)
    assert seen["input_channels_last"] is channels_last


def test_channels_last_optimizer_state_saves(make_policy, batch, tmp_path):
    """lerobot-train saves the optimizer state to safetensors at every checkpoint: it must be contiguous."""
    from lerobot.optim.optimizers import save_optimizer_state

    policy = make_policy(channels_last=True, train_bf16=False)
    optimizer = policy.config.get_optimizer_preset().build(policy.get_optim_params())
    loss, _ = policy.train().forward(batch)
    loss.backward()
    optimizer.step()
    save_optimizer_state(optimizer, tmp_path)  # raised "non contiguous tensor ... momentum_buffer" before
    assert any(tmp_path.iterdir())


def test_channels_last_gives_the_same_features_and_round_trips(make_policy, batch, tmp_path):
    nchw, nhwc = (make_policy(seed=4, channels_last=f, train_bf16=False).eval() for f in (False, True))
    torch.testing.assert_close(nhwc.embed(batch), nchw.embed(batch), rtol=1e-4, atol=1e-5)
    nhwc.save_pretrained(tmp_path / "ckpt")  # safetensors needs contiguous tensors: must not raise
    loaded = ClassKnnPolicy.from_pretrained(tmp_path / "ckpt").eval()
    torch.testing.assert_close(loaded.embed(batch), nhwc.embed(batch), rtol=0, atol=0)


# ---------------------------------------------------------------------- small-map weight gradients
CONV_CASES = [  # (in, out, kernel, stride, padding, input hw): layer4's 3x3 and 1x1 convs, and odd shapes
    (16, 24, 3, 1, 1, (2, 2)),
    (8, 16, 3, 2, 1, (4, 3)),
    (8, 16, 1, 2, 0, (4, 4)),
    (3, 8, 7, 2, 3, (9, 11)),
]


@pytest.mark.parametrize(("c_in", "c_out", "k", "stride", "pad", "hw"), CONV_CASES)
def test_gemm_weight_grad_equals_autograd_of_conv2d(c_in, c_out, k, stride, pad, hw):
    """The GEMM formulation against autograd's own conv2d weight gradient, in float64 (no rounding to hide)."""
    gen = torch.Generator().manual_seed(0)
    x = torch.randn(5, c_in, *hw, dtype=torch.float64, generator=gen)
    weight = torch.randn(c_out, c_in, k, k, dtype=torch.float64, generator=gen, requires_grad=True)
    y = F.conv2d(x, weight, stride=stride, padding=pad)
    grad_out = torch.randn(y.shape, dtype=torch.float64, generator=gen)
    (expected,) = torch.autograd.grad(y, weight, grad_out)
    got = conv_weight_grad_gemm(grad_out, x, (k, k), (stride, stride), (pad, pad))
    assert got.shape == weight.shape
    torch.testing.assert_close(got, expected, rtol=1e-12, atol=1e-12)


def stock_and_small_map(c_in, c_out, k, stride, pad):
    torch.manual_seed(0)
    stock = torch.nn.Conv2d(c_in, c_out, k, stride=stride, padding=pad, bias=False)
    return stock, SmallMapConv2d.from_conv(copy.deepcopy(stock))


@pytest.mark.parametrize("channels_last", [False, True])
@pytest.mark.parametrize(("c_in", "c_out", "k", "stride", "pad", "hw"), CONV_CASES)
def test_small_map_conv_matches_the_stock_conv_under_bf16_autocast(
    c_in, c_out, k, stride, pad, hw, channels_last
):
    stock, small = stock_and_small_map(c_in, c_out, k, stride, pad)
    small.max_output_area = 10_000  # every case through the GEMM path
    x0 = torch.randn(6, c_in, *hw)
    if channels_last:  # --policy.channels_last=true: NHWC activations reach every convolution
        x0 = x0.contiguous(memory_format=torch.channels_last)
    outputs, grads = [], []
    for conv in (stock, small):
        x = x0.clone().requires_grad_(True)
        with torch.autocast("cpu", dtype=torch.bfloat16):
            y = conv(x)
        y.float().square().sum().backward()
        outputs.append(y)
        grads.append((x.grad, conv.weight.grad))
    assert "GemmWeightGrad" in type(outputs[1].grad_fn).__name__
    assert outputs[1].dtype == outputs[0].dtype == torch.bfloat16
    torch.testing.assert_close(outputs[1], outputs[0], rtol=0, atol=0)  # the same forward kernel
    for got, expected in zip(grads[1], grads[0], strict=True):
        assert got.dtype == expected.dtype == torch.float32  # the fp32 parameter gets an fp32 gradient
        scale = expected.abs().max()
        assert (got - expected).abs().max() <= 2e-2 * scale  # bf16 rounding of the two summation orders


def test_small_map_conv_takes_the_gemm_path_only_where_it_is_faster():
    _, small = stock_and_small_map(8, 8, 3, 1, 1)

    def path(hw, autocast=True, grad=True, area=None):
        if area is not None:
            small.max_output_area = area
        with torch.autocast("cpu", dtype=torch.bfloat16, enabled=autocast), torch.set_grad_enabled(grad):
            y = small(torch.randn(2, 8, *hw))
        small.max_output_area = DEFAULT_MAX_OUTPUT_AREA
        return "GemmWeightGrad" in type(y.grad_fn).__name__ if y.grad_fn is not None else False

    assert path((3, 3))  # a 3x3 output map: layer4 at 96x96
    assert not path((4, 4))  # 16 pixels: oneDNN is faster there
    assert not path((3, 3), autocast=False)  # fp32: the GEMM never wins
    assert not path((3, 3), grad=False)  # acting and the EMA encoder: forward only
    assert not path((3, 3), area=0)  # switched off


def test_trunk_convs_share_torchvision_parameters_and_rng_stream():
    """The swap to SmallMapConv2d re-initialises nothing: same weights, same RNG draws after, same keys."""
    import torchvision
    from lerobot.policies.diffusion.modeling_diffusion import _replace_submodules

    torch.manual_seed(3)
    trunk = build_resnet_trunk("resnet18", None, use_group_norm=True)
    after = torch.rand(3)
    torch.manual_seed(3)
    model = torchvision.models.resnet18(weights=None)
    reference = _replace_submodules(
        torch.nn.Sequential(*list(model.children())[:8]),
        predicate=lambda m: isinstance(m, torch.nn.BatchNorm2d),
        func=lambda m: torch.nn.GroupNorm(m.num_features // 16, m.num_features),
    )
    torch.testing.assert_close(torch.rand(3), after, rtol=0, atol=0)
    assert trunk.state_dict().keys() == reference.state_dict().keys()
    for key, value in reference.state_dict().items():
        torch.testing.assert_close(trunk.state_dict()[key], value, rtol=0, atol=0)
    convs = [m for m in trunk.modules() if isinstance(m, torch.nn.Conv2d)]
    assert len(convs) == 20 and all(type(m) is SmallMapConv2d for m in convs)
