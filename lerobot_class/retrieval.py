"""Non-parametric acting: similarity-weighted average of the action chunks of the k nearest frames."""

from __future__ import annotations

import torch
import torch.nn.functional as F  # noqa: N812
from torch import Tensor


def knn_action_chunk(query: Tensor, keys: Tensor, chunks: Tensor, k: int, temperature: float) -> Tensor:
    """(B, T, A) chunks: sum_i softmax(cos_i / temperature) * chunk_i over the k most cosine-similar keys.

    query (B, D) and keys (N, D) are L2-normalised here; chunks (N, T, A). k is clipped to N.
    """
    if keys.shape[0] == 0:
        raise ValueError("The retrieval bank is empty: build it (`lerobot-class bank ...`) before acting.")
    sim = F.normalize(query, dim=-1) @ F.normalize(keys, dim=-1).T  # (B, N) cosine similarities
    top_sim, top_idx = sim.topk(min(k, keys.shape[0]), dim=1)
    weights = torch.softmax(top_sim / temperature, dim=1)  # (B, k)
    return torch.einsum("bk,bkta->bta", weights, chunks[top_idx])
