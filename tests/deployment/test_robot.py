"""The simulated FetchPush robot and expert teleoperator: LeRobot's Robot contract, seeding, and the real CLIs
(lerobot-record with the expert, lerobot-train on that recording, lerobot-rollout base and episodic)."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

pytest.importorskip("gymnasium_robotics")


def _config(tmp_path: Path, **overrides):
    from lerobot_class.robots import FetchPushSimConfig

    return FetchPushSimConfig(calibration_dir=tmp_path / "calibration", **overrides)


def _robot(tmp_path: Path, **overrides):
    from lerobot.robots.utils import make_robot_from_config

    return make_robot_from_config(_config(tmp_path, **overrides))


def test_configs_register_light_and_match_the_env():
    """The types are registered by importing the plugin; the config's defaults are the env's constants."""
    from lerobot.robots.config import RobotConfig
    from lerobot.teleoperators.config import TeleoperatorConfig

    import lerobot_class  # noqa: F401
    from lerobot_class.envs import fetch
    from lerobot_class.robots import FetchPushSimConfig

    assert "fetch_push_sim" in RobotConfig.get_known_choices()
    assert "fetch_push_expert" in TeleoperatorConfig.get_known_choices()
    cfg = FetchPushSimConfig()
    assert (cfg.image_size, cfg.fps, cfg.episode_steps) == (fetch.IMAGE_SIZE, fetch.FPS, fetch.MAX_STEPS)
    with pytest.raises(ValueError, match="variant"):
        FetchPushSimConfig(variant="upside_down")


def test_robot_contract(tmp_path):
    """What LeRobot's loops rely on: features readable unconnected, observations and actions matching them,
    errors when not connected, and LeRobot's naming (`.pos` state, `.vel` actions) for the recorder's layout."""
    from lerobot.utils.errors import DeviceAlreadyConnectedError, DeviceNotConnectedError
    from lerobot.utils.feature_utils import hw_to_dataset_features

    from lerobot_class.demos.fetch_expert import FEATURES
    from lerobot_class.robots.fetch_push_sim import FetchPushSim

    robot = _robot(tmp_path)
    assert isinstance(robot, FetchPushSim) and not robot.is_connected and robot.is_calibrated
    with pytest.raises(DeviceNotConnectedError, match="not connected"):  # LeRobot's own errors
        robot.get_observation()
    # Shapes, dtypes and value order of the recorder's features (names carry LeRobot's suffixes).
    obs_ft = hw_to_dataset_features(robot.observation_features, "observation")
    act_ft = hw_to_dataset_features(robot.action_features, "action")
    for key, ours in [("observation.state", obs_ft["observation.state"]), ("action", act_ft["action"])]:
        assert (ours["dtype"], tuple(ours["shape"])) == (FEATURES[key]["dtype"], FEATURES[key]["shape"])
        assert [n.rsplit(".", 1)[0] for n in ours["names"]] == FEATURES[key]["names"]["motors"]
    image = obs_ft["observation.images.front"]
    assert (image["dtype"], image["shape"]) == ("video", FEATURES["observation.image"]["shape"])

    robot.connect()
    try:
        with pytest.raises(DeviceAlreadyConnectedError, match="already connected"):
            robot.connect()
        obs = robot.get_observation()
        assert set(obs) == set(robot.observation_features)
        for key, ft in robot.observation_features.items():
            if ft is float:
                assert isinstance(obs[key], float)
            else:
                assert obs[key].shape == ft and obs[key].dtype == np.uint8
        sent = robot.send_action(dict.fromkeys(robot.action_features, 5.0))
        assert sent == dict.fromkeys(robot.action_features, 1.0)  # clipped to the env's action range
        assert robot.episode_step == 1
        with pytest.raises(ValueError, match="Unexpected action keys"):
            robot.send_action({"elbow.pos": 0.0})
    finally:
        robot.disconnect()
    assert not robot.is_connected
    assert robot.episode_results[-1]["complete"] is False  # an episode cut short by the disconnect


def test_seeded_episodes_are_lerobot_evals(tmp_path):
    """Episode i is the env reset with seed + i (as lerobot-eval seeds), replayed identically; the expert
    teleoperator solves them; episode ends are recorded with their success."""
    from lerobot.teleoperators.utils import make_teleoperator_from_config

    from lerobot_class.envs.fetch import make_fetch_env
    from lerobot_class.robots import FetchPushExpertTeleopConfig

    steps = 30
    runs = []
    for _ in range(2):
        robot = _robot(tmp_path, seed=7, episode_steps=steps, results_path=tmp_path / "results.jsonl")
        teleop = make_teleoperator_from_config(FetchPushExpertTeleopConfig(calibration_dir=tmp_path / "c"))
        teleop.connect()
        robot.connect()
        frames = []
        for _ in range(steps + 1):  # one whole episode, then the first frame of the next
            frames.append(robot.get_observation())
            robot.send_action(teleop.get_action())
        robot.disconnect()
        teleop.disconnect()
        runs.append((frames, robot.episode_results))
    (a, results), (b, _) = runs
    for fa, fb in zip(a, b, strict=True):
        np.testing.assert_array_equal(fa["front"], fb["front"])
        assert {k: v for k, v in fa.items() if k != "front"} == {k: v for k, v in fb.items() if k != "front"}
    env = make_fetch_env()
    try:
        for seed, frame in [(7, a[0]), (8, a[steps])]:
            obs, _ = env.reset(seed=seed)
            np.testing.assert_array_equal(obs["pixels"], frame["front"])
    finally:
        env.close()
    assert results[0] == {"episode": 0, "seed": 7, "success": True, "steps": steps, "complete": True}
    lines = [json.loads(line) for line in (tmp_path / "results.jsonl").read_text().splitlines()]
    assert lines[0] == results[0] and len(lines) == 4  # two runs: a whole episode, then one cut short


def test_hold_until_return_to_initial_position(tmp_path):
    """auto_reset=False: after its last step the episode holds (actions ignored) until LeRobot's "return to
    initial position" (a `.pos` command) starts the next seed; that command is a no-op on a fresh episode."""
    robot = _robot(tmp_path, seed=3, episode_steps=2, auto_reset=False)
    robot.connect()
    try:
        move = dict.fromkeys(robot.action_features, 0.5)
        robot.send_action(move)
        robot.send_action(move)
        held = robot.get_observation()
        robot.send_action(move)
        assert robot.episode_done and robot.get_observation()["grip_x.pos"] == held["grip_x.pos"]
        home = {k: v for k, v in held.items() if k.endswith(".pos")}
        robot.send_action(home)
        robot.send_action(home)
        assert (robot.seed, robot.episode_step, robot.episode_done) == (4, 0, False)
    finally:
        robot.disconnect()


# ----------------------------------------------------------------------------------- the real CLIs
def _cli(module: str, *args: str, cwd: Path) -> subprocess.CompletedProcess:
    env = {**os.environ, "HF_HUB_OFFLINE": "1", "MUJOCO_GL": "egl", "PYTHONWARNINGS": "ignore"}
    cmd = [sys.executable, "-m", f"lerobot.scripts.{module}", *args]
    proc = subprocess.run(cmd, env=env, capture_output=True, text=True, timeout=600, cwd=cwd)
    assert proc.returncode == 0, f"{' '.join(cmd)} failed:\n{proc.stdout[-3000:]}\n{proc.stderr[-6000:]}"
    return proc


def _features(repo_id: str, root: Path) -> dict:
    from lerobot.datasets import LeRobotDataset

    ds = LeRobotDataset(repo_id, root=root)
    return ds, {k: (v["dtype"], tuple(v["shape"]), v["names"]) for k, v in ds.meta.features.items()}


@pytest.fixture(scope="module")
def expert_recording(tmp_path_factory):
    """2 expert demonstrations recorded by lerobot-record through the robot and the teleoperator."""
    tmp = tmp_path_factory.mktemp("lerobot_record")
    root = tmp / "fetch_expert"
    _cli("lerobot_record", "--robot.type=fetch_push_sim", f"--robot.calibration_dir={tmp / 'c'}",
         f"--robot.results_path={tmp / 'results.jsonl'}", "--teleop.type=fetch_push_expert",
         f"--teleop.calibration_dir={tmp / 'c'}", "--dataset.repo_id=local/fetch_expert", f"--dataset.root={root}",
         "--dataset.single_task=push the block", "--dataset.num_episodes=2", "--dataset.episode_time_s=2",
         "--dataset.reset_time_s=0", "--dataset.fps=25", "--dataset.push_to_hub=false", "--play_sounds=false",
         cwd=tmp)  # fmt: skip
    return "local/fetch_expert", root, tmp


@pytest.fixture(scope="module")
def recorded_ckpt(expert_recording):
    """class_knn trained (2 steps) by lerobot-train on the lerobot-record dataset."""
    repo_id, root, tmp = expert_recording
    out = tmp / "train"
    _cli("lerobot_train", "--policy.type=class_knn", f"--dataset.repo_id={repo_id}", f"--dataset.root={root}",
         "--policy.push_to_hub=false", "--policy.pretrained_backbone_weights=null", "--policy.device=cpu",
         "--batch_size=8", "--steps=2", "--save_freq=2", "--num_workers=0", f"--output_dir={out}",
         "--policy.pair_quantile=0.05", "--policy.k_nn=4", "--policy.spatial_softmax_num_keypoints=8",
         "--policy.resize_shape=[48,48]", cwd=tmp)  # fmt: skip
    ckpt = out / "checkpoints" / "last" / "pretrained_model"
    assert (ckpt / "model.safetensors").exists()
    return ckpt


@pytest.mark.slow
def test_lerobot_record_with_the_expert(expert_recording):
    repo_id, root, tmp = expert_recording
    ds, features = _features(repo_id, root)
    assert ds.num_episodes == 2 and ds.fps == 25
    assert features["observation.images.front"][:2] == ("video", (96, 96, 3))
    assert features["observation.state"][:2] == ("float32", (5,))
    assert features["action"][:2] == ("float32", (4,))
    results = [json.loads(line) for line in (tmp / "results.jsonl").read_text().splitlines()]
    assert [r["seed"] for r in results[:2]] == [1000, 1001] and all(r["success"] for r in results[:2])


@pytest.mark.slow
def test_rollout_base_and_episodic(recorded_ckpt, expert_recording, tmp_path):
    """lerobot-rollout runs class_knn on the robot to the end (base), and records its episodes (episodic) into
    a dataset with the features of the one it was trained on, one simulator episode per dataset episode."""
    common = ["--robot.type=fetch_push_sim", f"--robot.calibration_dir={tmp_path / 'c'}",
              f"--policy.path={recorded_ckpt}", "--policy.device=cpu", "--fps=25", "--play_sounds=false"]  # fmt: skip
    proc = _cli("lerobot_rollout", "--strategy.type=base", *common, "--duration=2.5", "--task=push the block",
                "--return_to_initial_position=false", f"--robot.results_path={tmp_path / 'base.jsonl'}",
                cwd=tmp_path)  # fmt: skip
    assert "Rollout finished" in proc.stderr + proc.stdout
    assert json.loads((tmp_path / "base.jsonl").read_text().splitlines()[0])["steps"] > 0

    root = tmp_path / "rollout_fetch"
    _cli("lerobot_rollout", "--strategy.type=episodic", *common, "--robot.auto_reset=false",
         f"--robot.results_path={tmp_path / 'episodic.jsonl'}", "--dataset.repo_id=local/rollout_fetch",
         f"--dataset.root={root}", "--dataset.single_task=push the block", "--dataset.num_episodes=2",
         "--dataset.episode_time_s=2.2", "--dataset.reset_time_s=0", "--dataset.fps=25",
         "--dataset.push_to_hub=false", cwd=tmp_path)  # fmt: skip
    ds, features = _features("local/rollout_fetch", root)
    _, trained_on = _features(expert_recording[0], expert_recording[1])
    assert ds.num_episodes == 2 and features == trained_on
    results = [json.loads(line) for line in (tmp_path / "episodic.jsonl").read_text().splitlines()]
    assert [r["seed"] for r in results] == [1000, 1001]
