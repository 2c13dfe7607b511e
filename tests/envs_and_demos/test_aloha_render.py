"""Aloha rendered directly at a reduced size: requested shape, same physics, same scene, recorder and eval.

References: the stock gym_aloha env (physics state, step by step), an area-downscaled stock 480x640 frame
(the scene and where the cube is), LeRobot's own env factory (eval), a LeRobotDataset read back (recorder).
"""

from __future__ import annotations

import json
import os

os.environ.setdefault("MUJOCO_GL", "egl")

import cv2  # noqa: E402
import gym_aloha  # noqa: E402,F401  (registers gym_aloha/*)
import gymnasium  # noqa: E402
import numpy as np  # noqa: E402
import pytest  # noqa: E402

from lerobot_class.demos.aloha_expert import plan_transfer_cube  # noqa: E402
from lerobot_class.envs.aloha_fast import make_aloha_env, scaled_shadow_size  # noqa: E402

SMALL = (120, 160)


def _physics(env: gymnasium.Env):
    return env.unwrapped._env.physics


def _red_mask(img: np.ndarray) -> np.ndarray:
    """The cube's pixels: the only saturated red in the scene."""
    r, g, b = (img[..., i].astype(int) for i in range(3))
    return (r > 120) & (g < 60) & (b < 60)


def test_scaled_shadow_size():
    assert scaled_shadow_size(480, 640) == 4096  # stock size: stock shadow map, stock pixels
    assert scaled_shadow_size(240, 320) == 2048
    assert scaled_shadow_size(120, 160) == 1024
    assert scaled_shadow_size(120, 320) == 2048  # the larger of the two ratios
    assert scaled_shadow_size(960, 1280) == 4096 and scaled_shadow_size(12, 16) == 256  # clamped


@pytest.mark.parametrize("size", [SMALL, (96, 128)])
def test_reduced_env_returns_the_requested_shape(size):
    h, w = size
    env = make_aloha_env(observation_height=h, observation_width=w)
    obs, _ = env.reset(seed=0)
    assert obs["pixels"]["top"].shape == (h, w, 3) and obs["pixels"]["top"].dtype == np.uint8
    assert env.observation_space["pixels"]["top"].shape == (h, w, 3)
    assert env.observation_space.contains(obs)
    obs = env.step(plan_transfer_cube(0).joint_actions[0])[0]
    assert env.observation_space.contains(obs)
    assert _physics(env).model.vis.quality.shadowsize == scaled_shadow_size(h, w)
    env.close()
    pixels = make_aloha_env(obs_type="pixels", cameras=("top", "angle"), observation_height=h,
                            observation_width=w)  # fmt: skip
    obs, _ = pixels.reset(seed=0)
    assert {k: v.shape for k, v in obs.items()} == {"top": (h, w, 3), "angle": (h, w, 3)}
    pixels.close()


def test_reduced_env_states_identical_to_stock():
    """50 expert steps: the full physics state, agent_pos, reward and info match the stock env bit for bit."""
    seed, n_steps = 7, 50
    actions = plan_transfer_cube(seed).joint_actions[:n_steps]
    stock = gymnasium.make("gym_aloha/AlohaTransferCube-v0", obs_type="pixels_agent_pos")
    small = make_aloha_env(observation_height=SMALL[0], observation_width=SMALL[1])
    s_obs, s_info = stock.reset(seed=seed)
    r_obs, r_info = small.reset(seed=seed)
    assert s_info == r_info
    start = _physics(stock).get_state().copy()
    for action in actions:
        np.testing.assert_array_equal(_physics(small).get_state(), _physics(stock).get_state())
        np.testing.assert_array_equal(r_obs["agent_pos"], s_obs["agent_pos"])
        s_obs, *s_rest = stock.step(action)
        r_obs, *r_rest = small.step(action)
        assert r_rest == s_rest  # reward, terminated, truncated, info
        assert r_obs["pixels"]["top"].shape == (*SMALL, 3)
    np.testing.assert_array_equal(_physics(small).get_state(), _physics(stock).get_state())
    assert not np.array_equal(_physics(stock).get_state(), start)  # the arms did move
    for env in (stock, small):
        env.close()


def test_reduced_frame_is_the_stock_view_downscaled():
    """Same camera and scene as the stock 480x640 frame; the cube stays clearly visible, in the same place."""
    stock = gymnasium.make("gym_aloha/AlohaTransferCube-v0", obs_type="pixels_agent_pos")
    full = stock.reset(seed=3)[0]["pixels"]["top"]
    stock.close()
    h, w = SMALL
    reference = cv2.resize(full, (w, h), interpolation=cv2.INTER_AREA)
    for shadow_size in (None, 4096):  # scaled shadow map (default) and the stock one
        env = make_aloha_env(observation_height=h, observation_width=w, shadow_size=shadow_size)
        small = env.reset(seed=3)[0]["pixels"]["top"]
        env.close()
        assert np.abs(small.astype(int) - reference).mean() < 2.0  # a wrong camera or flip gives > 20
        cube, ref_cube = _red_mask(small), _red_mask(reference)
        assert cube.sum() >= 12  # a few pixels wide at 120x160
        centre = np.argwhere(cube).mean(axis=0)
        np.testing.assert_allclose(centre, np.argwhere(ref_cube).mean(axis=0), atol=1.0)
    # The cube moves with the seed, and the frame shows it (not just the arms).
    other = make_aloha_env(observation_height=h, observation_width=w)
    moved = np.argwhere(_red_mask(other.reset(seed=4)[0]["pixels"]["top"])).mean(axis=0)
    other.close()
    assert np.abs(moved - centre).max() > 2.0


def test_larger_than_the_xml_framebuffer_and_bad_sizes():
    env = make_aloha_env(observation_height=600, observation_width=800, obs_type="pixels")
    assert env.reset(seed=0)[0]["top"].shape == (600, 800, 3)  # framebuffer grown past the XML's 640x480
    env.close()
    with pytest.raises(ValueError, match="observation_height"):
        make_aloha_env(observation_height=0, observation_width=160)
    with pytest.raises(ValueError, match="observation_width"):
        make_aloha_env(observation_height=120, observation_width=160.0)
    with pytest.raises(ValueError, match="shadow_size"):
        make_aloha_env(shadow_size=-1)


@pytest.mark.slow
def test_expert_succeeds_at_reduced_size():
    """A whole expert episode (grasp, lift, hand-over) at 120x160 tracks the render-free env exactly."""
    from lerobot_class.demos.aloha_expert import replay_transfer_cube

    seed = 1
    plan = plan_transfer_cube(seed)
    free = make_aloha_env(obs_type="agent_pos", max_episode_steps=400)
    success, steps = replay_transfer_cube(plan, env=free, seed=seed)
    assert success
    free.reset(seed=seed)
    small = make_aloha_env(observation_height=SMALL[0], observation_width=SMALL[1], max_episode_steps=400)
    small.reset(seed=seed)
    for action in plan.joint_actions[:steps]:
        *_, f_info = free.step(action)
        *_, s_info = small.step(action)
        np.testing.assert_array_equal(_physics(small).get_state(), _physics(free).get_state())
    assert s_info["is_success"] and f_info["is_success"]
    for env in (free, small):
        env.close()


@pytest.mark.parametrize("env_type", ["aloha_fast", "aloha_dyn_cam"])
def test_eval_env_types_follow_observation_size(env_type):
    """LeRobot's own factory (what lerobot-eval calls) builds the env at the config's size."""
    from lerobot.envs.configs import EnvConfig
    from lerobot.envs.factory import make_env

    import lerobot_class.envs.configs  # noqa: F401  (registers the env types)

    cfg = EnvConfig.get_choice_class(env_type)(observation_height=SMALL[0], observation_width=SMALL[1])
    assert cfg.features["pixels/top"].shape == (*SMALL, 3)  # the policy feature follows the size
    assert (cfg.gym_kwargs["observation_height"], cfg.gym_kwargs["observation_width"]) == SMALL
    envs = make_env(cfg, n_envs=1)
    vec = next(iter(next(iter(envs.values())).values()))
    obs, _ = vec.reset(seed=[0])
    assert obs["pixels"]["top"].shape == (1, *SMALL, 3)
    vec.close()
    default = EnvConfig.get_choice_class(env_type)()
    assert default.features["pixels/top"].shape == (480, 640, 3)
    assert (default.gym_kwargs["observation_height"], default.gym_kwargs["observation_width"]) == (480, 640)


def test_record_at_reduced_size(tmp_path):
    """Dataset features, decoded frames and the sidecar follow `image_size`; a resume cannot mix sizes."""
    from lerobot.datasets import LeRobotDataset

    from lerobot_class.demos.record import SIDECAR, record

    root, repo_id, size = tmp_path / "aloha_small", "local/aloha_small", (96, 128)
    kw = dict(root=root, repo_id=repo_id, driver="random", max_steps=4, progress=False)
    report = record("aloha_transfer_cube", num_episodes=1, image_size=size, **kw)
    assert report.recorded == 1
    assert json.loads((root / SIDECAR).read_text())["image_size"] == list(size)
    with pytest.raises(FileExistsError, match="image_size"):
        record("aloha_transfer_cube", num_episodes=2, image_size=(120, 160), **kw)
    with pytest.raises(FileExistsError, match="image_size"):
        record("aloha_transfer_cube", num_episodes=2, **kw)  # the default 480x640
    assert record("aloha_transfer_cube", num_episodes=2, image_size=size, **kw).recorded == 2
    ds = LeRobotDataset(repo_id, root=root)
    assert tuple(ds.meta.features["observation.images.top"]["shape"]) == (*size, 3)
    assert ds.num_episodes == 2 and ds.num_frames == 8
    frame = ds[5]
    assert tuple(frame["observation.images.top"].shape) == (3, *size)
    with pytest.raises(ValueError, match="fixed image size"):
        record("pusht", root=tmp_path / "p", repo_id="local/p", num_episodes=1, image_size=size)


def test_old_sidecar_resumes_at_the_default_size(tmp_path):
    """A sidecar written before `image_size` existed is a default-size (480x640) recording."""
    from lerobot_class.demos.record import SIDECAR, record

    root = tmp_path / "aloha_default"
    kw = dict(root=root, repo_id="local/aloha_default", driver="random", max_steps=2, progress=False)
    record("aloha_transfer_cube", num_episodes=1, **kw)
    sidecar = root / SIDECAR
    state = json.loads(sidecar.read_text())
    assert state["image_size"] == [480, 640]
    del state["image_size"]
    sidecar.write_text(json.dumps(state))
    with pytest.raises(FileExistsError, match="image_size"):
        record("aloha_transfer_cube", num_episodes=2, image_size=SMALL, **kw)
    assert record("aloha_transfer_cube", num_episodes=2, image_size=(480, 640), **kw).recorded == 2


def test_cli_image_size_flag():
    from lerobot_class.cli import parse

    _, cfg = parse(["record", "--task=aloha_transfer_cube", "--image_size=[120,160]"])
    assert cfg.image_size == (120, 160)
    assert parse(["record"])[1].image_size is None
    _, cfg = parse(["record", "--task=aloha_transfer_cube", "--shadow_size=0", "--multisamples=0"])
    assert (cfg.shadow_size, cfg.multisamples) == (0, 0)
    for bad in ("[120]", "[0,160]", "[a,b]"):
        with pytest.raises(SystemExit, match="image_size"):
            parse(["record", f"--image_size={bad}"])


def test_flat_render_changes_pixels_not_physics():
    """No shadows and no anti-aliasing: the same physics step for step, the same scene, harder edges."""
    seed, actions = 2, plan_transfer_cube(2).joint_actions[:20]
    size = dict(observation_height=SMALL[0], observation_width=SMALL[1])
    default = make_aloha_env(**size)
    flat = make_aloha_env(shadow_size=0, multisamples=0, **size)
    d_quality, f_quality = _physics(default).model.vis.quality, _physics(flat).model.vis.quality
    assert (d_quality.offsamples, f_quality.offsamples, f_quality.shadowsize) == (4, 0, 0)
    d_obs, _ = default.reset(seed=seed)
    f_obs, _ = flat.reset(seed=seed)
    for action in actions:
        d_img, f_img = d_obs["pixels"]["top"], f_obs["pixels"]["top"]
        assert not np.array_equal(d_img, f_img)  # the settings reach the renderer
        assert np.abs(d_img.astype(int) - f_img).mean() < 6.0  # the same scene (a wrong view differs by > 20)
        np.testing.assert_allclose(  # the cube where it was, under either renderer
            np.argwhere(_red_mask(f_img)).mean(axis=0), np.argwhere(_red_mask(d_img)).mean(axis=0), atol=1.0
        )
        d_obs, *d_rest = default.step(action)
        f_obs, *f_rest = flat.step(action)
        np.testing.assert_array_equal(_physics(flat).get_state(), _physics(default).get_state())
        assert f_rest == d_rest
    for env in (default, flat):
        env.close()
    with pytest.raises(ValueError, match="multisamples"):
        make_aloha_env(multisamples=-1)


def test_flat_render_reaches_recorder_and_eval_env(tmp_path):
    """`record(render=...)` renders what `--env.shadow_size/--env.multisamples` render, and a resume keeps it."""
    from lerobot.datasets import LeRobotDataset
    from lerobot.envs.configs import EnvConfig
    from lerobot.envs.factory import make_env

    import lerobot_class.envs.configs  # noqa: F401  (registers the env types)
    from lerobot_class.demos.record import SIDECAR, record

    flat = {"shadow_size": 0, "multisamples": 0}
    root, repo_id = tmp_path / "aloha_flat", "local/aloha_flat"
    kw = dict(root=root, repo_id=repo_id, driver="random", max_steps=2, progress=False, image_size=SMALL,
              video=False)  # fmt: skip
    record("aloha_transfer_cube", num_episodes=1, render=flat, **kw)
    assert json.loads((root / SIDECAR).read_text())["render"] == flat
    with pytest.raises(FileExistsError, match="render"):
        record("aloha_transfer_cube", num_episodes=2, **kw)  # the default renderer would mix two looks
    recorded = LeRobotDataset(repo_id, root=root)[0]["observation.images.top"]  # (3, H, W) in [0, 1]
    recorded = (recorded.permute(1, 2, 0).numpy() * 255).round().astype(np.uint8)

    size = dict(observation_height=SMALL[0], observation_width=SMALL[1])
    cfg = EnvConfig.get_choice_class("aloha_fast")(**size, **flat)
    vec = next(iter(next(iter(make_env(cfg, n_envs=1).values())).values()))
    eval_frame = vec.reset(seed=[0])[0]["pixels"]["top"][0]  # the recorder's first seed is 0 too
    vec.close()
    np.testing.assert_array_equal(eval_frame, recorded)
    stock = make_aloha_env(**size)
    assert not np.array_equal(stock.reset(seed=0)[0]["pixels"]["top"], recorded)
    stock.close()
    with pytest.raises(ValueError, match="takes no render setting"):
        record("pusht", root=tmp_path / "p", repo_id="local/p", num_episodes=1, render={"shadow_size": 0})
    bad_root = tmp_path / "bad"
    with pytest.raises(ValueError, match="multisamples must be an int >= 0"):  # the env refuses it
        record("aloha_transfer_cube", num_episodes=1, render={"multisamples": -1}, **{**kw, "root": bad_root})
    assert not bad_root.exists()  # the env is built before the root is started


@pytest.mark.slow
def test_aloha_render_benchmark_quick(tmp_path):
    import subprocess
    import sys
    from pathlib import Path

    script = Path(__file__).resolve().parents[2] / "benchmarks" / "aloha_render.py"
    out = tmp_path / "aloha_render.md"
    proc = subprocess.run([sys.executable, str(script), "--quick", f"--out={out}"], capture_output=True,
                          text=True, timeout=600)  # fmt: skip
    assert proc.returncode == 0, proc.stdout[-2000:] + proc.stderr[-4000:]
    text = out.read_text()
    assert "| top 120x160 |" in text and "| stock (3 cameras) | " in text and "| top 120x160, flat |" in text
    assert "all physics states identical to stock" in text


def test_render_is_the_frame_the_policy_saw():
    """env.render() (lerobot-eval's videos) is a fresh render of the current state at the observation size
    by default, served from the step's own frame; a larger visualization size is still rendered at that size."""
    env = make_aloha_env(observation_height=SMALL[0], observation_width=SMALL[1], render_mode="rgb_array")
    env.reset(seed=3)
    obs = env.step(plan_transfer_cube(3).joint_actions[0])[0]
    frame = env.render()
    fresh = _physics(env).render(height=SMALL[0], width=SMALL[1], camera_id="top")
    np.testing.assert_array_equal(frame, fresh)
    np.testing.assert_array_equal(frame, obs["pixels"]["top"])
    frame[:] = 0  # a copy: the caller cannot change the next observation's frame
    assert env.render().any()
    env.close()
    big = make_aloha_env(observation_height=SMALL[0], observation_width=SMALL[1], render_mode="rgb_array",
                         visualization_height=240, visualization_width=320)  # fmt: skip
    big.reset(seed=3)
    assert big.render().shape == (240, 320, 3)
    big.close()
