"""DTW in torch: batched (B, C) distance matrices on CPU or CUDA, and an exact CUDA pair engine.

`pairwise_dtw` serves the "online" training mode (DTW between the action windows of one batch) and the GPU
engine. The DP runs over the 2H - 1 anti-diagonals of the H x H grid: cells of one anti-diagonal only depend
on the two previous ones, so each step is a handful of vectorised tensor ops over all pairs at once.
Arithmetic matches aeon's: point cost = squared Euclidean distance (channels summed in order), each cell =
cost + min of its three predecessors, no square root.
"""

from __future__ import annotations

import logging
from collections.abc import Callable

import numpy as np
import torch
from tqdm.auto import tqdm

from .planning import check_m, check_windows, plan, total_pairs
from .selection import PositivePairs
from .smallest import select_smallest

logger = logging.getLogger(__name__)

CostFn = Callable[[torch.Tensor, torch.Tensor], torch.Tensor]


def _default_max_pairs(device: torch.device) -> int:
    """Pairs per DP call: bounds the (pairs, H) working tensors (~6 alive at once)."""
    return 1 << 21 if device.type == "cuda" else 1 << 16


def _dtw_diagonals(
    cost_fn: CostFn, lead: tuple[int, ...], h: int, w: int, like: torch.Tensor
) -> torch.Tensor:
    """DTW over the anti-diagonals of an h x w grid; cost_fn(p, q) gives the (*lead, L) costs of cells (p, q).

    Diagonal k is stored by row index p at position p + 1 of a length-(h + 1) vector whose position 0 and
    off-grid cells hold +inf, so cell (p, q) reads (p - 1, q) and (p, q - 1) from diagonal k - 1 at
    positions p and p + 1, and (p - 1, q - 1) from diagonal k - 2 at position p: plain slices, no copies.
    Three buffers rotate; a stale entry is never read, since reads stay within [lo, hi + 1] of diagonal k
    (position 0, or positions above hi + 1 that no earlier diagonal reached, both still +inf).
    """
    bufs = [torch.full((*lead, h + 1), torch.inf, dtype=like.dtype, device=like.device) for _ in range(3)]
    prev2, prev1, cur = bufs
    for k in range(h + w - 1):
        lo, hi = max(0, k - w + 1), min(k, h - 1)
        p = torch.arange(lo, hi + 1, device=like.device)
        cost = cost_fn(p, k - p)
        if k == 0:
            cur[..., 1:2] = cost
        else:
            best = torch.minimum(prev1[..., lo : hi + 1], prev1[..., lo + 1 : hi + 2])
            best = torch.minimum(best, prev2[..., lo : hi + 1])
            cur[..., lo + 1 : hi + 2] = cost + best
        prev2, prev1, cur = prev1, cur, prev2
    return prev1[..., h]


def _check_pair_inputs(x: torch.Tensor, y: torch.Tensor, dtype: torch.dtype | None):
    if x.ndim != 3 or y.ndim != 3 or x.shape[2] != y.shape[2] or min(x.shape[1], y.shape[1]) < 1:
        raise ValueError(
            f"x and y must be (B, H, A) and (C, H', A) windows, got {tuple(x.shape)}, {tuple(y.shape)}."
        )
    dtype = dtype or torch.promote_types(x.dtype, y.dtype)
    if not dtype.is_floating_point:
        dtype = torch.float64
    return x.to(dtype), y.to(device=x.device, dtype=dtype)


@torch.no_grad()
def pairwise_dtw(
    x: torch.Tensor, y: torch.Tensor, dtype: torch.dtype | None = None, max_pairs: int | None = None
) -> torch.Tensor:
    """(B, C) DTW between the windows x (B, H, A) and y (C, H', A), on x's device, without autograd.

    Computes in `dtype` (default: the inputs' promoted floating type; pass torch.float64 for exact pair
    selection) in chunks of at most `max_pairs` pairs, so memory stays O(max_pairs * H).
    """
    x, y = _check_pair_inputs(x, y, dtype)
    b, h, a = x.shape
    c, w = y.shape[:2]
    out = torch.empty((b, c), dtype=x.dtype, device=x.device)
    if b == 0 or c == 0:
        return out
    max_pairs = max_pairs or _default_max_pairs(x.device)
    cols = max(1, min(c, max_pairs // max(b, 1)))
    rows = max(1, min(b, max_pairs // cols))
    for r0 in range(0, b, rows):
        xb = x[r0 : r0 + rows]
        for c0 in range(0, c, cols):
            yb = y[c0 : c0 + cols]

            def cost(p: torch.Tensor, q: torch.Tensor, xb=xb, yb=yb) -> torch.Tensor:
                xp, yq = xb[:, p, :], yb[:, q, :]  # (B', L, A), (C', L, A)
                diff = xp[:, None, :, 0] - yq[None, :, :, 0]
                total = diff * diff
                for ch in range(1, a):
                    diff = xp[:, None, :, ch] - yq[None, :, :, ch]
                    total = total + diff * diff
                return total

            out[r0 : r0 + rows, c0 : c0 + cols] = _dtw_diagonals(cost, (xb.shape[0], yb.shape[0]), h, w, x)
    return out


def torch_positive_pairs(
    windows: np.ndarray,
    m: int,
    device: str | torch.device | None = None,
    progress: bool = False,
    block: int | None = None,
    seed: int = 0,
    sample_size: int | None = None,
) -> PositivePairs:
    """Exactly the m smallest-DTW pairs, every pair evaluated in float64 by `pairwise_dtw` on `device`.

    Same exactness rule as the numba engine: keep every pair under a planned upper bound t_hi, raise t_hi
    and redo if fewer than m survive, then select by (distance, i, j). Memory O(block * N + survivors).
    """
    w = check_windows(windows)
    m = check_m(m, len(w))
    device = torch.device(device or ("cuda" if torch.cuda.is_available() else "cpu"))
    n = len(w)
    block = block or (1024 if device.type == "cuda" else 128)
    x = torch.as_tensor(w, dtype=torch.float64, device=device)
    threshold_plan = plan(w, m, seed=seed, sample_size=sample_size)
    for t in threshold_plan.bounds():
        ds, iis, js = [], [], []
        with tqdm(total=total_pairs(n), desc=f"DTW pairs (torch, {device.type})", unit="pair", unit_scale=True,
                  disable=not progress) as bar:  # fmt: skip
            for a0 in range(0, n - 1, block):
                a1 = min(a0 + block, n - 1)
                dist = pairwise_dtw(x[a0:a1], x[a0 + 1 :], dtype=torch.float64)  # (a1 - a0, n - a0 - 1)
                rows = torch.arange(a0, a1, device=device)[:, None]
                cols = torch.arange(a0 + 1, n, device=device)[None, :]
                keep = (cols > rows) & (dist <= t)
                ii, jj = torch.nonzero(keep, as_tuple=True)
                ds.append(dist[ii, jj].cpu().numpy())
                iis.append((ii + a0).cpu().numpy())
                js.append((jj + a0 + 1).cpu().numpy())
                bar.update(int(((a1 - a0) * (2 * n - a0 - a1 - 1)) // 2))
        d, i, j = np.concatenate(ds), np.concatenate(iis), np.concatenate(js)
        logger.info("torch DTW pass at t_hi=%.6g kept %d pairs (need %d)", t, len(d), m)
        if len(d) >= m:
            return select_smallest(d, i, j, m, n)
        logger.warning("Only %d pairs under t_hi=%.6g, %d needed: raising the bound.", len(d), t, m)
    raise AssertionError("unreachable: the last bound is inf")
