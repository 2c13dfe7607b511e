"""`resnet_stages`: a trunk that stops before the ResNet's last stage, and every place that must know it."""

from __future__ import annotations

import json

import pytest
import torch
import torchvision
from conftest import tiny_config
from safetensors.torch import save_file

from lerobot_class.encoder import ObservationEncoder, RgbEncoder
from lerobot_class.encoder_io import EncoderSpec, weights_architecture
from lerobot_class.policies.class_knn.modeling_class_knn import ClassKnnPolicy


def test_three_stages_are_torchvisions_resnet_up_to_layer3(pusht_meta):
    """The trunk is literally torchvision's stem + layer1-3 (same weights, same output), at stride 16."""
    torch.manual_seed(0)
    rgb = RgbEncoder(tiny_config(pusht_meta, resnet_stages=3, use_group_norm=False))
    reference = torchvision.models.resnet18(weights=None)
    names = ["conv1", "bn1", "relu", "maxpool", "layer1", "layer2", "layer3"]
    for index, name in enumerate(names):
        getattr(reference, name).load_state_dict(rgb.backbone[index].state_dict())
    rgb.eval(), reference.eval()
    x = torch.rand(2, 3, *tiny_config(pusht_meta).crop_hw)  # 43x43
    expected = x
    for name in names:
        expected = getattr(reference, name)(expected)
    features = rgb.backbone(x)
    torch.testing.assert_close(features, expected)
    assert features.shape == (2, 256, 3, 3)
    whole = RgbEncoder(tiny_config(pusht_meta)).backbone(x)
    assert whole.shape == (2, 512, 2, 2)  # the keypoints' grid: 3x3 instead of 2x2
    assert len(rgb.backbone) == len(names)
    assert rgb(x).shape == (2, 2 * 8)


def test_stage_count_is_validated(pusht_meta):
    with pytest.raises(ValueError, match=r"resnet_stages must be 1, 2, 3 or 4.*got 5"):
        tiny_config(pusht_meta, resnet_stages=5)


def test_a_crop_that_leaves_a_one_pixel_map_is_named(pusht_meta):
    """At 32x32 (a 29x29 crop) the whole trunk ends on a 1x1 map: every image would get the same keypoints."""
    with pytest.raises(ValueError, match=r"29x29 crop leaves the 4-stage ResNet trunk a 1x1 feature map.*"
                       r"--policy.resize_shape.*--policy.resnet_stages"):  # fmt: skip
        RgbEncoder(tiny_config(pusht_meta, resize_shape=(32, 32)))
    # The fixes it names both work: fewer stages at that size, or the whole trunk on a larger image.
    for cfg in (tiny_config(pusht_meta, resize_shape=(32, 32), resnet_stages=3), tiny_config(pusht_meta)):
        rgb = RgbEncoder(cfg).eval()
        keypoints = rgb(torch.rand(4, 3, *cfg.crop_hw))
        assert keypoints.shape == (4, 2 * 8) and keypoints.std(dim=0).max() > 0  # they differ per image


def test_spec_carries_the_stage_count_and_an_incomplete_spec_is_refused(pusht_meta):
    spec = EncoderSpec.of(tiny_config(pusht_meta, resnet_stages=3))
    assert EncoderSpec.from_json(json.loads(json.dumps(spec.to_json()))) == spec
    assert spec.config_fields()["resnet_stages"] == 3
    incomplete = {k: v for k, v in spec.to_json().items() if k != "resnet_stages"}
    with pytest.raises(ValueError, match=r"lacks \['resnet_stages'\].*Export the encoder again"):
        EncoderSpec.from_json(incomplete)
    assert spec.architecture() == "resnet18 (GroupNorm, 3 of 4 stages, 8 keypoints)"


def test_weights_name_their_stage_count(pusht_meta):
    state = ObservationEncoder(tiny_config(pusht_meta, resnet_stages=3)).state_dict()
    assert weights_architecture(state) == "resnet18 (GroupNorm, 3 of 4 stages)"


@pytest.fixture(scope="module")
def three_stage_encoder(trained, pusht_meta, tmp_path_factory):
    """(an exported encoder folder whose config and weights are a 3-stage trunk's, those weights)."""
    from lerobot_class.export import export_encoder

    *_, ckpt = trained
    folder = export_encoder(ckpt, tmp_path_factory.mktemp("enc3") / "encoder")
    cfg = tiny_config(pusht_meta, resnet_stages=3)
    torch.manual_seed(1)
    state = ObservationEncoder(cfg).state_dict()
    save_file({k: v.contiguous() for k, v in state.items()}, str(folder / "model.safetensors"))
    meta = json.loads((folder / "encoder_config.json").read_text())
    meta["spec"] = EncoderSpec.of(cfg).to_json()
    (folder / "encoder_config.json").write_text(json.dumps(meta))
    return folder, state


def test_a_three_stage_encoder_loads_into_a_three_stage_policy_only(three_stage_encoder, pusht_meta):
    folder, state = three_stage_encoder
    policy = ClassKnnPolicy(tiny_config(pusht_meta, encoder_path=str(folder), resnet_stages=3))
    assert len(policy.encoder.rgb.backbone) == 7
    for key, value in policy.encoder.state_dict().items():
        torch.testing.assert_close(value, state[key])
    with pytest.raises(ValueError, match=r"3 of 4 stages.*--policy.resnet_stages=3"):
        ClassKnnPolicy(tiny_config(pusht_meta, encoder_path=str(folder)))


def test_class_diffusion_refuses_a_three_stage_encoder(three_stage_encoder, pusht_meta):
    from test_contract import dp_config

    from lerobot_class.policies.class_diffusion.modeling_class_diffusion import ClassDiffusionPolicy

    cfg = dp_config(encoder_path=str(three_stage_encoder[0]))
    cfg.input_features = tiny_config(pusht_meta).input_features
    with pytest.raises(
        ValueError, match=r"3 of 4 stages.*needs an encoder pretrained with --policy.resnet_stages=4"
    ):
        ClassDiffusionPolicy(cfg)
