"""soft_info_nce and knn_action_chunk against literal loops over the paper's equations."""

from __future__ import annotations

import math

import pytest
import torch

from lerobot_class.loss import soft_info_nce
from lerobot_class.retrieval import knn_action_chunk


def literal_soft_info_nce(z, w, tau):
    b = len(z)
    zh = [[x / math.sqrt(sum(y * y for y in zi)) for x in zi] for zi in z.tolist()]
    s = [[sum(p * q for p, q in zip(zh[i], zh[j], strict=True)) / tau for j in range(b)] for i in range(b)]
    losses = []
    for i in range(b):
        wi = [0.0 if j == i else float(w[i][j]) for j in range(b)]
        if sum(wi) == 0:
            continue
        denom = sum(math.exp(s[i][k]) for k in range(b) if k != i)
        losses.append(-sum(wi[j] * math.log(math.exp(s[i][j]) / denom) for j in range(b) if wi[j]) / sum(wi))
    return sum(losses) / len(losses)


def test_soft_info_nce_matches_equation_1():
    g = torch.Generator().manual_seed(0)
    z = torch.randn(7, 5, generator=g, dtype=torch.float64)
    w = torch.rand(7, 7, generator=g, dtype=torch.float64) * (torch.rand(7, 7, generator=g) > 0.6)
    w = (w + w.T) / 2
    w[3] = 0  # an anchor without positives is left out...
    w[:, 3] = 0
    w.fill_diagonal_(0.9)  # ...and the diagonal never counts
    loss, stats = soft_info_nce(z, w, temperature=0.05)
    assert loss.item() == pytest.approx(literal_soft_info_nce(z, w, 0.05), rel=1e-9)
    assert stats["anchors_with_positive"] < 1.0


def test_soft_info_nce_without_positives_is_zero_with_gradient():
    z = torch.randn(4, 3, requires_grad=True)
    loss, stats = soft_info_nce(z, torch.zeros(4, 4), 0.05)
    loss.backward()
    assert loss.item() == 0.0 and z.grad is not None and stats["anchors_with_positive"] == 0.0


def literal_knn(query, keys, chunks, k, tau):
    out = []
    for q in query:
        qn = q / q.norm()
        sims = [(float(qn @ (key / key.norm())), n) for n, key in enumerate(keys)]
        sims.sort(key=lambda t: -t[0])
        top = sims[:k]
        ws = [math.exp(s / tau) for s, _ in top]
        out.append(sum(w * chunks[n] for w, (_, n) in zip(ws, top, strict=True)) / sum(ws))
    return torch.stack(out)


def test_knn_action_chunk_matches_paper_formula():
    g = torch.Generator().manual_seed(1)
    query, keys = (
        torch.randn(3, 6, generator=g, dtype=torch.float64),
        torch.randn(40, 6, generator=g, dtype=torch.float64),
    )
    chunks = torch.randn(40, 4, 2, generator=g, dtype=torch.float64)
    got = knn_action_chunk(query, keys, chunks, k=5, temperature=0.1)
    torch.testing.assert_close(got, literal_knn(query, keys, chunks, 5, 0.1))
    # k larger than the bank uses the whole bank
    torch.testing.assert_close(
        knn_action_chunk(query, keys[:3], chunks[:3], 64, 0.1),
        literal_knn(query, keys[:3], chunks[:3], 3, 0.1),
    )


def test_faiss_index_probing_every_list_equals_exact_retrieval():
    pytest.importorskip("faiss")
    from lerobot_class.retrieval import FaissBankIndex

    g = torch.Generator().manual_seed(2)
    keys, query = torch.randn(500, 8, generator=g), torch.randn(4, 8, generator=g)
    chunks = torch.randn(500, 3, 2, generator=g)
    index = FaissBankIndex(keys, nlist=10, nprobe=10)  # every list probed: exhaustive
    torch.testing.assert_close(
        index.action_chunk(query, chunks, k=6, temperature=0.1),
        knn_action_chunk(query, keys, chunks, k=6, temperature=0.1),
        rtol=1e-4,
        atol=1e-5,
    )
