"""MetaWorld: scripted-policy recordings match what lerobot-eval hands a policy, one dataset for many tasks, the
reduced-size env is LeRobot's env in all but its pixel count, and Dyn-Cam is seeded per episode."""

from __future__ import annotations

import os
import sys
from pathlib import Path

import numpy as np
import pytest

os.environ.setdefault("MUJOCO_GL", "egl")

SIZE = (48, 48)
FLAT = {"shadow_size": 0, "multisamples": 0}
TASKS = "metaworld/reach-v3,push-v3"


@pytest.fixture(scope="module")
def two_task_dataset(tmp_path_factory):
    """4 scripted-policy episodes over two tasks (seeds 0-3 alternate reach, push), 48x48 flat PNG frames."""
    from lerobot_class.demos.record import record

    root = tmp_path_factory.mktemp("datasets") / "metaworld_two"
    report = record(TASKS, root=root, repo_id="local/metaworld_two", num_episodes=4, seed=0, progress=False,
                    image_size=SIZE, video=False, render=FLAT)  # fmt: skip
    return "local/metaworld_two", root, report


def test_unknown_task_lists_valid_names():
    from lerobot_class.demos.tasks import get_task

    with pytest.raises(ValueError, match=r"Unknown MetaWorld task 'pushh-v3'.*valid tasks: \[.*'push-v3'"):
        get_task("metaworld/pushh-v3")
    with pytest.raises(ValueError, match=r"valid groups: \[.*'mt10'"):
        get_task("metaworld/reach-v3,nope")
    with pytest.raises(ValueError, match=r"valid variants: \['dyn_cam'\]"):
        get_task("metaworld/push-v3", "rand_color")
    assert get_task("metaworld/mt10").name == "metaworld_mt10"


def test_multi_task_dataset_tags_each_episode_with_its_task(two_task_dataset):
    from lerobot.datasets import LeRobotDataset
    from lerobot.envs.metaworld import TASK_DESCRIPTIONS

    repo_id, root, report = two_task_dataset
    assert report.recorded == 4 and report.dropped == 0  # both scripted policies succeed on these seeds
    ds = LeRobotDataset(repo_id, root=root)
    episodes = ds.meta.episodes
    expected = [TASK_DESCRIPTIONS[t] for t in ("reach-v3", "push-v3", "reach-v3", "push-v3")]
    assert [tasks[0] for tasks in episodes["tasks"]] == expected
    for ep, task in enumerate(expected):
        first = episodes["dataset_from_index"][ep]
        assert ds[first]["task"] == task and ds[episodes["dataset_to_index"][ep] - 1]["task"] == task
    assert max(episodes["length"]) < 500  # each ended at the scripted policy's success, as lerobot-eval's do


def test_features_are_what_lerobot_eval_hands_the_policy(two_task_dataset):
    """The dataset's keys, shapes and dtypes equal the metaworld_fast env's observation after LeRobot's
    `preprocess_observation`; the task string is the env's task_description; the recorded first frame is the
    eval env's first frame for the same seed (PNG frames: lossless)."""
    from lerobot.datasets import LeRobotDataset
    from lerobot.envs.configs import EnvConfig
    from lerobot.envs.factory import make_env
    from lerobot.envs.utils import preprocess_observation

    import lerobot_class.envs.configs  # noqa: F401  (registers the env types)

    repo_id, root, _ = two_task_dataset
    ds = LeRobotDataset(repo_id, root=root)
    cfg = EnvConfig.get_choice_class("metaworld_fast")(
        task="reach-v3,push-v3", observation_height=SIZE[0], observation_width=SIZE[1], **FLAT
    )
    assert cfg.features["pixels/top"].shape == (*SIZE, 3) and cfg.features["agent_pos"].shape == (4,)
    envs = make_env(cfg, n_envs=1)
    assert list(envs) == ["reach-v3", "push-v3"]  # one group per task: lerobot-eval reports each
    vec = envs["reach-v3"][0]
    try:
        raw, _ = vec.reset(seed=[0])
        obs = preprocess_observation(raw)
        item = ds[0]
        for key in ("observation.image", "observation.state"):
            assert obs[key].shape[1:] == item[key].shape, key
            assert obs[key].dtype == item[key].dtype, key
        assert set(obs) == {k for k in ds.meta.features if k.startswith("observation.")}
        assert ds.meta.features["action"]["shape"] == vec.single_action_space.shape
        assert list(vec.call("task_description")) == [item["task"]]
        np.testing.assert_allclose(obs["observation.state"][0].numpy(), item["observation.state"].numpy())
        recorded = (item["observation.image"].permute(1, 2, 0).numpy() * 255).round().astype(np.uint8)
        np.testing.assert_array_equal(raw["pixels"][0], recorded)
        assert recorded.std() > 5  # a real frame, not a blank buffer
    finally:
        for group in envs.values():
            for env in group.values():
                env.close()


def test_fast_env_states_equal_stock_env(two_task_dataset):
    """The same seed and actions give the stock 480x480 env's exact states and success at a reduced size; the
    frames are the same camera (the stock frame downsampled is close to the small one)."""
    from lerobot.envs.metaworld import MetaworldEnv

    from lerobot_class.envs.metaworld_fast import FastMetaworldEnv

    stock = MetaworldEnv("push-v3", obs_type="pixels_agent_pos")
    fast = FastMetaworldEnv(
        "push-v3", obs_type="pixels_agent_pos", observation_height=96, observation_width=96
    )
    a, _ = stock.reset(seed=7)
    b, _ = fast.reset(seed=7)
    assert a["pixels"].shape == (480, 480, 3) and b["pixels"].shape == (96, 96, 3)
    small = a["pixels"].reshape(96, 5, 96, 5, 3).mean(axis=(1, 3))
    assert np.abs(small - b["pixels"]).mean() < 12.0  # same view, same flip
    for _ in range(60):
        action = fast.expert_action()
        a, _, term_a, _, info_a = stock.step(action)
        b, _, term_b, _, info_b = fast.step(action)
        np.testing.assert_array_equal(a["agent_pos"], b["agent_pos"])
        np.testing.assert_array_equal(stock._env.data.qpos, fast._env.data.qpos)
        assert (term_a, info_a["is_success"]) == (term_b, info_b["is_success"])
        if term_a:
            break


def test_dyn_cam_deterministic_per_seed_and_differs_across_seeds():
    from lerobot_class.envs.metaworld_fast import FastMetaworldEnv

    kw = dict(
        obs_type="pixels_agent_pos", observation_height=48, observation_width=48, camera="dyn_cam", **FLAT
    )
    env, fixed = FastMetaworldEnv("reach-v3", **kw), FastMetaworldEnv("reach-v3", **{**kw, "camera": None})
    first, _ = env.reset(seed=1)
    moved = [env.step(np.zeros(4, dtype=np.float32))[0]["pixels"] for _ in range(30)]
    again, _ = env.reset(seed=1)
    np.testing.assert_array_equal(again["pixels"], first["pixels"])
    np.testing.assert_array_equal(env.step(np.zeros(4, dtype=np.float32))[0]["pixels"], moved[0])
    other, _ = env.reset(seed=2)
    assert np.abs(other["pixels"].astype(int) - first["pixels"]).mean() > 2.0
    assert np.abs(moved[-1].astype(int) - first["pixels"]).mean() > 0.5  # the camera moves within an episode
    plain, _ = fixed.reset(seed=1)
    np.testing.assert_array_equal(plain["agent_pos"], first["agent_pos"])  # pixels only, never physics
    assert not np.array_equal(plain["pixels"], first["pixels"])
    # Every drawn path stays above the table and in front of the robot's base for the whole horizon.
    cam = env.dyn_cam
    for seed in range(20):
        cam.reset(np.random.default_rng(seed))
        path = cam.path() + cam.target
        assert (path[:, 2] >= cam.target[2] + 0.1 - 1e-9).all() and (path[:, 1] >= 0.0).all()


def test_scripted_policies_succeed():
    """MetaWorld's own scripted policies (LeRobot's TASK_POLICY_MAPPING), physics only, on fresh seeds."""
    import imitability  # benchmarks/ (pytest's pythonpath)

    task = imitability.MetaWorldTask("metaworld/reach-v3,drawer-close-v3")
    demos = imitability.record_demos(task, 4, dart=0.0, seed=100)
    assert len(demos.keys) == 4 and demos.expert_success == 1.0
    assert demos.keys[0].shape[1] == 39 + 2  # MetaWorld's state and the task one-hot


@pytest.mark.slow
def test_train_then_eval_round_trip(two_task_dataset, tmp_path):
    """lerobot-train (class_knn, 2 steps) on the two-task recording, then lerobot-eval in metaworld_fast over
    both tasks: per-task results as LeRobot's multi-task evaluation reports them."""
    import json

    from conftest import BIN, run, train

    repo_id, root, _ = two_task_dataset
    ckpt = train(repo_id, root, tmp_path / "train", "--policy.resize_shape=[48,48]")
    out = tmp_path / "eval"
    run([
        str(BIN / "lerobot-eval"), f"--policy.path={ckpt}", "--env.type=metaworld_fast", "--env.task=reach-v3,push-v3",
        f"--env.observation_height={SIZE[0]}", f"--env.observation_width={SIZE[1]}", "--env.shadow_size=0",
        "--env.multisamples=0", "--env.episode_length=10", "--eval.n_episodes=2", "--eval.batch_size=2",
        "--eval.use_async_envs=true", "--policy.device=cpu", "--seed=1000", f"--output_dir={out}",
    ])  # fmt: skip
    info = json.loads((out / "eval_info.json").read_text())
    assert set(info["per_group"]) == {"reach-v3", "push-v3"}  # per task, from async (forkserver) workers
    assert all(g["n_episodes"] == 2 for g in info["per_group"].values())
    assert info["overall"]["n_episodes"] == 4


@pytest.mark.slow
def test_success_benchmark_tiny_metaworld(tmp_path):
    """`benchmarks/success.py --tiny --tasks metaworld`: one dataset over the three tasks, lerobot-eval per task,
    the oracle per task; a row per task and the mean."""
    import csv
    import subprocess

    root = Path(__file__).resolve().parents[2]
    out = tmp_path / "out"
    env = {**os.environ, "HF_HUB_OFFLINE": "1", "PYTHONWARNINGS": "ignore"}
    proc = subprocess.run([sys.executable, str(root / "benchmarks" / "success.py"), "--tiny", "--tasks", "metaworld",
                           "--methods", "class_knn", "oracle", f"--out-dir={out}"],
                          env=env, capture_output=True, text=True, timeout=600)  # fmt: skip
    assert proc.returncode == 0, proc.stderr[-4000:]
    rows = list(csv.DictReader((out / "results.csv").open()))
    names = ["reach-v3", "push-v3", "drawer-close-v3"]
    for method in ("class_knn", "oracle"):
        tasks = {r["task"] for r in rows if r["method"] == method}
        assert tasks == {"metaworld", *(f"metaworld:{n}" for n in names)}, (method, tasks)
    assert "metaworld:push-v3" in (out / "results.md").read_text()
