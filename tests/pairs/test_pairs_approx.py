"""Approximate pair mode: exact where the candidates cover all pairs, recall equal to a literal count,
cache fingerprints that keep modes apart, sharded and datatrove builds equal to one build."""

from __future__ import annotations

import logging

import numpy as np
import pytest
from aeon.distances import dtw_distance

from lerobot_class.pairs import (
    action_windows,
    find_positive_pairs,
    find_positive_pairs_with_stats,
    num_positives,
)
from lerobot_class.pairs.approximate import (
    WindowFrames,
    approximate_from_frames,
    approximate_positive_pairs,
    quantile_for,
)
from lerobot_class.pairs.cache import load_or_build_pairs, pair_fingerprint, read_pairs, read_stats
from lerobot_class.pairs.recall import recall_anchors
from lerobot_class.pairs.reference import aeon_positive_pairs
from lerobot_class.pairs.shards import build_shard, merge_shards, merge_shards_with_stats, plan_threshold

pytest.importorskip("faiss")

from test_pairs_fast import assert_same  # noqa: E402
from test_pairs_fast import trajectories as fast_trajectories  # noqa: E402


def trajectories(n: int, dim: int, seed: int, lengths: tuple[int, int] = (20, 80)):
    """test_pairs_fast's smooth multi-episode walks, with longer episodes by default."""
    return fast_trajectories(n, dim, seed, lengths)


# few candidates, a 2-D projection and no doubling: the recall is well below 1
LOSSY = {"index": "flat", "pca_dim": 2, "min_candidates": 3, "candidate_factor": 1.5, "max_candidates": 13}


def test_covering_candidates_give_the_exact_set() -> None:
    """k_c >= N - 1 makes every pair a candidate: the set is aeon's, and the measured recall is 1."""
    actions, episodes = trajectories(260, 2, seed=1)
    q = 0.03
    ref = aeon_positive_pairs(action_windows(actions, episodes, 6), num_positives(260, q), progress=False)
    got, stats = find_positive_pairs_with_stats(
        actions,
        episodes,
        horizon=6,
        quantile=q,
        mode="approximate",
        approximate_options={"min_candidates": 300},
    )
    assert_same(ref, got)
    assert stats["recall"] == 1.0 and stats["n_candidates"] == 2 * (
        260 * 259 // 2
    )  # each pair from both ends
    assert stats["index"] == "flat" and stats["mode"] == "approximate"
    # IVF with every list probed is exact kNN too
    ivf = {"index": "ivf", "nlist": 4, "nprobe": 4, "min_candidates": 300}
    assert_same(
        ref, find_positive_pairs(actions, episodes, 6, q, mode="approximate", approximate_options=ivf)
    )


def test_recall_equals_a_literal_count() -> None:
    """stats["recall"] = (exact anchor-row pairs under the same threshold and tie rule held by the set) /
    (those pairs), counted here with aeon's DTW in a plain loop."""
    actions, episodes = trajectories(400, 3, seed=2)
    w = action_windows(actions, episodes, 5)
    n = len(w)
    m = num_positives(n, 0.02)
    options = {**LOSSY, "recall_anchors": 12, "seed": 3}
    pairs, stats = approximate_positive_pairs(w, m, options)
    held = set(zip(pairs.i.tolist(), pairs.j.tolist(), strict=True))
    t, last = pairs.threshold, (int(pairs.i[-1]), int(pairs.j[-1]))
    wanted = set()
    for a in recall_anchors(n, 12, seed=3).tolist():
        for j in range(n):
            if j == a:
                continue
            d = dtw_distance(w[a].T, w[j].T)
            key = (min(a, j), max(a, j))
            if d < t * (1 - 1e-9) or (abs(d - t) <= 1e-9 * t and key <= last):
                wanted.add(key)
    found = len(wanted & held)
    assert stats["recall_pairs"] == len(wanted) and stats["recall_found"] == found
    assert stats["recall"] == pytest.approx(found / len(wanted), abs=1e-12)
    assert stats["recall"] < 0.97  # the literal count is not trivially everything
    # every returned distance is an exact DTW
    for k in range(0, m, max(1, m // 40)):
        assert pairs.distance[k] == pytest.approx(dtw_distance(w[pairs.i[k]].T, w[pairs.j[k]].T), rel=1e-9)


def test_fingerprint_keeps_modes_apart(tmp_path, caplog) -> None:
    actions, episodes = trajectories(200, 2, seed=4)
    args = (actions, episodes, 4, 0.05, None)
    exact = pair_fingerprint(*args)
    assert exact == pair_fingerprint(*args, mode="exact")
    approx = pair_fingerprint(*args, mode="approximate")
    assert approx != exact
    assert approx == pair_fingerprint(*args, mode="approximate", approximate_options={"threads": 1})
    assert approx != pair_fingerprint(*args, mode="approximate", approximate_options={"nprobe": 4})
    with pytest.raises(ValueError, match="Unknown pair mode"):
        pair_fingerprint(*args, mode="fuzzy")
    with pytest.raises(ValueError, match="Unknown approximate option"):
        pair_fingerprint(*args, mode="approximate", approximate_options={"nprob": 4})

    path = tmp_path / "pairs.npz"
    load_or_build_pairs(path, *args, progress=False)
    assert read_stats(path) is None
    with caplog.at_level(logging.INFO):
        approx_pairs = load_or_build_pairs(path, *args, progress=False, mode="approximate")
    assert "stale cache" in caplog.text and "recall" in caplog.text
    stats = read_stats(path)
    assert stats["mode"] == "approximate" and "recall" in stats and "n_candidates" in stats
    assert read_pairs(path, exact)[0] is None and read_pairs(path, approx)[0] is not None
    assert len(approx_pairs) == num_positives(200, 0.05)


def test_memory_refusal_and_quantile_rule() -> None:
    actions, episodes = trajectories(300, 2, seed=5)
    with pytest.raises(ValueError, match=r"above the .* GiB limit. Lower the quantile to at most"):
        find_positive_pairs(
            actions, episodes, 4, 0.4, mode="approximate", approximate_options={"max_memory_gb": 1e-4}
        )
    with pytest.raises(ValueError, match="runs on the numba engine"):
        find_positive_pairs(actions, episodes, 4, 0.1, engine="aeon", mode="approximate")
    q = quantile_for(1_000_000, 40)
    assert 2 * num_positives(1_000_000, q) / 1_000_000 == pytest.approx(40, rel=1e-6)


def test_sharded_approximate_equals_single_build(tmp_path) -> None:
    """Shards agree on t_hi; their merged union is one approximate build (from actions, not windows)."""
    actions, episodes = trajectories(1500, 3, seed=6)
    w = action_windows(actions, episodes, 8)
    m = num_positives(len(w), 0.01)
    options = {"index": "ivf", "nlist": 16, "nprobe": 2, "min_candidates": 8, "candidate_factor": 0.5}
    single = approximate_from_frames(WindowFrames.from_actions(actions, episodes, 8), m, options)
    assert 0.5 < single.stats["recall"] < 1.0  # a lossy candidate set, so the equality means something
    t_hi = plan_threshold(w, m, mode="approximate", approximate_options=options)
    assert t_hi == single.stats["t_hi"]
    for k in range(3):
        build_shard(w, m, t_hi, k, 3, tmp_path, "cfg", mode="approximate", approximate_options=options)
    merged, stats = merge_shards_with_stats(tmp_path, "cfg", w)
    assert_same(single.pairs, merged)
    assert stats["recall"] == single.stats["recall"]
    assert stats["n_candidates"] == single.stats["n_candidates"]
    # an exact shard never merges with approximate ones
    other = tmp_path / "mixed"
    for k in range(3):
        build_shard(
            w, m, t_hi, k, 3, other, "cfg", mode="approximate" if k else "exact", approximate_options=None
        )
    with pytest.raises(ValueError, match="disagree.*mode"):
        merge_shards(other, "cfg")


def test_datatrove_approximate(tmp_path) -> None:
    pytest.importorskip("datatrove")
    from lerobot_class.pairs.distributed import run_local

    actions, episodes = trajectories(700, 2, seed=7)
    w = action_windows(actions, episodes, 6)
    path = tmp_path / "windows.npy"
    np.save(path, w)
    m = num_positives(len(w), 0.02)
    options = {"min_candidates": 6, "candidate_factor": 0.5, "pca_dim": 4}
    single, single_stats = approximate_positive_pairs(w, m, options)
    got, stats = run_local(
        path, tmp_path / "shards", num_shards=2, workers=1, m=m, n_threads=1, mode="approximate",
        approximate_options=options,
    )  # fmt: skip
    assert_same(single, got)
    assert stats["recall"] == single_stats["recall"]
