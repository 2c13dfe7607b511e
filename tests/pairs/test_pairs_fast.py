"""The fast pair engines (numba, torch), sharded build, distributed launcher and approximate mode.

Every exact engine must reproduce the aeon reference: same pairs in the same (distance, i, j) order,
distances to 1e-9 relative, same soft weights and threshold.
"""

from __future__ import annotations

import logging
import shutil

import numpy as np
import pytest
import torch
from aeon.distances import dtw_pairwise_distance

from lerobot_class.pairs import (
    action_windows,
    find_positive_pairs,
    num_positives,
    numba_dtw,
    planning,
    smallest,
)
from lerobot_class.pairs.approximate import approximate_positive_pairs
from lerobot_class.pairs.kernels import _paired_dtw
from lerobot_class.pairs.numba_dtw import numba_positive_pairs
from lerobot_class.pairs.planning import check_windows, pair_from_index
from lerobot_class.pairs.recall import pair_recall
from lerobot_class.pairs.reference import aeon_positive_pairs
from lerobot_class.pairs.selection import PositivePairs
from lerobot_class.pairs.shards import (
    InsufficientPairsError,
    build_shard,
    merge_shards,
    plan_threshold,
    shard_path,
    shard_rows,
)
from lerobot_class.pairs.torch_dtw import pairwise_dtw, torch_positive_pairs


def dtw_of_pairs(windows: np.ndarray, i: np.ndarray, j: np.ndarray) -> np.ndarray:
    """Exact DTW of the pairs (windows[i[k]], windows[j[k]]) by the engines' own one-pair kernel."""
    w = check_windows(windows)
    return _paired_dtw(
        w, w.min(axis=1), w.max(axis=1), np.asarray(i, np.int64), np.asarray(j, np.int64), np.inf
    )


def trajectories(
    n: int, dim: int, seed: int, lengths: tuple[int, int] = (3, 60)
) -> tuple[np.ndarray, np.ndarray]:
    """Smooth multi-episode random walks; episode lengths drawn in `lengths` (some shorter than H)."""
    rng = np.random.default_rng(seed)
    actions, episodes, total, e = [], [], 0, 0
    while total < n:
        size = min(int(rng.integers(lengths[0], lengths[1] + 1)), n - total)
        steps = rng.normal(0.0, 0.3, size=(size, dim))
        actions.append(np.cumsum(np.cumsum(steps, axis=0) * 0.2, axis=0) + rng.normal(0.0, 1.0, size=dim))
        episodes.append(np.full(size, e))
        total += size
        e += 1
    return np.concatenate(actions), np.concatenate(episodes)


def assert_same(ref: PositivePairs, got: PositivePairs) -> None:
    assert got.n_frames == ref.n_frames
    np.testing.assert_array_equal(got.i, ref.i)
    np.testing.assert_array_equal(got.j, ref.j)
    np.testing.assert_allclose(got.distance, ref.distance, rtol=1e-9, atol=1e-12)
    np.testing.assert_array_equal(got.weight, ref.weight)
    assert got.threshold == pytest.approx(ref.threshold, rel=1e-9, abs=1e-12)


def windows_of(n: int, dim: int, seed: int, horizon: int = 16, **kw) -> np.ndarray:
    actions, episodes = trajectories(n, dim, seed, **kw)
    return action_windows(actions, episodes, horizon)


@pytest.mark.parametrize(
    ("n", "dim", "horizon", "quantile", "sample_size"),
    [
        (300, 2, 16, 0.025, 2_000),  # sampled plan: the tile pass runs
        (260, 10, 16, 0.05, 2_000),
        (200, 3, 16, 0.025, 10**6),  # exhaustive plan (all pairs sampled)
        (150, 1, 4, 0.1, 500),
        (120, 2, 1, 0.03, 500),  # horizon 1: DTW = one squared distance
        (140, 2, 3, 0.03, 500),  # horizon below the 4-cell bound
    ],
)
def test_numba_matches_aeon(n, dim, horizon, quantile, sample_size) -> None:
    w = windows_of(n, dim, seed=n + dim, horizon=horizon)
    m = num_positives(len(w), quantile)
    assert_same(
        aeon_positive_pairs(w, m, progress=False), numba_positive_pairs(w, m, sample_size=sample_size)
    )


@pytest.mark.parametrize("numpy_up_to", [0, smallest.NUMPY_CANDIDATES], ids=["numba-select", "numpy-select"])
def test_numba_ties_padding_and_scale(numpy_up_to, monkeypatch) -> None:
    """Exact ties everywhere: actions on a 0.5 grid (all arithmetic exact), constant and duplicated episodes,
    episodes shorter than the horizon; plus a per-dimension scale. Both selection paths."""
    monkeypatch.setattr(smallest, "NUMPY_CANDIDATES", numpy_up_to)
    rng = np.random.default_rng(7)
    parts = [np.round(np.cumsum(rng.integers(-1, 2, size=(40, 2)), axis=0) * 0.5, 1)]
    parts.append(np.full((25, 2), 1.5))  # constant actions
    parts.append(parts[0][:30].copy())  # duplicated (partial) episode
    parts.append(np.full((3, 2), -0.5))  # shorter than the horizon
    parts.append(parts[0].copy())  # exact duplicate episode
    parts.append(np.array([[0.0, 0.5]]))  # single-frame episode
    actions = np.concatenate(parts)
    episodes = np.concatenate([np.full(len(p), k) for k, p in enumerate(parts)])
    for scale in (None, np.array([1.0, 0.5])):
        w = action_windows(actions, episodes, 16, scale)
        for quantile in (0.01, 0.1):
            m = num_positives(len(w), quantile)
            ref = aeon_positive_pairs(w, m, progress=False)
            assert len(np.unique(ref.distance)) < len(ref) // 2  # the selection really cuts through ties
            assert_same(ref, numba_positive_pairs(w, m, sample_size=300))
            assert_same(ref, numba_positive_pairs(w, m, sample_size=10**6))


def test_both_selections_equal_a_literal_sort(monkeypatch) -> None:
    """select_smallest's numpy and numba paths against sorted() of (d, i, j) tuples, ties cut at the m-th."""
    rng = np.random.default_rng(5)
    n, size, m = 60, 1500, 400
    d = rng.integers(0, 40, size).astype(np.float64) * 0.25  # many exact ties, one straddling rank m
    k = rng.choice(n * (n - 1) // 2, size, replace=False)
    i, j = planning.pair_from_index(k, n)
    literal = sorted(zip(d.tolist(), i.tolist(), j.tolist(), strict=True))[:m]
    dist = np.array([t[0] for t in literal])
    weight = 1.0 - np.array([np.sum(dist <= x) for x in dist]) / m  # 1 - empirical CDF of the kept distances
    for numpy_up_to in (0, smallest.NUMPY_CANDIDATES):
        monkeypatch.setattr(smallest, "NUMPY_CANDIDATES", numpy_up_to)
        got = smallest.select_smallest(d, i, j, m, n)
        assert [(a, b, c) for a, b, c in zip(got.distance, got.i, got.j, strict=True)] == literal
        np.testing.assert_array_equal(got.weight, weight)
        assert got.threshold == literal[-1][0]


def test_numba_without_shared_frames() -> None:
    """Windows that do not slide (shuffled, or independent noise) take the general tiling path."""
    rng = np.random.default_rng(2)
    shuffled = windows_of(260, 2, seed=6)[rng.permutation(260)]
    noise = rng.normal(size=(150, 16, 3))
    for w in (shuffled, noise):
        m = num_positives(len(w), 0.03)
        assert_same(aeon_positive_pairs(w, m, progress=False), numba_positive_pairs(w, m, sample_size=1_000))


def test_plan_when_dtw_equals_the_diagonal() -> None:
    """Constant windows: DTW equals the diagonal's squared L2 in reals, and differs from it by rounding."""
    rng = np.random.default_rng(12)
    w = np.repeat(rng.normal(size=(400, 1, 3)), 16, axis=1)
    m = num_positives(len(w), 0.025)
    for seed in range(5):
        assert np.isfinite(planning.plan(w, m, seed=seed, sample_size=5_000).first)
    assert_same(aeon_positive_pairs(w, m, progress=False), numba_positive_pairs(w, m, sample_size=5_000))


def test_raised_bound_when_the_plan_is_too_small(monkeypatch, caplog) -> None:
    w = windows_of(200, 2, seed=3)
    m = num_positives(len(w), 0.05)
    monkeypatch.setattr(planning.ThresholdPlan, "bounds", lambda self: iter([1e-6, 1e-3, np.inf]))
    with caplog.at_level(logging.WARNING):
        got = numba_positive_pairs(w, m, sample_size=500)
    assert "raising the bound" in caplog.text
    assert_same(aeon_positive_pairs(w, m, progress=False), got)


def test_find_positive_pairs_engines(one_torch_thread) -> None:
    actions, episodes = trajectories(220, 3, seed=11)
    ref = find_positive_pairs(actions, episodes, quantile=0.03, engine="aeon")
    assert_same(ref, find_positive_pairs(actions, episodes, quantile=0.03, engine="numba"))
    assert_same(ref, find_positive_pairs(actions, episodes, quantile=0.03, engine="auto"))
    assert_same(ref, find_positive_pairs(actions, episodes, quantile=0.03, engine="torch"))
    with pytest.raises(ValueError, match="Unknown pair engine"):
        find_positive_pairs(actions, episodes, engine="nope")


def test_input_validation() -> None:
    w = windows_of(50, 2, seed=1)
    with pytest.raises(ValueError, match="m must lie"):
        numba_positive_pairs(w, 0)
    bad = w.copy()
    bad[7, 3, 1] = np.nan
    with pytest.raises(ValueError, match="window 7"):
        numba_positive_pairs(bad, 5)


def test_pair_from_index() -> None:
    for n in (2, 3, 10, 97):
        i, j = pair_from_index(np.arange(n * (n - 1) // 2), n)
        ri, rj = np.triu_indices(n, k=1)
        np.testing.assert_array_equal(i, ri)
        np.testing.assert_array_equal(j, rj)


# ---------------------------------------------------------------------------------------------- torch


@pytest.fixture
def one_torch_thread():
    """Small CPU tensors: one intra-op thread avoids spin-wait stalls on a busy shared machine."""
    old = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(old)


@pytest.mark.parametrize(("h", "h2", "dim"), [(16, 16, 2), (16, 16, 10), (5, 9, 3), (1, 1, 2), (7, 1, 1)])
def test_pairwise_dtw_matches_aeon(h, h2, dim, one_torch_thread) -> None:
    rng = np.random.default_rng(h * 100 + h2 * 10 + dim)
    x, y = rng.normal(size=(9, h, dim)), rng.normal(size=(13, h2, dim))
    ref = dtw_pairwise_distance(x.transpose(0, 2, 1), y.transpose(0, 2, 1))
    got = pairwise_dtw(torch.from_numpy(x), torch.from_numpy(y))
    assert got.dtype == torch.float64 and got.shape == (9, 13)
    np.testing.assert_allclose(got.numpy(), ref, rtol=1e-12)
    chunked = pairwise_dtw(torch.from_numpy(x), torch.from_numpy(y), max_pairs=7)
    np.testing.assert_array_equal(chunked.numpy(), got.numpy())
    f32 = pairwise_dtw(torch.from_numpy(x).float(), torch.from_numpy(y).float())
    assert f32.dtype == torch.float32
    np.testing.assert_allclose(f32.numpy(), ref, rtol=1e-4)


def test_pairwise_dtw_on_windows_matches_aeon(one_torch_thread) -> None:
    w = windows_of(120, 2, seed=5)
    ref = dtw_pairwise_distance(np.ascontiguousarray(w.transpose(0, 2, 1)))
    got = pairwise_dtw(torch.from_numpy(w), torch.from_numpy(w)).numpy()
    np.testing.assert_allclose(got, ref, rtol=1e-12, atol=1e-12)


def test_torch_engine_matches_aeon(one_torch_thread) -> None:
    w = windows_of(240, 3, seed=9)
    m = num_positives(len(w), 0.025)
    got = torch_positive_pairs(w, m, device="cpu", block=50, sample_size=2_000)
    assert_same(aeon_positive_pairs(w, m, progress=False), got)


# ---------------------------------------------------------------------------------------------- shards


def test_shard_rows_cover_all_anchors() -> None:
    for n, k in ((10, 3), (100, 7), (5, 9)):
        rows = [shard_rows(n, s, k) for s in range(k)]
        assert rows[0][0] == 0 and rows[-1][1] == n
        assert all(a[1] == b[0] for a, b in zip(rows, rows[1:], strict=False))


def test_sharded_build_equals_single_build(tmp_path, caplog) -> None:
    w = windows_of(320, 2, seed=21)
    m = num_positives(len(w), 0.025)
    single = numba_positive_pairs(w, m, sample_size=2_000)
    t_hi = plan_threshold(w, m, seed=0)
    assert t_hi == plan_threshold(w, m, seed=0)  # deterministic
    for k in range(4):
        build_shard(w, m, t_hi, k, 4, tmp_path, settings_fingerprint="cfg-a")
    assert_same(single, merge_shards(tmp_path, "cfg-a"))
    # resume: a valid shard is skipped
    before = shard_path(tmp_path, 2, 4).stat().st_mtime_ns
    with caplog.at_level(logging.INFO):
        build_shard(w, m, t_hi, 2, 4, tmp_path, settings_fingerprint="cfg-a")
    assert "skipping" in caplog.text
    assert shard_path(tmp_path, 2, 4).stat().st_mtime_ns == before
    assert not list(tmp_path.glob(".*tmp"))


def test_merge_refusals_and_corrupt_resume(tmp_path) -> None:
    w = windows_of(200, 2, seed=4)
    m = num_positives(len(w), 0.03)
    t_hi = plan_threshold(w, m)
    for k in range(3):
        build_shard(w, m, t_hi, k, 3, tmp_path, settings_fingerprint="cfg")
    single = merge_shards(tmp_path, "cfg")

    with pytest.raises(ValueError, match="settings 'cfg', expected 'other'"):
        merge_shards(tmp_path, "other")

    missing = shard_path(tmp_path, 1, 3)
    moved = tmp_path / "aside.npz"
    missing.rename(moved)
    with pytest.raises(ValueError, match="Missing 1 of 3 shards.*shard-00001-of-00003.npz"):
        merge_shards(tmp_path, "cfg")
    moved.rename(missing)

    copy = tmp_path / "shard-00001-of-00003.copy.npz"
    shutil.copy(missing, copy)
    with pytest.raises(ValueError, match="Duplicate shard 1"):
        merge_shards(tmp_path, "cfg")
    copy.unlink()

    other_dir = tmp_path / "other"
    build_shard(w, m, t_hi * 1.5, 0, 3, other_dir, settings_fingerprint="cfg")
    shutil.copy(shard_path(other_dir, 0, 3), shard_path(tmp_path, 0, 3))
    with pytest.raises(ValueError, match="disagree.*t_hi"):
        merge_shards(tmp_path, "cfg")
    build_shard(w, m, t_hi, 0, 3, tmp_path, settings_fingerprint="cfg")  # other settings: rebuilt

    path = shard_path(tmp_path, 2, 3)
    data = path.read_bytes()
    path.write_bytes(data[: len(data) // 2])  # a crashed/partial write
    with pytest.raises(ValueError, match="Corrupted shard file .*shard-00002-of-00003.npz"):
        merge_shards(tmp_path, "cfg")
    build_shard(w, m, t_hi, 2, 3, tmp_path, settings_fingerprint="cfg")  # resume rebuilds it
    assert_same(single, merge_shards(tmp_path, "cfg"))

    with np.load(path) as z:
        members = {key: z[key] for key in z.files}
    members["distance"] = members["distance"] * (1 + 1e-15)  # silent corruption, stale checksum
    np.savez(path, **members)
    with pytest.raises(ValueError, match="Corrupted shard file .*checksum"):
        merge_shards(tmp_path, "cfg")


def test_merge_with_too_small_bound(tmp_path) -> None:
    w = windows_of(150, 2, seed=8)
    m = num_positives(len(w), 0.05)
    for k in range(2):
        build_shard(w, m, 1e-9, k, 2, tmp_path)
    with pytest.raises(InsufficientPairsError, match="larger t_hi"):
        merge_shards(tmp_path, "")


# ---------------------------------------------------------------------------------------------- approximate


def pairs_of(edges: list[tuple[int, int]], n: int) -> PositivePairs:
    i, j = np.array(edges).T
    d = np.arange(len(edges), dtype=float)
    return PositivePairs(i=i, j=j, distance=d, weight=1 - d / len(d), threshold=d[-1], n_frames=n)


def test_pair_recall() -> None:
    exact = pairs_of([(0, 1), (0, 2), (1, 3), (2, 3)], 5)
    approx = pairs_of([(2, 3), (0, 1), (1, 2), (0, 4)], 5)
    assert pair_recall(approx, exact) == 0.5
    assert pair_recall(exact, exact) == 1.0
    with pytest.raises(ValueError, match="different datasets"):
        pair_recall(pairs_of([(0, 1)], 6), exact)


def test_approximate_mode() -> None:
    """ANN candidates (exact flat kNN below flat_max) + exact DTW: high recall, exact distances; candidates
    covering all pairs give the exact set (more cases in test_pairs_approx.py)."""
    w = windows_of(400, 2, seed=13, lengths=(40, 120))
    n = len(w)
    m = num_positives(n, 0.025)
    exact = aeon_positive_pairs(w, m, progress=False)
    approx, stats = approximate_positive_pairs(w, m, {"candidate_factor": 2.0})
    assert len(approx) == m and m <= stats["n_candidates"] < n * (n - 1) // 4  # < half the pairs, twice
    assert pair_recall(approx, exact) >= 0.95
    assert stats["recall"] >= 0.95
    d = dtw_of_pairs(w, approx.i, approx.j)  # every returned distance is an exact DTW
    np.testing.assert_array_equal(approx.distance, d)
    full, stats = approximate_positive_pairs(w, m, {"min_candidates": n})
    assert stats["n_candidates"] == n * (n - 1)  # every pair, from both ends
    assert_same(exact, full)


def test_approximate_mode_ivf() -> None:
    pytest.importorskip("faiss")
    w = windows_of(1200, 3, seed=14, lengths=(40, 120))
    m = num_positives(len(w), 0.02)
    approx, stats = approximate_positive_pairs(w, m, {"index": "ivf", "nlist": 8, "nprobe": 8})
    assert stats["backend"] == "faiss" and stats["index"] == "ivf" and len(approx) == m
    exact = aeon_positive_pairs(w, m, progress=False)
    assert pair_recall(approx, exact) >= 0.95
    np.testing.assert_array_equal(approx.distance, dtw_of_pairs(w, approx.i, approx.j))
    hnsw, stats = approximate_positive_pairs(w, m, {"index": "hnsw", "hnsw_m": 16, "ef_search": 64})
    assert stats["index"] == "hnsw" and pair_recall(hnsw, exact) >= 0.95


# ---------------------------------------------------------------------------------------------- datatrove


def test_datatrove_local_launcher(tmp_path) -> None:
    pytest.importorskip("datatrove")
    from lerobot_class.pairs.distributed import PairShardStep, run_local, run_slurm

    w = windows_of(260, 2, seed=17)
    path = tmp_path / "windows.npy"
    np.save(path, w)
    m = num_positives(len(w), 0.025)
    got, _ = run_local(path, tmp_path / "shards", num_shards=3, workers=1, n_threads=1)
    assert_same(numba_positive_pairs(w, m), got)
    executor = run_slurm(path, tmp_path / "slurm", num_shards=5, partition="cpu", launch=False)
    assert executor.world_size == 5 and isinstance(executor.pipeline[0], PairShardStep)


# ---------------------------------------------------------------------------------------------- exact engine


def test_tile_pass_keeps_every_pair_under_t() -> None:
    """The cascade (box tests per sub-block, first + last cell, envelope, 8-lane and one-by-one DP) keeps
    exactly the pairs whose aeon DTW is <= t, for thresholds from very selective to loose."""
    w = windows_of(700, 2, seed=33, lengths=(5, 120))
    tiles = numba_dtw.FrameTiles(w)
    assert tiles.regular.any() and not tiles.regular.all()  # both DP paths run
    full = dtw_pairwise_distance(np.ascontiguousarray(w.transpose(0, 2, 1)))
    iu, ju = np.triu_indices(len(w), k=1)
    ref = full[iu, ju]
    for t in np.quantile(ref, [0.001, 0.02, 0.2]):
        d, i, j = numba_dtw.collect_pairs(tiles, float(t))
        order = np.lexsort((j, i))
        keep = ref <= t
        np.testing.assert_array_equal(i[order], iu[keep])
        np.testing.assert_array_equal(j[order], ju[keep])
        np.testing.assert_allclose(d[order], ref[keep], rtol=1e-12, atol=1e-12)


def test_numba_lanes_match_aeon_and_pairwise_bits() -> None:
    """Several tiles and sub-blocks of sliding windows: same pairs as aeon, and every distance has the bits
    of `dtw_of_pairs` (the DP lanes reproduce the one-pair DP exactly)."""
    w = windows_of(900, 3, seed=31, lengths=(5, 150))
    m = num_positives(len(w), 0.02)
    got = numba_positive_pairs(w, m, sample_size=5_000)
    assert_same(aeon_positive_pairs(w, m, progress=False), got)
    np.testing.assert_array_equal(got.distance, dtw_of_pairs(w, got.i, got.j))
