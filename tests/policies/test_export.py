"""Exported CLASS encoders, class_knn started from one, CLASS-DP, Hub upload path, model cards."""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch
from conftest import tiny_config
from lerobot.utils.constants import IMAGENET_STATS

from lerobot_class.encoder_io import encoder_image_stats, load_encoder
from lerobot_class.export import export_encoder, push_encoder
from lerobot_class.policies.class_knn.modeling_class_knn import ClassKnnPolicy


@pytest.fixture(scope="module")
def exported(trained, tmp_path_factory):
    policy, batch, _, _, ckpt = trained
    out = export_encoder(ckpt, tmp_path_factory.mktemp("enc") / "class_encoder")
    return policy, batch, ckpt, out


def test_export_load_gives_identical_features(exported):
    policy, batch, _, out = exported
    assert sorted(p.name for p in out.iterdir()) == ["README.md", "encoder_config.json", "model.safetensors"]
    encoder, meta = load_encoder(out)
    assert meta["spec"]["camera_keys"] == ["observation.image"]
    torch.testing.assert_close(encoder(batch), policy.ema.module(batch, augment=False))
    card = (out / "README.md").read_text()
    assert "pip install lerobot_policy_class" in card and "pair_quantile" in card and "@inproceedings" in card


def test_class_knn_from_exported_encoder_acts_like_the_original(exported, pusht_dataset, pusht_meta):
    policy, batch, ckpt, out = exported
    original = ClassKnnPolicy.from_pretrained(ckpt).eval()
    fresh = ClassKnnPolicy(tiny_config(pusht_meta, encoder_path=str(out)), dataset_stats=pusht_meta.stats,
                           dataset_meta=pusht_meta)  # fmt: skip
    fresh.refresh_bank(progress=False)
    fresh.eval()
    torch.testing.assert_close(fresh.bank_keys, original.bank_keys)
    torch.testing.assert_close(fresh.predict_action_chunk(batch), original.predict_action_chunk(batch))


def test_an_encoder_on_other_image_statistics_is_warned_about(exported, pusht_meta, caplog):
    *_, out = exported  # trained on the dataset's own image stats (the fixture's processors)
    cfg = tiny_config(pusht_meta, encoder_path=str(out))
    with caplog.at_level("WARNING", logger="lerobot_class.encoder_io"):
        ClassKnnPolicy(cfg, dataset_stats=pusht_meta.stats)
    assert "normalised" not in caplog.text
    imagenet = {**pusht_meta.stats, "observation.image": {**pusht_meta.stats["observation.image"], **{
        k: np.asarray(v) for k, v in IMAGENET_STATS.items()}}}  # fmt: skip
    with caplog.at_level("WARNING", logger="lerobot_class.encoder_io"):
        ClassKnnPolicy(tiny_config(pusht_meta, encoder_path=str(out)), dataset_stats=imagenet)
    assert "observation.image images normalised with mean" in caplog.text
    assert "--dataset.use_imagenet_stats" in caplog.text


def test_bad_encoder_paths(exported, pusht_meta, tmp_path):
    *_, out = exported
    with pytest.raises(ValueError, match="is not a CLASS encoder"):
        ClassKnnPolicy(tiny_config(pusht_meta, encoder_path=str(tmp_path)))
    with pytest.raises(ValueError, match=r"image_shape=\[3, 48, 48\].*image_shape=\[3, 40, 40\]"):
        ClassKnnPolicy(tiny_config(pusht_meta, encoder_path=str(out), resize_shape=(40, 40)))
    cfg = tiny_config(pusht_meta, encoder_path=str(out))
    cfg.input_features = {
        ("observation.images.wrist" if k == "observation.image" else k): v
        for k, v in cfg.input_features.items()
    }
    with pytest.raises(
        ValueError, match=r"camera_keys=\['observation.image'\].*\['observation.images.wrist'\]"
    ):
        ClassKnnPolicy(cfg)
    with pytest.raises(RuntimeError, match="not-a/real-repo"):
        load_encoder("not-a/real-repo")  # HF_HUB_OFFLINE: the Hub cannot be reached


def test_upload_path_up_to_the_network(exported, monkeypatch):
    *_, out = exported
    sent = {}

    class FakeApi:  # the network boundary: everything before it is real
        def create_repo(self, repo_id, exist_ok):
            sent["repo"] = repo_id

        def upload_folder(self, repo_id, folder_path, commit_message):
            from pathlib import Path

            sent["files"] = sorted(p.name for p in Path(folder_path).iterdir())
            sent["config"] = json.loads((Path(folder_path) / "encoder_config.json").read_text())
            return "ok"

    monkeypatch.setattr("huggingface_hub.HfApi", FakeApi)
    push_encoder(out, "user/class-encoder")
    assert sent["repo"] == "user/class-encoder"
    assert sent["files"] == ["README.md", "encoder_config.json", "model.safetensors"]
    assert sent["config"]["format"] == "class_encoder"


def test_unreachable_hub_names_the_repo_and_keeps_the_folder(exported):
    *_, out = exported
    before = sorted(p.name for p in out.iterdir())
    with pytest.raises(RuntimeError, match="user/class-encoder"):
        push_encoder(out, "user/class-encoder")  # HF_HUB_OFFLINE=1
    assert sorted(p.name for p in out.iterdir()) == before


def test_policy_model_card_is_built_offline(trained):
    policy, *_ = trained
    card = str(policy.generate_model_card("local/pusht_tiny", "class_knn", None, None))
    assert "pip install lerobot_policy_class" in card and "@inproceedings" in card and "tau_nn" in card


def test_bank_command_rebuilds_and_builds_from_an_encoder(exported, pusht_dataset, tmp_path):
    """`lerobot-class bank`: in place on a checkpoint, and a new evaluable checkpoint from an exported encoder."""
    from lerobot_class.cli import main

    _, batch, ckpt, enc = exported
    repo_id, root = pusht_dataset
    original = ClassKnnPolicy.from_pretrained(ckpt).eval()
    rebuilt_dir = tmp_path / "rebuilt"
    assert main(["bank", f"--policy.path={ckpt}", f"--dataset.repo_id={repo_id}", f"--dataset.root={root}",
                 f"--output_dir={rebuilt_dir}"]) == 0  # fmt: skip
    rebuilt = ClassKnnPolicy.from_pretrained(rebuilt_dir).eval()
    torch.testing.assert_close(rebuilt.bank_keys, original.bank_keys)
    from_encoder = tmp_path / "from_encoder"
    assert main(["bank", f"--policy.encoder_path={enc}", f"--dataset.repo_id={repo_id}", f"--dataset.root={root}",
                 f"--output_dir={from_encoder}"]) == 0  # fmt: skip
    assert (from_encoder / "policy_preprocessor.json").exists()
    new = ClassKnnPolicy.from_pretrained(from_encoder).eval()
    assert new.config.bank_size == original.config.bank_size
    torch.testing.assert_close(new.bank_keys, original.bank_keys)  # images normalised as in training


def test_export_records_the_image_statistics_of_training(exported, pusht_meta):
    *_, out = exported
    meta = json.loads((out / "encoder_config.json").read_text())
    for name in ("mean", "std"):  # this checkpoint's processors were saved with the dataset's own stats
        np.testing.assert_allclose(
            meta["image_stats"]["observation.image"][name], pusht_meta.stats["observation.image"][name]
        )
    del meta["image_stats"]  # an encoder exported before the field: LeRobot's default, ImageNet's
    assert encoder_image_stats(meta) == {"observation.image": {k: list(v) for k, v in IMAGENET_STATS.items()}}
