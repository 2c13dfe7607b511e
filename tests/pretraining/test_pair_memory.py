"""The loss's memory of earlier frames: the literal equation over batch + memory, FIFO order, the policy path."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch
from conftest import preprocessed_batch, tiny_config

from lerobot_class.loss import FeatureMemory, soft_info_nce
from lerobot_class.pairs import find_positive_pairs
from lerobot_class.pairs.lookup import PairLookup
from lerobot_class.policies.class_knn.modeling_class_knn import ClassKnnPolicy


def literal_loss_with_memory(z, rows, w_of, memory, memory_rows, tau):
    """Eq. 1 with the candidates j, k running over the batch and the memory, the anchor's own frame left out."""

    def unit(v):
        return [x / math.sqrt(sum(y * y for y in v)) for x in v]

    cands = [(unit(v), r) for v, r in zip(z.tolist(), rows, strict=True)]
    cands += [(unit(v), r) for v, r in zip(memory.tolist(), memory_rows, strict=True)]
    losses = []
    for a, (za, ra) in enumerate(cands[: len(z)]):
        others = [(c, r) for n, (c, r) in enumerate(cands) if n != a and r != ra]
        s = [sum(p * q for p, q in zip(za, c, strict=True)) / tau for c, _ in others]
        w = [w_of(ra, r) for _, r in others]
        if sum(w) == 0:
            continue
        denom = sum(math.exp(x) for x in s)
        losses.append(-sum(wi * (si - math.log(denom)) for wi, si in zip(w, s, strict=True) if wi) / sum(w))
    return sum(losses) / len(losses)


def test_loss_with_memory_matches_the_equation_over_batch_and_memory():
    g = torch.Generator().manual_seed(0)
    rows = [0, 1, 2, 3, 4]
    memory_rows = [5, 6, 2, 7, 8, 9]  # frame 2 is also in the batch: never its own positive or negative
    table = {(0, 5): 0.8, (1, 2): 0.5, (1, 6): 0.3, (3, 9): 0.9, (2, 7): 0.2}

    def w_of(a, b):
        return table.get((min(a, b), max(a, b)), 0.0)

    z = torch.randn(5, 4, generator=g, dtype=torch.float64)
    memory = torch.randn(6, 4, generator=g, dtype=torch.float64)
    w = torch.tensor([[w_of(a, b) if a != b else 0.0 for b in rows] for a in rows], dtype=torch.float64)
    memory_w = torch.tensor([[w_of(a, b) for b in memory_rows] for a in rows], dtype=torch.float64)
    memory_self = torch.tensor([[a == b for b in memory_rows] for a in rows])
    loss, stats = soft_info_nce(z, w, 0.05, memory=memory, memory_w=memory_w, memory_self=memory_self)
    assert loss.item() == pytest.approx(
        literal_loss_with_memory(z, rows, w_of, memory, memory_rows, 0.05), rel=1e-9
    )
    # Anchor 4 has no positive anywhere; 0 and 3 have theirs only in the memory.
    assert stats["anchors_with_positive"] == pytest.approx(4 / 5)
    batch_only, batch_stats = soft_info_nce(z, w, 0.05)
    assert batch_stats["anchors_with_positive"] == pytest.approx(2 / 5)
    assert loss.item() != pytest.approx(batch_only.item())


def test_an_empty_memory_is_the_batch_loss_exactly():
    g = torch.Generator().manual_seed(1)
    z, w = torch.randn(6, 3, generator=g), torch.rand(6, 6, generator=g)
    empty = FeatureMemory(4)
    loss, _ = soft_info_nce(z, w, 0.05, memory=torch.empty(0, 3), memory_w=torch.empty(6, 0),
                            memory_self=torch.empty(6, 0, dtype=torch.bool))  # fmt: skip
    assert loss.item() == soft_info_nce(z, w, 0.05)[0].item() and len(empty) == 0
    with pytest.raises(ValueError, match="memory_w"):
        soft_info_nce(z, w, 0.05, memory=torch.randn(2, 3))


def test_feature_memory_keeps_the_newest_frames_in_order():
    memory = FeatureMemory(5)
    for step in range(3):
        rows = torch.arange(3) + 10 * step
        memory.push(rows[:, None].float().expand(3, 2), rows)
    assert memory.rows.tolist() == [11, 12, 20, 21, 22]
    torch.testing.assert_close(memory.features[:, 0], memory.rows.float())
    memory.push(torch.zeros(7, 2), torch.arange(7))  # a batch larger than the memory: its newest frames
    assert memory.rows.tolist() == [2, 3, 4, 5, 6]
    first, rows = torch.ones(2, 2), torch.arange(2)
    fresh = FeatureMemory(5)
    fresh.push(first, rows)
    first.add_(1.0), rows.add_(1)  # the caller reuses its tensors: the memory holds its own copy
    assert fresh.features.tolist() == [[1.0, 1.0]] * 2 and fresh.rows.tolist() == [0, 1]
    with pytest.raises(ValueError, match="size >= 1"):
        FeatureMemory(0)


def test_lookup_between_batch_and_memory_matches_the_pair_dictionary():
    rng = np.random.default_rng(0)
    actions = rng.normal(size=(40, 2)).cumsum(0)
    pairs = find_positive_pairs(actions, np.repeat([0, 1], 20), horizon=4, quantile=0.2)
    table = {(int(i), int(j)): w for i, j, w in zip(pairs.i, pairs.j, pairs.weight, strict=True)}
    rows, cols = np.array([0, 5, 3, 21]), np.array([5, 7, 1, 30, 22, 0])
    w = PairLookup(pairs).weights(rows, cols)
    assert w.shape == (4, 6)
    for a, ra in enumerate(rows):
        for b, cb in enumerate(cols):
            assert w[a, b] == pytest.approx(
                0.0 if ra == cb else table.get((min(ra, cb), max(ra, cb)), 0.0), abs=1e-6
            )
    with pytest.raises(IndexError, match="Frame rows"):
        PairLookup(pairs).weights(rows, np.array([40]))


def test_policy_memory_adds_earlier_frames_as_positives(pusht_dataset, pusht_meta):
    repo_id, root = pusht_dataset
    cfg = tiny_config(pusht_meta, pair_memory_size=16)
    policy = ClassKnnPolicy(cfg, dataset_stats=pusht_meta.stats, dataset_meta=pusht_meta)
    batch = preprocessed_batch(repo_id, root, policy)
    policy.train()
    _, first = policy.forward(batch)  # nothing remembered yet: the batch alone
    assert len(policy.memory) == 8
    loss, second = policy.forward(batch)  # the same frames remembered: each has more positives now
    loss.backward()
    assert second["positives_per_anchor"] > first["positives_per_anchor"]
    assert len(policy.memory) == 16 and policy.memory.rows.tolist() == batch["index"].tolist() * 2
    policy.eval()
    policy.forward(batch)  # evaluation never writes the memory
    assert len(policy.memory) == 16


def test_memory_config_errors_name_the_fix(pusht_meta):
    with pytest.raises(ValueError, match="pair_memory_size must be >= 0"):
        tiny_config(pusht_meta, pair_memory_size=-1)
    with pytest.raises(ValueError, match="pair_mode='exact'"):
        tiny_config(pusht_meta, pair_memory_size=8, pair_mode="online")
