"""The pair cache against a brute-force aeon reference and the issue's definition."""

from __future__ import annotations

import numpy as np
import pytest
from aeon.distances import dtw_distance

from lerobot_class.pairs import find_positive_pairs, window_rows
from lerobot_class.pairs.cache import load_or_build_pairs, pair_fingerprint, read_pairs, write_pairs
from lerobot_class.pairs.lookup import PairLookup


def brute_force(actions, episode_index, horizon, quantile, scale=None):
    """Literal definition: every pair's DTW with aeon, sorted by (d, i, j), the floor(qP) first."""
    a = actions * (scale if scale is not None else 1.0)
    n = len(a)
    windows = []
    for t in range(n):
        ep = episode_index[t]
        last = max(k for k in range(n) if episode_index[k] == ep)
        windows.append(np.stack([a[min(t + s, last)] for s in range(horizon)]).T)  # (A, H)
    triples = [(dtw_distance(windows[i], windows[j]), i, j) for i in range(n) for j in range(i + 1, n)]
    triples.sort()
    m = int(np.floor(quantile * len(triples)))
    kept = triples[:m]
    d = np.array([t[0] for t in kept])
    w = np.array([1.0 - np.sum(d <= x) / m for x in d])
    return np.array([t[1] for t in kept]), np.array([t[2] for t in kept]), d, w


def random_episodes(rng, lengths, dim):
    acts = np.concatenate([np.cumsum(rng.normal(size=(n, dim)), axis=0) * 0.1 for n in lengths])
    eps = np.repeat(np.arange(len(lengths)), lengths)
    return acts, eps


@pytest.mark.parametrize("dim,scale", [(2, None), (3, np.array([1.0, 0.5, 2.0]))])
def test_matches_brute_force_aeon(dim, scale):
    rng = np.random.default_rng(dim)
    actions, eps = random_episodes(rng, [9, 3, 14, 6], dim)  # episode of 3 < horizon: padded
    pairs = find_positive_pairs(actions, eps, horizon=5, quantile=0.1, scale=scale)
    i, j, d, w = brute_force(actions, eps, 5, 0.1, scale)
    np.testing.assert_array_equal(pairs.i, i)
    np.testing.assert_array_equal(pairs.j, j)
    np.testing.assert_allclose(pairs.distance, d, rtol=1e-12)
    np.testing.assert_allclose(pairs.weight, w)
    assert pairs.threshold == pytest.approx(d[-1])
    assert pairs.i.dtype == np.int64 and (pairs.i < pairs.j).all()


def test_ties_are_broken_by_index():
    actions = np.zeros((8, 2))  # every pair at distance 0
    pairs = find_positive_pairs(actions, np.zeros(8, int), horizon=3, quantile=0.25)
    assert len(pairs) == 7  # floor(0.25 * 28)
    assert list(zip(pairs.i, pairs.j, strict=True))[:3] == [(0, 1), (0, 2), (0, 3)]
    np.testing.assert_allclose(pairs.weight, 0.0)  # all tied at the largest distance: F = 1


def test_window_padding_repeats_last_action():
    rows = window_rows(np.array([0, 0, 0, 1, 1]), 4)
    np.testing.assert_array_equal(
        rows, [[0, 1, 2, 2], [1, 2, 2, 2], [2, 2, 2, 2], [3, 4, 4, 4], [4, 4, 4, 4]]
    )


def test_nan_action_names_episode_and_frame():
    actions = np.zeros((10, 2))
    actions[7, 1] = np.nan
    with pytest.raises(ValueError, match=r"episode 1 at frame 2"):
        find_positive_pairs(actions, np.repeat([0, 1], 5), horizon=3)


@pytest.mark.parametrize("q", [0.0, 1.0, -0.1, 1.5])
def test_quantile_outside_unit_interval(q):
    with pytest.raises(ValueError, match="strictly between 0 and 1"):
        find_positive_pairs(np.zeros((10, 2)), np.zeros(10, int), quantile=q)


def test_quantile_too_small_for_any_pair():
    with pytest.raises(ValueError, match="keeps no positive pair"):
        find_positive_pairs(np.zeros((10, 2)), np.zeros(10, int), quantile=0.01)


def test_split_episode_is_rejected():
    with pytest.raises(ValueError, match="not contiguous"):
        find_positive_pairs(np.zeros((6, 2)), np.array([0, 0, 1, 1, 0, 0]), horizon=2, quantile=0.5)


def _cache_inputs():
    rng = np.random.default_rng(0)
    actions, eps = random_episodes(rng, [12, 10], 2)
    return actions, eps


def test_cache_round_trip_and_stale_detection(tmp_path, caplog):
    actions, eps = _cache_inputs()
    path = tmp_path / "pairs.npz"
    first = load_or_build_pairs(path, actions, eps, 4, 0.1, progress=False)
    again, why = read_pairs(path, pair_fingerprint(actions, eps, 4, 0.1, None))
    assert why == "" and np.array_equal(again.i, first.i) and np.array_equal(again.weight, first.weight)
    assert [p.name for p in tmp_path.iterdir()] == ["pairs.npz"]  # no temporary file left behind
    moved = actions.copy()
    moved[3] += 1.0
    _, why = read_pairs(path, pair_fingerprint(moved, eps, 4, 0.1, None))
    assert "stale" in why
    with caplog.at_level("INFO"):
        rebuilt = load_or_build_pairs(path, moved, eps, 4, 0.1, progress=False)
    assert "stale" in caplog.text
    assert rebuilt.threshold != first.threshold or not np.array_equal(rebuilt.i, first.i)


def test_corrupted_cache_is_detected_and_rebuilt(tmp_path):
    actions, eps = _cache_inputs()
    path = tmp_path / "pairs.npz"
    pairs = load_or_build_pairs(path, actions, eps, 4, 0.1, progress=False)
    fp = pair_fingerprint(actions, eps, 4, 0.1, None)
    path.write_bytes(path.read_bytes()[:100])  # truncated file
    assert read_pairs(path, fp)[0] is None
    rebuilt = load_or_build_pairs(path, actions, eps, 4, 0.1, progress=False)
    np.testing.assert_array_equal(rebuilt.j, pairs.j)
    # Tampered arrays with an intact zip: the checksum catches it.
    tampered = pairs.__class__(
        pairs.i, pairs.j, pairs.distance, pairs.weight * 0.5, pairs.threshold, pairs.n_frames
    )
    write_pairs(path, tampered, fp)
    with np.load(path) as data:
        members = {k: data[k] for k in data.files}
    members["weight"] = pairs.weight
    np.savez(path, **members)
    assert "checksum" in read_pairs(path, fp)[1]


def test_lookup_matches_pair_dictionary():
    actions, eps = _cache_inputs()
    pairs = find_positive_pairs(actions, eps, horizon=4, quantile=0.2)
    lookup = PairLookup(pairs)
    table = {(int(i), int(j)): w for i, j, w in zip(pairs.i, pairs.j, pairs.weight, strict=True)}
    rows = np.array([0, 5, 5, 3, 21, 7, 1])  # frame 5 drawn twice: not its own positive
    w = lookup.weights(rows)
    for a, ra in enumerate(rows):
        for b, rb in enumerate(rows):
            expected = 0.0 if ra == rb else table.get((min(ra, rb), max(ra, rb)), 0.0)
            assert w[a, b] == pytest.approx(expected, abs=1e-6)


def test_online_pairs_match_the_exact_definition_on_the_whole_sample():
    """With the sample = the whole dataset, online weights of a batch equal the exact cache's."""
    import torch

    from lerobot_class.pairs.online import OnlinePairs, pairwise_dtw

    rng = np.random.default_rng(3)
    actions, eps = random_episodes(rng, [10, 7, 9], 2)
    windows = np.stack([np.stack([actions[r] for r in row]) for row in window_rows(eps, 4)])
    d = pairwise_dtw(torch.from_numpy(windows[:5]), torch.from_numpy(windows)).numpy()
    expected = np.array(
        [[dtw_distance(windows[i].T, windows[j].T) for j in range(len(windows))] for i in range(5)]
    )
    np.testing.assert_allclose(d, expected, rtol=1e-12)
    online = OnlinePairs.from_sample(actions, eps, horizon=4, quantile=0.1, sample_size=1000)
    exact = find_positive_pairs(actions, eps, horizon=4, quantile=0.1)
    assert online.threshold == pytest.approx(exact.threshold)
    rows = np.array([0, 1, 2, 11, 12, 20, 21])
    w = online.weights(torch.from_numpy(windows[rows])).numpy()
    np.testing.assert_allclose(w, PairLookup(exact).weights(rows), atol=1e-6)
