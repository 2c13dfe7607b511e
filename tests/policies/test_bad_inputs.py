"""Bad inputs: each gives a clear error that names the problem and the fix, and nothing is lost."""

from __future__ import annotations

import hashlib
import json
import re
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import pytest
from conftest import tiny_config
from lerobot.datasets import LeRobotDataset, LeRobotDatasetMetadata

from lerobot_class import cli
from lerobot_class.data import read_dataset_actions
from lerobot_class.policies.class_knn.modeling_class_knn import ClassKnnPolicy

BIN = Path(sys.executable).parent


def tree_digest(root: Path) -> dict[str, str]:
    """sha256 of every file under root: 'nothing lost' means this is unchanged."""
    return {str(p.relative_to(root)): hashlib.sha256(p.read_bytes()).hexdigest() for p in sorted(root.rglob("*"))
            if p.is_file()}  # fmt: skip


# ------------------------------------------------------------------------------------ truncated video
@pytest.fixture
def truncated_video(pusht_dataset, tmp_path):
    """A copy of the Push-T dataset whose second video file (of three) lost its second half."""
    repo_id, root = pusht_dataset
    copy = tmp_path / "pusht_truncated"
    shutil.copytree(root, copy, ignore=shutil.ignore_patterns("class_pairs"))
    videos = sorted((copy / "videos").rglob("*.mp4"))
    assert len(videos) > 1
    video = videos[1]
    video.write_bytes(video.read_bytes()[: video.stat().st_size // 2])
    return repo_id, copy, video


def test_truncated_video_pairs_still_build(truncated_video, capsys):
    repo_id, root, _ = truncated_video
    code = cli.main(["pairs", f"--dataset.repo_id={repo_id}", f"--dataset.root={root}", "--policy.pair_engine=aeon",
                     "--policy.pair_quantile=0.05"])  # fmt: skip
    assert code == 0
    assert list((root / "class_pairs").glob("pairs-h16-q0.05.npz"))
    frames = LeRobotDatasetMetadata(repo_id, root=root).total_frames
    assert f"positives over {frames} frames" in capsys.readouterr().out


def test_truncated_video_training_names_the_file(truncated_video):
    from lerobot.policies.factory import make_policy
    from test_contract import dp_config

    from lerobot_class.policies.class_diffusion.modeling_class_diffusion import ClassDiffusionPolicy

    repo_id, root, video = truncated_video
    before = tree_digest(root)
    meta = LeRobotDatasetMetadata(repo_id, root=root)
    # The failure LeRobot's loader would hit later, inside a DataLoader worker of lerobot-train:
    with pytest.raises(Exception, match=video.name):  # av's "Invalid data" or LeRobot's FrameTimestampError
        LeRobotDataset(repo_id, root=root)[int(meta.episodes["dataset_to_index"][1]) - 1]
    expected = rf"video file {video}.*truncated or corrupt.*Re-download"
    with pytest.raises(ValueError, match=expected):
        make_policy(tiny_config(meta), ds_meta=meta)  # what lerobot-train calls, before its first step
    with pytest.raises(ValueError, match=expected):
        cfg = dp_config()
        cfg.input_features = tiny_config(meta).input_features
        ClassDiffusionPolicy(cfg, dataset_meta=meta)
    assert tree_digest(root) == before


# ------------------------------------------------------------------------------------ episode order
@pytest.fixture
def state_dataset(tmp_path):
    """2 episodes x 6 frames, no video: (root, parquet file, its table)."""
    root = tmp_path / "state_ds"
    features = {"observation.state": {"dtype": "float32", "shape": (2,), "names": None},
                "action": {"dtype": "float32", "shape": (2,), "names": None}}  # fmt: skip
    ds = LeRobotDataset.create("local/state_ds", fps=10, root=root, use_videos=False, features=features)
    for ep in range(2):
        for t in range(6):
            x = np.full(2, 10 * ep + t, np.float32)
            ds.add_frame({"observation.state": x, "action": x, "task": "x"})
        ds.save_episode()
    ds.finalize()
    (path,) = (root / "data").rglob("*.parquet")
    return root, path, pq.read_table(path)


def _rewrite(path: Path, table, **columns) -> None:
    for name, values in columns.items():
        i = table.schema.get_field_index(name)
        table = table.set_column(i, table.schema.field(i), [np.asarray(values, dtype=np.int64)])
    pq.write_table(table, path)


def test_well_ordered_episodes_read_back(state_dataset):
    root, _, table = state_dataset
    frames = read_dataset_actions(root)
    np.testing.assert_array_equal(frames.index, np.arange(12))
    np.testing.assert_array_equal(frames.episode_index, np.repeat([0, 1], 6))
    np.testing.assert_array_equal(frames.action[:, 0], [0, 1, 2, 3, 4, 5, 10, 11, 12, 13, 14, 15])


def test_interleaved_episode_is_named(state_dataset):
    root, path, table = state_dataset
    index = np.arange(12)
    index[[2, 7]] = index[[7, 2]]  # frame 2 of episode 0 and frame 1 of episode 1 swap places
    _rewrite(path, table, index=index)
    before = tree_digest(root)
    match = r"Episode 0 .* is not contiguous: its frames are split into 3 runs, starting at index \[0, 3, 7\]"
    with pytest.raises(ValueError, match=match + r".*consecutive `index` values"):
        read_dataset_actions(root)
    assert tree_digest(root) == before


def test_gap_in_episode_index_is_named(state_dataset):
    root, path, table = state_dataset
    _rewrite(path, table, index=[0, 1, 2, 3, 4, 5, 6, 7, 9, 10, 11, 12])  # episode 1 skips index 8
    with pytest.raises(ValueError, match=r"Episode 1 .* not contiguous in `index`: 7 is followed by 9"):
        read_dataset_actions(root)


def test_episode_out_of_time_order_is_named(state_dataset):
    root, path, table = state_dataset
    _rewrite(path, table, frame_index=[0, 1, 2, 3, 4, 5, 0, 1, 3, 2, 4, 5])
    with pytest.raises(ValueError, match=r"Episode 1 .* not in time order: frame_index 3 \(index 8\) is "
                                         r"followed by frame_index 2"):  # fmt: skip
        read_dataset_actions(root)


# ------------------------------------------------------------------------------------ checkpoint configs
def test_checkpoint_config_with_unknown_field(trained, tmp_path):
    *_, out_dir = trained
    ckpt = tmp_path / "ckpt"
    shutil.copytree(out_dir, ckpt)
    cfg = json.loads((ckpt / "config.json").read_text())
    cfg["retrieval_rerank"] = True  # a field of some future version
    (ckpt / "config.json").write_text(json.dumps(cfg))
    before = tree_digest(ckpt)
    with pytest.raises(ValueError, match=r"retrieval_rerank.*newer lerobot_policy_class.*pip install -U"):
        ClassKnnPolicy.from_pretrained(ckpt)
    assert tree_digest(ckpt) == before


def test_diffusion_checkpoint_config_with_unknown_field(tmp_path):
    from lerobot.policies.factory import get_policy_class
    from test_contract import dp_config

    from lerobot_class.policies.class_diffusion.modeling_class_diffusion import ClassDiffusionPolicy

    ClassDiffusionPolicy(dp_config()).save_pretrained(tmp_path)
    cfg = json.loads((tmp_path / "config.json").read_text())
    cfg["future_knob"] = 3
    (tmp_path / "config.json").write_text(json.dumps(cfg))
    with pytest.raises(ValueError, match=r"future_knob.*newer lerobot_policy_class.*pip install -U"):
        get_policy_class("class_diffusion").from_pretrained(tmp_path)


@pytest.fixture(scope="module")
def encoder_folder(trained, tmp_path_factory):
    from lerobot_class.export import export_encoder

    *_, ckpt = trained
    return export_encoder(ckpt, tmp_path_factory.mktemp("enc") / "encoder")


def test_encoder_of_a_newer_format(encoder_folder, pusht_meta, tmp_path):
    folder = tmp_path / "enc"
    shutil.copytree(encoder_folder, folder)
    meta = json.loads((folder / "encoder_config.json").read_text())
    meta["version"] = 99
    (folder / "encoder_config.json").write_text(json.dumps(meta))
    with pytest.raises(ValueError, match=r"format version 99.*newer lerobot_policy_class.*pip install -U"):
        ClassKnnPolicy(tiny_config(pusht_meta, encoder_path=str(folder)))


# ------------------------------------------------------------------------------------ encoder architecture
def test_encoder_of_another_architecture_names_both(encoder_folder, pusht_meta):
    cfg = tiny_config(pusht_meta, encoder_path=str(encoder_folder), vision_backbone="resnet34")
    with pytest.raises(ValueError, match=r"is resnet18 \(GroupNorm, 8 keypoints\).*builds resnet34 \(GroupNorm, "
                                         r"8 keypoints\).*--policy.vision_backbone=resnet18"):  # fmt: skip
        ClassKnnPolicy(cfg)


def test_encoder_weights_of_another_architecture_names_both(encoder_folder, pusht_meta, tmp_path):
    """encoder_config.json says resnet18, the weights are a resnet34's: read from the weights themselves."""
    from safetensors.torch import save_file

    from lerobot_class.encoder import ObservationEncoder
    from lerobot_class.encoder_io import weights_architecture

    folder = tmp_path / "enc"
    shutil.copytree(encoder_folder, folder)
    other = ObservationEncoder(tiny_config(pusht_meta, vision_backbone="resnet34")).state_dict()
    save_file({k: v.contiguous() for k, v in other.items()}, str(folder / "model.safetensors"))
    assert weights_architecture(other) == "resnet34 (GroupNorm)"
    own = ObservationEncoder(tiny_config(pusht_meta)).state_dict()
    assert weights_architecture(own) == "resnet18 (GroupNorm)"
    with pytest.raises(ValueError, match=r"belong to another architecture: they are resnet34 \(GroupNorm\).*"
                                         r"say resnet18"):  # fmt: skip
        ClassKnnPolicy(tiny_config(pusht_meta, encoder_path=str(folder)))


# ------------------------------------------------------------------------------------ dataset root
@pytest.mark.parametrize("command", [["pairs"], ["bank", "--policy.path=unused"]])
@pytest.mark.parametrize("exists", [True, False])
def test_root_without_dataset_is_named(command, exists, tmp_path):
    root = tmp_path / "not_a_dataset"
    if exists:
        root.mkdir()
        (root / "notes.txt").write_text("keep me")
    with pytest.raises(SystemExit, match=rf"--dataset.root {root} holds no LeRobotDataset: {root}/meta/info.json "
                                         r"is missing.*Point --dataset.root at the dataset's folder"):  # fmt: skip
        cli.main([*command, "--dataset.repo_id=local/nothing", f"--dataset.root={root}"])
    if exists:
        assert [p.name for p in root.iterdir()] == ["notes.txt"]
    else:
        assert not root.exists()


def test_root_without_dataset_from_the_console_script(tmp_path):
    """The real `lerobot-class pairs`, offline: no Hub traceback, the root and the missing file named."""
    import os

    env = {**os.environ, "HF_HUB_OFFLINE": "1"}
    proc = subprocess.run([str(BIN / "lerobot-class"), "pairs", "--dataset.repo_id=local/nothing",
                           f"--dataset.root={tmp_path}"], capture_output=True, text=True, env=env, timeout=300)  # fmt: skip
    assert proc.returncode == 1
    assert f"{tmp_path}/meta/info.json is missing" in proc.stderr
    assert "Traceback" not in proc.stderr and "OfflineModeIsEnabled" not in proc.stderr


def test_nan_action_from_the_console_script_is_one_message(pusht_dataset, tmp_path):
    """`lerobot-class pairs` on a dataset with a NaN action: exit 1 and the offending episode and frame in one
    message, no traceback (LEROBOT_CLASS_DEBUG=1 brings it back), and no notice about devices it never uses."""
    import os

    repo_id, root = pusht_dataset
    copy = tmp_path / "pusht_nan"
    shutil.copytree(root, copy, ignore=shutil.ignore_patterns("class_pairs"))
    (parquet,) = sorted((copy / "data").rglob("*.parquet"))[:1]
    table = pq.read_table(parquet)
    frame_table = table.to_pandas()
    row = len(frame_table) // 2
    episode, frame = int(frame_table["episode_index"][row]), int(frame_table["frame_index"][row])
    frame_table.at[row, "action"] = np.full_like(frame_table["action"][row], np.nan)
    pq.write_table(pa.Table.from_pandas(frame_table, schema=table.schema, preserve_index=False), parquet)
    cmd = [str(BIN / "lerobot-class"), "pairs", f"--dataset.repo_id={repo_id}", f"--dataset.root={copy}",
           "--policy.pair_engine=aeon", "--policy.pair_quantile=0.05"]  # fmt: skip
    env = {**os.environ, "HF_HUB_OFFLINE": "1"}
    proc = subprocess.run(cmd, capture_output=True, text=True, env=env, timeout=300)
    assert proc.returncode == 1
    assert f"Non-finite action (NaN or inf) in episode {episode} at frame {frame}" in proc.stderr
    assert "Traceback" not in proc.stderr, proc.stderr[-3000:]
    assert not re.search(r"(?i)\b(cuda|mps|gpu|accelerat)", proc.stdout + proc.stderr), proc.stderr[-3000:]
    debug = subprocess.run(
        cmd, capture_output=True, text=True, env={**env, "LEROBOT_CLASS_DEBUG": "1"}, timeout=300
    )
    assert debug.returncode == 1 and "Traceback" in debug.stderr
