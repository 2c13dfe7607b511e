"""Where a CLASS pretraining step's time goes on this machine, and whether graph compilation or NHWC buys any.

The step is class_knn's own observation encoder (ResNet-18 with GroupNorm + spatial softmax, random crop +
noise) forward, the soft InfoNCE loss and backward, fp32, batch 64, at the dataset size and at the CPU
preset. Variants, each timed in this run against the eager NCHW baseline: `channels_last` (the policy's
flag), `torch.compile` of the encoder (inductor; its compile time is reported apart) and, other models,
`resnet_stages=3` / `2` (the trunk without its last one / two stages; 2 is the quickstart's). The profiler's
share of convolution kernels (forward + backward) says how much any fusion could save at best.

    python benchmarks/step_profile.py                 # 96x96 and 64x64, with torch.compile (~5 min on 2 cores)
    python benchmarks/step_profile.py --no-compile    # eager variants only
    python benchmarks/step_profile.py --quick --out t.md   # seconds, tiny images
"""

from __future__ import annotations

import argparse
import time
from collections.abc import Callable
from pathlib import Path

import torch
from common import machine
from lerobot.configs import FeatureType, PolicyFeature

from lerobot_class import ClassKnnConfig
from lerobot_class.atomic import write_text
from lerobot_class.encoder import ObservationEncoder
from lerobot_class.loss import soft_info_nce

CAMERA = "observation.image"


def make_encoder(
    size: int, channels_last: bool, keypoints: int, stages: int = 4
) -> tuple[ObservationEncoder, ClassKnnConfig]:
    """class_knn's encoder for (3, size, size) images, fp32, the same initial weights for every variant."""
    cfg = ClassKnnConfig(
        pretrained_backbone_weights=None,
        device="cpu",
        train_bf16=False,
        channels_last=channels_last,
        spatial_softmax_num_keypoints=keypoints,
        resnet_stages=stages,
    )
    cfg.input_features = {CAMERA: PolicyFeature(FeatureType.VISUAL, (3, size, size))}
    cfg.output_features = {"action": PolicyFeature(FeatureType.ACTION, (2,))}
    torch.manual_seed(0)
    return ObservationEncoder(cfg).train(), cfg


def training_step(
    encoder: Callable, cfg: ClassKnnConfig, batch: dict, weights: torch.Tensor
) -> Callable[[], None]:
    def step() -> None:
        loss, _ = soft_info_nce(encoder(batch, augment=True), weights, cfg.temperature)
        loss.backward()

    return step


def seconds_per_call(fn: Callable[[], None], warmup: int, repeats: int) -> tuple[float, float]:
    """(seconds of the warm-up calls, median seconds of one call after them)."""
    t0 = time.perf_counter()
    for _ in range(warmup):
        fn()
    warm = time.perf_counter() - t0
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t0)
    return warm, sorted(times)[len(times) // 2]


def convolution_share(fn: Callable[[], None], repeats: int) -> float:
    """Share of the profiled CPU time spent in convolution kernels (forward and backward)."""
    from torch.profiler import ProfilerActivity, profile

    with profile(activities=[ProfilerActivity.CPU]) as prof:
        for _ in range(repeats):
            fn()
    events = prof.key_averages()
    total = sum(e.self_cpu_time_total for e in events)
    conv = sum(e.self_cpu_time_total for e in events if "convolution" in e.key)
    return conv / total if total else 0.0


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--sizes", type=int, nargs="+", default=[96, 64], help="image sides (square)")
    parser.add_argument("--batch-size", type=int, default=64)
    parser.add_argument("--repeats", type=int, default=5)
    parser.add_argument("--no-compile", action="store_true", help="skip the torch.compile variant")
    parser.add_argument("--quick", action="store_true", help="tiny sizes, one repeat (smoke run)")
    parser.add_argument("--out", type=Path, default=None, help="also write the markdown table here")
    args = parser.parse_args()
    if args.quick:
        args.sizes, args.batch_size, args.repeats, args.no_compile = [40], 8, 1, True
    keypoints = 8 if args.quick else 32
    # name -> (channels_last, torch.compile, ResNet stages kept)
    variants = {"baseline (eager, NCHW)": (False, False, 4), "channels_last": (True, False, 4)}
    if not args.no_compile:
        variants["torch.compile (inductor)"] = (False, True, 4)
    variants["resnet_stages=3 (stride 16; another trunk)"] = (False, False, 3)
    variants["resnet_stages=2 (stride 8; the quickstart's trunk)"] = (False, False, 2)

    lines = [
        f"machine: {machine()}, torch {torch.__version__}, "
        f"{torch.get_num_threads()} threads, fp32, batch {args.batch_size}",
        "",
        "| image | variant | s / step | samples / s | x baseline | first calls (compile) s |",
        "|---:|---|---:|---:|---:|---:|",
    ]
    shares = []
    for size in args.sizes:
        g = torch.Generator().manual_seed(size)
        batch = {CAMERA: torch.rand(args.batch_size, 3, size, size, generator=g)}
        weights = (torch.rand(args.batch_size, args.batch_size, generator=g) < 0.03).float()
        base = None
        for name, (channels_last, compiled, stages) in variants.items():
            encoder, cfg = make_encoder(size, channels_last, keypoints, stages)
            run = torch.compile(encoder) if compiled else encoder
            step = training_step(run, cfg, batch, weights)
            warm, sec = seconds_per_call(step, warmup=2, repeats=args.repeats)
            base = sec if base is None else base
            lines.append(
                f"| {size}x{size} | {name} | {sec:.3f} | {args.batch_size / sec:.0f} | {base / sec:.2f} | {warm:.1f} |"
            )
            if name == next(iter(variants)):
                shares.append((size, convolution_share(step, repeats=max(1, args.repeats // 2))))
    lines.append("")
    lines += [
        f"- {s}x{s} baseline: {share:.0%} of the step's CPU time in convolution kernels"
        for s, share in shares
    ]
    text = "\n".join(lines) + "\n"
    print(text, end="")
    if args.out:
        write_text(args.out, text)  # atomic: a cut run leaves no half table


if __name__ == "__main__":
    main()
