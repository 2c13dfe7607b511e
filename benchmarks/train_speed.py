"""Samples/s of class_knn's real training step: today's code vs the fast CPU path (batched crop,
channels_last, bf16 autocast, GEMM weight gradients on small maps), at the dataset's resolution and at the
CPU preset (`resize_shape` 64x64).

The step is lerobot-train's own `update_policy` (forward with the pair lookup and the soft InfoNCE loss,
backward, gradient clipping, LARS step, `policy.update()` = EMA). "baseline" is today's code: fp32,
NCHW, the per-sample torchvision RandomCrop loop. Every ratio is against a baseline measured in the same
run; "pair memory 4096" is the default step with `pair_memory_size` 4096 (the memory full): what the
loss's extra candidates and their pair lookup cost. Then a fixed-seed pretraining run per precision (fp32
vs bf16, two seeds each: the seed-to-seed gap is the noise) reports the contrastive loss and a retrieval
metric (the share of frames whose nearest neighbour under the EMA encoder is a DTW positive).

The dataset is created here (LeRobotDataset.create, dtype "image", no video): a Push-T-like scene, an agent
disc following smooth random 2-D target actions and a per-episode block.

    python benchmarks/train_speed.py                       # 96x96 and the 64x64 preset, batch 128
    python benchmarks/train_speed.py --preset 48 --quality-steps 0   # another preset size, speed only
    python benchmarks/train_speed.py --quick --out t.md    # seconds, tiny images, the full size only
"""

from __future__ import annotations

import argparse
import logging
import os
import tempfile
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch
import torch.nn.functional as F  # noqa: N812
from common import machine

logger = logging.getLogger("train_speed_benchmark")

VARIANTS = {  # name -> (train_bf16, channels_last, batched crop, small-map GEMM weight gradients, pair memory)
    "baseline": (False, False, False, False, 0),
    "fp32+crop+CL": (False, True, True, False, 0),
    "bf16+crop+CL": (True, True, True, True, 0),
    "bf16+crop, oneDNN weight grads": (True, False, True, False, 0),  # the default before SmallMapConv2d
    "bf16+crop (default)": (True, False, True, True, 0),  # what ClassKnnConfig ships: channels_last off
    # The default plus `pair_memory_size` 4096 (full from the first timed step): what the memory costs.
    "bf16+crop, pair memory 4096": (True, False, True, True, 4096),
}


@dataclass
class Setting:
    image_hw: int
    preset_hw: int
    episodes: int
    episode_len: int
    batch_size: int
    warmup: int
    steps: int
    quality_steps: int
    quality_seeds: tuple[int, ...]
    eval_frames: int
    keypoints: int = 32
    device: str = "cpu"  # --device cuda: the same steps on the GPU (the CPU runs are unchanged)
    time_preset: bool = True  # also time every variant at the preset's input size (quick: the full size only)


FULL = Setting(96, 64, 12, 250, 128, 2, 16, 150, (0, 1), 512)
# Quick: a ResNet-18 needs >= ~36 px crops for a 2x2 feature map (1x1 makes every keypoint the same).
QUICK = Setting(48, 40, 2, 40, 16, 1, 2, 3, (0,), 32, keypoints=8, time_preset=False)


# ------------------------------------------------------------------------------------------------ data
def smooth_actions(n: int, rng: np.random.Generator) -> np.ndarray:
    """(n, 2) targets in [0, 512]: piecewise-linear moves between random waypoints, smoothed."""
    knots = np.unique(np.concatenate([[0, n + 20], rng.integers(1, n + 20, n // 20 + 1)]))
    waypoints = rng.uniform(60, 452, size=(len(knots), 2))
    t = np.arange(n + 20)
    path = np.stack([np.interp(t, knots, waypoints[:, c]) for c in range(2)], axis=1)
    kernel = np.ones(9) / 9
    path = np.stack([np.convolve(path[:, c], kernel, mode="same") for c in range(2)], axis=1)
    return path[10 : 10 + n]


def render(agent_xy: np.ndarray, block_xy: np.ndarray, size: int) -> np.ndarray:
    """(size, size, 3) uint8: grey background, a green block square and a blue agent disc."""
    img = np.full((size, size, 3), 230, dtype=np.uint8)
    yy, xx = np.mgrid[0:size, 0:size]
    s = size / 512
    bx, by = block_xy * s
    img[(np.abs(xx - bx) < 40 * s) & (np.abs(yy - by) < 15 * s)] = (60, 160, 60)
    ax, ay = agent_xy * s
    img[(xx - ax) ** 2 + (yy - ay) ** 2 < (15 * s) ** 2] = (40, 60, 200)
    return img


def make_dataset(root: Path, setting: Setting, seed: int = 0):
    """A LeRobotDataset v3 with image (not video) frames; returns (repo_id, root, images (N, H, W, 3))."""
    from lerobot.datasets import LeRobotDataset

    size = setting.image_hw
    features = {
        "observation.image": {
            "dtype": "image",
            "shape": (size, size, 3),
            "names": ["height", "width", "channels"],
        },
        "observation.state": {"dtype": "float32", "shape": (2,), "names": ["x", "y"]},
        "action": {"dtype": "float32", "shape": (2,), "names": ["x", "y"]},
    }
    repo_id = "local/train_speed"
    ds = LeRobotDataset.create(repo_id, fps=10, features=features, root=root, use_videos=False)
    rng = np.random.default_rng(seed)
    images = []
    for _ in range(setting.episodes):
        actions = smooth_actions(setting.episode_len, rng).astype(np.float32)
        agent = np.concatenate([actions[:1], actions[:-1]])  # the agent reaches its target one step later
        block = rng.uniform(100, 412, size=2)
        for a, s in zip(actions, agent, strict=True):
            img = render(s, block, size)
            images.append(img)
            ds.add_frame({"observation.image": img, "observation.state": s, "action": a, "task": "push"})
        ds.save_episode()
    ds.finalize()
    return repo_id, root, np.stack(images)


class Frames:
    """The dataset's frames in memory: images (uint8 NCHW), state, action and frame index, read once."""

    def __init__(self, images: np.ndarray, meta) -> None:
        from lerobot.datasets import LeRobotDataset

        ds = LeRobotDataset(meta.repo_id, root=meta.root)
        cols = ds.hf_dataset.with_format("numpy", columns=["observation.state", "action", "index"])[:]
        self.state = torch.from_numpy(np.asarray(cols["observation.state"], dtype=np.float32))
        self.action = torch.from_numpy(np.asarray(cols["action"], dtype=np.float32))
        self.index = torch.from_numpy(np.asarray(cols["index"], dtype=np.int64))
        self.images = torch.from_numpy(images).permute(0, 3, 1, 2)


class Batches:
    """Uniformly random frames (as a shuffled DataLoader), collated and preprocessed as lerobot-train does."""

    def __init__(self, frames: Frames, preprocessor, batch_size: int, seed: int):
        self.images, self.state, self.action = frames.images, frames.state, frames.action
        self.index = frames.index
        self.pre, self.batch_size = preprocessor, batch_size
        self.gen = torch.Generator().manual_seed(seed)

    def take(self, rows: torch.Tensor) -> dict:
        raw = {
            "observation.image": self.images[rows].float() / 255.0,
            "observation.state": self.state[rows],
            "action": self.action[rows],
            "index": self.index[rows],
        }
        return self.pre(raw)

    def next(self) -> dict:
        return self.take(torch.randint(0, len(self.index), (self.batch_size,), generator=self.gen))


# ----------------------------------------------------------------------------------------------- policy
def loop_random_crop(aug) -> Callable[[torch.Tensor], torch.Tensor]:
    """Today's crop, kept as the baseline: one torchvision RandomCrop call per sample, then a stack."""
    import torchvision

    crop = torchvision.transforms.RandomCrop(aug.crop_hw)
    return lambda x: torch.stack([crop(img) for img in x])


def build(meta, setting: Setting, variant: str, resize: int | None, seed: int):
    """(policy, optimizer, scheduler, preprocessor) exactly as lerobot-train builds them for class_knn."""
    from lerobot.configs import FeatureType
    from lerobot.utils.feature_utils import dataset_to_policy_features

    from lerobot_class import ClassKnnConfig
    from lerobot_class.policies.class_knn.modeling_class_knn import ClassKnnPolicy
    from lerobot_class.policies.class_knn.processor_class_knn import make_class_knn_pre_post_processors
    from lerobot_class.small_map_conv import SmallMapConv2d

    bf16, channels_last, batched, small_map_gemm, memory = VARIANTS[variant]
    features = dataset_to_policy_features(meta.features)
    cfg = ClassKnnConfig(
        device=setting.device,
        pretrained_backbone_weights=None,  # offline here; the architecture (and cost) is the same
        pair_quantile=0.015,
        resize_shape=(resize, resize) if resize else None,
        spatial_softmax_num_keypoints=setting.keypoints,
        train_bf16=bf16,
        channels_last=channels_last,
        pair_memory_size=memory,
    )
    cfg.output_features = {k: f for k, f in features.items() if f.type is FeatureType.ACTION}
    cfg.input_features = {k: f for k, f in features.items() if k not in cfg.output_features}
    torch.manual_seed(seed)
    policy = ClassKnnPolicy(cfg, dataset_stats=meta.stats, dataset_meta=meta)
    if setting.device != "cpu":
        policy.to(setting.device)
    if not batched:
        policy.encoder.augment.random_crop = loop_random_crop(policy.encoder.augment)
    if not small_map_gemm:  # every weight gradient by oneDNN's own convolution kernel
        for module in policy.modules():
            if isinstance(module, SmallMapConv2d):
                module.max_output_area = 0
    if memory:  # full from the start, as after the first memory / batch steps of a run
        rows = torch.randint(0, meta.total_frames, (memory,), generator=torch.Generator().manual_seed(seed))
        policy.memory.push(torch.randn(memory, cfg.feature_dim), rows)
    policy.train()
    optimizer = cfg.get_optimizer_preset().build(policy.get_optim_params())
    scheduler = cfg.get_scheduler_preset().build(optimizer, num_training_steps=10_000)
    pre, _ = make_class_knn_pre_post_processors(cfg, meta.stats)
    return policy, optimizer, scheduler, pre


class StepParts:
    """Wall time spent inside a step in the pair lookup, the loss forward and the EMA update (`seconds`)."""

    def __init__(self, policies) -> None:
        import lerobot_class.policies.class_knn.modeling_class_knn as modeling

        self.seconds = 0.0
        self.modeling, self._loss = modeling, modeling.soft_info_nce
        self._patched = [(p, p.batch_weights, p.memory_terms, p.ema.update) for p in policies]
        modeling.soft_info_nce = self._timed(self._loss)
        for policy, weights, memory_terms, ema_update in self._patched:
            policy.batch_weights = self._timed(weights)
            policy.memory_terms = self._timed(memory_terms)  # the batch-against-memory lookup
            policy.ema.update = self._timed(ema_update)

    def _timed(self, fn):
        def wrapper(*args, **kwargs):
            t0 = time.perf_counter()
            try:
                return fn(*args, **kwargs)
            finally:
                self.seconds += time.perf_counter() - t0

        return wrapper

    def restore(self) -> None:
        self.modeling.soft_info_nce = self._loss
        for policy, weights, memory_terms, ema_update in self._patched:
            policy.batch_weights = weights
            policy.memory_terms = memory_terms
            policy.ema.update = ema_update


def make_step(policy, optimizer, scheduler):
    """One call of lerobot-train's `update_policy` (forward, backward, clip, LARS, scheduler, update())."""
    from accelerate import Accelerator
    from lerobot.scripts.lerobot_train import update_policy
    from lerobot.utils.logging_utils import AverageMeter, MetricsTracker

    on_cpu = next(policy.parameters()).device.type == "cpu"
    accelerator = Accelerator(cpu=on_cpu, mixed_precision="no")
    metrics = {k: AverageMeter(k, ":.3f") for k in ("loss", "grad_norm", "lr", "update_s")}
    tracker = MetricsTracker(1, 1, 1, metrics)
    clip = policy.config.optimizer_grad_clip_norm

    def step(batch: dict) -> dict:
        _, out = update_policy(tracker, policy, batch, optimizer, clip, accelerator, lr_scheduler=scheduler)
        return out

    return step


def synchronize(device: str) -> None:
    """Wait for queued GPU work, so that wall-clock timings cover it (no-op on the CPU)."""
    if torch.device(device).type == "cuda":
        torch.cuda.synchronize()


def time_variants(
    meta, frames: Frames, setting: Setting, runs: list[tuple[str, str, int | None]]
) -> list[dict]:
    """Per-step medians of every run (label, variant, resize), timed interleaved: one step of each in turn.

    On a shared machine the speed drifts over minutes; timing the runs in turn, step by step, gives each the
    same drift, so their ratios hold even when the absolute figures move.
    """
    built, prepared = [], None
    for _, variant, resize in runs:
        policy, optimizer, scheduler, pre = build(meta, setting, variant, resize, seed=0)
        if prepared is None:  # one set of batches for all runs: their preprocessors only normalise, alike
            batches = Batches(frames, pre, setting.batch_size, seed=1)
            prepared = [batches.next() for _ in range(setting.warmup + setting.steps)]
        built.append((policy, make_step(policy, optimizer, scheduler)))
    for _, step in built:
        for b in prepared[: setting.warmup]:
            step(b)
    parts = StepParts([policy for policy, _ in built])
    walls, cpus, shares, positives = ([[] for _ in runs] for _ in range(4))
    for i in range(setting.warmup, setting.warmup + setting.steps):
        for j, (_, step) in enumerate(built):
            parts.seconds = 0.0
            synchronize(setting.device)
            t0, c0 = time.perf_counter(), time.process_time()
            out = step(prepared[i])
            synchronize(setting.device)
            walls[j].append(time.perf_counter() - t0)
            cpus[j].append(time.process_time() - c0)
            shares[j].append(parts.seconds / walls[j][-1])
            positives[j].append(out["positives_per_anchor"])
    parts.restore()
    return [
        {
            "samples_s": setting.batch_size / float(np.median(walls[j])),
            "samples_cpu_s": setting.batch_size / float(np.median(cpus[j])),
            "share": float(np.median(shares[j])),
            "positives": float(np.mean(positives[j])),
        }
        for j in range(len(runs))
    ]


# ---------------------------------------------------------------------------------------------- quality
@torch.no_grad()
def nn_positive_rate(policy, batches: Batches, rows: torch.Tensor) -> tuple[float, float]:
    """(share of frames whose nearest other frame under the EMA encoder is a DTW positive, chance level).

    Over the frames of `rows` that have at least one positive among them; z only (no state in the key).
    """
    policy.eval()
    z = torch.cat([policy.acting_encoder(batches.take(r), augment=False) for r in rows.split(128)])
    policy.train()
    z = F.normalize(z.float(), dim=-1).cpu()  # the pair weights below live on the CPU
    sim = (z @ z.T).fill_diagonal_(-2.0)
    w = policy.batch_weights({"index": batches.index[rows]})
    has = (w > 0).any(dim=1)
    hit = (w[torch.arange(len(rows)), sim.argmax(dim=1)] > 0)[has]
    chance = ((w > 0).sum(dim=1)[has] / (len(rows) - 1)).mean()
    return float(hit.float().mean()), float(chance)


def quality_run(meta, frames: Frames, setting: Setting, variant: str, resize: int | None, seed: int) -> dict:
    """Fixed-seed pretraining; the mean loss of the last 20 % of the steps and the NN-positive rate."""
    policy, optimizer, scheduler, pre = build(meta, setting, variant, resize, seed=seed)
    batches = Batches(frames, pre, setting.batch_size, seed=100 + seed)
    step = make_step(policy, optimizer, scheduler)
    torch.manual_seed(seed)  # the augmentation draws
    losses = [step(batches.next())["contrastive_loss"] for _ in range(setting.quality_steps)]
    eval_rows = torch.randperm(len(batches.index), generator=torch.Generator().manual_seed(7))
    rate, chance = nn_positive_rate(policy, batches, eval_rows[: setting.eval_frames])
    tail = max(1, len(losses) // 5)
    return {"first": losses[0], "final": float(np.mean(losses[-tail:])), "nn_pos": rate, "chance": chance}


# ------------------------------------------------------------------------------------------------ main
def device_note(device: str) -> str:
    """', on <GPU name>' for CUDA runs; empty on the CPU (the CPU table reads as before)."""
    if torch.device(device).type != "cuda":
        return ""
    return f", on {torch.cuda.get_device_name(torch.device(device))}"


def run(setting: Setting, work: Path, threads: int) -> str:
    from lerobot.datasets import LeRobotDatasetMetadata

    from lerobot_class.encoder import bf16_autocast_support

    torch.set_num_threads(threads)
    t0 = time.perf_counter()
    repo_id, root, images = make_dataset(work / "dataset", setting)
    meta = LeRobotDatasetMetadata(repo_id, root=root)
    frames = Frames(images, meta)
    logger.info("dataset: %d frames in %.1f s", len(images), time.perf_counter() - t0)
    bf16_ok, why = bf16_autocast_support(setting.device)
    hw, preset = setting.image_hw, setting.preset_hw
    sizes = [(f"{hw}x{hw}", None)]
    if setting.time_preset:
        sizes.append((f"{preset}x{preset} (preset)", preset))
    runs = [(label, variant, resize) for label, resize in sizes for variant in VARIANTS]
    logger.info("timing %d runs interleaved, %d steps each", len(runs), setting.steps)
    timed = time_variants(meta, frames, setting, runs)
    rows = [(label, variant, r) for (label, variant, _), r in zip(runs, timed, strict=True)]
    base_full = rows[0][2]
    lines = [
        f"class_knn training step, batch {setting.batch_size}, {threads} threads, torch {torch.__version__}, "
        f"{machine()}{device_note(setting.device)}; "
        f"bf16 autocast: {'yes' if bf16_ok else 'no'} ({why}).",
        f"{setting.steps} timed steps of each run after {setting.warmup} warm-up, interleaved (one step of "
        "each run in turn) and reported as per-step medians; ratios against today's code (baseline) timed in "
        "this run. 'lookup+loss+EMA' = share of the step's wall time in the pair lookup, the loss forward and "
        "the EMA update.",
        "",
        f"| images | variant | samples/s | vs baseline, same size | vs baseline {hw}x{hw} | samples/CPU-s "
        f"| vs baseline {hw}x{hw} (CPU) | lookup+loss+EMA | positives/anchor |",
        "|---|---|---:|---:|---:|---:|---:|---:|---:|",
    ]
    for i, (label, variant, r) in enumerate(rows):
        same = rows[i - i % len(VARIANTS)][2]
        lines.append(
            f"| {label} | {variant} | {r['samples_s']:.1f} | {r['samples_s'] / same['samples_s']:.2f}x "
            f"| {r['samples_s'] / base_full['samples_s']:.2f}x | {r['samples_cpu_s']:.1f} "
            f"| {r['samples_cpu_s'] / base_full['samples_cpu_s']:.2f}x "
            f"| {100 * r['share']:.1f} % | {r['positives']:.2f} |"
        )
    if setting.quality_steps <= 0:
        return "\n".join(lines) + "\n"
    lines += [
        "",
        f"Fixed-seed pretraining at the preset ({preset}x{preset}), {setting.quality_steps} steps, seeds "
        f"{list(setting.quality_seeds)}: contrastive loss (first step, mean of the last 20 %) and the share of "
        f"{setting.eval_frames} frames whose nearest neighbour (EMA encoder, fp32) is a DTW positive. "
        "The fp32 seed-to-seed spread is the noise the bf16 gap is compared with.",
        "",
        "| precision | seed | loss, first | loss, final | NN is a positive | chance |",
        "|---|---|---:|---:|---:|---:|",
    ]
    quality = {}
    for variant, name in (("fp32+crop+CL", "fp32"), ("bf16+crop+CL", "bf16")):
        for seed in setting.quality_seeds:
            logger.info("pretraining %s seed %d", name, seed)
            q = quality_run(meta, frames, setting, variant, preset, seed)
            quality[name, seed] = q
            lines.append(
                f"| {name} | {seed} | {q['first']:.4f} | {q['final']:.4f} | {q['nn_pos']:.3f} | "
                f"{q['chance']:.3f} |"
            )
    seeds = setting.quality_seeds
    gap_loss = max(abs(quality["bf16", s]["final"] - quality["fp32", s]["final"]) for s in seeds)
    gap_nn = max(abs(quality["bf16", s]["nn_pos"] - quality["fp32", s]["nn_pos"]) for s in seeds)
    lines.append("")
    lines.append(f"bf16 vs fp32 (same seed): final loss gap {gap_loss:.4f}, NN-positive gap {gap_nn:.3f}.")
    if len(seeds) > 1:
        noise_loss = abs(quality["fp32", seeds[0]]["final"] - quality["fp32", seeds[1]]["final"])
        noise_nn = abs(quality["fp32", seeds[0]]["nn_pos"] - quality["fp32", seeds[1]]["nn_pos"])
        lines.append(f"fp32 seed {seeds[0]} vs seed {seeds[1]} (noise): {noise_loss:.4f}, {noise_nn:.3f}.")
    return "\n".join(lines) + "\n"


def write_atomic(path: Path, text: str) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.name}.tmp")
    tmp.write_text(text)
    os.replace(tmp, path)


def main() -> None:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--quick", action="store_true", help="tiny images and a few steps (seconds)")
    parser.add_argument("--threads", type=int, default=2, help="torch.set_num_threads (default 2)")
    parser.add_argument("--batch-size", type=int, help="override the batch size (default 128, quick 16)")
    parser.add_argument("--steps", type=int, help="timed steps per variant")
    parser.add_argument(
        "--quality-steps", type=int, help="pretraining steps of the fp32 vs bf16 runs (0: skip them)"
    )
    parser.add_argument("--preset", type=int, help="the preset's square input size (default 64, quick 40)")
    parser.add_argument("--out", type=Path, help="also write the table (markdown) here")
    parser.add_argument(
        "--device", default="cpu", help="cpu (default) or cuda[:k]: policy, batches and steps on that device"
    )
    args = parser.parse_args()
    if torch.device(args.device).type == "cuda" and not torch.cuda.is_available():
        raise SystemExit(f"--device {args.device}: CUDA is not available (torch {torch.__version__}).")
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(name)s %(message)s")
    setting = QUICK if args.quick else FULL
    setting.device = args.device
    for name, field in (("batch_size",) * 2, ("steps",) * 2, ("quality_steps",) * 2, ("preset", "preset_hw")):
        if getattr(args, name) is not None:
            setattr(setting, field, getattr(args, name))
    with tempfile.TemporaryDirectory(prefix="train_speed_") as work:
        table = run(setting, Path(work), args.threads)
    print(table)
    if args.out:
        write_atomic(args.out, table)


if __name__ == "__main__":
    main()
