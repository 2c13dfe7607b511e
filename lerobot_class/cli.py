"""`lerobot-class <command>`: the project's one console script, with LeRobot's flag conventions.

Commands: `record` (scripted demonstrations), `mirror` (a Push-T dataset doubled by its exact mirror
twins), `pairs` (build/check the DTW pair cache ahead of training), `bank` (rebuild a checkpoint's kNN bank
on any dataset), `export` (a standalone CLASS encoder), `neighbors` (a PNG of held-out frames and their nearest
bank frames, trained against untrained encoder), and `quickstart` (record -> lerobot-train -> lerobot-eval on a
small embedded default).

Every command takes dotted flags parsed by draccus from a dataclass config, as LeRobot's own scripts do
(`--dataset.repo_id`, `--dataset.root`, `--policy.path`, `--output_dir`, ...), with one spelling per concept:
the pair settings are spelt as on `lerobot-train` (`--policy.pair_quantile`, ...). `lerobot-class <command>
--help` lists every field with its doc.
"""

from __future__ import annotations

import json
import logging
import os
import sys
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

import draccus
from draccus.utils import DecodingError, ParsingError

from .policies.class_knn.configuration_class_knn import ClassKnnConfig

logger = logging.getLogger("lerobot_class")

RECORD_EPISODES = {"pusht": 206, "aloha_transfer_cube": 100}  # the paper's sizes; other tasks: 50


# ------------------------------------------------------------------------------------------- configs
@dataclass
class DatasetArgs:
    # Dataset repo id, `<user>/<name>` (or `local/<name>` for one that lives only on disk).
    repo_id: str | None = None
    # Folder holding the dataset (meta/info.json, data/, videos/). Default: LeRobot's cache for that repo id
    # (record: data/<repo_id with / as __>).
    root: str | None = None


@dataclass
class RecordDatasetArgs(DatasetArgs):
    # Demonstrations to record (record: 206 for pusht, 100 for aloha_transfer_cube, 50 otherwise; quickstart:
    # the preset's).
    num_episodes: int | None = None


@dataclass
class RecordConfig:
    """Record scripted demonstrations of a task into a LeRobotDataset (v3), resumable after a kill."""

    dataset: RecordDatasetArgs = field(default_factory=RecordDatasetArgs)
    # Task: pusht, aloha_transfer_cube, fetch_push, or metaworld/<task> (MetaWorld's scripted policy, e.g.
    # metaworld/push-v3; a comma list metaworld/reach-v3,push-v3, or a group: metaworld/mt10, metaworld/easy).
    task: str = "pusht"
    # Heterogeneous variant of the task: rand_color (pusht) or dyn_cam (aloha_transfer_cube, fetch_push, metaworld).
    variant: str | None = None
    # expert (pusht: the smooth expert), random (smoke-test data), or a task's other driver
    # (pusht: smooth_dart, planner, feedback, feedback_dart).
    driver: str = "expert"
    # Episode k uses the k-th seed tried from this one on (failed expert episodes are dropped).
    seed: int = 0
    # Steps per episode (default: the task's own limit).
    max_steps: int | None = None
    # Store cameras as AV1 video; false: per-frame PNG images (larger, but a CPU training step decodes in ms).
    video: bool = True
    # Render the camera at (height, width), e.g. [120,160] (aloha_transfer_cube; default: the task's size).
    image_size: tuple[int, int] | None = None
    # Shadow map size of aloha_transfer_cube's render (0: no shadows; default: scaled with the image). With
    # multisamples 0 it renders ~4x faster on a CPU, a flatter image; evaluate with the same env flag.
    shadow_size: int | None = None
    # Anti-aliasing samples of aloha_transfer_cube's or fetch_push's render (0: none; default: the stock 4);
    # evaluate with the same env flag.
    multisamples: int | None = None
    # Push the finished dataset (with its card) to the Hub as dataset.repo_id.
    push_to_hub: bool = False

    def __post_init__(self) -> None:
        if self.image_size is not None and min(self.image_size) <= 0:
            raise ValueError(
                f"--image_size must be [height,width] of positive ints, got {list(self.image_size)}."
            )


@dataclass
class MirrorConfig:
    """Double a Push-T dataset with its mirror twins (reflected across the goal's axis; exact for the task)."""

    # The Push-T dataset to mirror (recorded here, or the Hub's lerobot/pusht).
    dataset: DatasetArgs = field(default_factory=DatasetArgs)
    # The new dataset: every episode followed by its twin. Default: <repo_id>_mirror under data/.
    output: DatasetArgs = field(default_factory=DatasetArgs)


@dataclass
class PairSettings:
    # Length of the future action window compared by DTW.
    dtw_horizon: int = ClassKnnConfig.dtw_horizon
    # Global quantile K: the floor(K * P) closest of all P frame pairs are positives. For 100k+ frames choose
    # ~k positives per frame: K = k / (N - 1) (pairs.approximate.quantile_for), e.g. 40 per frame at 1M frames.
    pair_quantile: float = ClassKnnConfig.pair_quantile
    # Per-action-dimension factor applied before DTW, e.g. [1,1,1,0.5,0.5,0.5,0.5,0.5,0.5,1].
    dtw_scale: list[float] | None = None
    # exact (the exact cache) or approximate (ANN candidates, exact DTW on them; for 100k+ frames).
    pair_mode: str = ClassKnnConfig.pair_mode
    # Exact DTW engine: auto, numba, torch or aeon.
    pair_engine: str = ClassKnnConfig.pair_engine
    # Where the cache lives (default: <dataset root>/class_pairs).
    pair_cache_dir: str | None = None


@dataclass
class PairsConfig:
    """Build (or check) a dataset's DTW pair cache: in one process, one shard of many, a merge, or via datatrove."""

    dataset: DatasetArgs = field(default_factory=DatasetArgs)
    # The pair settings, spelt as on lerobot-train (--policy.pair_quantile, ...).
    policy: PairSettings = field(default_factory=PairSettings)
    # Split the anchor rows into this many shards.
    num_shards: int = 1
    # Build only this shard (one process or GPU each); merge them with --merge=true.
    shard_index: int = 0
    # Merge the finished shards into the cache.
    merge: bool = False
    # Run all shards through datatrove: local or slurm.
    launcher: str | None = None
    # Local datatrove workers.
    workers: int = 2
    # Slurm partition.
    partition: str | None = None
    # Only report whether a valid cache exists (exit code 0 if so, 1 if not).
    check: bool = False


@dataclass
class BankPolicyArgs:
    # A class_knn checkpoint (its bank is rebuilt on the dataset).
    path: str | None = None
    # Or: a CLASS encoder to make a new checkpoint from: an exported one (folder or Hub id), or a class_knn /
    # class_mlp checkpoint's pretrained_model folder (e.g. a kNN over class_mlp's fine-tuned encoder).
    encoder_path: str | None = None
    # Device of the encoding pass (default: the checkpoint's, or cpu).
    device: str | None = None
    # Bank chunks relative to each frame's state (true) or absolute (false); default: the checkpoint's, or false.
    relative_actions: bool | None = None


@dataclass
class BankConfig:
    """Rebuild a class_knn checkpoint's kNN bank on a dataset, or make a checkpoint from an exported encoder."""

    dataset: DatasetArgs = field(default_factory=DatasetArgs)
    policy: BankPolicyArgs = field(default_factory=BankPolicyArgs)
    # Write the checkpoint here (default: in place, atomically).
    output_dir: str | None = None


@dataclass
class PolicyPath:
    # A class_knn or class_mlp checkpoint (a lerobot-train pretrained_model folder).
    path: str | None = None


@dataclass
class ExportConfig:
    """Export a class_knn or class_mlp checkpoint's acting encoder as a standalone folder (optionally push it to
    the Hub)."""

    policy: PolicyPath = field(default_factory=PolicyPath)
    # Where to write the encoder folder (replaced whole, atomically).
    output_dir: str | None = None
    # Upload the exported folder to the Hub as repo_id.
    push_to_hub: bool = False
    # Hub repo id of the encoder.
    repo_id: str | None = None


@dataclass
class NeighborsConfig:
    """A PNG grid of held-out query frames and their nearest bank frames, trained against untrained encoder."""

    policy: PolicyPath = field(default_factory=PolicyPath)
    # The dataset the bank was built on (default: the checkpoint's training dataset, from train_config.json).
    dataset: DatasetArgs = field(default_factory=DatasetArgs)
    # Query this episode (default: frames spread over the held-out episodes) ...
    episode: int | None = None
    # ... at this frame of it (default: n_queries frames spread over it).
    frame: int | None = None
    n_queries: int = 4
    # Neighbours shown per query and encoder.
    k: int = 5
    # Seed of the untrained encoder's weights.
    seed: int = 0
    # The PNG to write.
    output: str = "outputs/neighbors.png"


@dataclass
class QuickstartPolicyArgs:
    # Device of pretraining, bank and rollouts.
    device: str = "cpu"
    # torchvision weights of the backbone (e.g. ResNet18_Weights.IMAGENET1K_V1); null: random init (offline).
    pretrained_backbone_weights: str | None = None


@dataclass
class EvalArgs:
    # Evaluation episodes (default: the preset's).
    n_episodes: int | None = None


@dataclass
class QuickstartConfig:
    """The main job on a small embedded default: record, pretrain CLASS, build the bank, roll out."""

    # Task preset: fetch_push or pusht.
    task: str = "fetch_push"
    # Heterogeneous variant to record and evaluate in (fetch_push: dyn_cam; pusht: rand_color); None: fixed.
    variant: str | None = None
    # Also fine-tune a policy head on the CLASS encoder and evaluate it: mlp (class_mlp, frozen encoder).
    head: str | None = None
    # The head's training steps (default: the preset's).
    head_steps: int | None = None
    # Everything the run writes (dataset, checkpoints, eval videos).
    output_dir: str = "outputs/quickstart"
    dataset: RecordDatasetArgs = field(default_factory=RecordDatasetArgs)
    policy: QuickstartPolicyArgs = field(default_factory=QuickstartPolicyArgs)
    eval: EvalArgs = field(default_factory=EvalArgs)
    # Pretraining steps (default: the preset's).
    steps: int | None = None
    # Also run knn_random (the same kNN on the untrained encoder) for comparison.
    baseline: bool = True


# ------------------------------------------------------------------------------------------- helpers
def _require(value: object, flag: str, why: str) -> None:
    if value is None:
        raise SystemExit(f"{flag} is required: {why}.")


def dataset_metadata(repo_id: str | None, root: str | Path | None):
    """The dataset's LeRobotDatasetMetadata; a `--dataset.root` that holds no dataset is named, not sent to the Hub.

    Given a root without `meta/info.json`, LeRobot falls back to downloading `repo_id` into it, which ends in a
    Hub traceback (OfflineModeIsEnabled offline). Every subcommand that takes `--dataset.*` reads it through here.
    """
    from lerobot.datasets import LeRobotDatasetMetadata  # noqa: PLC0415 (heavy; only commands that read data)

    _require(repo_id, "--dataset.repo_id", "the dataset to read (with --dataset.root for a local copy)")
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


def save_policy_atomically(policy, directory: Path, *processors) -> None:
    """Write the policy (and its processors) as a whole new folder, swapped in for `directory` in one step.

    A reader (or a run killed mid-save) sees the old checkpoint or the new one, never a mix of the two; files
    of the old folder that are not rewritten (e.g. train_config.json) are carried over.
    """
    from .atomic import atomic_folder  # noqa: PLC0415

    with atomic_folder(directory, keep_other_files=True) as tmp:
        policy.save_pretrained(tmp)
        for processor in processors:
            processor.save_pretrained(tmp)


# ------------------------------------------------------------------------------------------- commands
def run_record(cfg: RecordConfig) -> int:
    from .demos.record import record  # noqa: PLC0415 (simulators load only for this command)
    from .demos.tasks import get_task  # noqa: PLC0415

    spec = get_task(cfg.task, cfg.variant)
    repo_id = cfg.dataset.repo_id or f"local/{spec.name}{'_' + cfg.variant if cfg.variant else ''}"
    root = cfg.dataset.root or str(Path("data") / repo_id.replace("/", "__"))
    report = record(
        cfg.task,
        root=root,
        repo_id=repo_id,
        num_episodes=cfg.dataset.num_episodes or RECORD_EPISODES.get(spec.name, 50),
        seed=cfg.seed,
        variant=cfg.variant,
        driver=cfg.driver,
        max_steps=cfg.max_steps,
        push_to_hub=cfg.push_to_hub,
        image_size=cfg.image_size,
        video=cfg.video,
        render={"shadow_size": cfg.shadow_size, "multisamples": cfg.multisamples},
    )
    print(json.dumps({**report.__dict__, "root": str(report.root)}))
    return 0


def run_mirror(cfg: MirrorConfig) -> int:
    from .demos.pusht_mirror import mirror_dataset  # noqa: PLC0415

    meta = dataset_metadata(cfg.dataset.repo_id, cfg.dataset.root)
    repo_id = cfg.output.repo_id or f"{cfg.dataset.repo_id}_mirror"
    root = cfg.output.root or str(Path("data") / repo_id.replace("/", "__"))
    report = mirror_dataset(cfg.dataset.repo_id, meta.root, repo_id, root)
    print(json.dumps({**report.__dict__, "root": str(report.root), "repo_id": repo_id}))
    return 0


def run_pairs(cfg: PairsConfig) -> int:
    """Build (or check) a dataset's pair cache: in one process, one shard of many, a merge, or via datatrove."""
    import numpy as np  # noqa: PLC0415
    from lerobot.configs import FeatureType  # noqa: PLC0415
    from lerobot.utils.feature_utils import dataset_to_policy_features  # noqa: PLC0415

    from .data import PairJob  # noqa: PLC0415
    from .pairs import action_windows, num_positives  # noqa: PLC0415
    from .pairs.cache import read_pairs, read_stats, write_pairs  # noqa: PLC0415

    if cfg.launcher not in (None, "local", "slurm"):
        raise SystemExit(f"--launcher must be local or slurm, got {cfg.launcher!r}.")
    meta = dataset_metadata(cfg.dataset.repo_id, cfg.dataset.root)
    s = cfg.policy
    # The pair settings only: DTW runs on the CPU, so the config names the CPU rather than probing for devices
    # (LeRobot's probe warns "no accelerated backend" otherwise).
    policy = ClassKnnConfig(
        dtw_horizon=s.dtw_horizon, pair_quantile=s.pair_quantile, dtw_scale=s.dtw_scale, pair_mode=s.pair_mode,
        pair_engine=s.pair_engine, pair_cache_dir=s.pair_cache_dir, device="cpu", pretrained_backbone_weights=None,
    )  # fmt: skip
    if policy.pair_mode == "online":
        raise SystemExit("--policy.pair_mode=online has no cache to build: it computes DTW on each batch.")
    features = dataset_to_policy_features(meta.features)
    policy.output_features = {k: ft for k, ft in features.items() if ft.type is FeatureType.ACTION}
    job = PairJob.of(policy, meta)  # the inputs, path and fingerprint lerobot-train builds from
    path, mode, fingerprint = job.path, job.mode, job.fingerprint
    if cfg.check:
        pairs, why = read_pairs(path, fingerprint)
        print(
            f"{path}: "
            + (f"valid, {len(pairs)} positives, threshold {pairs.threshold:.6g}" if pairs else why)
        )
        return 0 if pairs is not None else 1

    shard_dir = path.with_suffix(".shards")
    stats: dict | None = None
    if cfg.num_shards > 1 or cfg.merge or cfg.launcher:
        from .pairs import shards  # noqa: PLC0415

        windows = action_windows(job.actions, job.frames.episode_index, job.horizon, job.scale)
        m = num_positives(len(windows), job.quantile)
        if cfg.launcher:
            from .pairs.distributed import run_local, run_slurm  # noqa: PLC0415 (datatrove: optional)

            shard_dir.mkdir(parents=True, exist_ok=True)
            windows_path = shard_dir / "windows.npy"
            np.save(windows_path, windows)
            if cfg.launcher == "slurm":
                run_slurm(windows_path, shard_dir, cfg.num_shards, partition=cfg.partition, m=m,
                          settings_fingerprint=fingerprint, mode=mode)  # fmt: skip
                print(
                    f"submitted {cfg.num_shards} shard jobs; merge with `lerobot-class pairs --merge=true ...`"
                )
                return 0
            pairs, stats = run_local(windows_path, shard_dir, cfg.num_shards, cfg.workers, m=m,
                                                settings_fingerprint=fingerprint, mode=mode)  # fmt: skip
        elif cfg.merge:
            pairs, stats = shards.merge_shards_with_stats(
                shard_dir, fingerprint, windows if mode == "approximate" else None
            )
        else:
            t_hi = shards.plan_threshold(windows, m, mode=mode)  # deterministic: every shard agrees on it
            out = shards.build_shard(windows, m, t_hi, cfg.shard_index, cfg.num_shards, shard_dir,
                                     settings_fingerprint=fingerprint, progress=True, mode=mode)  # fmt: skip
            print(f"shard written: {out}")
            return 0
        write_pairs(path, pairs, fingerprint, stats)
    else:
        pairs = job.load_or_build()
        stats = read_stats(path)
    recall = f", recall {stats['recall']:.4f} (sampled exact rows)" if stats and "recall" in stats else ""
    per_frame = 2 * len(pairs) / pairs.n_frames
    print(
        f"{path}: {len(pairs)} positives over {pairs.n_frames} frames, threshold {pairs.threshold:.6g}, "
        f"{per_frame:.1f} positives per frame{recall}"
    )
    return 0


def run_bank(cfg: BankConfig) -> int:
    """Rebuild the bank of a class_knn checkpoint, or make a checkpoint from an exported encoder + a dataset."""
    import numpy as np  # noqa: PLC0415
    from lerobot.policies.factory import make_policy, make_pre_post_processors  # noqa: PLC0415

    from .bank import bank_dataset  # noqa: PLC0415
    from .encoder_io import encoder_image_stats, read_encoder  # noqa: PLC0415
    from .policies.class_knn.modeling_class_knn import ClassKnnPolicy  # noqa: PLC0415
    from .policies.class_knn.processor_class_knn import normalizer_stats  # noqa: PLC0415

    meta = dataset_metadata(cfg.dataset.repo_id, cfg.dataset.root)
    if cfg.policy.path:
        path = Path(cfg.policy.path)
        policy = ClassKnnPolicy.from_pretrained(str(path), require_bank=False)
        if cfg.policy.device:
            policy.config.device = cfg.policy.device
            policy.to(cfg.policy.device)
        overrides = {"device_processor": {"device": str(policy.config.device)}}
        pre, post = make_pre_post_processors(
            policy.config, pretrained_path=str(path), preprocessor_overrides=overrides
        )
        relative = cfg.policy.relative_actions
        if relative is not None and relative != policy.config.relative_actions:
            policy.set_relative_actions(relative, normalizer_stats(pre))
    elif cfg.policy.encoder_path:
        _require(
            cfg.output_dir, "--output_dir", "where to write the new checkpoint (with --policy.encoder_path)"
        )
        _, spec, encoder_meta = read_encoder(cfg.policy.encoder_path)
        for camera, camera_stats in encoder_image_stats(encoder_meta).items():  # as the encoder was trained
            stats = {n: np.asarray(v, dtype=np.float32) for n, v in camera_stats.items()}
            meta.stats[camera] = {**meta.stats.get(camera, {}), **stats}
        policy_cfg = ClassKnnConfig(
            encoder_path=cfg.policy.encoder_path, device=cfg.policy.device or "cpu", push_to_hub=False,
            relative_actions=bool(cfg.policy.relative_actions), **spec.config_fields(),
        )  # fmt: skip
        policy = make_policy(policy_cfg, ds_meta=meta)
        pre, post = make_pre_post_processors(policy_cfg, dataset_stats=meta.stats)
    else:
        raise SystemExit(
            "Give --policy.path (a class_knn checkpoint) or --policy.encoder_path (an exported encoder)."
        )
    dataset = bank_dataset(cfg.dataset.repo_id, cfg.dataset.root, policy.config.chunk_size)
    policy.refresh_bank(dataset=dataset, preprocessor=pre)
    out = Path(cfg.output_dir) if cfg.output_dir else Path(cfg.policy.path)
    save_policy_atomically(policy, out, pre, post)
    print(f"bank of {policy.config.bank_size} frames written to {out}")
    return 0


def run_export(cfg: ExportConfig) -> int:
    from .export import export_encoder  # noqa: PLC0415

    _require(cfg.policy.path, "--policy.path", "the class_knn / class_mlp checkpoint to export")
    _require(cfg.output_dir, "--output_dir", "where to write the encoder folder")
    out = export_encoder(cfg.policy.path, cfg.output_dir, push_to_hub=cfg.push_to_hub, repo_id=cfg.repo_id)
    print(f"encoder exported to {out}")
    return 0


def run_neighbors(cfg: NeighborsConfig) -> int:
    """What the encoder learnt: held-out queries and their nearest bank frames, trained against untrained."""
    from .neighbors import write_neighbors_png  # noqa: PLC0415

    _require(
        cfg.policy.path, "--policy.path", "the class_knn checkpoint (a pretrained_model folder) to look into"
    )
    out = write_neighbors_png(
        cfg.policy.path, cfg.output, repo_id=cfg.dataset.repo_id, root=cfg.dataset.root, episode=cfg.episode,
        frame=cfg.frame, n_queries=cfg.n_queries, k=cfg.k, seed=cfg.seed,
    )  # fmt: skip
    print(f"neighbours written to {out}")
    return 0


def run_quickstart(cfg: QuickstartConfig) -> int:
    """The main job on a small embedded default: record, pretrain CLASS, build the bank, roll out."""
    from .quickstart import quickstart  # noqa: PLC0415

    quickstart(
        task=cfg.task, output_dir=cfg.output_dir, episodes=cfg.dataset.num_episodes, steps=cfg.steps,
        eval_episodes=cfg.eval.n_episodes, device=cfg.policy.device,
        backbone_weights=cfg.policy.pretrained_backbone_weights, baseline=cfg.baseline, variant=cfg.variant,
        head=cfg.head, head_steps=cfg.head_steps,
    )  # fmt: skip
    return 0


COMMANDS: dict[str, tuple[type, Callable[..., int]]] = {
    "record": (RecordConfig, run_record),
    "mirror": (MirrorConfig, run_mirror),
    "pairs": (PairsConfig, run_pairs),
    "bank": (BankConfig, run_bank),
    "export": (ExportConfig, run_export),
    "neighbors": (NeighborsConfig, run_neighbors),
    "quickstart": (QuickstartConfig, run_quickstart),
}


def _usage() -> str:
    lines = [f"  {name:<11} {cls.__doc__.splitlines()[0]}" for name, (cls, _) in COMMANDS.items()]
    return (
        "usage: lerobot-class <command> [--flag=value ...]   (lerobot-class <command> --help lists the flags)\n\n"
        "commands:\n" + "\n".join(lines)
    )


def parse(argv: list[str]) -> tuple[Callable[..., int], object]:
    """(command function, its parsed draccus config) for `lerobot-class` arguments."""
    if not argv or argv[0] in ("-h", "--help"):
        print(_usage())
        raise SystemExit(0 if argv else 2)
    name, rest = argv[0], argv[1:]
    if name not in COMMANDS:
        raise SystemExit(f"Unknown command {name!r}; valid commands: {', '.join(COMMANDS)}.\n\n{_usage()}")
    config_class, run = COMMANDS[name]
    try:
        return run, draccus.parse(config_class=config_class, args=rest, prog=f"lerobot-class {name}")
    except (DecodingError, ParsingError, ValueError) as err:  # a bad flag value: name it, no traceback
        raise SystemExit(
            f"lerobot-class {name}: {_why(err)}{_culprit(config_class, rest)}\n"
            f"(`lerobot-class {name} --help` lists the flags)"
        ) from None


def _why(err: Exception) -> Exception:
    """The config's own check (its __post_init__) rather than draccus' "could not instantiate" wrapper."""
    return err.__cause__ if isinstance(err, ParsingError) and err.__cause__ is not None else err


def _culprit(config_class: type, argv: list[str]) -> str:
    """` (in --flag=value)` for the one argument that does not parse on its own, when there is one."""
    for arg in argv:
        try:
            draccus.parse(config_class=config_class, args=[arg])
        except (DecodingError, ParsingError, ValueError):
            return f" (in {arg})"
    return ""


#: Set to 1 for the full traceback of a data error (a NaN action, a missing file) instead of its one message.
DEBUG_ENV = "LEROBOT_CLASS_DEBUG"


def main(argv: list[str] | None = None) -> int:
    logging.basicConfig(level=logging.INFO, format="%(levelname)s %(name)s: %(message)s", force=True)
    argv = list(sys.argv[1:] if argv is None else argv)
    run, cfg = parse(argv)
    try:
        return run(cfg)
    except (ValueError, OSError, KeyError, RuntimeError) as err:  # bad data or files: the message names it
        if os.environ.get(DEBUG_ENV, "") not in ("", "0"):
            raise
        raise SystemExit(f"lerobot-class {argv[0]}: {err}\n({DEBUG_ENV}=1 shows the traceback)") from None


if __name__ == "__main__":
    sys.exit(main())
