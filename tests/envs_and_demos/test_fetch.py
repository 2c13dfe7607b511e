"""Fetch Push image env: the scripted expert works, Dyn-Cam changes pixels only, features match."""

from __future__ import annotations

import json
import os

import numpy as np
import pytest

os.environ.setdefault("MUJOCO_GL", "egl")

import gymnasium as gym  # noqa: E402

from lerobot_class.demos.fetch_expert import FEATURES, FetchPushExpert, fetch_frame  # noqa: E402
from lerobot_class.envs import fetch  # noqa: E402


@pytest.fixture(scope="module")
def env():
    e = fetch.make_fetch_env()
    yield e
    e.close()


@pytest.fixture(scope="module")
def dyn_env():
    e = fetch.make_fetch_env(variant="dyn_cam")
    yield e
    e.close()


def _rollout(env: gym.Env, seed: int, actions: list[np.ndarray] | None = None, steps: int = 50):
    """Run the expert (or replay `actions`); return (observations, actions, success)."""
    expert = FetchPushExpert()
    obs, _ = env.reset(seed=seed)
    expert.reset(env)
    observations, taken, success = [obs], [], False
    for t in range(steps if actions is None else len(actions)):
        action = expert.act(env) if actions is None else actions[t]
        obs, _, terminated, truncated, info = env.step(action)
        observations.append(obs)
        taken.append(action)
        success = bool(info["is_success"])
        if actions is None and (success or terminated or truncated):
            break
    return observations, taken, success


def test_expert_succeeds(env):
    successes = [_rollout(env, seed)[2] for seed in (0, 1, 2)]
    assert sum(successes) >= 2, successes


def test_observations_match_features(env):
    obs, _ = env.reset(seed=0)
    features = FEATURES
    assert set(obs) == {"pixels", "agent_pos"}
    assert obs["pixels"].dtype == np.uint8
    assert obs["pixels"].shape == tuple(features["observation.image"]["shape"])
    assert obs["agent_pos"].dtype == np.float32
    assert obs["agent_pos"].shape == tuple(features["observation.state"]["shape"])
    assert env.observation_space.contains(obs)
    assert env.action_space.shape == tuple(features["action"]["shape"])
    obs, *_ = env.step(env.action_space.sample())
    assert env.observation_space.contains(obs)
    frame = fetch_frame(obs, np.zeros(4, dtype=np.float32))
    for key, spec in features.items():
        assert frame[key].shape == tuple(spec["shape"]), key


def test_dyn_cam_moves_pixels_not_physics(env, dyn_env):
    fixed_obs, actions, _ = _rollout(env, seed=3, steps=20)
    dyn_obs, _, _ = _rollout(dyn_env, seed=3, actions=actions)
    for a, b in zip(fixed_obs, dyn_obs, strict=True):
        np.testing.assert_array_equal(a["agent_pos"], b["agent_pos"])
    # the camera moves within an episode ...
    first, last = dyn_obs[0]["pixels"].astype(int), dyn_obs[-1]["pixels"].astype(int)
    assert np.abs(first - last).mean() > 2.0
    # ... and starts elsewhere for another seed; the same seed gives the same view
    other, _ = dyn_env.reset(seed=4)
    assert np.abs(other["pixels"].astype(int) - first).mean() > 2.0
    again, _ = dyn_env.reset(seed=3)
    np.testing.assert_array_equal(again["pixels"], dyn_obs[0]["pixels"])


def test_dyn_cam_paths_stay_in_front_of_the_robot_and_above_the_target():
    """Every step of every drawn path obeys the reference code's rule (it checks only the start); the sphere
    without the rule draws paths that break it, so the rule is what holds it."""
    camera, free = fetch.DynamicCamera(), fetch.DynamicCamera(min_front=None, min_above=None)
    broken = 0
    for seed in range(40):
        camera.reset(np.random.default_rng(seed))
        predicted, offsets = camera.path(), []
        for _ in range(fetch.MAX_STEPS + 1):
            params = camera.params()
            offsets.append(camera.offset.copy())
            assert params["distance"] == pytest.approx(fetch.DYN_CAM_RADIUS)
            camera.step()
        offsets = np.array(offsets)
        np.testing.assert_allclose(offsets, predicted, atol=1e-9)  # the path checked is the path flown
        assert (offsets[:, 0] >= fetch.DYN_CAM_MIN_FRONT).all()  # in front of the robot
        assert (offsets[:, 2] >= fetch.DYN_CAM_MIN_ABOVE).all()  # above the look-at target
        assert (
            offsets[:, 2] <= fetch.DYN_CAM_RADIUS * np.cos(fetch.DYN_CAM_POLAR[0]) + 1e-9
        ).all()  # polar range
        free.reset(np.random.default_rng(seed))
        broken += not camera.allowed(free.path())
    assert broken > 10  # most free draws look from behind the robot or from below the target


def test_dyn_cam_views_show_gripper_block_and_goal(dyn_env):
    """MuJoCo's segmentation sees the three task parts at every step of expert episodes under Dyn-Cam (the
    benchmark checks 1000 draws); a view from under the table sees none of them, so the check can fail."""
    visibility = fetch.TaskVisibility(dyn_env)
    try:
        for seed in (0, 1):
            dyn_env.reset(seed=seed)
            expert = FetchPushExpert()
            expert.reset(dyn_env)
            for _ in range(fetch.MAX_STEPS):
                counts = visibility()
                assert min(counts.values()) > 0, (seed, counts)
                dyn_env.step(expert.act(dyn_env))
        below = {"lookat": fetch.DYN_CAM_TARGET, "distance": 1.0, "azimuth": 0.0, "elevation": 30.0}
        dyn_env._set_camera(below)
        assert visibility() == {"gripper": 0, "block": 0, "goal": 0}  # from below: the table's underside
    finally:
        visibility.close()


def test_render_is_the_current_state_frame(env, dyn_env):
    """render() (lerobot-eval's video) returns the observed frame without rendering again, and it is the frame a
    fresh render of the current state gives, after reset and after steps, with a fixed or moving camera."""
    for e in (env, dyn_env):
        obs, _ = e.reset(seed=5)
        for _ in range(3):
            frame = e.render()
            np.testing.assert_array_equal(frame, obs["pixels"])
            np.testing.assert_array_equal(frame, e._render_scene())
            frame[:] = 0  # a caller's edit does not reach the next call
            np.testing.assert_array_equal(e.render(), obs["pixels"])
            obs, *_ = e.step(e.action_space.sample())
        assert not np.array_equal(e.render(), frame)


def test_gym_and_recorder_registration(dyn_env):
    fetch.register_fetch_envs()
    fetch.register_fetch_envs()  # idempotent
    assert "lerobot_class/FetchPushImageDynCam-v0" in gym.registry
    made = gym.make("lerobot_class/FetchPushImageDynCam-v0")
    try:
        assert made.get_wrapper_attr("variant") == "dyn_cam"
        assert type(made.unwrapped) is type(dyn_env.unwrapped)  # the same gymnasium-robotics Fetch Push
        # The registered env is the Dyn-Cam env itself: same seed, same pixels and state, step after step.
        obs, _ = made.reset(seed=0)
        ref, _ = dyn_env.reset(seed=0)
        for t in range(3):
            np.testing.assert_array_equal(obs["pixels"], ref["pixels"])
            np.testing.assert_array_equal(obs["agent_pos"], ref["agent_pos"])
            action = np.array([0.5, -0.5, 0.2, 1.0], dtype=np.float32) * (-1) ** t
            obs, *_ = made.step(action)
            ref, *_ = dyn_env.step(action)
    finally:
        made.close()
    from lerobot_class.demos.tasks import get_task

    spec = get_task("fetch_push", "dyn_cam")
    assert spec.max_steps == fetch.MAX_STEPS
    assert spec.features == FEATURES


def _red_mask(img: np.ndarray) -> np.ndarray:
    """The red goal site and block: red well above green and blue."""
    r, g, b = (img[..., c].astype(int) for c in range(3))
    return (r > 120) & (r > g + 60) & (r > b + 60)


def test_no_antialiasing_changes_pixels_not_physics(env):
    """multisamples=0 (no anti-aliasing): the same physics and scene, harder edges."""
    flat = fetch.make_fetch_env(multisamples=0)
    try:
        assert (env.multisamples, flat.multisamples) == (4, 0)
        assert flat.unwrapped.model.vis.quality.offsamples == 0
        obs, actions, _ = _rollout(env, seed=6, steps=15)
        flat_obs, _, _ = _rollout(flat, seed=6, actions=actions)
        for a, b in zip(obs, flat_obs, strict=True):
            np.testing.assert_array_equal(a["agent_pos"], b["agent_pos"])
            assert a["pixels"].shape == b["pixels"].shape
            assert not np.array_equal(a["pixels"], b["pixels"])  # the setting reaches the renderer
            assert np.abs(a["pixels"].astype(int) - b["pixels"]).mean() < 6.0  # the same scene
            np.testing.assert_allclose(  # the block and goal where they were, under either renderer
                np.argwhere(_red_mask(b["pixels"])).mean(axis=0),
                np.argwhere(_red_mask(a["pixels"])).mean(axis=0),
                atol=1.0,
            )
    finally:
        flat.close()
    for bad in (-1, 1.5, True):
        with pytest.raises(ValueError, match="multisamples must be an int >= 0"):
            fetch.make_fetch_env(multisamples=bad)


def test_no_antialiasing_reaches_recorder_and_eval_env(tmp_path):
    """`record(render={"multisamples": 0})` stores the frames `--env.type=fetch_push --env.multisamples=0`
    renders, its sidecar says so, and a resume with the default renderer is refused."""
    from lerobot.datasets import LeRobotDataset
    from lerobot.envs.configs import EnvConfig
    from lerobot.envs.factory import make_env

    import lerobot_class.envs.configs  # noqa: F401  (registers the env types)
    from lerobot_class.demos.record import SIDECAR, record

    flat = {"multisamples": 0}
    root, repo_id = tmp_path / "fetch_flat", "local/fetch_flat"
    kw = dict(root=root, repo_id=repo_id, driver="random", max_steps=2, progress=False, video=False)
    record("fetch_push", num_episodes=1, render=flat, **kw)
    assert json.loads((root / SIDECAR).read_text())["render"] == flat
    with pytest.raises(FileExistsError, match="render"):
        record("fetch_push", num_episodes=2, **kw)
    recorded = LeRobotDataset(repo_id, root=root)[0]["observation.image"]  # (3, H, W) in [0, 1]
    recorded = (recorded.permute(1, 2, 0).numpy() * 255).round().astype(np.uint8)

    cfg = EnvConfig.get_choice_class("fetch_push")(**flat)
    assert cfg.gym_kwargs["multisamples"] == 0
    assert "multisamples" not in EnvConfig.get_choice_class("fetch_push")().gym_kwargs
    vec = next(iter(next(iter(make_env(cfg, n_envs=1).values())).values()))
    eval_frame = vec.reset(seed=[0])[0]["pixels"][0]  # the recorder's first seed is 0 too
    vec.close()
    np.testing.assert_array_equal(eval_frame, recorded)
    stock = fetch.make_fetch_env()
    assert not np.array_equal(stock.reset(seed=0)[0]["pixels"], recorded)
    stock.close()
    with pytest.raises(ValueError, match="takes no render setting"):
        record("fetch_push", num_episodes=1, render={"shadow_size": 0}, **{**kw, "root": tmp_path / "b"})
