"""select_action latency: class_knn (encode + retrieve) against LeRobot's Diffusion Policy, same machine.

Both policies see the same Push-T-shaped observations (96x96 image + 2-D state). class_knn is timed with
banks from 10k to 1M frames (random unit keys: retrieval cost depends on the size, not the content), with
exact torch retrieval and with the FAISS index; Diffusion Policy with its default (paper) U-Net and its
default number of denoising steps. Prints a markdown table with the ratios measured in this run.

    python benchmarks/inference.py                  # full table (CPU: a few minutes)
    python benchmarks/inference.py --quick          # tiny smoke run
"""

from __future__ import annotations

import argparse
import statistics
import time
from pathlib import Path

import torch
from common import machine
from lerobot.configs import FeatureType, PolicyFeature


def features():
    inputs = {
        "observation.image": PolicyFeature(FeatureType.VISUAL, (3, 96, 96)),
        "observation.state": PolicyFeature(FeatureType.STATE, (2,)),
    }
    return inputs, {"action": PolicyFeature(FeatureType.ACTION, (2,))}


def observation(device: str) -> dict[str, torch.Tensor]:
    g = torch.Generator().manual_seed(0)
    return {
        "observation.image": torch.randn(1, 3, 96, 96, generator=g).to(device),
        "observation.state": torch.rand(1, 2, generator=g).to(device) * 2 - 1,
    }


def timed(fn, repeats: int, device: str) -> float:
    """Median wall time in ms of `fn()` (after one warm-up call)."""
    fn()
    times = []
    for _ in range(repeats):
        if device.startswith("cuda"):
            torch.cuda.synchronize()
        t0 = time.perf_counter()
        fn()
        if device.startswith("cuda"):
            torch.cuda.synchronize()
        times.append((time.perf_counter() - t0) * 1e3)
    return statistics.median(times)


def class_knn_policy(bank_size: int, device: str, index: str):
    from lerobot_class import ClassKnnConfig
    from lerobot_class.policies.class_knn.modeling_class_knn import ClassKnnPolicy

    inputs, outputs = features()
    cfg = ClassKnnConfig(
        pretrained_backbone_weights=None, device=device, bank_size=bank_size, retrieval_index=index
    )
    cfg.input_features, cfg.output_features = inputs, outputs
    policy = ClassKnnPolicy(cfg).to(device).eval()
    g = torch.Generator().manual_seed(1)
    policy.bank_keys = torch.nn.functional.normalize(
        torch.randn(bank_size, cfg.key_dim, generator=g), dim=-1
    ).to(device)
    policy.bank_chunks = torch.rand(bank_size, cfg.chunk_size, 2, generator=g).to(device) * 2 - 1
    policy.bank_built = torch.ones((), dtype=torch.bool, device=device)
    return policy


def diffusion_policy(device: str):
    from lerobot.policies.diffusion.configuration_diffusion import DiffusionConfig
    from lerobot.policies.diffusion.modeling_diffusion import DiffusionPolicy

    inputs, outputs = features()
    cfg = DiffusionConfig(pretrained_backbone_weights=None, use_group_norm=True, device=device, n_obs_steps=1)
    cfg.input_features, cfg.output_features = inputs, outputs
    return DiffusionPolicy(cfg).to(device).eval(), cfg


@torch.no_grad()
def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument(
        "--bank-sizes", type=int, nargs="+", default=[10_000, 30_000, 100_000, 300_000, 1_000_000]
    )
    parser.add_argument("--device", default="cuda" if torch.cuda.is_available() else "cpu")
    parser.add_argument("--repeats", type=int, default=10)
    parser.add_argument("--dp-repeats", type=int, default=3)
    parser.add_argument("--quick", action="store_true", help="tiny sizes, few repeats (smoke run)")
    parser.add_argument("--no-faiss", action="store_true")
    parser.add_argument("--out", type=Path, default=None, help="also write the markdown table here")
    args = parser.parse_args()
    if args.quick:
        args.bank_sizes, args.repeats, args.dp_repeats = [2_000, 8_000], 2, 1
    dev = args.device
    obs = observation(dev)
    try:
        import faiss  # noqa: F401

        indexes = ["exact"] if args.no_faiss else ["exact", "faiss"]
    except ImportError:
        indexes = ["exact"]

    dp, dp_cfg = diffusion_policy(dev)
    if args.quick:
        dp.diffusion.num_inference_steps = 2
    # After reset() the first select_action generates a whole chunk: the time per action chunk.
    dp_ms = timed(lambda: (dp.reset(), dp.select_action(obs)), args.dp_repeats, dev)
    steps = dp.diffusion.num_inference_steps
    rows = []
    for n in args.bank_sizes:
        for index in indexes:
            policy = class_knn_policy(n, dev, index)
            query = policy.embed(obs)
            full = timed(lambda p=policy: p.predict_action_chunk(obs), args.repeats, dev)
            if index == "faiss":
                retrieve = timed(lambda p=policy, q=query: p._index.action_chunk(q, p.bank_chunks, 64, 0.01),
                                 args.repeats, dev)  # fmt: skip
            else:
                from lerobot_class.retrieval import knn_action_chunk

                retrieve = timed(lambda p=policy, q=query: knn_action_chunk(q, p.bank_keys, p.bank_chunks, 64, 0.01),
                                 args.repeats, dev)  # fmt: skip
            rows.append((n, index, full, retrieve, dp_ms / full))
            del policy
    lines = [
        f"Machine: {machine()}, device {dev}, torch {torch.__version__}, "
        f"{torch.get_num_threads()} threads. Diffusion Policy: default U-Net, {steps} denoising steps, "
        f"{dp_ms:.1f} ms per action chunk.",
        "",
        "| bank frames | retrieval | class_knn ms / chunk (encode + retrieve) | retrieval ms | DP / class_knn |",
        "|---:|---|---:|---:|---:|",
    ]
    lines += [
        f"| {n:,} | {idx} | {full:.2f} | {ret:.2f} | {ratio:.1f}x |" for n, idx, full, ret, ratio in rows
    ]
    for index in indexes:
        sizes = {n: ret for n, idx, _, ret, _ in rows if idx == index}
        if len(sizes) > 1:
            lo, hi = min(sizes), max(sizes)
            lines.append(
                f"\n{index}: retrieval time x{sizes[hi] / sizes[lo]:.2f} from {lo:,} to {hi:,} frames."
            )
    text = "\n".join(lines)
    print(text)
    if args.out:
        args.out.write_text(text + "\n")


if __name__ == "__main__":
    main()
