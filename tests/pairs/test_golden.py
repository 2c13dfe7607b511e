"""Golden regression: committed artifacts (tests/golden/) pin class_knn's actions, its bank and the pair cache.

A change that alters any of them fails here. If the change is intended, regenerate with
`python tests/golden/make_golden.py` (see its docstring) and commit the new artifacts with the change.
"""

from __future__ import annotations

import importlib.util
from pathlib import Path

import numpy as np
import pytest
import torch

GOLDEN = Path(__file__).resolve().parents[1] / "golden"
ATOL = 1e-5  # the acting path is fp32; exact pair indices, float64 distances to 1e-9


def _maker():
    spec = importlib.util.spec_from_file_location("make_golden", GOLDEN / "make_golden.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


@pytest.fixture(scope="module")
def golden():
    from lerobot.datasets import LeRobotDatasetMetadata
    from lerobot.policies.factory import make_pre_post_processors

    from lerobot_class.policies.class_knn.modeling_class_knn import ClassKnnPolicy

    mk = _maker()
    ckpt = GOLDEN / "checkpoint"
    policy = ClassKnnPolicy.from_pretrained(str(ckpt), require_bank=True).eval()
    pre, post = make_pre_post_processors(policy.config, pretrained_path=str(ckpt))
    meta = LeRobotDatasetMetadata(mk.REPO_ID, root=GOLDEN / "dataset")
    return mk, policy, pre, post, meta


def test_golden_artifacts_stay_small():
    size = sum(p.stat().st_size for p in GOLDEN.rglob("*") if p.is_file() and "__pycache__" not in p.parts)
    assert size < 1_000_000, f"tests/golden holds {size} bytes; keep it under 1 MB"


def test_dataset_is_the_seeded_walk(golden):
    """The committed dataset is what make_golden.py's generator writes (so regenerating it changes nothing)."""
    from lerobot.datasets import LeRobotDataset

    mk, *_, meta = golden
    ds = LeRobotDataset(mk.REPO_ID, root=GOLDEN / "dataset")
    cols = ds.hf_dataset.with_format("numpy", columns=["action", "observation.state", "episode_index"])[:]
    expected = [mk.episode(k) for k in range(mk.EPISODES)]
    np.testing.assert_array_equal(cols["action"], np.concatenate([a for _, a in expected]))
    np.testing.assert_array_equal(cols["observation.state"], np.concatenate([s for s, _ in expected]))
    assert meta.total_frames == mk.EPISODES * mk.FRAMES


def test_checkpoint_actions_match_golden(golden):
    mk, policy, pre, post, _ = golden
    expected = np.load(GOLDEN / "actions.npz")
    chunks = mk.act(policy, pre, post, expected["states"])
    assert chunks.shape == expected["chunks"].shape
    np.testing.assert_allclose(chunks, expected["chunks"], rtol=0, atol=ATOL * 512)  # actions in [0, 512] px


def test_actions_match_a_literal_knn(golden):
    """Independent reference: softmax(cos / tau) over the k nearest bank keys, written out by hand."""
    mk, policy, pre, post, meta = golden
    states = np.load(GOLDEN / "actions.npz")["states"]
    lo, hi = (np.asarray(meta.stats["observation.state"][s], dtype=np.float64) for s in ("min", "max"))
    a_lo, a_hi = (np.asarray(meta.stats["action"][s], dtype=np.float64) for s in ("min", "max"))
    s = 2 * (states - lo) / (hi - lo) - 1  # LeRobot's MIN_MAX normalisation to [-1, 1]
    with torch.no_grad():
        encoder = policy.ema.module if policy.ema is not None else policy.encoder
        z = encoder.state(torch.from_numpy(s).float()).double()
    keys = torch.nn.functional.normalize(torch.cat([z, torch.from_numpy(s)], dim=-1), dim=-1).numpy()
    bank = policy.bank_keys.double().numpy()
    chunks_n = policy.bank_chunks.double().numpy()
    cfg = policy.config
    out = []
    for q in keys:
        sim = bank @ q
        top = np.argsort(-sim, kind="stable")[: cfg.k_nn]
        w = np.exp((sim[top] - sim[top].max()) / cfg.tau_nn)
        out.append(np.tensordot(w / w.sum(), chunks_n[top], axes=1))
    expected = (np.asarray(out) + 1) / 2 * (a_hi - a_lo) + a_lo
    np.testing.assert_allclose(mk.act(policy, pre, post, states), expected, rtol=0, atol=1e-3)


def test_bank_rebuilt_from_the_dataset_matches_the_checkpoint(golden):
    from lerobot_class.bank import bank_dataset

    mk, policy, pre, _, _ = golden
    stored_keys, stored_chunks = policy.bank_keys.clone(), policy.bank_chunks.clone()
    dataset = bank_dataset(mk.REPO_ID, str(GOLDEN / "dataset"), policy.config.chunk_size)
    policy.refresh_bank(dataset, pre, progress=False)
    torch.testing.assert_close(policy.bank_keys, stored_keys, rtol=0, atol=ATOL)
    torch.testing.assert_close(policy.bank_chunks, stored_chunks, rtol=0, atol=ATOL)


def test_pair_inputs_match_golden(golden):
    from lerobot_class.data import pair_inputs

    mk, policy, _, _, meta = golden
    expected = np.load(GOLDEN / "pairs.npz")
    frames, actions, _ = pair_inputs(mk.golden_config(meta), meta)
    np.testing.assert_array_equal(frames.episode_index, expected["episode_index"])
    np.testing.assert_allclose(actions, expected["actions"], rtol=0, atol=1e-12)


@pytest.mark.parametrize("engine", ["aeon", "numba"])
def test_pairs_match_golden(engine):
    from lerobot_class.pairs import find_positive_pairs

    g = np.load(GOLDEN / "pairs.npz")
    pairs = find_positive_pairs(g["actions"], g["episode_index"], int(g["horizon"]), float(g["quantile"]),
                                engine=engine)  # fmt: skip
    np.testing.assert_array_equal(pairs.i, g["i"])
    np.testing.assert_array_equal(pairs.j, g["j"])
    np.testing.assert_allclose(pairs.distance, g["distance"], rtol=1e-9, atol=1e-12)
    np.testing.assert_allclose(pairs.weight, g["weight"], rtol=1e-9, atol=1e-12)
    assert pairs.threshold == pytest.approx(float(g["threshold"]), rel=1e-9)


def test_pair_cache_round_trip_matches_golden(tmp_path):
    """The cache file path of training (build, write, read back) yields the golden pairs."""
    from lerobot_class.pairs.cache import load_or_build_pairs, pair_fingerprint, read_pairs

    g = np.load(GOLDEN / "pairs.npz")
    args = (g["actions"], g["episode_index"], int(g["horizon"]), float(g["quantile"]), None)
    path = tmp_path / "pairs.npz"
    load_or_build_pairs(path, *args, engine="numba", progress=False)
    pairs, why = read_pairs(path, pair_fingerprint(*args))
    assert pairs is not None, why
    np.testing.assert_array_equal(pairs.i, g["i"])
    np.testing.assert_array_equal(pairs.j, g["j"])
    np.testing.assert_allclose(pairs.weight, g["weight"], rtol=1e-9, atol=1e-12)
