"""Bank build time: the bank's in-memory chunk gather against LeRobot's per-frame delta-timestamp query.

Every class_knn checkpoint re-encodes the whole training dataset into its bank (and the first one encodes it
once more with the untrained encoder, for the held-out metric), so on a CPU the bank build is a large share
of a run. Both variants below run the same `build_bank` (same encoder, same preprocessor, same batches) over
demonstrations recorded here with the Push-T expert; they differ only in where each frame's next
`chunk_size` actions come from:

- `lerobot delta_timestamps` (the baseline, the bank's code before): `LeRobotDataset(delta_timestamps=...)`,
  which queries the 16 future actions of every frame from the Arrow table;
- `in-memory gather` (today's `bank_dataset`): the action column read once, chunks gathered by index with
  LeRobot's padding.

The two banks are asserted equal. Prints the seconds of the data pass alone and of the whole build (data +
encoding), with ratios against the baseline measured in the same run.

    python benchmarks/bank_build.py                   # 30 Push-T demos at 96x96, encoder input 64x64
    python benchmarks/bank_build.py --quick --out t.md
"""

from __future__ import annotations

import argparse
import logging
import tempfile
import time
from pathlib import Path

import torch
from common import machine
from lerobot.datasets import LeRobotDataset, LeRobotDatasetMetadata
from lerobot.utils.constants import ACTION

logger = logging.getLogger("bank_build_benchmark")


def policy_for(meta: LeRobotDatasetMetadata, resize: int):
    from lerobot.configs import FeatureType
    from lerobot.utils.feature_utils import dataset_to_policy_features

    from lerobot_class import ClassKnnConfig
    from lerobot_class.policies.class_knn.modeling_class_knn import ClassKnnPolicy
    from lerobot_class.policies.class_knn.processor_class_knn import make_class_knn_pre_post_processors

    features = dataset_to_policy_features(meta.features)
    cfg = ClassKnnConfig(pretrained_backbone_weights=None, device="cpu", resize_shape=(resize, resize),
                         heldout_fraction=0.0, pair_engine="aeon")  # fmt: skip
    cfg.output_features = {k: f for k, f in features.items() if f.type is FeatureType.ACTION}
    cfg.input_features = {k: f for k, f in features.items() if k not in cfg.output_features}
    torch.manual_seed(0)
    policy = ClassKnnPolicy(cfg, dataset_stats=meta.stats).eval()  # no dataset_meta: no pair cache needed
    pre, _ = make_class_knn_pre_post_processors(cfg, meta.stats)
    return policy, pre


def timed(fn) -> tuple[float, object]:
    t0 = time.perf_counter()
    out = fn()
    return time.perf_counter() - t0, out


def data_pass(dataset, batch_size: int) -> int:
    """Iterate the bank's DataLoader without encoding: the data share of a build."""
    n = 0
    for batch in torch.utils.data.DataLoader(dataset, batch_size=batch_size, shuffle=False, num_workers=0):
        n += len(batch["index"])
    return n


def run(episodes: int, resize: int, threads: int, work: Path) -> str:
    from lerobot_class.bank import bank_dataset, build_bank
    from lerobot_class.demos.record import record

    torch.set_num_threads(threads)
    root, repo_id = work / "pusht", "local/bank_build"
    record("pusht", root=root, repo_id=repo_id, num_episodes=episodes, seed=0, progress=False, video=False)
    meta = LeRobotDatasetMetadata(repo_id, root=root)
    policy, pre = policy_for(meta, resize)
    chunk, batch = policy.config.chunk_size, policy.config.bank_batch_size
    variants = {
        "lerobot delta_timestamps": lambda: LeRobotDataset(
            repo_id, root=root, delta_timestamps={ACTION: [t / meta.fps for t in range(chunk)]}
        ),
        "in-memory gather": lambda: bank_dataset(repo_id, root, chunk),
    }
    rows, banks = [], {}
    for name, make in variants.items():
        logger.info("timing %s", name)
        data_s, _ = timed(lambda make=make: data_pass(make(), batch))
        build_s, bank = timed(
            lambda make=make: build_bank(policy.embed, make(), pre, batch, 0, progress=False)
        )
        rows.append((name, data_s, build_s))
        banks[name] = bank
    (k0, c0), (k1, c1) = banks.values()
    torch.testing.assert_close(k1, k0, rtol=0, atol=0)
    torch.testing.assert_close(c1, c0, rtol=0, atol=0)
    base = rows[0]
    lines = [
        f"Bank build over {meta.total_frames} Push-T frames ({episodes} demos, 96x96 PNG frames, encoder input "
        f"{resize}x{resize}, ResNet-18 untrained, batch {batch}, chunk {chunk}), {threads} threads, "
        f"{machine()}, torch {torch.__version__}. Both banks are equal.",
        "",
        "| chunks from | data pass, s | vs baseline | whole build, s | frames/s | vs baseline |",
        "|---|---:|---:|---:|---:|---:|",
    ]
    for name, data_s, build_s in rows:
        lines.append(
            f"| {name} | {data_s:.1f} | {base[1] / data_s:.2f}x | {build_s:.1f} | "
            f"{meta.total_frames / build_s:.0f} | {base[2] / build_s:.2f}x |"
        )
    return "\n".join(lines) + "\n"


def main() -> None:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument(
        "--episodes", type=int, default=30, help="Push-T demonstrations to record (default 30)"
    )
    parser.add_argument("--resize", type=int, default=64, help="the encoder's square input size (default 64)")
    parser.add_argument("--threads", type=int, default=2, help="torch.set_num_threads (default 2)")
    parser.add_argument("--quick", action="store_true", help="2 demos, 40x40 input (seconds)")
    parser.add_argument("--out", type=Path, help="also write the table (markdown) here")
    args = parser.parse_args()
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(name)s %(message)s")
    episodes, resize = (2, 40) if args.quick else (args.episodes, args.resize)
    with tempfile.TemporaryDirectory(prefix="bank_build_") as work:
        table = run(episodes, resize, args.threads, Path(work))
    print(table)
    if args.out:
        from lerobot_class.atomic import write_text

        write_text(args.out, table)


if __name__ == "__main__":
    main()
