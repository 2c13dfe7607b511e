"""class_mlp: the paper's "MLP" head (a U-Net regressing the action chunk) on the CLASS encoder.

LeRobot's contract (lookup, save/load, processors, select_action in the env), the encoder from a class_knn
checkpoint or an export, the frozen encoder and its feature cache, a head that must learn a mapping, a class_knn
bank over the fine-tuned encoder, and one real `lerobot-train`.
"""

from __future__ import annotations

import inspect
import json
import math
import shutil
import subprocess
import sys
from pathlib import Path

import pytest
import torch
from conftest import tiny_config
from lerobot.configs import PreTrainedConfig
from lerobot.policies.factory import get_policy_class, make_pre_post_processors
from test_contract import _env_batch, _pusht_env, assert_same_policy, features, observation

from lerobot_class import ClassMlpConfig
from lerobot_class.policies.class_mlp.modeling_class_mlp import ClassMlpPolicy
from lerobot_class.policies.class_mlp.processor_class_mlp import make_class_mlp_pre_post_processors

BIN = Path(sys.executable).parent


@pytest.fixture(autouse=True)
def _one_torch_thread():
    """Tiny models run fastest on one thread, and then a busy machine does not stall them: beside another job,
    two threads ran the synthetic-mapping test 20x slower (2026-12-25). Set per test: a numba-parallel call
    (aeon's DTW, e.g. a class_knn pair cache) resets torch's thread count to the core count."""
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(threads)


def mlp_config(meta=None, **overrides) -> ClassMlpConfig:
    """A class_mlp config small enough for 2 CPU cores (random init: no weight download)."""
    kwargs = dict(device="cpu", push_to_hub=False, resize_shape=(32, 32), resnet_stages=2,
                  spatial_softmax_num_keypoints=8, down_dims=(16, 32))  # fmt: skip
    cfg = ClassMlpConfig(**{**kwargs, **overrides})
    if meta is None:
        cfg.input_features, cfg.output_features = features()
    else:
        knn = tiny_config(meta)
        cfg.input_features, cfg.output_features = knn.input_features, knn.output_features
    return cfg


@pytest.fixture(scope="module")
def chunk_dataset(pusht_dataset, pusht_meta):
    """The tiny Push-T dataset with class_mlp's 16-action chunks, as lerobot-train loads it."""
    from lerobot.datasets import LeRobotDataset
    from lerobot.datasets.factory import resolve_delta_timestamps

    repo_id, root = pusht_dataset
    deltas = resolve_delta_timestamps(mlp_config(pusht_meta), pusht_meta)
    return LeRobotDataset(repo_id, root=root, delta_timestamps=deltas)


def chunk_batch(dataset, config: ClassMlpConfig, stats, indices) -> dict[str, torch.Tensor]:
    """Frames `indices`, collated and preprocessed as lerobot-train would."""
    pre, _ = make_class_mlp_pre_post_processors(config, stats)
    return pre(torch.utils.data.default_collate([dataset[i] for i in indices]))


def encoder_tensors(module: torch.nn.Module) -> dict[str, torch.Tensor]:
    return {k: v.detach().clone() for k, v in module.state_dict().items()}


# ------------------------------------------------------------------------------------ LeRobot's contract
def test_generic_code_finds_the_type_and_its_processors():
    policy_cls = get_policy_class("class_mlp")
    assert policy_cls is ClassMlpPolicy and policy_cls.name == "class_mlp"
    assert policy_cls.__module__ == "lerobot_class.policies.class_mlp.modeling_class_mlp"
    annotation = inspect.signature(policy_cls.__init__).parameters["config"].annotation
    assert isinstance(annotation, type) and issubclass(annotation, PreTrainedConfig)
    assert annotation is policy_cls.config_class
    config = ClassMlpConfig(device="cpu")
    assert config.type == "class_mlp"
    pre, post = make_pre_post_processors(config, dataset_stats=None)
    assert pre.steps and post.steps
    # The paper's recipe (shared policy hyperparameters; the reference's fine-tuning config).
    opt, sched = config.get_optimizer_preset(), config.get_scheduler_preset()
    assert (opt.type, opt.lr, opt.weight_decay, opt.grad_clip_norm) == ("adamw", 1e-4, 1e-6, 0.5)
    assert (sched.type, sched.num_warmup_steps) == ("cosine_annealing_with_warmup", 500)
    assert (config.horizon, config.n_action_steps, config.encoder_lr) == (16, 12, 1e-5)
    assert (tuple(config.down_dims), config.kernel_size, config.n_groups) == ((256, 512, 1024), 5, 8)
    missing = sorted(f for f in ClassMlpConfig.__annotations__ if f not in ClassMlpConfig.__doc__)
    assert missing == []  # every field of our own is documented


def test_registering_the_type_imports_no_modeling_code():
    """LeRobot imports every plugin at each CLI start: the package and its config stay light (test_layout checks
    the whole plugin in a fresh interpreter for the other types)."""
    from test_layout import _top_level_imports

    import lerobot_class

    folder = Path(lerobot_class.__file__).parent / "policies" / "class_mlp"
    for name in ("__init__.py", "configuration_class_mlp.py"):
        imported = _top_level_imports(folder / name)
        assert not [m for m in imported if "modeling" in m or m.endswith((".encoder", ".encoder_io"))], name
    assert "class_mlp" in PreTrainedConfig.get_known_choices()


@pytest.mark.parametrize(
    "bad,match",
    [
        (dict(horizon=14), "multiple of 4"),
        (dict(n_action_steps=17), "n_action_steps"),
        (dict(n_obs_steps=2), "current frame only"),
        (dict(down_dims=(12, 32)), "multiple of n_groups"),
        (dict(resnet_stages=5), "resnet_stages"),  # the encoder fields: class_knn's own checks
    ],
)
def test_bad_settings_are_named(bad, match):
    with pytest.raises(ValueError, match=match):
        ClassMlpConfig(device="cpu", **bad)


def test_round_trip_gives_identical_actions(tmp_path):
    """save_pretrained -> from_pretrained: every tensor (the trained model, its EMA copy and the EMA step), the
    config and every action are identical."""
    torch.manual_seed(0)
    policy = ClassMlpPolicy(mlp_config(n_action_steps=3))
    with torch.no_grad():  # a state unlike any fresh init: every tensor must come from the checkpoint
        for p in policy.parameters():
            p.add_(torch.randn_like(p))
        policy.update()
        for p in policy.model.parameters():  # and the trained weights differ from the EMA's
            p.add_(0.1 * torch.randn_like(p))
    policy.save_pretrained(tmp_path)
    loaded = get_policy_class("class_mlp").from_pretrained(tmp_path)
    assert_same_policy(policy, loaded)
    assert int(loaded.ema.step) == 1
    policy.eval()
    obs = observation(3, batch=2)
    chunk = loaded.predict_action_chunk(obs)
    assert chunk.shape == (2, 3, 2)  # (B, n_action_steps, A), as LeRobot's Diffusion Policy
    torch.testing.assert_close(policy.predict_action_chunk(obs), chunk, rtol=0, atol=0)
    for _ in range(7):  # across queue refills
        torch.testing.assert_close(policy.select_action(obs), loaded.select_action(obs), rtol=0, atol=0)


def test_processors_save_and_load(chunk_dataset, pusht_meta, tmp_path):
    cfg = mlp_config(pusht_meta)
    pre, post = make_class_mlp_pre_post_processors(cfg, pusht_meta.stats)
    pre.save_pretrained(tmp_path)
    post.save_pretrained(tmp_path)
    pre2, post2 = make_pre_post_processors(cfg, pretrained_path=str(tmp_path))  # LeRobot's generic loader
    raw = torch.utils.data.default_collate([chunk_dataset[i] for i in (0, 5, 30)])
    a, b = pre(dict(raw)), pre2(dict(raw))
    for key in ("observation.image", "observation.state", "action"):
        torch.testing.assert_close(a[key], b[key], rtol=0, atol=0)
    lo, hi = (torch.as_tensor(pusht_meta.stats["action"][s]).float() for s in ("min", "max"))
    torch.testing.assert_close(b["action"], (raw["action"] - lo) / (hi - lo) * 2 - 1)  # min-max to [-1, 1]
    torch.testing.assert_close(post2(b["action"]), raw["action"], rtol=1e-5, atol=1e-3)


def test_select_action_in_env(pusht_meta):
    """The queue: one regressed chunk serves n_action_steps env steps, then a new one is regressed."""
    cfg = mlp_config(pusht_meta, n_action_steps=3)
    torch.manual_seed(0)
    policy = ClassMlpPolicy(cfg).eval()
    pre, post = make_class_mlp_pre_post_processors(cfg, pusht_meta.stats)
    env = _pusht_env()
    obs, _ = env.reset(seed=0)
    policy.reset()
    try:
        for t in range(7):
            batch = pre(_env_batch(obs))
            if t % 3 == 0:  # the queue is empty: the acting (EMA) model regresses a chunk from this frame
                reference = policy.ema.module(batch)[:, :3]
            action = policy.select_action(batch)
            torch.testing.assert_close(action, reference[:, t % 3], rtol=1e-5, atol=1e-6)
            action = post(action)
            assert action.shape == (1, 2) and torch.isfinite(action).all()
            obs, *_ = env.step(action[0].numpy())
    finally:
        env.close()
    with pytest.raises(ValueError, match="trained on"):
        policy.predict_action_chunk({"observation.state": torch.zeros(1, 2)})


# ------------------------------------------------------------------------------------ the CLASS encoder
def test_bad_encoder_paths_name_the_problem_and_the_fix(tmp_path):
    with pytest.raises(ValueError, match=r"does not exist.*lerobot-class export.*pretrained_model"):
        ClassMlpPolicy(mlp_config(encoder_path=str(tmp_path / "nowhere" / "encoder")))
    with pytest.raises(ValueError, match=r"is not a CLASS encoder.*lerobot-class export.*pretrained_model"):
        ClassMlpPolicy(mlp_config(encoder_path=str(tmp_path)))
    (tmp_path / "config.json").write_text(json.dumps({"type": "diffusion"}))
    with pytest.raises(ValueError, match=r"'diffusion' checkpoint, which holds no CLASS encoder.*class_mlp"):
        ClassMlpPolicy(mlp_config(encoder_path=str(tmp_path)))


@pytest.fixture(scope="module")
def exported(trained, tmp_path_factory):
    """(class_knn checkpoint, its exported encoder folder)."""
    from lerobot_class.export import export_encoder

    *_, ckpt = trained
    return ckpt, export_encoder(ckpt, tmp_path_factory.mktemp("mlp_enc") / "encoder")


@pytest.mark.parametrize("source", ["checkpoint", "export"])
def test_encoder_from_a_class_knn_checkpoint_or_an_export(source, exported, pusht_meta, tmp_path):
    """The spec comes from the encoder (its resize, crop, keypoints, stages), the weights are the class_knn
    checkpoint's EMA encoder; the saved policy loads without the encoder folder."""
    from lerobot_class.policies.class_knn.modeling_class_knn import ClassKnnPolicy

    ckpt, export = exported
    path = tmp_path / "encoder"
    shutil.copytree(ckpt if source == "checkpoint" else export, path)
    policy = ClassMlpPolicy(mlp_config(pusht_meta, encoder_path=str(path)), dataset_stats=pusht_meta.stats)
    cfg = policy.config
    assert (cfg.resnet_stages, cfg.spatial_softmax_num_keypoints) == (4, 8)  # tiny_config's, not mlp_config's
    assert (tuple(cfg.resize_shape), tuple(cfg.crop_shape)) == ((48, 48), (43, 43))
    knn = ClassKnnPolicy.from_pretrained(ckpt).ema.module
    ours = policy.model.encoder.state_dict()
    assert ours.keys() == knn.state_dict().keys()
    for k, v in knn.state_dict().items():
        assert torch.equal(ours[k], v), k
    assert all(
        torch.equal(a, b)
        for a, b in zip(policy.ema.module.encoder.state_dict().values(), ours.values(), strict=True)
    )

    policy.save_pretrained(tmp_path / "mlp")
    shutil.rmtree(path)  # the checkpoint holds every weight: the encoder folder is not read again
    loaded = ClassMlpPolicy.from_pretrained(tmp_path / "mlp")
    assert_same_policy(policy, loaded)
    obs = observation(4)
    torch.testing.assert_close(policy.eval().predict_action_chunk(obs), loaded.predict_action_chunk(obs))


# ------------------------------------------------------------------------------------ training
def _optimizer(policy: ClassMlpPolicy) -> torch.optim.Optimizer:
    """What lerobot-train builds: the config's AdamW preset over get_optim_params()."""
    return policy.config.get_optimizer_preset().build(policy.get_optim_params())


def _step(policy: ClassMlpPolicy, optimizer: torch.optim.Optimizer, batch: dict) -> float:
    loss, _ = policy.forward(batch)
    optimizer.zero_grad()
    loss.backward()
    torch.nn.utils.clip_grad_norm_(policy.parameters(), policy.config.optimizer_grad_clip_norm)
    optimizer.step()
    policy.update()
    return float(loss.detach())


def test_frozen_encoder_never_changes_and_encodes_each_frame_once(exported, chunk_dataset, pusht_meta):
    ckpt, _ = exported
    cfg = mlp_config(pusht_meta, encoder_path=str(ckpt), freeze_encoder=True)
    policy = ClassMlpPolicy(cfg, dataset_stats=pusht_meta.stats).train()
    before = encoder_tensors(policy.model.encoder)
    head_before = policy.model.learned_input.detach().clone()
    encoded = []
    original = policy.model.encoder.forward

    def counting(batch, augment=False):
        assert augment is False  # a frozen encoder: centre crop, no noise
        encoded.append(len(batch["observation.image"]))
        return original(batch, augment=augment)

    policy.model.encoder.forward = counting
    optimizer = _optimizer(policy)
    assert len(optimizer.param_groups) == 1  # the head only
    assert not any(p.requires_grad for p in policy.model.encoder.parameters())
    batches = [chunk_batch(chunk_dataset, cfg, pusht_meta.stats, ix) for ix in ((0, 1, 2, 3), (2, 3, 30, 31))]
    for step in range(4):
        _step(policy, optimizer, batches[step % 2])
    assert sum(encoded) == 6  # 6 distinct frames, each encoded once
    assert policy.feature_cache.encoded_frames == 6 and len(policy.feature_cache) == 6
    assert not policy.model.encoder.training
    for name, module in (("model", policy.model.encoder), ("ema", policy.ema.module.encoder)):
        after = module.state_dict()
        for k, v in before.items():
            assert torch.equal(after[k], v), (name, k)
    assert not torch.equal(policy.model.learned_input, head_before)  # while the head trained
    # The cached features are the frozen encoder's centre-crop features of those frames.
    policy.model.encoder.forward = original
    with torch.no_grad():
        expected = original(batches[1], augment=False)
    cached = policy.feature_cache.get(batches[1]["index"], lambda rows: pytest.fail("cache miss"))
    torch.testing.assert_close(cached, expected, rtol=1e-5, atol=1e-6)


def test_finetuning_trains_the_encoder_at_its_own_rate(exported, chunk_dataset, pusht_meta):
    ckpt, _ = exported
    cfg = mlp_config(pusht_meta, encoder_path=str(ckpt))
    policy = ClassMlpPolicy(cfg, dataset_stats=pusht_meta.stats).train()
    optimizer = _optimizer(policy)
    assert [g["lr"] for g in optimizer.param_groups] == [1e-4, 1e-5]  # head first (lerobot-train logs it)
    encoder_ids = {id(p) for p in policy.model.encoder.parameters()}
    assert {id(p) for p in optimizer.param_groups[1]["params"]} == encoder_ids
    assert not encoder_ids & {id(p) for p in optimizer.param_groups[0]["params"]}
    assert id(policy.model.learned_input) in {id(p) for p in optimizer.param_groups[0]["params"]}
    before = encoder_tensors(policy.model.encoder)
    batch = chunk_batch(chunk_dataset, cfg, pusht_meta.stats, (0, 1, 30, 31))
    torch.manual_seed(0)
    z1 = policy.model.encoder(batch, augment=True)
    assert not torch.allclose(z1, policy.model.encoder(batch, augment=True))  # random crop + noise
    _step(policy, optimizer, batch)
    weight = "rgb.backbone.0.weight"
    moved = (policy.model.encoder.state_dict()[weight] - before[weight]).abs().max()
    assert 0 < moved <= 1.5e-5  # AdamW's first step moves each weight by about its lr
    assert len(policy.feature_cache) == 0


def test_padded_actions_are_left_out_of_the_loss():
    torch.manual_seed(0)
    policy = ClassMlpPolicy(mlp_config(use_ema=False)).train()
    batch = {**observation(0, batch=2), "action": torch.rand(2, 16, 2) * 2 - 1}
    batch["action_is_pad"] = torch.zeros(2, 16, dtype=torch.bool)
    batch["action_is_pad"][:, 10:] = True
    torch.manual_seed(1)
    loss, _ = policy.forward(batch)
    far = {**batch, "action": batch["action"].clone()}
    far["action"][:, 10:] = 100.0  # only padded steps differ
    torch.manual_seed(1)
    torch.testing.assert_close(policy.forward(far)[0], loss)
    torch.manual_seed(1)
    per_sample, _ = policy.forward(batch, reduction="none")
    assert per_sample.shape == (2,)
    torch.testing.assert_close(per_sample.mean(), loss)
    with pytest.raises(ValueError, match="action_is_pad"):
        policy.forward({k: v for k, v in batch.items() if k != "action_is_pad"})


def test_ema_follows_the_weights_and_acts():
    """update() after each optimizer step: the first copies the weights (decay 0), later ones lerp with
    Diffusion Policy's warm-up decay; select_action uses the EMA copy, not the trained weights."""
    from lerobot_class.encoder import ema_decay

    torch.manual_seed(0)
    policy = ClassMlpPolicy(mlp_config())
    policy.update()
    ema, model = policy.ema.module.learned_input, policy.model.learned_input
    assert torch.equal(ema, model)
    old = ema.detach().clone()
    with torch.no_grad():
        model.add_(1.0)
    policy.update()
    decay = ema_decay(1, policy.config.ema_power, policy.config.ema_max_decay)
    torch.testing.assert_close(ema, decay * old + (1 - decay) * model.detach())
    obs = observation(5)
    policy.eval()
    torch.testing.assert_close(policy.predict_action_chunk(obs), policy.ema.module(obs)[:, :12])
    assert not torch.allclose(policy.predict_action_chunk(obs), policy.model(obs)[:, :12])


def _synthetic(identical_inputs: bool) -> tuple[float, float, torch.Tensor, torch.Tensor]:
    """Train the head (frozen random encoder) to map 2 images (same state) to 2 chunks; return (final
    loss, loss of the best constant chunk, the targets, the predictions)."""
    torch.manual_seed(0)
    cfg = mlp_config(freeze_encoder=True, use_ema=False, optimizer_lr=1e-3)
    cfg.input_features, cfg.output_features = features(hw=(32, 32))
    policy = ClassMlpPolicy(cfg).train()
    t = torch.linspace(0, 1, 16)
    a = 0.8 * torch.stack([torch.sin(math.pi * t), torch.cos(math.pi * t)], -1)
    chunks = torch.stack([a, -a.flip(0)])  # (2, 16, 2) in [-1, 1]: two distinct normalised chunks
    images = torch.rand(2, 3, 32, 32, generator=torch.Generator().manual_seed(0))
    if identical_inputs:
        images = images[:1].expand(2, -1, -1, -1)
    batch = {"observation.image": images, "observation.state": torch.zeros(2, 2), "action": chunks,
             "action_is_pad": torch.zeros(2, 16, dtype=torch.bool), "index": torch.tensor([0, 1])}  # fmt: skip
    optimizer = _optimizer(policy)
    for _ in range(150):
        loss = _step(policy, optimizer, batch)
    constant = float(((chunks - chunks.mean(0)) ** 2).mean())
    with torch.no_grad():
        pred = policy.model(batch)
    return loss, constant, chunks, pred


def test_the_head_learns_two_images_to_two_chunks():
    """Measured (seeds 0-2, lr 1e-3, frozen random 2-stage encoder at 32x32, down_dims (16, 32)): the loss is
    ~1e-4 after 50 steps and < 1e-5 after 150, against 0.15 for the best constant chunk, which is the floor of
    any head that ignores the image: the control below, with one image twice, stays there."""
    loss, constant, chunks, pred = _synthetic(identical_inputs=False)
    assert constant == pytest.approx(0.15, abs=0.01)
    assert loss < 1e-3 < constant / 100
    own = ((pred - chunks) ** 2).mean((1, 2))
    other = ((pred - chunks.flip(0)) ** 2).mean((1, 2))
    assert (own < 1e-2).all() and (other > 0.3).all()
    loss, constant, *_ = _synthetic(identical_inputs=True)  # the same observation for both chunks
    assert loss > 0.9 * constant


# ------------------------------------------------------------------------------------ kNN over the fine-tuned encoder
def test_a_class_knn_bank_over_the_finetuned_encoder(
    exported, chunk_dataset, pusht_dataset, pusht_meta, tmp_path
):
    """A class_mlp checkpoint is an encoder_path for class_knn (and `lerobot-class export` / `bank`): the bank
    is built over the fine-tuned (EMA) encoder, not the class_knn one it started from."""
    from lerobot_class.cli import main
    from lerobot_class.encoder_io import load_encoder
    from lerobot_class.export import export_encoder
    from lerobot_class.policies.class_knn.modeling_class_knn import ClassKnnPolicy

    ckpt, _ = exported
    cfg = mlp_config(pusht_meta, encoder_path=str(ckpt), encoder_lr=1e-3)
    policy = ClassMlpPolicy(cfg, dataset_stats=pusht_meta.stats).train()
    optimizer = _optimizer(policy)
    batch = chunk_batch(chunk_dataset, cfg, pusht_meta.stats, (0, 1, 30, 31))
    for _ in range(2):
        _step(policy, optimizer, batch)
    mlp_ckpt = tmp_path / "mlp" / "pretrained_model"
    policy.save_pretrained(mlp_ckpt)
    for processor in make_class_mlp_pre_post_processors(cfg, pusht_meta.stats):
        processor.save_pretrained(mlp_ckpt)  # as lerobot-train's checkpoints hold them
    finetuned = policy.acting_encoder.state_dict()
    start = ClassKnnPolicy.from_pretrained(ckpt).ema.module.state_dict()
    assert not torch.equal(finetuned["rgb.backbone.0.weight"], start["rgb.backbone.0.weight"])

    # `lerobot-class export` of the class_mlp checkpoint: the fine-tuned encoder, loadable as any export.
    encoder, meta = load_encoder(export_encoder(mlp_ckpt, tmp_path / "exported"))
    assert meta["training"]["steps"] == 2 and meta["spec"]["spatial_softmax_num_keypoints"] == 8
    policy.eval()
    torch.testing.assert_close(encoder(batch), policy.acting_encoder(batch, augment=False))

    # `lerobot-class bank --policy.encoder_path=<class_mlp checkpoint>`: a class_knn checkpoint whose bank keys
    # are the fine-tuned encoder's.
    repo_id, root = pusht_dataset
    out = tmp_path / "knn_from_mlp"
    assert main(["bank", f"--policy.encoder_path={mlp_ckpt}", f"--dataset.repo_id={repo_id}",
                 f"--dataset.root={root}", f"--output_dir={out}"]) == 0  # fmt: skip
    knn = ClassKnnPolicy.from_pretrained(out).eval()
    for k, v in finetuned.items():
        assert torch.equal(knn.encoder.state_dict()[k], v), k
    assert bool(knn.bank_built) and knn.config.bank_size == pusht_meta.total_frames
    keys = knn.embed({k: v for k, v in batch.items() if k != "action"}, encoder=policy.acting_encoder)
    rows = batch["index"].long()
    torch.testing.assert_close(knn.bank_keys[rows], keys, rtol=1e-4, atol=1e-5)


# ------------------------------------------------------------------------------------ the real lerobot-train
@pytest.mark.slow
def test_lerobot_train_class_mlp_from_a_class_knn_checkpoint(exported, pusht_dataset, tmp_path):
    import os

    from safetensors.torch import load_file

    ckpt, _ = exported
    repo_id, root = pusht_dataset
    out = tmp_path / "train_mlp"
    cmd = [
        str(BIN / "lerobot-train"), "--policy.type=class_mlp", f"--policy.encoder_path={ckpt}",
        f"--dataset.repo_id={repo_id}", f"--dataset.root={root}", "--policy.push_to_hub=false",
        "--policy.device=cpu", "--batch_size=4", "--steps=2", "--save_freq=2", "--num_workers=0",
        "--policy.down_dims=[16,32]", f"--output_dir={out}",
    ]  # fmt: skip
    env = {**os.environ, "HF_HUB_OFFLINE": "1", "MUJOCO_GL": "egl", "PYTHONWARNINGS": "ignore"}
    proc = subprocess.run(cmd, env=env, capture_output=True, text=True, timeout=600)
    assert proc.returncode == 0, f"{proc.stdout[-3000:]}\n{proc.stderr[-6000:]}"
    mlp_ckpt = out / "checkpoints" / "last" / "pretrained_model"
    cfg = json.loads((mlp_ckpt / "config.json").read_text())
    assert cfg["type"] == "class_mlp" and (cfg["horizon"], cfg["n_action_steps"]) == (16, 12)
    assert cfg["spatial_softmax_num_keypoints"] == 8 and cfg["resize_shape"] == [48, 48]  # the encoder's spec
    weights = load_file(mlp_ckpt / "model.safetensors")
    assert int(weights["ema.step"]) == 2
    start = load_file(ckpt / "model.safetensors")["ema.module.rgb.backbone.0.weight"]
    moved = (weights["model.encoder.rgb.backbone.0.weight"] - start).abs().max()
    assert 0 < moved < 1e-5  # fine-tuned at encoder_lr 1e-5, in the cosine warm-up
    policy = get_policy_class("class_mlp").from_pretrained(mlp_ckpt)
    pre, post = make_pre_post_processors(policy.config, pretrained_path=str(mlp_ckpt))
    obs = {"observation.image": torch.rand(1, 3, 96, 96), "observation.state": torch.rand(1, 2) * 500}
    action = post(policy.select_action(pre(obs)))
    assert action.shape == (1, 2) and torch.isfinite(action).all()
