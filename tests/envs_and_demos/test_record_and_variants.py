"""The recorder (features, resume, refusals) and the heterogeneous variants (pixels change, physics not)."""

from __future__ import annotations

import json

import numpy as np
import pytest
from lerobot.datasets import LeRobotDataset

from lerobot_class.demos.record import record
from lerobot_class.demos.tasks import PUSHT, get_task


def test_recording_reloads_with_declared_features(pusht_dataset):
    repo_id, root = pusht_dataset
    ds = LeRobotDataset(repo_id, root=root)
    for key, ft in PUSHT.features.items():
        assert ds.meta.features[key]["shape"] == tuple(ft["shape"]) or list(
            ds.meta.features[key]["shape"]
        ) == list(ft["shape"])
        assert ds.meta.features[key]["dtype"] == ft["dtype"]
    assert ds.meta.fps == 10 and ds.meta.total_episodes == 3
    item = ds[0]
    assert item["observation.image"].shape == (3, 96, 96) and item["action"].shape == (2,)
    card = (root / "README.md").read_text()
    assert "seeds" in card and "success rate" in card


def test_interrupted_recording_resumes(tmp_path):
    root = tmp_path / "rec"
    kwargs = dict(root=root, repo_id="local/rec", seed=3, driver="random", max_steps=8, progress=False)
    record("pusht", num_episodes=1, **kwargs)  # a run that stopped after one episode
    state = json.loads((root / "meta" / "class_record.json").read_text())
    assert state["recorded"] == 1 and state["next_seed"] == 4
    record("pusht", num_episodes=3, **kwargs)  # the same command resumes
    ds = LeRobotDataset("local/rec", root=root)
    assert ds.meta.total_episodes == 3
    assert json.loads((root / "meta" / "class_record.json").read_text())["seeds"] == [3, 4, 5]


def test_root_holding_another_dataset_is_refused(tmp_path):
    root = tmp_path / "rec"
    record(
        "pusht",
        root=root,
        repo_id="local/rec",
        num_episodes=1,
        seed=0,
        driver="random",
        max_steps=5,
        progress=False,
    )
    with pytest.raises(FileExistsError, match="different recording"):
        record("pusht", root=root, repo_id="local/rec", num_episodes=2, seed=1, driver="random", max_steps=5)
    other = tmp_path / "other"
    other.mkdir()
    (other / "precious.txt").write_text("keep me")
    with pytest.raises(FileExistsError, match="refusing to overwrite"):
        record("pusht", root=other, repo_id="local/x", num_episodes=1, driver="random", max_steps=5)
    assert (other / "precious.txt").read_text() == "keep me"


def test_unknown_names_list_the_valid_ones():
    with pytest.raises(ValueError, match=r"valid tasks: \[.*'pusht'"):
        get_task("pushtt")
    with pytest.raises(ValueError, match=r"valid variants: \['rand_color'\]"):
        get_task("pusht", "dyn_cam")


def test_failed_save_leaves_no_half_episode(tmp_path, monkeypatch):
    """A disk that fills up during save_episode: the partial episode is discarded, earlier ones stay."""
    root = tmp_path / "rec"
    kwargs = dict(root=root, repo_id="local/rec", seed=0, driver="random", max_steps=6, progress=False)
    record("pusht", num_episodes=1, **kwargs)

    def disk_full(self, *args, **kwargs):
        raise OSError(28, "No space left on device")

    monkeypatch.setattr(LeRobotDataset, "save_episode", disk_full)
    with pytest.raises(OSError, match="No space left"):
        record("pusht", num_episodes=2, **kwargs)
    monkeypatch.undo()
    assert json.loads((root / "meta" / "class_record.json").read_text())["recorded"] == 1
    assert LeRobotDataset("local/rec", root=root).meta.total_episodes == 1


def _rollout(env, seed, steps=6):
    obs, _ = env.reset(seed=seed)
    frames, states = [obs["pixels"]], [np.asarray(obs["agent_pos"]).copy()]
    for t in range(steps):
        obs, *_ = env.step(env.action_space.sample() * 0 + np.asarray(_action(env, t), dtype=np.float32))
        frames.append(obs["pixels"])
        states.append(np.asarray(obs["agent_pos"]).copy())
    return frames, np.array(states)


def _action(env, t):
    low, high = env.action_space.low, env.action_space.high
    return low + (high - low) * (0.3 + 0.05 * t)


def test_rand_color_changes_pixels_not_physics():
    import gym_pusht  # noqa: F401
    import gymnasium as gym

    from lerobot_class.envs.variants import PushTRandColor

    def make():
        return gym.make("gym_pusht/PushT-v0", obs_type="pixels_agent_pos")

    plain_frames, plain_states = _rollout(make(), seed=5)
    env = PushTRandColor(make())
    frames_a, states_a = _rollout(env, seed=5)
    frames_b, _ = _rollout(env, seed=6)
    np.testing.assert_array_equal(states_a, plain_states)  # same physics
    assert not np.array_equal(frames_a[0], plain_frames[0])  # recoloured
    assert not np.array_equal(frames_a[0][0, 0], frames_b[0][0, 0])  # background differs across episodes
    np.testing.assert_array_equal(frames_a[0][0, 0], frames_a[-1][0, 0])  # fixed within an episode
    np.testing.assert_array_equal(_rollout(env, seed=5)[0][0], frames_a[0])  # reproducible per seed


def test_dyn_cam_rotates_pixels_not_physics():
    from lerobot_class.envs.aloha_fast import make_aloha_env
    from lerobot_class.envs.variants import RotatingCamera

    plain = make_aloha_env(
        "AlohaTransferCube-v0", cameras=("top",), observation_height=48, observation_width=64
    )
    env = RotatingCamera(make_aloha_env("AlohaTransferCube-v0", cameras=("top",), observation_height=48,
                                        observation_width=64))  # fmt: skip
    plain_frames, plain_states = _rollout(plain, seed=1, steps=3)
    frames, states = _rollout(env, seed=1, steps=3)
    np.testing.assert_allclose(states, plain_states)
    assert not np.array_equal(frames[0]["top"], plain_frames[0]["top"])
    assert env.angle == pytest.approx((env.angle0 + 3 * 0.5 * env.direction) % 360)
    # render() (lerobot-eval's videos) shows the rotated view the policy observed, not the plain camera.
    video, plain_video = env.render(), plain.render()  # the same state: the same camera frame before rotation
    assert not np.array_equal(video, plain_video)
    np.testing.assert_array_equal(video, env._rotate_image(plain_video))
    env.reset(seed=2)
    other = env.angle0
    env.reset(seed=1)
    assert env.angle0 != other


@pytest.mark.parametrize("driver", ["smooth", "smooth_dart"])
def test_smooth_expert_records_successful_demonstrations(tmp_path, driver):
    """`--driver=smooth` (the memoryless Push-T expert built for imitation) records episodes that succeed."""
    root = tmp_path / driver
    report = record("pusht", root=root, repo_id=f"local/{driver}", num_episodes=2, seed=0, driver=driver,
                    progress=False, video=False)  # fmt: skip
    assert report.recorded == 2 and report.success_rate > 0.5
    ds = LeRobotDataset(f"local/{driver}", root=root)
    assert ds.meta.total_episodes == 2 and ds.meta.total_frames < 2 * 300
    assert json.loads((root / "meta" / "class_record.json").read_text())["driver"] == driver


def test_pusht_default_expert_is_the_smooth_expert(tmp_path):
    """`record --task=pusht` (driver `expert`) records what `--driver=smooth` records; the planner is opt-in."""
    actions = {}
    for driver in ("expert", "smooth"):
        root = tmp_path / driver
        record("pusht", root=root, repo_id=f"local/{driver}", num_episodes=1, seed=0, driver=driver,
               progress=False, video=False)  # fmt: skip
        actions[driver] = LeRobotDataset(f"local/{driver}", root=root).hf_dataset["action"]
    assert len(actions["expert"]) == len(actions["smooth"])
    assert all(np.array_equal(a, b) for a, b in zip(actions["expert"], actions["smooth"], strict=True))
