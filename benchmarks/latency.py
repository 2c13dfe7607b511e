"""Per-tick `select_action` latency: class_knn (exact torch and FAISS retrieval) by bank size vs Diffusion Policy.

Why: a deployed policy must answer within the control period (40 ms at FetchPush's 25 Hz). class_knn re-plans
by one encoder pass plus a kNN search over the bank every `n_action_steps` ticks; Diffusion Policy re-plans by
`num_inference_steps` U-Net passes. Both are timed through their real `select_action` on this box, over ticks
that include the re-planning ones (p50 / p99 over all ticks, and the mean of the re-planning ticks alone).

class_knn: the quickstart's FetchPush architecture (random init: weights do not change the cost) over a
synthetic bank of the real key dimension (L2-normalised random keys, random action chunks) of 2.5k, 10k, 100k
and 1M frames. Diffusion Policy: LeRobot's, with the settings of benchmarks/success.py's `dp` (DDIM,
n_obs_steps 1, horizon 16, n_action_steps 12; the cpu scale's 10 inference steps and down_dims [64,128,256] by
default). Inputs are already-normalised tensors: the pre/post-processors (the same for both) are left out.

    python benchmarks/latency.py            # all bank sizes, both retrievals, beside DP
    python benchmarks/latency.py --quick    # smoke run: small banks, few ticks
"""

from __future__ import annotations

import argparse
import json
import logging
import time
from pathlib import Path

import numpy as np
import torch
from common import machine

logger = logging.getLogger("latency")

IMAGE, STATE, ACTION = "observation.image", "observation.state", "action"
BANK_SIZES = (2_500, 10_000, 100_000, 1_000_000)


def _features():
    from lerobot.configs import FeatureType, PolicyFeature

    inputs = {
        IMAGE: PolicyFeature(type=FeatureType.VISUAL, shape=(3, 96, 96)),
        STATE: PolicyFeature(type=FeatureType.STATE, shape=(5,)),
    }
    return inputs, {ACTION: PolicyFeature(type=FeatureType.ACTION, shape=(4,))}


def knn_policy(bank_size: int, retrieval: str):
    """class_knn with the quickstart FetchPush architecture and a synthetic bank of `bank_size` frames."""
    from lerobot_class import ClassKnnConfig
    from lerobot_class.policies.class_knn.modeling_class_knn import ClassKnnPolicy

    inputs, outputs = _features()
    config = ClassKnnConfig(
        pretrained_backbone_weights=None, device="cpu", resize_shape=(56, 56), resnet_stages=2,
        projection_dim=64, k_nn=64, n_action_steps=4, use_state_in_keys=False, retrieval_index=retrieval,
        bank_size=bank_size, input_features=inputs, output_features=outputs,
    )  # fmt: skip
    policy = ClassKnnPolicy(config).eval()
    gen = torch.Generator().manual_seed(0)
    policy.bank_keys = torch.nn.functional.normalize(
        torch.randn(policy.bank_keys.shape, generator=gen), dim=-1
    )
    policy.bank_chunks = torch.rand(policy.bank_chunks.shape, generator=gen) * 2 - 1
    policy.bank_built = torch.ones((), dtype=torch.bool)
    return policy


def dp_policy(inference_steps: int, down_dims: tuple[int, ...]):
    """LeRobot's Diffusion Policy with the settings benchmarks/success.py trains `dp` with."""
    from lerobot.policies.diffusion.configuration_diffusion import DiffusionConfig
    from lerobot.policies.diffusion.modeling_diffusion import DiffusionPolicy

    inputs, outputs = _features()
    config = DiffusionConfig(
        device="cpu", noise_scheduler_type="DDIM", num_inference_steps=inference_steps, n_obs_steps=1, horizon=16,
        n_action_steps=12, down_dims=down_dims, pretrained_backbone_weights=None, use_group_norm=True,
        crop_shape=(84, 84), input_features=inputs, output_features=outputs,
    )  # fmt: skip
    return DiffusionPolicy(config).eval()


def time_ticks(policy, queue_len, ticks: int, warmup: int) -> dict[str, float]:
    """select_action times (ms) over `ticks` ticks after `warmup`; re-planning ticks found by the empty queue."""
    gen = torch.Generator().manual_seed(1)
    policy.reset()
    times, replans = [], []
    with torch.inference_mode():
        for tick in range(warmup + ticks):
            batch = {IMAGE: torch.rand(1, 3, 96, 96, generator=gen), STATE: torch.randn(1, 5, generator=gen)}
            replan = queue_len(policy) == 0
            start = time.perf_counter()
            policy.select_action(batch)
            ms = 1e3 * (time.perf_counter() - start)
            if tick >= warmup:
                times.append(ms)
                if replan:
                    replans.append(ms)
    return {
        "p50_ms": float(np.percentile(times, 50)),
        "p99_ms": float(np.percentile(times, 99)),
        "replan_mean_ms": float(np.mean(replans)),
        "replan_ticks": len(replans),
        "ticks": len(times),
    }


def main(argv: list[str] | None = None) -> list[dict]:
    """Time every configuration; print a table and the JSON rows (returned)."""
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--ticks", type=int, default=200, help="timed ticks per configuration")
    parser.add_argument("--bank-sizes", type=int, nargs="+", default=list(BANK_SIZES))
    parser.add_argument("--dp-inference-steps", type=int, default=10, help="DDIM steps (gpu-full tables: 16)")
    parser.add_argument("--dp-down-dims", type=int, nargs="+", default=[64, 128, 256],
                        help="DP U-Net widths (gpu-full tables: LeRobot's 512 1024 2048)")  # fmt: skip
    parser.add_argument("--threads", type=int, help="torch threads (default: torch's)")
    parser.add_argument("--out", type=Path, help="also write the table (markdown) to this file")
    parser.add_argument("--quick", action="store_true", help="smoke run: banks of 2.5k and 10k, 24 ticks")
    args = parser.parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(message)s")
    if args.threads:
        torch.set_num_threads(args.threads)
    ticks, warmup = (24, 4) if args.quick else (args.ticks, 8)
    sizes = [s for s in args.bank_sizes if s <= 10_000] if args.quick else args.bank_sizes
    rows = []
    dp = time_ticks(
        dp_policy(args.dp_inference_steps, tuple(args.dp_down_dims)),
        lambda p: len(p._queues[ACTION]),
        ticks,
        warmup,
    )
    rows.append({"policy": "diffusion", "retrieval": f"DDIM x{args.dp_inference_steps}", "bank": None, **dp})
    for retrieval in ("exact", "faiss"):
        for size in sizes:
            try:
                policy = knn_policy(size, retrieval)
                start = time.perf_counter()
                if retrieval == "faiss":  # built once, before acting (as the first re-plan would)
                    from lerobot_class.retrieval import FaissBankIndex

                    policy._index = FaissBankIndex(policy.bank_keys, nprobe=policy.config.retrieval_nprobe)
                build_s = time.perf_counter() - start
                row = time_ticks(policy, lambda p: len(p._action_queue), ticks, warmup)
            except ImportError as err:
                logger.warning("Skipping %s: %s", retrieval, err)
                break
            row = {
                "policy": "class_knn",
                "retrieval": retrieval,
                "bank": size,
                **row,
                "index_build_s": build_s,
            }
            row["dp_replan_over_this"] = dp["replan_mean_ms"] / row["replan_mean_ms"]
            rows.append(row)
            del policy
    lines = [
        f"{machine()}; torch threads: {torch.get_num_threads()}; {ticks} timed ticks per row",
        "",
        "| policy | retrieval | bank | p50 ms | p99 ms | re-plan ms | DP re-plan / this |",
        "|---|---|---|---|---|---|---|",
    ]
    for r in rows:
        bank = "-" if r["bank"] is None else f"{r['bank']:,}"
        ratio = f"{r['dp_replan_over_this']:.1f}x" if "dp_replan_over_this" in r else "-"
        lines.append(
            f"| {r['policy']} | {r['retrieval']} | {bank} | {r['p50_ms']:.2f} | {r['p99_ms']:.2f} | "
            f"{r['replan_mean_ms']:.2f} | {ratio} |"
        )
    print("\n".join(lines))
    if args.out is not None:
        args.out.write_text("\n".join(lines) + "\n")
    print(json.dumps(rows, indent=2))
    return rows


if __name__ == "__main__":
    main()
