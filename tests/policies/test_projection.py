"""`projection_dim`: a learnt linear map of the keypoints as z, and every place that must know its size."""

from __future__ import annotations

import pytest
import torch
from conftest import preprocessed_batch, tiny_config

from lerobot_class.encoder import RgbEncoder
from lerobot_class.encoder_io import EncoderSpec, load_encoder, weights_architecture
from lerobot_class.export import export_encoder
from lerobot_class.policies.class_knn.modeling_class_knn import ClassKnnPolicy


def test_z_is_the_literal_linear_map_of_the_keypoints(pusht_meta):
    cfg = tiny_config(pusht_meta, projection_dim=6)
    assert cfg.feature_dim == 6 and cfg.key_dim == 6 + cfg.state_dim
    torch.manual_seed(0)
    rgb = RgbEncoder(cfg).eval()
    x = torch.rand(3, 3, *cfg.crop_hw)
    keypoints = torch.flatten(rgb.pool(rgb.backbone(x)), start_dim=1)  # (3, 2 * 8)
    expected = keypoints @ rgb.out.weight.T + rgb.out.bias
    torch.testing.assert_close(rgb(x), expected)
    assert rgb(x).shape == (3, 6)
    plain = RgbEncoder(tiny_config(pusht_meta))
    assert plain.out is None and plain(x).shape == (3, 2 * 8)


def test_projection_dim_is_validated(pusht_meta):
    with pytest.raises(ValueError, match=r"projection_dim must be an int >= 0.*got -1"):
        tiny_config(pusht_meta, projection_dim=-1)


def test_the_loss_trains_the_projection(pusht_dataset, pusht_meta):
    repo_id, root = pusht_dataset
    policy = ClassKnnPolicy(tiny_config(pusht_meta, projection_dim=6), dataset_stats=pusht_meta.stats,
                            dataset_meta=pusht_meta)  # fmt: skip
    batch = preprocessed_batch(repo_id, root, policy)
    policy.train()
    loss, _ = policy.forward(batch)
    loss.backward()
    grad = policy.encoder.rgb.out.weight.grad
    assert grad is not None and grad.abs().sum() > 0
    assert policy.embed(batch).shape == (8, policy.config.key_dim)


@pytest.fixture(scope="module")
def projected_encoder(pusht_meta, tmp_path_factory):
    """(an exported encoder whose z is a 16-feature projection of its 8 keypoints, the policy it came from)."""
    torch.manual_seed(0)
    policy = ClassKnnPolicy(tiny_config(pusht_meta, projection_dim=16))
    ckpt = tmp_path_factory.mktemp("proj") / "pretrained_model"
    policy.save_pretrained(ckpt)
    return export_encoder(ckpt, ckpt.parent / "encoder"), policy


def test_an_exported_projection_round_trips_and_is_checked(projected_encoder, pusht_meta):
    folder, policy = projected_encoder
    encoder, meta = load_encoder(folder)
    assert meta["spec"]["projection_dim"] == 16
    x = {"observation.image": torch.rand(2, 3, 96, 96)}
    torch.testing.assert_close(encoder(x), policy.ema.module(x, augment=False))
    assert weights_architecture(encoder.state_dict()) == "resnet18 (GroupNorm, keypoints -> linear 16)"
    # A policy built without the projection refuses it by name, with the flag that matches.
    with pytest.raises(ValueError, match=r"8 keypoints -> linear 16.*--policy.projection_dim=16"):
        ClassKnnPolicy(tiny_config(pusht_meta, encoder_path=str(folder)))
    fresh = ClassKnnPolicy(tiny_config(pusht_meta, encoder_path=str(folder), projection_dim=16))
    torch.testing.assert_close(fresh.encoder.rgb.out.weight, policy.ema.module.rgb.out.weight)
    incomplete = {k: v for k, v in meta["spec"].items() if k != "projection_dim"}
    with pytest.raises(ValueError, match=r"lacks \['projection_dim'\]"):
        EncoderSpec.from_json(incomplete)


def test_class_diffusion_takes_a_projection_of_its_own_width_only(projected_encoder, pusht_meta, tmp_path):
    from test_contract import dp_config

    from lerobot_class.policies.class_diffusion.modeling_class_diffusion import ClassDiffusionPolicy

    folder, policy = projected_encoder  # 8 keypoints -> 16 features: the size of DP's `out` layer
    cfg = dp_config(encoder_path=str(folder))
    cfg.input_features = tiny_config(pusht_meta).input_features
    dp = ClassDiffusionPolicy(cfg)
    encoders = dp.diffusion.rgb_encoder
    for rgb_encoder in encoders if isinstance(encoders, torch.nn.ModuleList) else [encoders]:
        torch.testing.assert_close(rgb_encoder.out.weight, policy.ema.module.rgb.out.weight)

    torch.manual_seed(0)
    narrow = ClassKnnPolicy(tiny_config(pusht_meta, projection_dim=6))
    narrow.save_pretrained(tmp_path / "ckpt")
    cfg = dp_config(encoder_path=str(export_encoder(tmp_path / "ckpt", tmp_path / "encoder")))
    cfg.input_features = tiny_config(pusht_meta).input_features
    with pytest.raises(ValueError, match=r"linear 6.*--policy.projection_dim=0 or 16"):
        ClassDiffusionPolicy(cfg)
