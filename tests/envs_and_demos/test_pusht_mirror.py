"""The Push-T mirror: a reflected demonstration is one the task itself produces, and the dataset transform
writes exactly the reflected frames next to the originals."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

pytest.importorskip("gym_pusht")
import gym_pusht  # noqa: E402, F401
import gymnasium as gym  # noqa: E402

from lerobot_class.demos.pusht_feedback import read_pusht_state  # noqa: E402
from lerobot_class.demos.pusht_mirror import (  # noqa: E402
    check_mirrorable,
    mirror_angle,
    mirror_dataset,
    mirror_image,
    mirror_points,
)
from lerobot_class.demos.record import record  # noqa: E402
from lerobot_class.demos.tasks import pusht_state_expert  # noqa: E402

ROOT = Path(__file__).resolve().parents[2]


def _set_state(env, agent, pose) -> None:
    u = env.unwrapped
    u.block.angle, u.block.position, u.agent.position = float(pose[2]), tuple(pose[:2]), tuple(agent)
    u.block.velocity, u.block.angular_velocity, u.agent.velocity = (0, 0), 0.0, (0, 0)


def test_mirror_twin_replays_like_the_original_in_the_simulator() -> None:
    """From the reflected start, the reflected actions move the block along the reflected path to the same
    coverage, and each rendered frame is the reflected frame (up to the rasteriser's edge pixels)."""
    env = gym.make(
        "gym_pusht/PushT-v0", obs_type="pixels_agent_pos", observation_width=96, observation_height=96
    )
    obs, _ = env.reset(seed=0)
    expert = pusht_state_expert("smooth")
    agent0, pose0 = read_pusht_state(env)
    actions, poses, frames, coverage = [], [], [obs["pixels"]], 0.0
    for _ in range(300):
        actions.append(expert.target(*read_pusht_state(env)))
        obs, _, _, _, info = env.step(actions[-1].astype(np.float32))
        poses.append(read_pusht_state(env)[1])
        frames.append(obs["pixels"])
        coverage = info["coverage"]
        if info["is_success"]:
            break
    assert coverage > 0.95

    env.reset(seed=0)
    _set_state(env, mirror_points(agent0), [*mirror_points(pose0[:2]), mirror_angle(pose0[2])])
    diffs = [np.abs(env.unwrapped._render().astype(int) - mirror_image(frames[0]).astype(int))]
    for action, pose, frame in zip(actions, poses, frames[1:], strict=True):
        obs, _, _, _, info = env.step(mirror_points(action).astype(np.float32))
        got = read_pusht_state(env)[1]
        np.testing.assert_allclose(got[:2], mirror_points(pose[:2]), atol=5.0)
        assert abs(np.angle(np.exp(1j * (got[2] - mirror_angle(pose[2]))))) < 0.05
        diffs.append(np.abs(obs["pixels"].astype(int) - mirror_image(frame).astype(int)))
    assert info["coverage"] == pytest.approx(coverage, abs=0.01)
    diffs = np.stack(diffs)
    assert (diffs.max(-1) > 8).mean() < 0.03 and diffs.mean() < 2.0  # measured: 0.8 % of pixels, mean 0.39
    plain = np.abs(np.stack(frames).astype(int) - np.stack(frames)[:, ::-1].astype(int)).mean()
    assert plain > 5 * diffs.mean()  # an upside-down frame is far off: the tolerance can tell


def test_mirror_maps_are_involutions_that_fix_the_goal() -> None:
    xy = np.random.default_rng(0).uniform(0, 512, size=(10, 2))
    np.testing.assert_allclose(mirror_points(mirror_points(xy)), xy)
    np.testing.assert_allclose(mirror_points(np.array([256.0, 256.0])), [256.0, 256.0])
    assert mirror_angle(np.pi / 4) == pytest.approx(np.pi / 4)
    image = np.random.default_rng(1).integers(0, 255, size=(8, 8, 3), dtype=np.uint8)
    np.testing.assert_array_equal(mirror_image(mirror_image(image)), image)
    assert mirror_image(image)[0, 0].tolist() == image[7, 7].tolist()  # (x, y) = (0, 0) <- (512, 512)
    with pytest.raises(ValueError, match="square"):
        mirror_image(np.zeros((4, 6, 3), dtype=np.uint8))


def test_mirror_dataset_writes_each_episode_then_its_exact_twin(tmp_path) -> None:
    from lerobot.datasets import LeRobotDataset

    src = tmp_path / "src"
    record("pusht", root=src, repo_id="local/src", num_episodes=2, driver="random", max_steps=6,
           progress=False, video=False)  # fmt: skip
    report = mirror_dataset("local/src", src, "local/mirror", tmp_path / "mirror", progress=False)
    assert (report.source_episodes, report.episodes, report.frames) == (2, 4, 24)

    a = LeRobotDataset("local/src", root=src)
    b = LeRobotDataset("local/mirror", root=tmp_path / "mirror")
    assert b.meta.total_episodes == 4 and b.meta.total_frames == 24 and b.meta.fps == a.meta.fps
    for ep in range(2):
        for t in range(6):
            orig, copy, twin = a[6 * ep + t], b[12 * ep + t], b[12 * ep + 6 + t]
            assert int(twin["episode_index"]) == 2 * ep + 1 and int(twin["frame_index"]) == t
            for key in ("action", "observation.state"):
                np.testing.assert_array_equal(copy[key].numpy(), orig[key].numpy())
                np.testing.assert_allclose(twin[key].numpy(), mirror_points(orig[key].numpy()), atol=1e-4)
            image = orig["observation.image"].permute(1, 2, 0).numpy()  # PNG frames: lossless
            np.testing.assert_allclose(copy["observation.image"].permute(1, 2, 0).numpy(), image, atol=1e-6)
            np.testing.assert_allclose(
                twin["observation.image"].permute(1, 2, 0).numpy(), mirror_image(image), atol=1e-6
            )
    with pytest.raises(FileExistsError, match="never overwrites"):
        mirror_dataset("local/src", src, "local/mirror", tmp_path / "mirror", progress=False)


def test_mirror_refuses_what_it_cannot_reflect(tmp_path) -> None:
    camera = {"dtype": "image", "shape": (96, 96, 3), "names": ["height", "width", "channel"]}
    point = {"dtype": "float32", "shape": (2,), "names": None}
    assert check_mirrorable({"observation.image": camera, "observation.state": point, "action": point}) == [
        "observation.image"
    ]
    with pytest.raises(ValueError, match=r"'action'.*shape \(14,\).*not a Push-T dataset"):
        check_mirrorable({"action": {"dtype": "float32", "shape": (14,), "names": None}})
    with pytest.raises(ValueError, match="no reflection for feature 'observation.environment_state'"):
        check_mirrorable(
            {"action": point, "observation.environment_state": {"dtype": "float32", "shape": (16,)}}
        )
    with pytest.raises(ValueError, match="no 'action' feature"):
        check_mirrorable({"observation.state": point})
    # Through the CLI: a folder that holds no dataset is named, with the flag to fix.
    from lerobot_class import cli

    with pytest.raises(SystemExit, match="holds no LeRobotDataset"):
        cli.main(["mirror", "--dataset.repo_id=local/x", f"--dataset.root={tmp_path / 'none'}"])


def test_imitability_mirror_keys_are_the_keys_of_the_mirrored_state() -> None:
    """The oracle's twin keys (both key modes) equal the keys the simulator gives in the reflected state."""
    import imitability

    for key in ("absolute", "relative", "error"):
        task = imitability.make_task("pusht", "smooth", key)
        task.reset(3)
        agent, pose = read_pusht_state(task.env)
        here = task._key()
        _set_state(task.env, mirror_points(agent), [*mirror_points(pose[:2]), mirror_angle(pose[2])])
        np.testing.assert_allclose(task.mirror_keys(here[None])[0], task._key(), atol=1e-9)
