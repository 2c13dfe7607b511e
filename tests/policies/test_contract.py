"""LeRobot's policy contract, for both policy types: what generic LeRobot code relies on.

Round trip through save_pretrained -> from_pretrained (with and without a kNN bank), processors save/load,
select_action in the real Push-T env, several cameras, and identical outputs across two fresh processes.
"""

from __future__ import annotations

import dataclasses
import inspect
import subprocess
import sys
from pathlib import Path

import gymnasium as gym
import numpy as np
import pytest
import torch
from conftest import tiny_config
from lerobot.configs import FeatureType, PolicyFeature, PreTrainedConfig
from lerobot.envs.utils import preprocess_observation
from lerobot.policies.factory import get_policy_class, make_pre_post_processors

from lerobot_class.policies.class_diffusion.configuration_class_diffusion import ClassDiffusionConfig
from lerobot_class.policies.class_diffusion.modeling_class_diffusion import ClassDiffusionPolicy
from lerobot_class.policies.class_diffusion.processor_class_diffusion import (
    make_class_diffusion_pre_post_processors,
)
from lerobot_class.policies.class_knn.configuration_class_knn import ClassKnnConfig
from lerobot_class.policies.class_knn.modeling_class_knn import ClassKnnPolicy
from lerobot_class.policies.class_knn.processor_class_knn import make_class_knn_pre_post_processors

TESTS = Path(__file__).resolve().parent
CAMERAS = ("observation.images.top", "observation.images.wrist")


def features(cameras=("observation.image",), hw=(96, 96)) -> tuple[dict, dict]:
    """(input, output) features of a Push-T-like dataset with the given cameras."""
    inputs = {k: PolicyFeature(FeatureType.VISUAL, (3, *hw)) for k in cameras}
    inputs["observation.state"] = PolicyFeature(FeatureType.STATE, (2,))
    return inputs, {"action": PolicyFeature(FeatureType.ACTION, (2,))}


def knn_config(cameras=("observation.image",), **overrides) -> ClassKnnConfig:
    kwargs = dict(pretrained_backbone_weights=None, device="cpu", resize_shape=(48, 48), k_nn=4,
                  spatial_softmax_num_keypoints=8, push_to_hub=False)  # fmt: skip
    cfg = ClassKnnConfig(**{**kwargs, **overrides})
    cfg.input_features, cfg.output_features = features(cameras)
    return cfg


def dp_config(cameras=("observation.image",), **overrides) -> ClassDiffusionConfig:
    kwargs = dict(device="cpu", resize_shape=(48, 48), crop_shape=(44, 44), down_dims=(16, 32, 64),
                  diffusion_step_embed_dim=16, spatial_softmax_num_keypoints=8, num_inference_steps=4,
                  push_to_hub=False)  # fmt: skip
    cfg = ClassDiffusionConfig(**{**kwargs, **overrides})
    cfg.input_features, cfg.output_features = features(cameras)
    return cfg


def observation(seed: int, cameras=("observation.image",), batch: int = 1) -> dict[str, torch.Tensor]:
    """A deterministic preprocessed-looking observation batch (its own generator: no global RNG used)."""
    g = torch.Generator().manual_seed(seed)
    obs = {k: torch.rand(batch, 3, 96, 96, generator=g) for k in cameras}
    obs["observation.state"] = torch.rand(batch, 2, generator=g) * 2 - 1
    return obs


def assert_same_policy(a: torch.nn.Module, b: torch.nn.Module) -> None:
    """Identical parameters, buffers (names, dtypes, values) and config."""
    sa, sb = a.state_dict(), b.state_dict()
    assert sa.keys() == sb.keys()
    for k in sa:
        assert sa[k].dtype == sb[k].dtype and sa[k].shape == sb[k].shape, k
        assert torch.equal(sa[k].cpu(), sb[k].cpu()), k
    assert dataclasses.asdict(a.config) == dataclasses.asdict(b.config)


# ------------------------------------------------------------------------------------ generic lookups
@pytest.mark.parametrize(
    "type_name,policy_cls", [("class_knn", ClassKnnPolicy), ("class_diffusion", ClassDiffusionPolicy)]
)
def test_generic_code_finds_the_config_class(type_name, policy_cls):
    """What generic code does: the `config` annotation of `__init__`, checked with issubclass."""
    assert get_policy_class(type_name) is policy_cls
    annotation = inspect.signature(policy_cls.__init__).parameters["config"].annotation
    assert isinstance(annotation, type), f"annotation is {annotation!r}, not a class"
    assert issubclass(annotation, PreTrainedConfig)
    assert annotation is policy_cls.config_class


# ------------------------------------------------------------------------------------ save / load
def test_knn_round_trip_with_bank(trained):
    policy, *_, out_dir = trained
    loaded = ClassKnnPolicy.from_pretrained(out_dir)
    assert bool(loaded.bank_built) and loaded.bank_keys.shape[0] == policy.config.bank_size > 0
    assert_same_policy(policy, loaded)


@pytest.mark.parametrize("bank_size", [0, 12])
def test_knn_without_bank_loads_and_refuses_to_act(bank_size, tmp_path):
    """Built from features only (no dataset, no bank): saves, loads identically; acting names the fix."""
    torch.manual_seed(0)
    policy = ClassKnnPolicy(knn_config(bank_size=bank_size))
    policy.save_pretrained(tmp_path)
    loaded = ClassKnnPolicy.from_pretrained(tmp_path)
    assert_same_policy(policy, loaded)
    assert not bool(loaded.bank_built)
    why = "empty kNN bank" if bank_size == 0 else "no kNN bank in its weights"
    for act in (loaded.select_action, loaded.predict_action_chunk):
        with pytest.raises(ValueError, match=rf"{why}.*lerobot-class bank --policy.path={tmp_path}"):
            act(observation(0))


def test_diffusion_round_trip(tmp_path):
    torch.manual_seed(0)
    policy = ClassDiffusionPolicy(dp_config())
    with torch.no_grad():  # a state unlike any fresh init: every tensor must come from the checkpoint
        for p in policy.parameters():
            p.add_(torch.randn_like(p))
    policy.save_pretrained(tmp_path)
    loaded = get_policy_class("class_diffusion").from_pretrained(tmp_path)
    assert_same_policy(policy, loaded)


# ------------------------------------------------------------------------------------ processors
@pytest.mark.parametrize("kind", ["class_knn", "class_diffusion"])
def test_processors_save_and_load(kind, pusht_dataset, pusht_meta, tmp_path):
    from lerobot.datasets import LeRobotDataset

    cfg = tiny_config(pusht_meta) if kind == "class_knn" else dp_config()
    if kind == "class_diffusion":
        cfg.input_features, cfg.output_features = tiny_config(pusht_meta).input_features, cfg.output_features
    make = (
        make_class_knn_pre_post_processors
        if kind == "class_knn"
        else make_class_diffusion_pre_post_processors
    )
    pre, post = make(cfg, pusht_meta.stats)
    pre.save_pretrained(tmp_path)
    post.save_pretrained(tmp_path)
    pre2, post2 = make_pre_post_processors(cfg, pretrained_path=str(tmp_path))  # LeRobot's generic loader

    repo_id, root = pusht_dataset
    ds = LeRobotDataset(repo_id, root=root)
    raw = torch.utils.data.default_collate([ds[i] for i in (0, 5, 30)])
    a, b = pre(dict(raw)), pre2(dict(raw))
    for key in ("observation.image", "observation.state", "action"):
        torch.testing.assert_close(a[key], b[key], rtol=0, atol=0)
    # Both normalise (min-max to [-1, 1]) with the dataset's stats: a loaded pipeline without them would differ.
    lo, hi = (torch.as_tensor(pusht_meta.stats["action"][s]).float() for s in ("min", "max"))
    torch.testing.assert_close(b["action"], (raw["action"] - lo) / (hi - lo) * 2 - 1)
    torch.testing.assert_close(post2(b["action"]), raw["action"], rtol=1e-5, atol=1e-3)
    torch.testing.assert_close(post(a["action"]), post2(b["action"]), rtol=0, atol=0)


# ------------------------------------------------------------------------------------ acting in the env
def _pusht_env() -> gym.Env:
    import gym_pusht  # noqa: F401  (registers the env)

    return gym.make(
        "gym_pusht/PushT-v0", obs_type="pixels_agent_pos", observation_width=96, observation_height=96
    )


def _env_batch(obs: dict) -> dict[str, torch.Tensor]:
    """What lerobot-eval feeds the preprocessor: the env observation, batched, in LeRobot's keys."""
    return preprocess_observation({k: np.asarray(v)[None] for k, v in obs.items()})


def test_knn_select_action_in_env(trained, pusht_meta):
    """Every action is the literal kNN average of the bank chunks, re-queried every n_action_steps."""
    policy, *_, out_dir = trained
    policy = ClassKnnPolicy.from_pretrained(out_dir)
    pre, post = make_pre_post_processors(policy.config, pretrained_path=str(out_dir))
    policy.reset()
    env = _pusht_env()
    obs, _ = env.reset(seed=0)
    n, reference = policy.config.n_action_steps, None
    try:
        for t in range(n + 3):
            batch = pre(_env_batch(obs))
            if t % n == 0:  # the queue is empty: the policy retrieves a new chunk from this observation
                q = torch.nn.functional.normalize(policy.embed(batch), dim=-1)
                sim = q @ torch.nn.functional.normalize(policy.bank_keys, dim=-1).T
                top, idx = sim.topk(policy.config.k_nn, dim=1)
                w = torch.softmax(top / policy.config.tau_nn, dim=1)
                reference = (w[:, :, None, None] * policy.bank_chunks[idx]).sum(1)
            action = policy.select_action(batch)
            torch.testing.assert_close(action, reference[:, t % n], rtol=1e-5, atol=1e-6)
            action = post(action)
            assert action.shape == (1, 2)
            obs, _, terminated, truncated, _ = env.step(action[0].numpy())
            assert not (terminated or truncated)
    finally:
        env.close()
    lo, hi = (np.asarray(pusht_meta.stats["action"][s]) for s in ("min", "max"))
    assert np.all(action[0].numpy() >= lo - 1e-3) and np.all(action[0].numpy() <= hi + 1e-3)


def test_diffusion_select_action_in_env(pusht_meta):
    """The queue contract: one chunk (given noise) serves n_action_steps env steps, then a new one is sampled."""
    cfg = dp_config()
    cfg.input_features = tiny_config(pusht_meta).input_features
    torch.manual_seed(0)
    policy = ClassDiffusionPolicy(cfg).eval()
    pre, post = make_class_diffusion_pre_post_processors(cfg, pusht_meta.stats)
    env = _pusht_env()
    obs, _ = env.reset(seed=0)
    n, g = cfg.n_action_steps, torch.Generator().manual_seed(0)
    policy.reset()
    try:
        for t in range(n + 2):
            batch = pre(_env_batch(obs))
            if t % n == 0:  # a new chunk: the reference samples it from this observation with the same noise
                noise = torch.randn(1, cfg.horizon, 2, generator=g)
                reference = _reference_dp_chunk(policy, batch, noise)
            action = policy.select_action(dict(batch), noise=noise)
            torch.testing.assert_close(action, reference[:, t % n], rtol=1e-5, atol=1e-5)
            action = post(action)
            assert action.shape == (1, 2) and torch.isfinite(action).all()
            obs, *_ = env.step(action[0].numpy())
    finally:
        env.close()


def _reference_dp_chunk(policy, batch, noise) -> torch.Tensor:
    """The chunk Diffusion Policy executes for `batch` (n_obs_steps=1: the current frame only)."""
    assert policy.config.n_obs_steps == 1
    obs = {k: batch[k] for k in policy.config.input_features}
    obs["observation.images"] = torch.stack([obs[k] for k in policy.config.image_features], dim=-4)
    obs = {k: v.unsqueeze(1) for k, v in obs.items()}  # (B, n_obs_steps=1, ...)
    with torch.no_grad():
        actions = policy.diffusion.generate_actions(obs, noise=noise)
    assert actions.shape[1] == policy.config.n_action_steps
    return actions


# ------------------------------------------------------------------------------------ several cameras
def test_knn_with_several_cameras():
    """One shared encoder: z is each camera's keypoints, concatenated in camera order."""
    torch.manual_seed(0)
    policy = ClassKnnPolicy(knn_config(CAMERAS)).eval()
    assert policy.config.feature_dim == 2 * 2 * 8
    batch = observation(1, CAMERAS, batch=3)
    z = policy.encoder(batch, augment=False)
    enc = policy.encoder
    expected = torch.cat([enc.rgb(enc.augment(batch[k], False)) for k in CAMERAS], dim=1)
    torch.testing.assert_close(z, expected, rtol=1e-4, atol=1e-5)
    swapped = {**batch, CAMERAS[0]: batch[CAMERAS[1]], CAMERAS[1]: batch[CAMERAS[0]]}
    assert not torch.allclose(policy.encoder(swapped, augment=False), z)
    assert policy.embed(batch).shape == (3, policy.config.key_dim)
    with pytest.raises(ValueError, match="trained on"):
        ClassKnnPolicy(knn_config(CAMERAS, bank_size=4)).predict_action_chunk(
            {k: v for k, v in batch.items() if k != CAMERAS[1]}
        )


def test_diffusion_with_several_cameras():
    torch.manual_seed(0)
    policy = ClassDiffusionPolicy(dp_config(CAMERAS)).eval()
    batch = observation(2, CAMERAS)
    torch.manual_seed(5)
    action = policy.select_action(batch)
    assert action.shape == (1, 2) and torch.isfinite(action).all()
    # Both cameras are read: another wrist image, same noise, gives another action.
    policy.reset()
    torch.manual_seed(5)
    other = policy.select_action({**batch, CAMERAS[1]: observation(3, CAMERAS)[CAMERAS[1]]})
    assert not torch.allclose(action, other)


# ------------------------------------------------------------------------------------ two processes
SCRIPT = """
import sys
import numpy as np, torch
sys.path[:0] = [{tests!r}, {conftest!r}]
from lerobot.utils.random_utils import set_seed
from test_contract import dp_config, knn_config, observation
from lerobot_class.policies.class_diffusion.modeling_class_diffusion import ClassDiffusionPolicy
from lerobot_class.policies.class_knn.modeling_class_knn import ClassKnnPolicy
set_seed(int(sys.argv[1]))
knn = ClassKnnPolicy(knn_config()).eval()
dp = ClassDiffusionPolicy(dp_config()).eval()
obs = observation(7)
np.savez(sys.argv[2], knn=knn.embed(obs).numpy(), dp=dp.select_action(obs).numpy())
"""


def test_same_seed_same_outputs_across_processes(tmp_path):
    """Two fresh interpreters with the same seed build and act identically; another seed differs."""
    code = SCRIPT.format(tests=str(TESTS), conftest=str(TESTS.parent))
    outs = {}
    for name, seed in (("a", 0), ("b", 0), ("c", 1)):
        path = tmp_path / f"{name}.npz"
        proc = subprocess.run([sys.executable, "-c", code, str(seed), str(path)], capture_output=True, text=True,
                              timeout=600)  # fmt: skip
        assert proc.returncode == 0, proc.stderr[-4000:]
        outs[name] = np.load(path)
    for key in ("knn", "dp"):
        np.testing.assert_array_equal(outs["a"][key], outs["b"][key])
        assert not np.allclose(outs["a"][key], outs["c"][key]), key


@pytest.mark.slow
def test_lerobot_eval_without_bank_names_the_fix(pusht_meta, tmp_path):
    """The real lerobot-eval on a checkpoint built from features only: it loads, then stops at the first action."""
    import os

    ckpt = tmp_path / "nobank"
    cfg = tiny_config(pusht_meta, push_to_hub=False)
    ClassKnnPolicy(cfg).save_pretrained(ckpt)
    for processor in make_class_knn_pre_post_processors(cfg, pusht_meta.stats):
        processor.save_pretrained(ckpt)
    env = {**os.environ, "HF_HUB_OFFLINE": "1", "MUJOCO_GL": "egl"}
    proc = subprocess.run([str(Path(sys.executable).parent / "lerobot-eval"), f"--policy.path={ckpt}", "--env.type=pusht",
                           "--eval.n_episodes=1", "--eval.batch_size=1", "--policy.device=cpu",
                           f"--output_dir={tmp_path / 'eval'}"], capture_output=True, text=True, env=env, timeout=900)  # fmt: skip
    assert proc.returncode != 0
    assert f"{ckpt} has an empty kNN bank" in proc.stderr
    assert f"lerobot-class bank --policy.path={ckpt}" in proc.stderr
    assert not (tmp_path / "eval" / "eval_info.json").exists()
