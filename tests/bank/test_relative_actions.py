"""relative_actions: the bank holds each chunk minus its frame's state; acting adds the query's state back."""

from __future__ import annotations

import copy

import numpy as np
import pytest
import torch
from conftest import preprocessed_batch, tiny_config
from lerobot.utils.constants import ACTION, OBS_STATE

from lerobot_class.data import read_dataset_actions
from lerobot_class.policies.class_knn.modeling_class_knn import ClassKnnPolicy
from lerobot_class.policies.class_knn.processor_class_knn import make_class_knn_pre_post_processors


def test_retrieved_chunk_is_the_neighbours_motion_from_the_query_state(pusht_dataset, pusht_meta, tmp_path):
    """k 1, keys from the image only: the query is a bank frame whose state moved by (3, -2) px, so it
    retrieves that frame, and the action chunk that comes out is the frame's raw chunk moved by (3, -2) px."""
    repo_id, root = pusht_dataset
    cfg = tiny_config(pusht_meta, relative_actions=True, k_nn=1, use_state_in_keys=False, n_action_steps=4)
    policy = ClassKnnPolicy(cfg, dataset_stats=pusht_meta.stats, dataset_meta=pusht_meta).eval()
    policy.refresh_bank(progress=False)
    pre, post = make_class_knn_pre_post_processors(cfg, pusht_meta.stats)
    batch = preprocessed_batch(repo_id, root, policy)
    rows = batch["index"].reshape(-1).numpy()

    # The literal chunks, in raw units from the dataset's own columns.
    table = read_dataset_actions(root)
    actions, episodes = table.action.astype(np.float64), table.episode_index
    last = np.array([np.flatnonzero(episodes == e).max() for e in episodes])
    raw = np.stack([actions[np.minimum(np.arange(i, i + cfg.chunk_size), last[i])] for i in rows])

    shift = np.array([3.0, -2.0])
    lo, hi = (np.asarray(pusht_meta.stats[OBS_STATE][k], dtype=np.float64) for k in ("min", "max"))
    moved = dict(batch)
    moved[OBS_STATE] = batch[OBS_STATE] + torch.from_numpy(2.0 * shift / (hi - lo)).to(batch[OBS_STATE])
    got = post(policy.predict_action_chunk(moved)).double().numpy()
    np.testing.assert_allclose(got, raw + shift, atol=1e-3)

    # Without the move it is the frame's own chunk; the bank row itself is not (it is relative).
    np.testing.assert_allclose(post(policy.predict_action_chunk(batch)).double().numpy(), raw, atol=1e-3)
    assert not torch.allclose(policy.bank_chunks[rows, 0], batch[ACTION], atol=1e-3)  # its first action

    # The factor travels with the weights: a loaded checkpoint (no dataset stats) acts the same.
    policy.save_pretrained(tmp_path / "ckpt")
    loaded = ClassKnnPolicy.from_pretrained(tmp_path / "ckpt")
    torch.testing.assert_close(loaded.state_to_action, policy.state_to_action)
    assert not torch.allclose(loaded.state_to_action, torch.ones(2))  # action and state spans differ here
    torch.testing.assert_close(loaded.predict_action_chunk(moved), policy.predict_action_chunk(moved))


def test_relative_actions_need_a_state_that_holds_the_actions(pusht_meta):
    cfg = tiny_config(pusht_meta, relative_actions=True)
    cfg.input_features = {k: v for k, v in cfg.input_features.items() if k != OBS_STATE}
    with pytest.raises(
        ValueError, match=r"relative_actions .* first 2 dimensions of 'observation.state'.*has 0"
    ):
        ClassKnnPolicy(cfg, dataset_stats=pusht_meta.stats, dataset_meta=pusht_meta)


def test_bank_command_switches_the_chunk_mode_without_retraining(
    trained, pusht_dataset, pusht_meta, tmp_path
):
    """`lerobot-class bank --policy.relative_actions=true` on an absolute checkpoint gives the bank and the acting
    of the same weights built relative from the start (checked against literal chunks above); `=false` on that
    checkpoint gives the absolute bank back."""
    from lerobot_class.cli import main

    *_, batch, _, _, ckpt = trained
    repo_id, root = pusht_dataset
    data = [f"--dataset.repo_id={repo_id}", f"--dataset.root={root}"]
    original = ClassKnnPolicy.from_pretrained(ckpt).eval()
    assert not original.config.relative_actions
    rel_dir, abs_dir = tmp_path / "relative", tmp_path / "absolute"
    assert main(["bank", f"--policy.path={ckpt}", "--policy.relative_actions=true", *data,
                 f"--output_dir={rel_dir}"]) == 0  # fmt: skip
    relative = ClassKnnPolicy.from_pretrained(rel_dir).eval()
    assert relative.config.relative_actions

    reference_cfg = copy.deepcopy(original.config)
    reference_cfg.relative_actions = True
    reference = ClassKnnPolicy(reference_cfg, dataset_stats=pusht_meta.stats, dataset_meta=pusht_meta).eval()
    weights = {k: v for k, v in original.state_dict().items() if not k.startswith("bank")}
    reference.load_state_dict(weights, strict=False)
    reference.refresh_bank(progress=False)
    torch.testing.assert_close(relative.state_to_action, reference.state_to_action)
    torch.testing.assert_close(relative.bank_keys, original.bank_keys)  # the encoder did not move
    torch.testing.assert_close(relative.bank_chunks, reference.bank_chunks)
    assert not torch.allclose(relative.bank_chunks, original.bank_chunks, atol=1e-3)
    torch.testing.assert_close(relative.predict_action_chunk(batch), reference.predict_action_chunk(batch))

    assert main(["bank", f"--policy.path={rel_dir}", "--policy.relative_actions=false", *data,
                 f"--output_dir={abs_dir}"]) == 0  # fmt: skip
    absolute = ClassKnnPolicy.from_pretrained(abs_dir).eval()
    assert not absolute.config.relative_actions and "state_to_action" not in absolute.state_dict()
    torch.testing.assert_close(absolute.bank_chunks, original.bank_chunks)
    torch.testing.assert_close(absolute.predict_action_chunk(batch), original.predict_action_chunk(batch))

    # A checkpoint made from the exported encoder takes the same flag (state factor from the dataset's stats).
    from lerobot_class.export import export_encoder

    encoder = export_encoder(ckpt, tmp_path / "encoder")
    from_encoder = tmp_path / "from_encoder"
    assert main(["bank", f"--policy.encoder_path={encoder}", "--policy.relative_actions=true", *data,
                 f"--output_dir={from_encoder}"]) == 0  # fmt: skip
    new = ClassKnnPolicy.from_pretrained(from_encoder).eval()
    assert new.config.relative_actions
    torch.testing.assert_close(new.state_to_action, reference.state_to_action)
    torch.testing.assert_close(new.bank_chunks, reference.bank_chunks)
