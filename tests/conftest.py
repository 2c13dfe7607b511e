"""Shared fixtures: tiny LeRobotDatasets recorded in the real simulators by the tests themselves."""

from __future__ import annotations

import os

os.environ.setdefault("HF_HUB_OFFLINE", "1")
os.environ.setdefault("MUJOCO_GL", "egl")
# The suite runs on pytest-xdist workers (`-n auto` in pyproject.toml): each worker and the lerobot-train /
# lerobot-eval it starts gets an equal share of the cores, never more threads than cores in all (oversubscribed
# torch threads slow a CPU step several times over).
_workers = int(os.environ.get("PYTEST_XDIST_WORKER_COUNT", "1"))
_cores = len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else os.cpu_count() or 1
os.environ.setdefault("OMP_NUM_THREADS", str(max(1, _cores // _workers)))

import subprocess  # noqa: E402
import sys  # noqa: E402
import tempfile  # noqa: E402
from pathlib import Path  # noqa: E402

import pytest  # noqa: E402


@pytest.fixture(scope="session", autouse=True)
def _temp_files_in_pytest_tmp(tmp_path_factory):
    """Keep temp files under pytest's own tmp (pruned after a few runs), subprocesses' included.

    LeRobot 0.6's `PreTrainedConfig.from_pretrained` writes a `tempfile.NamedTemporaryFile(delete=False)` per
    call and never removes it: one run of this suite (2026-12-23) left 69 `tmp*.json` files in /tmp.
    """
    folder = str(tmp_path_factory.mktemp("tempfiles"))
    with pytest.MonkeyPatch.context() as mp:
        mp.setenv("TMPDIR", folder)
        mp.setattr(tempfile, "tempdir", folder)
        yield


@pytest.fixture(scope="session")
def pusht_dataset(tmp_path_factory):
    """3 short Push-T episodes (random-walk driver): real env, real LeRobotDataset v3 with video."""
    from lerobot_class.demos.record import record

    root = tmp_path_factory.mktemp("datasets") / "pusht_tiny"
    record("pusht", root=root, repo_id="local/pusht_tiny", num_episodes=3, seed=0, driver="random",
           max_steps=24, progress=False)  # fmt: skip
    return "local/pusht_tiny", root


@pytest.fixture(scope="session")
def pusht_meta(pusht_dataset):
    from lerobot.datasets import LeRobotDatasetMetadata

    repo_id, root = pusht_dataset
    return LeRobotDatasetMetadata(repo_id, root=root)


def tiny_config(meta, **overrides):
    """A class_knn config for `meta` small enough for 2 CPU cores (random init: no weight download)."""
    from lerobot.configs import FeatureType
    from lerobot.utils.feature_utils import dataset_to_policy_features

    from lerobot_class import ClassKnnConfig

    features = dataset_to_policy_features(meta.features)
    kwargs = dict(
        pretrained_backbone_weights=None,
        device="cpu",
        pair_quantile=0.05,
        k_nn=4,
        resize_shape=(48, 48),
        spatial_softmax_num_keypoints=8,
        bank_batch_size=32,
        pair_engine="aeon",
    )
    kwargs.update(overrides)
    cfg = ClassKnnConfig(**kwargs)
    cfg.output_features = {k: ft for k, ft in features.items() if ft.type is FeatureType.ACTION}
    cfg.input_features = {k: ft for k, ft in features.items() if k not in cfg.output_features}
    return cfg


def preprocessed_batch(repo_id, root, policy, n=8):
    """n frames of the dataset, collated and preprocessed as lerobot-train would."""
    import torch
    from lerobot.datasets import LeRobotDataset

    from lerobot_class.policies.class_knn.processor_class_knn import make_class_knn_pre_post_processors

    ds = LeRobotDataset(repo_id, root=root)
    # Consecutive frames of two episodes: neighbours in time are DTW positives, so the batch has some.
    items = [ds[i] for i in [*range(n // 2), *range(30, 30 + n - n // 2)]]
    batch = torch.utils.data.default_collate(items)
    pre, _ = make_class_knn_pre_post_processors(policy.config, policy._dataset_stats)
    return pre(batch)


@pytest.fixture(scope="session")
def trained(pusht_dataset, pusht_meta, tmp_path_factory):
    """(policy after one pretraining step, its batch, loss, logged stats, saved checkpoint folder)."""
    from lerobot_class.policies.class_knn.modeling_class_knn import ClassKnnPolicy

    repo_id, root = pusht_dataset
    policy = ClassKnnPolicy(tiny_config(pusht_meta), dataset_stats=pusht_meta.stats, dataset_meta=pusht_meta)
    batch = preprocessed_batch(repo_id, root, policy)
    policy.train()
    loss, out = policy.forward(batch)
    loss.backward()
    policy.update()
    out_dir = tmp_path_factory.mktemp("ckpt") / "pretrained_model"
    policy.save_pretrained(out_dir)  # rebuilds the stale bank first
    from lerobot_class.policies.class_knn.processor_class_knn import make_class_knn_pre_post_processors

    for processor in make_class_knn_pre_post_processors(policy.config, pusht_meta.stats):
        processor.save_pretrained(out_dir)  # as lerobot-train's checkpoints hold them
    return policy, batch, loss, out, out_dir


# ------------------------------------------------------------------ the real entry points
BIN = Path(sys.executable).parent


def run(cmd: list[str], timeout: int = 600) -> subprocess.CompletedProcess:
    # The environment is read at call time: conftest's session fixture points TMPDIR at pytest's tmp.
    env = {**os.environ, "HF_HUB_OFFLINE": "1", "MUJOCO_GL": "egl", "PYTHONWARNINGS": "ignore"}
    proc = subprocess.run(cmd, env=env, capture_output=True, text=True, timeout=timeout)
    assert proc.returncode == 0, f"{' '.join(cmd)} failed:\n{proc.stdout[-3000:]}\n{proc.stderr[-6000:]}"
    return proc


def train(repo_id: str, root: Path, out: Path, *extra: str, with_output: bool = False):
    proc = run([
        str(BIN / "lerobot-train"), "--policy.type=class_knn", f"--dataset.repo_id={repo_id}",
        f"--dataset.root={root}", "--policy.push_to_hub=false", "--policy.pretrained_backbone_weights=null",
        "--policy.device=cpu", "--batch_size=8", "--steps=2", "--save_freq=2", "--num_workers=0",
        f"--output_dir={out}", "--policy.pair_quantile=0.05", "--policy.k_nn=4",
        "--policy.spatial_softmax_num_keypoints=8", *extra,
    ])  # fmt: skip
    ckpt = out / "checkpoints" / "last" / "pretrained_model"
    assert (ckpt / "model.safetensors").exists()
    return (ckpt, proc) if with_output else ckpt
