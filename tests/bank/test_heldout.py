"""The held-out retrieval metric: against a literal loop, the split by whole last episodes, checkpoints."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest
import torch
from conftest import preprocessed_batch, tiny_config

from lerobot_class import ClassKnnConfig
from lerobot_class.heldout import (
    HELDOUT_FILE,
    heldout_episodes,
    heldout_retrieval_error,
    heldout_retrieval_errors,
    heldout_skip_reason,
    sweep_temperatures,
    tau_nn_sweep,
)


def literal_heldout_error(keys, chunks, episode_index, held, k, tau):
    """Per query frame: cosine to every bank key, top-k, softmax(sim / tau), weighted chunk, error."""
    keys, chunks = keys.tolist(), chunks.tolist()
    bank = [j for j, e in enumerate(episode_index) if e not in held]
    queries = [i for i, e in enumerate(episode_index) if e in held]

    def cos(a, b):
        return sum(x * y for x, y in zip(a, b, strict=True)) / math.sqrt(
            sum(x * x for x in a) * sum(y * y for y in b)
        )

    abs_err, sq_err, n = 0.0, 0.0, 0
    for i in queries:
        sims = sorted(((cos(keys[i], keys[j]), j) for j in bank), reverse=True)[:k]
        z = sum(math.exp(s / tau) for s, _ in sims)
        for t in range(len(chunks[i])):
            for a in range(len(chunks[i][t])):
                pred = sum(math.exp(s / tau) / z * chunks[j][t][a] for s, j in sims)
                abs_err += abs(pred - chunks[i][t][a])
                sq_err += (pred - chunks[i][t][a]) ** 2
                n += 1
    return abs_err / n, sq_err / n, len(queries), len(bank)


@pytest.mark.parametrize("query_batch_size", [512, 3])
def test_error_equals_a_literal_loop(query_batch_size):
    g = torch.Generator().manual_seed(0)
    lengths = [5, 3, 6, 4, 7, 2, 5, 4, 3, 6]
    episode_index = np.repeat(np.arange(len(lengths)), lengths)
    n = len(episode_index)
    keys = torch.randn(n, 6, generator=g, dtype=torch.float64)
    chunks = torch.rand(n, 3, 2, generator=g, dtype=torch.float64) * 2 - 1
    out = heldout_retrieval_error(
        keys, chunks, episode_index, k=4, temperature=0.1, holdout_fraction=0.2,
        query_batch_size=query_batch_size,
    )  # fmt: skip
    mae, mse, n_q, n_b = literal_heldout_error(keys, chunks, episode_index, {8, 9}, k=4, tau=0.1)
    assert out["heldout_episodes"] == [8, 9]
    assert (out["n_queries"], out["n_bank"]) == (n_q, n_b) == (9, n - 9)
    assert out["chunk_mae"] == pytest.approx(mae, rel=1e-9)
    assert out["chunk_mse"] == pytest.approx(mse, rel=1e-9)
    assert mae > 0.05  # a random bank does not predict random chunks: the comparison is not vacuous


def test_tau_sweep_equals_the_literal_loop_at_each_temperature():
    """Keys with a structure (chunks follow the keys) so that the temperature matters and has a best value."""
    g = torch.Generator().manual_seed(2)
    lengths = [4, 5, 3, 6, 4, 5, 4, 3]
    episode_index = np.repeat(np.arange(len(lengths)), lengths)
    keys = torch.randn(len(episode_index), 4, generator=g, dtype=torch.float64)
    chunks = torch.tanh(keys[:, :2]).unsqueeze(1).repeat(1, 3, 1)
    chunks = chunks + 0.3 * torch.randn(chunks.shape, generator=g, dtype=torch.float64)
    swept = heldout_retrieval_errors(
        keys, chunks, episode_index, k=5, temperatures=sweep_temperatures(0.2), holdout_fraction=0.25,
        query_batch_size=7,
    )  # fmt: skip
    sweep = tau_nn_sweep(swept)
    assert list(sweep["chunk_mae"]) == ["0.05", "0.1", "0.2", "0.4"]
    literal = {
        tau: literal_heldout_error(keys, chunks, episode_index, {6, 7}, k=5, tau=float(tau))[0]
        for tau in sweep["chunk_mae"]
    }
    for tau, err in sweep["chunk_mae"].items():
        assert err == pytest.approx(literal[tau], rel=1e-9), tau
    assert sweep["best_tau_nn"] == float(min(literal, key=literal.get))
    assert len({round(e, 6) for e in literal.values()}) == 4  # the temperatures do differ here
    # One search weighted four ways gives each temperature's figure of its own run.
    for tau, out in swept.items():
        alone = heldout_retrieval_error(keys, chunks, episode_index, 5, tau, 0.25)
        assert out.keys() == alone.keys() and out["heldout_episodes"] == alone["heldout_episodes"]
        for name in ("chunk_mae", "chunk_mse", "n_queries", "n_bank"):
            assert out[name] == pytest.approx(alone[name], rel=1e-12), (tau, name)
    # A temperature with more digits than the JSON keys show: the sweep still runs at it, not at a rounding.
    assert 0.0123456789 in sweep_temperatures(0.0123456789)
    odd = tau_nn_sweep(
        heldout_retrieval_errors(keys, chunks, episode_index, 5, sweep_temperatures(0.0123456789))
    )
    assert odd["best_tau_nn"] in {0.0123456789 * f for f in (0.25, 0.5, 1.0, 2.0)}


def test_a_query_never_retrieves_its_own_episode():
    """Two episodes that are exact copies of each other: a held-out query finds its twin (error 0) only
    because the twin is in the bank; its own frames (also exact matches) are not."""
    g = torch.Generator().manual_seed(1)
    keys = torch.randn(4, 5, generator=g, dtype=torch.float64)
    chunks = torch.randn(4, 2, 3, generator=g, dtype=torch.float64)
    keys, chunks = torch.cat([keys, keys]), torch.cat([chunks, chunks])
    episode_index = np.array([0] * 4 + [1] * 4)
    out = heldout_retrieval_error(keys, chunks, episode_index, k=1, temperature=0.01, holdout_fraction=0.1)
    assert out["chunk_mae"] == pytest.approx(0.0, abs=1e-12)
    # Swap the bank episode's chunks: the prediction now comes from the other episode, not the query's own.
    out = heldout_retrieval_error(
        keys, torch.cat([chunks[:4] + 1.0, chunks[4:]]), episode_index, k=1, temperature=0.01
    )
    assert out["chunk_mae"] == pytest.approx(1.0, rel=1e-9)


@pytest.mark.parametrize(
    ("n_episodes", "fraction", "n_held"),
    [(2, 0.1, 1), (10, 0.1, 1), (11, 0.1, 2), (30, 0.1, 3), (3, 0.9, 2), (20, 0.25, 5)],
)
def test_split_is_the_last_whole_episodes(n_episodes, fraction, n_held):
    rng = np.random.default_rng(0)
    episode_index = rng.permutation(np.repeat(np.arange(n_episodes), 3))  # rows in any order
    held = heldout_episodes(episode_index, fraction)
    assert held.tolist() == list(range(n_episodes - n_held, n_episodes))


def test_one_episode_or_a_bad_fraction_is_a_clear_error():
    with pytest.raises(ValueError, match="at least 2 episodes.*heldout_fraction=0"):
        heldout_episodes(np.zeros(5, dtype=np.int64), 0.1)
    with pytest.raises(ValueError, match="strictly between 0 and 1"):
        heldout_episodes(np.arange(5), 1.0)
    with pytest.raises(ValueError, match="heldout_fraction must lie in"):
        ClassKnnConfig(pretrained_backbone_weights=None, heldout_fraction=1.0)


def dataset_episode_index(repo_id, root) -> np.ndarray:
    """The dataset's episode of every frame, read through LeRobot (independently of the policy)."""
    from lerobot.datasets import LeRobotDataset

    ds = LeRobotDataset(repo_id, root=root)
    cols = ds.hf_dataset.with_format("numpy", columns=["index", "episode_index"])[:]
    assert np.array_equal(cols["index"], np.arange(len(cols["index"])))
    return cols["episode_index"]


def test_skip_reason_names_a_bank_out_of_dataset_order_or_a_single_episode():
    """The metric splits bank rows by episode: it needs row i = frame i and two episodes at least."""
    episodes = np.array([0, 0, 1, 1])
    assert heldout_skip_reason(4, np.arange(4), episodes) is None
    assert "dataset order" in heldout_skip_reason(4, np.array([0, 2, 1, 3]), episodes)
    assert "dataset order" in heldout_skip_reason(3, np.arange(4), episodes)
    assert "heldout_fraction=0" in heldout_skip_reason(4, np.arange(4), np.zeros(4, dtype=int))


def _pretend_training(policy) -> None:
    """Stand-in for training, no loss: move the encoder's weights; the EMA's first update copies them."""
    with torch.no_grad():
        for p in policy.encoder.parameters():
            p.add_(0.5 * torch.randn_like(p))
    policy.update()


def test_checkpoint_holds_trained_and_untrained_figures(pusht_dataset, pusht_meta, tmp_path):
    """The untrained figure is that of a twin policy with the same initial weights that never trained."""
    from lerobot_class.policies.class_knn.modeling_class_knn import ClassKnnPolicy

    repo_id, root = pusht_dataset
    # Keys from the image alone and smooth weights: any change of the encoder moves the figure.
    cfg = dict(k_nn=3, tau_nn=0.5, use_state_in_keys=False)  # 48x48: a 2x2 feature map (32x32: 1x1)
    torch.manual_seed(0)
    policy = ClassKnnPolicy(tiny_config(pusht_meta, **cfg), dataset_meta=pusht_meta)
    torch.manual_seed(0)
    twin = ClassKnnPolicy(tiny_config(pusht_meta, **cfg), dataset_meta=pusht_meta)
    _pretend_training(policy)

    rng = torch.get_rng_state()
    policy._untrained_bank_keys()
    assert torch.equal(torch.get_rng_state(), rng), "the untrained pass must not move training's RNG"

    rng = torch.get_rng_state()
    # Saving re-encodes the bank: a checkpoint written mid-run must not change the rest of the training.
    policy.save_pretrained(tmp_path / "ckpt")
    assert torch.equal(torch.get_rng_state(), rng), "saving a checkpoint must not move training's RNG"
    saved = json.loads((tmp_path / "ckpt" / HELDOUT_FILE).read_text())
    episodes = dataset_episode_index(repo_id, root)
    twin.refresh_bank(progress=False)
    for name, bank in [("trained", policy), ("untrained", twin)]:
        ref = heldout_retrieval_error(bank.bank_keys, bank.bank_chunks, episodes, k=3, temperature=0.5)
        assert saved[name]["chunk_mae"] == pytest.approx(ref["chunk_mae"], rel=1e-5), name
        assert saved[name]["chunk_mse"] == pytest.approx(ref["chunk_mse"], rel=1e-5), name
        assert saved[name]["n_queries"] == 24 and saved[name]["n_bank"] == 48
    assert saved["trained"]["chunk_mae"] != pytest.approx(saved["untrained"]["chunk_mae"], rel=1e-3)
    # The trained encoder's tau_nn sweep includes the configured temperature's figure.
    sweep = saved["tau_nn_sweep"]
    assert sweep["chunk_mae"]["0.5"] == pytest.approx(saved["trained"]["chunk_mae"], rel=1e-9)
    assert sweep["best_tau_nn"] in {float(t) for t in sweep["chunk_mae"]}

    # forward reports the latest figures, which lerobot-train logs with its other training metrics.
    batch = preprocessed_batch(repo_id, root, policy)
    _, out = policy.forward(batch)
    assert out["heldout_chunk_err"] == saved["trained"]["chunk_mae"]
    assert out["heldout_chunk_err_untrained"] == saved["untrained"]["chunk_mae"]

    # A policy that never trained: its bank is the untrained encoding, the two figures coincide.
    twin.save_pretrained(tmp_path / "twin")
    same = json.loads((tmp_path / "twin" / HELDOUT_FILE).read_text())
    assert same["trained"] == same["untrained"]
    assert same["untrained"]["chunk_mae"] == pytest.approx(saved["untrained"]["chunk_mae"], rel=1e-5)


def test_tau_nn_from_heldout_saves_the_sweeps_best(pusht_dataset, pusht_meta, tmp_path):
    """The checkpoint acts with the swept temperature of lowest held-out error (a literal argmin over
    `heldout_retrieval_error` at each temperature); the grid stays centred on the starting tau_nn."""
    from lerobot_class.policies.class_knn.modeling_class_knn import ClassKnnPolicy

    repo_id, root = pusht_dataset
    cfg = dict(k_nn=3, tau_nn=0.5, use_state_in_keys=False, tau_nn_from_heldout=True)
    torch.manual_seed(0)
    policy = ClassKnnPolicy(tiny_config(pusht_meta, **cfg), dataset_meta=pusht_meta)
    _pretend_training(policy)
    policy.save_pretrained(tmp_path / "ckpt")

    episodes = dataset_episode_index(repo_id, root)
    grid = (0.125, 0.25, 0.5, 1.0)  # 0.5 x 1/4 .. 2
    errors = {
        tau: heldout_retrieval_error(policy.bank_keys, policy.bank_chunks, episodes, k=3, temperature=tau)
        for tau in grid
    }
    best = min(grid, key=lambda tau: errors[tau]["chunk_mae"])
    assert best != 0.5, "the test needs a best temperature other than the starting one"
    saved_cfg = json.loads((tmp_path / "ckpt" / "config.json").read_text())
    report = json.loads((tmp_path / "ckpt" / HELDOUT_FILE).read_text())
    assert saved_cfg["tau_nn"] == best and report["tau_nn_selected"] == best
    assert ClassKnnConfig.from_pretrained(tmp_path / "ckpt").tau_nn == best
    # The report's trained figure stays at the starting temperature, so checkpoints compare.
    assert report["tau_nn"] == 0.5
    assert report["trained"]["chunk_mae"] == pytest.approx(errors[0.5]["chunk_mae"], rel=1e-5)

    policy.save_pretrained(tmp_path / "again")  # tau_nn is now `best`: the grid must not move with it
    again = json.loads((tmp_path / "again" / HELDOUT_FILE).read_text())
    assert set(again["tau_nn_sweep"]["chunk_mae"]) == {f"{t:g}" for t in grid}


def test_tau_nn_from_heldout_needs_the_heldout_split(pusht_meta):
    with pytest.raises(ValueError, match="heldout_fraction"):
        tiny_config(pusht_meta, heldout_fraction=0.0, tau_nn_from_heldout=True)


def test_disabled_with_fraction_zero(pusht_meta, tmp_path):
    from lerobot_class.policies.class_knn.modeling_class_knn import ClassKnnPolicy

    policy = ClassKnnPolicy(tiny_config(pusht_meta, heldout_fraction=0.0), dataset_meta=pusht_meta)
    policy.save_pretrained(tmp_path / "ckpt")
    assert (tmp_path / "ckpt" / "model.safetensors").exists()
    assert not (tmp_path / "ckpt" / HELDOUT_FILE).exists()
    assert policy._initial_encoder_state is None


@pytest.mark.slow
def test_lerobot_train_writes_the_metric_at_every_checkpoint(pusht_dataset, tmp_path):
    from conftest import BIN, run

    repo_id, root = pusht_dataset
    out = tmp_path / "train"
    proc = run([
        str(BIN / "lerobot-train"), "--policy.type=class_knn", f"--dataset.repo_id={repo_id}",
        f"--dataset.root={root}", "--policy.push_to_hub=false", "--policy.pretrained_backbone_weights=null",
        "--policy.device=cpu", "--batch_size=8", "--steps=3", "--save_freq=2", "--log_freq=1",
        "--num_workers=0", f"--output_dir={out}", "--policy.pair_quantile=0.05", "--policy.k_nn=4",
        "--policy.spatial_softmax_num_keypoints=8", "--policy.resize_shape=[48,48]",
        "--policy.tau_nn_from_heldout=true",
    ])  # fmt: skip
    figures = {}
    for step in ("000002", "000003"):
        ckpt = out / "checkpoints" / step / "pretrained_model"
        saved = json.loads((ckpt / HELDOUT_FILE).read_text())
        # The checkpoint (policy and train config) acts with the sweep's best temperature.
        best = saved["tau_nn_sweep"]["best_tau_nn"]
        assert saved["tau_nn_selected"] == best and saved["tau_nn"] == 0.01
        assert json.loads((ckpt / "config.json").read_text())["tau_nn"] == best
        assert json.loads((ckpt / "train_config.json").read_text())["policy"]["tau_nn"] == best
        for name in ("trained", "untrained"):
            assert math.isfinite(saved[name]["chunk_mae"]) and saved[name]["chunk_mae"] > 0
            assert saved[name]["n_queries"] == 24 and saved[name]["n_bank"] == 48
        figures[step] = saved
    # The untrained reference is computed once and reused; the trained one follows the encoder.
    assert figures["000002"]["untrained"] == figures["000003"]["untrained"]
    # Step 3's training log line (after the step-2 checkpoint) carries the figure beside the loss.
    log = proc.stdout + proc.stderr
    assert "heldout_chunk_err:" in log and "heldout_chunk_err_untrained:" in log
