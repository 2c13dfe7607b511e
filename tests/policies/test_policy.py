"""ClassKnnPolicy on a real recorded LeRobotDataset: pretraining step, bank, save/load, bad input."""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch
from conftest import preprocessed_batch, tiny_config
from lerobot.datasets import LeRobotDataset
from safetensors.torch import load_file, save_file

from lerobot_class.policies.class_knn.modeling_class_knn import ClassKnnPolicy


def test_forward_is_a_contrastive_step(trained, pusht_meta):
    policy, _, loss, out, _ = trained
    assert torch.isfinite(loss) and loss.item() > 0
    assert out["anchors_with_positive"] > 0
    assert {"contrastive_loss", "positives_per_anchor", "anchors_with_positive"} <= set(out)
    assert any(p.grad is not None and p.grad.abs().sum() > 0 for p in policy.encoder.parameters())
    assert any((pusht_meta.root / "class_pairs").glob("pairs-*.npz"))


def test_bank_is_one_row_per_frame(trained, pusht_meta):
    policy, batch, *_ = trained
    n = pusht_meta.total_frames
    assert policy.bank_keys.shape == (n, policy.config.key_dim)
    assert policy.bank_chunks.shape == (n, policy.config.chunk_size, 2)
    assert bool(policy.bank_built)
    torch.testing.assert_close(policy.bank_keys.norm(dim=1), torch.ones(n))
    # Each bank row is exactly what embed() gives for that frame (the batch holds frames 0-3 and 30-33).
    rows = batch["index"].reshape(-1)
    assert rows.tolist() == [0, 1, 2, 3, 30, 31, 32, 33]
    torch.testing.assert_close(policy.embed(batch), policy.bank_keys[rows], rtol=1e-4, atol=1e-5)
    assert not torch.allclose(policy.bank_keys[0], policy.bank_keys[30])  # distinct frames, distinct keys
    assert policy.bank_chunks.abs().max() <= 1.0 + 1e-5  # min-max normalised actions


def test_save_load_round_trip_gives_identical_actions(trained):
    policy, batch, _, _, out_dir = trained
    policy.eval()
    policy.reset()
    expected = policy.predict_action_chunk(batch)
    loaded = ClassKnnPolicy.from_pretrained(out_dir)
    assert loaded.config.bank_size == policy.config.bank_size
    torch.testing.assert_close(loaded.predict_action_chunk(batch), expected)
    loaded.reset()
    first = loaded.select_action(batch)
    torch.testing.assert_close(first, expected[:, 0])
    assert len(loaded._action_queue) == loaded.config.n_action_steps - 1


def test_checkpoint_without_bank_loads_but_cannot_act(trained, tmp_path):
    """Loading always works (export, `lerobot-class bank` need it); acting names `lerobot-class bank`."""
    _, batch, _, _, out_dir = trained
    bad = tmp_path / "nobank"
    bad.mkdir()
    (bad / "config.json").write_text((out_dir / "config.json").read_text())
    weights = load_file(out_dir / "model.safetensors")
    save_file({k: v for k, v in weights.items() if not k.startswith("bank_")}, bad / "model.safetensors")
    loaded = ClassKnnPolicy.from_pretrained(bad)
    torch.testing.assert_close(loaded.encoder.state_dict(), {
        k.removeprefix("encoder."): v for k, v in weights.items() if k.startswith("encoder.")})  # fmt: skip
    with pytest.raises(
        ValueError, match=rf"no kNN bank in its weights.*lerobot-class bank --policy.path={bad}"
    ):
        loaded.select_action(batch)
    with pytest.raises(ValueError, match="no kNN bank in its weights"):
        ClassKnnPolicy.from_pretrained(bad, require_bank=True)
    cfg = json.loads((out_dir / "config.json").read_text())
    cfg["bank_size"] = 0
    (bad / "config.json").write_text(json.dumps(cfg))
    loaded = ClassKnnPolicy.from_pretrained(bad)
    assert loaded.bank_keys.shape == (0, loaded.config.key_dim)
    with pytest.raises(ValueError, match=r"empty kNN bank.*lerobot-class bank"):
        loaded.predict_action_chunk(batch)


def test_online_mode_without_dataset_is_a_clear_error(trained, pusht_meta):
    """Both pair modes name the missing dataset (online used to raise AttributeError: `_online` unset)."""
    _, batch, *_ = trained
    for mode in ("exact", "online"):
        policy = ClassKnnPolicy(tiny_config(pusht_meta, pair_mode=mode))
        with pytest.raises(RuntimeError, match=rf"not built on a dataset.*pair_mode='{mode}'.*ds_meta="):
            policy.forward(batch)


def test_camera_mismatch_names_both_sets(trained):
    policy, batch, *_ = trained
    renamed = {("observation.images.wrist" if k == "observation.image" else k): v for k, v in batch.items()}
    with pytest.raises(
        ValueError, match=r"trained on \['observation.image'\].*provides \['observation.images.wrist'\]"
    ):
        policy.predict_action_chunk(renamed)


def test_imagenet_weights_offline_names_the_flag(pusht_meta, monkeypatch, tmp_path):
    monkeypatch.setenv("TORCH_HOME", str(tmp_path))  # an empty hub cache: the download is attempted
    cfg = tiny_config(pusht_meta, pretrained_backbone_weights="ResNet18_Weights.IMAGENET1K_V1")
    with pytest.raises(RuntimeError, match="pretrained_backbone_weights=null"):
        ClassKnnPolicy(cfg)


def test_dataset_without_action_is_an_error(tmp_path):
    from lerobot.datasets import LeRobotDatasetMetadata

    from lerobot_class.data import read_dataset_actions

    root = tmp_path / "noaction"
    ds = LeRobotDataset.create("local/noaction", fps=10, root=root, use_videos=False,
                               features={"observation.state": {"dtype": "float32", "shape": (2,), "names": None}})  # fmt: skip
    for t in range(5):
        ds.add_frame({"observation.state": np.full(2, t, np.float32), "task": "x"})
    ds.save_episode()
    ds.finalize()
    with pytest.raises(ValueError, match="no 'action' column"):
        read_dataset_actions(root)
    meta = LeRobotDatasetMetadata("local/noaction", root=root)
    with pytest.raises(ValueError, match="needs an 'action' feature"):
        ClassKnnPolicy(tiny_config(meta), dataset_stats=meta.stats, dataset_meta=meta)


def test_state_only_dataset_trains_with_mlp_encoder(pusht_dataset, pusht_meta):
    repo_id, root = pusht_dataset
    cfg = tiny_config(pusht_meta)
    cfg.input_features = {k: v for k, v in cfg.input_features.items() if k == "observation.state"}
    policy = ClassKnnPolicy(cfg, dataset_stats=pusht_meta.stats, dataset_meta=pusht_meta)
    assert not hasattr(policy.encoder, "rgb") and cfg.feature_dim == cfg.state_feature_dim
    loss, _ = policy.forward(preprocessed_batch(repo_id, root, policy))
    assert torch.isfinite(loss)
