"""`lerobot-class <command>`: the project's one console script.

Commands: `record` (scripted demonstrations), `pairs` (build/check the DTW pair cache ahead of training),
`bank` (rebuild a checkpoint's kNN bank on any dataset), `export` (a standalone CLASS encoder), and
`quickstart` (record -> lerobot-train -> lerobot-eval on a small Push-T default).
"""

from __future__ import annotations

import argparse
import json
import logging
import sys
from pathlib import Path

logger = logging.getLogger("lerobot_class")


def _add_dataset_args(p: argparse.ArgumentParser) -> None:
    p.add_argument("--dataset.repo_id", dest="repo_id", required=True)
    p.add_argument("--dataset.root", dest="root", default=None)


def dataset_metadata(repo_id: str, root: str | Path | None):
    """The dataset's LeRobotDatasetMetadata; a `--dataset.root` that holds no dataset is named, not sent to the Hub.

    Given a root without `meta/info.json`, LeRobot falls back to downloading `repo_id` into it, which ends in a
    Hub traceback (OfflineModeIsEnabled offline). Every subcommand that takes `--dataset.*` reads it through here.
    """
    from lerobot.datasets import LeRobotDatasetMetadata

    if root is not None:
        info = Path(root) / "meta" / "info.json"
        if not info.is_file():
            absent = "" if Path(root).is_dir() else " (the folder does not exist)"
            raise SystemExit(
                f"--dataset.root {root} holds no LeRobotDataset: {info} is missing{absent}. Point "
                "--dataset.root at the dataset's folder (the one holding meta/info.json, data/ and videos/), "
                "or omit it to download --dataset.repo_id from the Hub."
            )
    return LeRobotDatasetMetadata(repo_id, root=root)


def _cmd_record(args: argparse.Namespace) -> int:
    from .demos.record import record

    root = args.root or str(Path("data") / args.repo_id.replace("/", "__"))
    report = record(
        args.env,
        root=root,
        repo_id=args.repo_id,
        num_episodes=args.num_episodes,
        seed=args.seed,
        variant=args.variant,
        driver=args.driver,
        max_steps=args.max_steps,
        push_to_hub=args.push_to_hub,
        image_size=args.image_size,
        video=not args.no_video,
    )
    print(json.dumps({**report.__dict__, "root": str(report.root)}))
    return 0


def _cmd_pairs(args: argparse.Namespace) -> int:
    """Build (or check) a dataset's pair cache: in one process, one shard of many, a merge, or via datatrove."""
    import numpy as np
    from lerobot.configs import FeatureType
    from lerobot.utils.feature_utils import dataset_to_policy_features

    from .data import pair_cache_path, pair_inputs
    from .pairs import action_windows, num_positives
    from .pairs.cache import load_or_build_pairs, pair_fingerprint, read_pairs, write_pairs
    from .policies.class_knn.configuration_class_knn import ClassKnnConfig

    meta = dataset_metadata(args.repo_id, args.root)
    cfg = ClassKnnConfig(
        dtw_horizon=args.horizon, pair_quantile=args.quantile, dtw_scale=args.scale, pair_engine=args.engine,
        pair_cache_dir=args.cache_dir,
    )  # fmt: skip
    features = dataset_to_policy_features(meta.features)
    cfg.output_features = {k: ft for k, ft in features.items() if ft.type is FeatureType.ACTION}
    frames, actions, scale = pair_inputs(cfg, meta)
    path = pair_cache_path(cfg, meta.root)
    fingerprint = pair_fingerprint(actions, frames.episode_index, cfg.dtw_horizon, cfg.pair_quantile, scale)
    if args.check:
        pairs, why = read_pairs(path, fingerprint)
        print(
            f"{path}: "
            + (f"valid, {len(pairs)} positives, threshold {pairs.threshold:.6g}" if pairs else why)
        )
        return 0 if pairs is not None else 1

    shard_dir = path.with_suffix(".shards")
    if args.num_shards > 1 or args.merge or args.launcher:
        from .pairs import shards

        windows = action_windows(actions, frames.episode_index, cfg.dtw_horizon, scale)
        m = num_positives(len(windows), cfg.pair_quantile)
        if args.launcher:
            from .pairs.distributed import run_local, run_slurm

            shard_dir.mkdir(parents=True, exist_ok=True)
            windows_path = shard_dir / "windows.npy"
            np.save(windows_path, windows)
            if args.launcher == "slurm":
                run_slurm(windows_path, shard_dir, args.num_shards, partition=args.partition, m=m,
                          settings_fingerprint=fingerprint)  # fmt: skip
                print(f"submitted {args.num_shards} shard jobs; merge with `lerobot-class pairs --merge ...`")
                return 0
            pairs = run_local(windows_path, shard_dir, args.num_shards, args.workers, m=m,
                              settings_fingerprint=fingerprint)  # fmt: skip
        elif args.merge:
            pairs = shards.merge_shards(shard_dir, fingerprint)
        else:
            t_hi = shards.plan_threshold(windows, m)  # deterministic: every shard agrees on it
            out = shards.build_shard(windows, m, t_hi, args.shard_index, args.num_shards, shard_dir,
                                     settings_fingerprint=fingerprint, progress=True)  # fmt: skip
            print(f"shard written: {out}")
            return 0
        write_pairs(path, pairs, fingerprint)
    else:
        pairs = load_or_build_pairs(path, actions, frames.episode_index, cfg.dtw_horizon, cfg.pair_quantile, scale,
                                    args.engine)  # fmt: skip
    per_frame = 2 * len(pairs) / pairs.n_frames
    print(
        f"{path}: {len(pairs)} positives over {pairs.n_frames} frames, threshold {pairs.threshold:.6g}, "
        f"{per_frame:.1f} positives per frame"
    )
    return 0


def _cmd_bank(args: argparse.Namespace) -> int:
    """Rebuild the bank of a class_knn checkpoint, or make a checkpoint from an exported encoder + a dataset."""
    from lerobot.policies.factory import make_policy, make_pre_post_processors

    from .bank import bank_dataset
    from .policies.class_knn.configuration_class_knn import ClassKnnConfig
    from .policies.class_knn.modeling_class_knn import ClassKnnPolicy

    meta = dataset_metadata(args.repo_id, args.root)
    if args.policy_path:
        path = Path(args.policy_path)
        policy = ClassKnnPolicy.from_pretrained(str(path), require_bank=False)
        if args.device:
            policy.config.device = args.device
            policy.to(args.device)
        overrides = {"device_processor": {"device": str(policy.config.device)}}
        pre, post = make_pre_post_processors(
            policy.config, pretrained_path=str(path), preprocessor_overrides=overrides
        )
    elif args.encoder_path:
        if args.output is None:
            raise SystemExit("--output is required with --encoder-path (where to write the new checkpoint).")
        from .encoder_io import read_encoder

        _, spec, _ = read_encoder(args.encoder_path)
        fields = spec.config_fields()
        cfg = ClassKnnConfig(
            encoder_path=args.encoder_path, device=args.device or "cpu", push_to_hub=False, **fields
        )
        policy = make_policy(cfg, ds_meta=meta)
        pre, post = make_pre_post_processors(cfg, dataset_stats=meta.stats)
    else:
        raise SystemExit(
            "Give --policy.path (a class_knn checkpoint) or --encoder-path (an exported encoder)."
        )
    dataset = bank_dataset(args.repo_id, args.root, meta.fps, policy.config.chunk_size)
    policy.refresh_bank(dataset=dataset, preprocessor=pre)
    out = Path(args.output) if args.output else Path(args.policy_path)
    save_policy_atomically(policy, out, pre, post)
    print(f"bank of {policy.config.bank_size} frames written to {out}")
    return 0


def save_policy_atomically(policy, directory: Path, *processors) -> None:
    """Write the policy (and its processors) as a whole new folder, swapped in for `directory` in one step.

    A reader (or a run killed mid-save) sees the old checkpoint or the new one, never a mix of the two; files
    of the old folder that are not rewritten (e.g. train_config.json) are carried over.
    """
    from .atomic import atomic_folder

    with atomic_folder(directory, keep_other_files=True) as tmp:
        policy.save_pretrained(tmp)
        for processor in processors:
            processor.save_pretrained(tmp)


def _cmd_export(args: argparse.Namespace) -> int:
    from .export import export_encoder

    out = export_encoder(args.policy_path, args.output, push_to_hub=args.push_to_hub, repo_id=args.repo_id)
    print(f"encoder exported to {out}")
    return 0


def _cmd_quickstart(args: argparse.Namespace) -> int:
    """The main job on a small embedded default: record, pretrain CLASS, build the bank, roll out."""
    from .quickstart import quickstart

    quickstart(
        task=args.env, output_dir=args.output_dir, episodes=args.episodes, steps=args.steps,
        eval_episodes=args.eval_episodes, device=args.device, backbone_weights=args.backbone_weights,
        baseline=not args.no_baseline,
    )  # fmt: skip
    return 0


def _image_size(text: str) -> tuple[int, int]:
    """`HxW` (e.g. `120x160`) -> (height, width)."""
    try:
        height, width = (int(v) for v in text.lower().split("x"))
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected HEIGHTxWIDTH such as 120x160, got {text!r}") from None
    if height <= 0 or width <= 0:
        raise argparse.ArgumentTypeError(f"image size must be positive, got {text!r}")
    return height, width


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="lerobot-class", description=__doc__)
    sub = parser.add_subparsers(dest="command", required=True)

    p = sub.add_parser("record", help="record scripted demonstrations into a LeRobotDataset")
    p.add_argument("--env", default="pusht", help="task name (pusht, aloha_transfer_cube, fetch_push)")
    p.add_argument("--variant", default=None, help="heterogeneous variant (rand_color, dyn_cam)")
    p.add_argument("--num-episodes", type=int, default=None)
    p.add_argument("--root", default=None)
    p.add_argument("--repo-id", default=None)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument(
        "--driver",
        default="expert",
        help="expert (default), random (smoke-test data), or a task-specific driver (pusht: feedback, "
        "feedback_dart: the memoryless expert, with DART noise on the executed targets)",
    )
    p.add_argument("--max-steps", type=int, default=None)
    p.add_argument(
        "--no-video",
        action="store_true",
        help="store frames as PNG images, not AV1 video (faster CPU training)",
    )
    p.add_argument("--push-to-hub", action="store_true")
    p.add_argument(
        "--image-size",
        type=_image_size,
        default=None,
        metavar="HxW",
        help="render the camera at this size, e.g. 120x160 (aloha_transfer_cube; default: the task's own)",
    )
    p.set_defaults(func=_cmd_record)

    p = sub.add_parser("pairs", help="build (or --check) the DTW pair cache of a dataset")
    _add_dataset_args(p)
    p.add_argument("--horizon", type=int, default=16)
    p.add_argument("--quantile", type=float, default=0.025)
    p.add_argument("--scale", type=float, nargs="*", default=None)
    p.add_argument("--engine", default="auto")
    p.add_argument("--cache-dir", default=None)
    p.add_argument("--num-shards", type=int, default=1, help="split the anchor rows into this many shards")
    p.add_argument(
        "--shard-index", type=int, default=0, help="build only this shard (one process / GPU each)"
    )
    p.add_argument("--merge", action="store_true", help="merge the finished shards into the cache")
    p.add_argument(
        "--launcher", choices=["local", "slurm"], default=None, help="run all shards via datatrove"
    )
    p.add_argument("--workers", type=int, default=2, help="local datatrove workers")
    p.add_argument("--partition", default=None, help="slurm partition")
    p.add_argument("--check", action="store_true", help="only report whether a valid cache exists")
    p.set_defaults(func=_cmd_pairs)

    p = sub.add_parser("bank", help="rebuild a class_knn checkpoint's kNN bank on a dataset")
    p.add_argument("--policy.path", dest="policy_path", default=None, help="a class_knn checkpoint")
    p.add_argument("--encoder-path", default=None, help="or: an exported CLASS encoder (folder or Hub id)")
    _add_dataset_args(p)
    p.add_argument("--output", default=None, help="write the checkpoint here (default: in place)")
    p.add_argument("--device", default=None)
    p.set_defaults(func=_cmd_bank)

    p = sub.add_parser("export", help="export a standalone CLASS encoder (optionally push it to the Hub)")
    p.add_argument("--policy.path", dest="policy_path", required=True)
    p.add_argument("--output", required=True)
    p.add_argument("--push-to-hub", action="store_true")
    p.add_argument("--repo-id", default=None)
    p.set_defaults(func=_cmd_export)

    p = sub.add_parser(
        "quickstart", help="record -> pretrain -> bank -> kNN rollout on a small embedded default"
    )
    p.add_argument("--env", default="fetch_push", help="fetch_push (default) or pusht")
    p.add_argument("--output-dir", default="outputs/quickstart")
    p.add_argument(
        "--episodes", type=int, default=None, help="demonstrations to record (default: the preset)"
    )
    p.add_argument("--steps", type=int, default=None, help="pretraining steps (default: the preset)")
    p.add_argument("--eval-episodes", type=int, default=None)
    p.add_argument("--device", default="cpu")
    p.add_argument("--backbone-weights", default="null", help="torchvision weights name, or null (offline)")
    p.add_argument("--no-baseline", action="store_true", help="skip the knn_random (untrained encoder) run")
    p.set_defaults(func=_cmd_quickstart)
    return parser


def main(argv: list[str] | None = None) -> int:
    logging.basicConfig(level=logging.INFO, format="%(levelname)s %(name)s: %(message)s", force=True)
    args = build_parser().parse_args(argv)
    if args.command == "record":
        from .demos.record import get_task

        spec = get_task(args.env, args.variant)
        defaults = {"pusht": 206, "aloha_transfer_cube": 100}
        args.num_episodes = args.num_episodes or defaults.get(spec.name, 50)
        args.repo_id = args.repo_id or f"local/{spec.name}{'_' + args.variant if args.variant else ''}"
    return args.func(args)


if __name__ == "__main__":
    sys.exit(main())
