"""A cheap learning signal: kNN retrieval error on held-out episodes, computed from the bank itself.

At every checkpoint the policy re-encodes the training dataset into its bank anyway. Using the last
episodes' frames as queries against a bank of the other episodes tells whether the encoder is learning
(the error should fall below the same figure for the untrained encoder) without running a simulator.
"""

from __future__ import annotations

import logging
import math
from collections.abc import Callable, Mapping, Sequence
from typing import Any

import numpy as np
import torch
from torch import Tensor

from .retrieval import cosine_top_k, weighted_chunks

logger = logging.getLogger(__name__)

HELDOUT_FILE = "heldout_retrieval.json"
# The paper picks tau_nn by validation retrieval error; the report tries the configured one times these.
TAU_FACTORS = (0.25, 0.5, 1.0, 2.0)


def heldout_episodes(episode_index: np.ndarray, holdout_fraction: float) -> np.ndarray:
    """The held-out episode ids: the last ceil(fraction * n_episodes), at least 1 and at most n - 1.

    "Last" means the highest episode ids. Raises ValueError when there are fewer than 2 episodes (no bank
    would be left) or the fraction is outside (0, 1).
    """
    if not 0.0 < holdout_fraction < 1.0:
        raise ValueError(f"holdout_fraction must lie strictly between 0 and 1, got {holdout_fraction}.")
    episodes = np.unique(np.asarray(episode_index))
    if len(episodes) < 2:
        raise ValueError(
            f"The held-out retrieval error needs at least 2 episodes (queries and a bank), the dataset has "
            f"{len(episodes)}. Record more episodes or set --policy.heldout_fraction=0 to disable it."
        )
    # The small epsilon keeps float products such as 0.1 * 30 = 3.0000000000000004 from rounding up.
    n_held = min(max(1, math.ceil(holdout_fraction * len(episodes) - 1e-9)), len(episodes) - 1)
    return episodes[-n_held:]


@torch.no_grad()
def heldout_retrieval_errors(
    keys: Tensor,
    chunks: Tensor,
    episode_index: np.ndarray | Tensor,
    k: int,
    temperatures: Sequence[float],
    holdout_fraction: float = 0.1,
    query_batch_size: int = 512,
) -> dict[float, dict[str, Any]]:
    """Error of the policy's kNN prediction for held-out frames, retrieved from a bank of the other episodes,
    at each of `temperatures` (one search, weighted once per temperature).

    keys (N, D) and chunks (N, T, A) are the bank rows in dataset order, `episode_index` (N,) their episodes.
    Each query frame's chunk is predicted exactly as the policy acts (`cosine_top_k`, then
    `weighted_chunks`: softmax(sim / temperature) weights; the exact search, whatever `retrieval_index`
    says) and compared with its true normalised chunk. `chunk_mae` is the mean absolute difference and
    `chunk_mse` the mean squared difference, both over every query, chunk step and action dimension, in
    normalised units (min-max actions lie in [-1, 1]).
    """
    episode_index = np.asarray(torch.as_tensor(episode_index).cpu())
    if len(episode_index) != len(keys) or len(keys) != len(chunks):
        raise ValueError(
            f"keys ({len(keys)}), chunks ({len(chunks)}) and episode_index ({len(episode_index)}) must "
            "hold one row per frame, in the same order."
        )
    held = heldout_episodes(episode_index, holdout_fraction)
    is_query = torch.from_numpy(np.isin(episode_index, held)).to(keys.device)
    bank_keys, bank_chunks = keys[~is_query], chunks[~is_query]
    query_keys, query_chunks = keys[is_query], chunks[is_query]
    sums = {tau: [0.0, 0.0] for tau in temperatures}  # tau -> [sum |error|, sum error^2]
    for start in range(0, len(query_keys), query_batch_size):
        stop = start + query_batch_size
        top_sim, top_idx = cosine_top_k(query_keys[start:stop], bank_keys, k)
        for tau, acc in sums.items():
            diff = (weighted_chunks(top_sim, top_idx, bank_chunks, tau) - query_chunks[start:stop]).double()
            acc[0] += float(diff.abs().sum())
            acc[1] += float(diff.square().sum())
    n_values = query_chunks.numel()
    return {
        tau: {
            "chunk_mae": abs_sum / n_values,
            "chunk_mse": sq_sum / n_values,
            "n_queries": len(query_keys),
            "n_bank": len(bank_keys),
            "heldout_episodes": [int(e) for e in held],
        }
        for tau, (abs_sum, sq_sum) in sums.items()
    }


def heldout_retrieval_error(
    keys: Tensor,
    chunks: Tensor,
    episode_index: np.ndarray | Tensor,
    k: int,
    temperature: float,
    holdout_fraction: float = 0.1,
    query_batch_size: int = 512,
) -> dict[str, Any]:
    """`heldout_retrieval_errors` at one temperature."""
    return heldout_retrieval_errors(
        keys, chunks, episode_index, k, (temperature,), holdout_fraction, query_batch_size
    )[temperature]


def sweep_temperatures(tau_nn: float) -> tuple[float, ...]:
    """tau_nn x `TAU_FACTORS`: powers of two, so each is exact and the factor-1 entry is tau_nn itself."""
    return tuple(tau_nn * f for f in TAU_FACTORS)


def tau_nn_sweep(errors: Mapping[float, dict[str, Any]]) -> dict[str, Any]:
    """The chunk MAE of `heldout_retrieval_errors` per temperature, and the tau_nn with the lowest.

    tau_nn only weights the retrieved neighbours, so it can be chosen after training, at no cost to the
    encoder: this is the validation choice the paper makes (from {0.01, 0.02}), over a wider grid
    (`sweep_temperatures`).
    """
    maes = {tau: err["chunk_mae"] for tau, err in errors.items()}
    return {
        "chunk_mae": {f"{tau:g}": mae for tau, mae in maes.items()},
        "best_tau_nn": min(maes, key=maes.get),
    }


def heldout_skip_reason(bank_rows: int, frame_index: np.ndarray, episode_index: np.ndarray) -> str | None:
    """Why the metric cannot be computed from this bank (None when it can).

    The bank must be the training dataset's frames in dataset order (row i = frame i), so that its rows can
    be split by episode, and there must be two episodes at least (queries and a bank).
    """
    if len(frame_index) != bank_rows or not np.array_equal(frame_index, np.arange(bank_rows)):
        return f"the bank ({bank_rows} rows) is not the training dataset's frames in dataset order."
    if len(np.unique(episode_index)) < 2:
        return (
            "the dataset has a single episode (it needs queries and a bank from different episodes). "
            "Set --policy.heldout_fraction=0 to silence this."
        )
    return None


def heldout_report(
    trained: dict[str, Any],
    untrained: dict[str, Any] | None,
    *,
    holdout_fraction: float,
    k: int,
    temperature: float,
    ema_step: int | None,
    tau_sweep: dict[str, Any] | None = None,
) -> dict[str, Any]:
    """The JSON written next to a checkpoint: both figures of `heldout_retrieval_error`, their settings and
    the trained encoder's `tau_nn_sweep`."""
    return {
        "metric": "normalised action-chunk error of the kNN prediction for held-out episodes' frames, "
        "retrieved from a bank of the other episodes (chunk_mae: mean |error|, chunk_mse: mean error^2)",
        "heldout_fraction": holdout_fraction,
        "k_nn": k,
        "tau_nn": temperature,
        "ema_step": ema_step,
        "trained": trained,
        "untrained": untrained,
        "tau_nn_sweep": tau_sweep,
    }


def heldout_log_metrics(report: dict[str, Any]) -> dict[str, float]:
    """The figures lerobot-train logs beside the loss: `heldout_chunk_err[_untrained]` (chunk MAE)."""
    metrics = {"heldout_chunk_err": report["trained"]["chunk_mae"]}
    if report["untrained"] is not None:
        metrics["heldout_chunk_err_untrained"] = report["untrained"]["chunk_mae"]
    return metrics


def log_heldout_report(report: dict[str, Any]) -> None:
    trained, untrained = report["trained"], report["untrained"]
    logger.info(
        "Held-out retrieval (%d query frames of episodes %s vs %d bank frames): chunk MAE %.4f trained, "
        "%s untrained encoder",
        trained["n_queries"],
        trained["heldout_episodes"],
        trained["n_bank"],
        trained["chunk_mae"],
        "n/a" if untrained is None else f"{untrained['chunk_mae']:.4f}",
    )
    sweep = report.get("tau_nn_sweep")
    if sweep is not None and sweep["best_tau_nn"] != report["tau_nn"]:
        errors = ", ".join(f"{tau} {err:.4f}" for tau, err in sweep["chunk_mae"].items())
        best = sweep["best_tau_nn"]
        how = (
            "this checkpoint acts with it (tau_nn_from_heldout)"
            if report.get("tau_nn_selected") == best
            else f"tau_nn only weights the retrieved neighbours: act with it by adding --policy.tau_nn={best:g} "
            "to lerobot-eval, or train with --policy.tau_nn_from_heldout=true"
        )
        logger.info(
            "Held-out chunk MAE by tau_nn: %s; the lowest is at tau_nn=%g (starting %g): %s.",
            errors, best, report["tau_nn"], how,
        )  # fmt: skip


class CheckpointHeldout:
    """The held-out report of each checkpoint a training run saves: the bank just re-encoded against the
    untrained encoder's figure (computed once, at the first checkpoint), both at the run's starting tau_nn so
    that checkpoints compare, with the temperature sweep around it.

    The policy hands it the bank and, the first time, a way to encode the dataset with the starting weights;
    `log_metrics` holds the latest figures for the training log (empty under torch.distributed: only the main
    process saves, and a metric the other ranks lack would break the tracker's reduce).
    """

    def __init__(
        self,
        episode_index: np.ndarray,
        frame_index: np.ndarray,
        *,
        k: int,
        tau_nn: float,
        holdout_fraction: float,
    ):
        self.episode_index, self.frame_index = episode_index, frame_index
        self.k, self.tau_nn, self.holdout_fraction = k, tau_nn, holdout_fraction
        self.untrained: dict[str, Any] | None = None
        self.log_metrics: dict[str, float] = {}

    def report(
        self,
        bank_keys: Tensor,
        bank_chunks: Tensor,
        untrained_keys: Callable[[], Tensor] | None,
        ema_step: int | None,
    ) -> dict[str, Any] | None:
        """This checkpoint's report (None, with a warning, when the dataset cannot hold episodes out)."""
        why = heldout_skip_reason(bank_keys.shape[0], self.frame_index, self.episode_index)
        if why is not None:
            logger.warning("Held-out retrieval metric skipped: %s", why)
            return None

        def errors(keys: Tensor, temperatures: tuple[float, ...]) -> dict[float, dict[str, Any]]:
            return heldout_retrieval_errors(
                keys, bank_chunks, self.episode_index, self.k, temperatures, self.holdout_fraction
            )

        swept = errors(bank_keys, sweep_temperatures(self.tau_nn))  # holds tau_nn itself
        if self.untrained is None and untrained_keys is not None:
            self.untrained = errors(untrained_keys(), (self.tau_nn,))[self.tau_nn]
        report = heldout_report(
            swept[self.tau_nn],
            self.untrained,
            holdout_fraction=self.holdout_fraction,
            k=self.k,
            temperature=self.tau_nn,
            ema_step=ema_step,
            tau_sweep=tau_nn_sweep(swept),
        )
        distributed = torch.distributed.is_available() and torch.distributed.is_initialized()
        self.log_metrics = {} if distributed else heldout_log_metrics(report)
        return report
