"""Soft InfoNCE (the paper's Eq. 1): positives weighted by 1 - CDF(DTW), all other frames negatives."""

from __future__ import annotations

import torch
import torch.nn.functional as F  # noqa: N812
from torch import Tensor


def soft_info_nce(z: Tensor, w: Tensor, temperature: float) -> tuple[Tensor, dict[str, float]]:
    """Loss of a batch of unnormalised features z (B, D) under soft positive weights w (B, B).

    S = z_hat z_hat^T / temperature; log p_ij = S_ij - logsumexp_{k != i} S_ik (the anchor itself is
    left out of the denominator); each anchor's loss is -sum_j w_ij log p_ij / sum_j w_ij, averaged over
    the anchors that have at least one positive in the batch (the others carry no signal). The diagonal
    of w is ignored: a frame is never its own positive.

    Returns the loss and statistics (mean positives per anchor, share of anchors with a positive).
    """
    b = z.shape[0]
    eye = torch.eye(b, dtype=torch.bool, device=z.device)
    w = w.to(z.dtype).masked_fill(eye, 0.0)
    z = F.normalize(z, dim=-1)
    sim = (z @ z.T) / temperature
    log_p = sim - torch.logsumexp(sim.masked_fill(eye, float("-inf")), dim=1, keepdim=True)
    w_sum = w.sum(dim=1)
    has_pos = w_sum > 0
    # Zero weights times the (finite) off-diagonal log p; the diagonal is masked out of the sum.
    per_anchor = -(w * log_p.masked_fill(eye, 0.0)).sum(dim=1)
    if has_pos.any():
        loss = (per_anchor[has_pos] / w_sum[has_pos]).mean()
    else:
        loss = (sim * 0.0).sum()  # keeps the graph (and DDP) alive on a batch without positives
    stats = {
        "positives_per_anchor": float((w > 0).sum(dim=1).float().mean()),
        "anchors_with_positive": float(has_pos.float().mean()),
    }
    return loss, stats
