"""The real entry points: lerobot-train --policy.type=class_knn, then lerobot-eval in Push-T and Aloha."""

from __future__ import annotations

import json
import sys
from pathlib import Path

import numpy as np
import pytest
from conftest import BIN, run, train


def test_plugin_is_discovered_without_flags():
    """A fresh interpreter: LeRobot's own discovery imports the installed distribution and registers class_knn."""
    code = (
        "from lerobot.utils.import_utils import register_third_party_plugins\n"
        "from lerobot.configs import PreTrainedConfig\n"
        "assert 'class_knn' not in PreTrainedConfig.get_known_choices()\n"
        "register_third_party_plugins()\n"
        "assert 'class_knn' in PreTrainedConfig.get_known_choices()\n"
        "from lerobot.policies.factory import get_policy_class\n"
        "print(get_policy_class('class_knn').__name__)\n"
    )
    out = run([sys.executable, "-c", code])
    assert out.stdout.strip().endswith("ClassKnnPolicy")


# The env types the plugin adds: evaluated as on a machine with 3+ cores, where LeRobot's default
# `--eval.batch_size` (0.7 x the CPU count) runs them in async forkserver workers.
def _project_env_types() -> set[str]:
    from lerobot.envs.configs import EnvConfig

    from lerobot_class.envs.configs import _ProjectEnv

    return {
        t for t in EnvConfig.get_known_choices() if issubclass(EnvConfig.get_choice_class(t), _ProjectEnv)
    }


PROJECT_ENV_TYPES = _project_env_types()


def evaluate(ckpt: Path, out: Path, *env_args: str) -> dict:
    env_type = next(a.split("=", 1)[1] for a in env_args if a.startswith("--env.type="))
    n = 2 if env_type in PROJECT_ENV_TYPES else 1  # LeRobot 0.6's stock pusht / aloha fail in async workers
    run([
        str(BIN / "lerobot-eval"), f"--policy.path={ckpt}", *env_args, f"--eval.n_episodes={n}",
        f"--eval.batch_size={n}", "--eval.use_async_envs=true", "--policy.device=cpu", f"--output_dir={out}",
    ])  # fmt: skip
    info = json.loads((out / "eval_info.json").read_text())
    assert info["overall"]["n_episodes"] == n
    return info


@pytest.fixture(scope="module")
def pusht_ckpt(pusht_dataset, tmp_path_factory):
    repo_id, root = pusht_dataset
    return train(
        repo_id, root, tmp_path_factory.mktemp("train_pusht") / "out", "--policy.resize_shape=[48,48]"
    )


ALOHA_SIZE = (96, 128)  # rendered directly at a reduced size, as benchmarks/success.py records Aloha


@pytest.fixture(scope="session")
def aloha_dataset(tmp_path_factory):
    from lerobot_class.demos.record import record

    root = tmp_path_factory.mktemp("datasets") / "aloha_tiny"
    record("aloha_transfer_cube", root=root, repo_id="local/aloha_tiny", num_episodes=2, seed=0,
           driver="random", max_steps=12, progress=False, image_size=ALOHA_SIZE)  # fmt: skip
    return "local/aloha_tiny", root


@pytest.fixture(scope="module")
def aloha_ckpt(aloha_dataset, tmp_path_factory):
    repo_id, root = aloha_dataset
    ckpt = train(repo_id, root, tmp_path_factory.mktemp("train_aloha") / "out")
    config = json.loads((ckpt / "config.json").read_text())
    assert config["input_features"]["observation.images.top"]["shape"] == [3, *ALOHA_SIZE]
    return ckpt


# pusht_rand_color and fetch_push are evaluated by lerobot-eval in test_benchmarks' tiny heterogeneous run and the
# quickstart test; here the env types no other test evaluates (the async workers included).
@pytest.mark.slow
@pytest.mark.parametrize("env_type", ["pusht"])
def test_train_then_eval_pusht(pusht_ckpt, env_type, tmp_path):
    info = evaluate(pusht_ckpt, tmp_path / "eval", f"--env.type={env_type}", "--env.episode_length=10")
    overall = info["overall"]
    assert info["per_group"][env_type]["n_episodes"] == info["overall"]["n_episodes"]
    # Push-T's reward is min(coverage / 0.95, 1) and success is coverage > 0.95: the two must agree.
    assert overall["pc_success"] == (100.0 if overall["avg_max_reward"] >= 1.0 else 0.0)
    assert 0.0 <= overall["avg_max_reward"] <= overall["avg_sum_reward"] <= 10 * overall["avg_max_reward"]
    # 10 steps from a random start with a 2-step policy on random-walk data cannot cover the goal.
    assert overall["pc_success"] == 0.0 and overall["avg_max_reward"] < 1.0


@pytest.mark.slow
@pytest.mark.parametrize("env_type", ["aloha", "aloha_fast", "aloha_dyn_cam"])
def test_train_then_eval_aloha(aloha_ckpt, env_type, tmp_path):
    """Trained at 96x128: `aloha_fast` renders at that size, the stock envs at 480x640 (resized by the encoder)."""
    size = [f"--env.observation_height={ALOHA_SIZE[0]}", f"--env.observation_width={ALOHA_SIZE[1]}"]
    info = evaluate(aloha_ckpt, tmp_path / "eval", f"--env.type={env_type}", "--env.task=AlohaTransferCube-v0",
                    "--env.episode_length=5", *(size if env_type == "aloha_fast" else []))  # fmt: skip
    assert info["per_group"][env_type]["n_episodes"] == info["overall"]["n_episodes"]


@pytest.mark.slow
def test_bank_from_an_exported_encoder_normalises_images_as_training_did(pusht_ckpt, pusht_dataset, tmp_path):
    """lerobot-train normalises camera images with ImageNet's mean/std (its default), not the dataset's: a bank
    built from the exported encoder (`lerobot-class bank --policy.encoder_path`) must do the same, or its keys
    are features of images the encoder never saw. On the training data it equals the checkpoint's own bank."""
    import torch
    from lerobot.utils.constants import IMAGENET_STATS

    from lerobot_class.cli import main
    from lerobot_class.export import export_encoder
    from lerobot_class.policies.class_knn.modeling_class_knn import ClassKnnPolicy

    repo_id, root = pusht_dataset
    encoder = export_encoder(pusht_ckpt, tmp_path / "encoder")
    saved = json.loads((encoder / "encoder_config.json").read_text())["image_stats"]["observation.image"]
    for name, imagenet in IMAGENET_STATS.items():
        np.testing.assert_allclose(saved[name], imagenet, rtol=1e-6)
    out = tmp_path / "from_encoder"
    assert main(["bank", f"--policy.encoder_path={encoder}", f"--dataset.repo_id={repo_id}",
                 f"--dataset.root={root}", f"--output_dir={out}"]) == 0  # fmt: skip
    original = ClassKnnPolicy.from_pretrained(pusht_ckpt)
    torch.testing.assert_close(ClassKnnPolicy.from_pretrained(out).bank_keys, original.bank_keys)


@pytest.mark.slow
def test_class_diffusion_trains_and_evaluates(trained, pusht_dataset, tmp_path):
    """CLASS-DP: LeRobot's Diffusion Policy started from an exported CLASS encoder, through the real CLIs."""
    from safetensors.torch import load_file

    from lerobot_class.export import export_encoder

    *_, ckpt = trained
    encoder = export_encoder(ckpt, tmp_path / "encoder")
    repo_id, root = pusht_dataset
    out = tmp_path / "train_dp"
    run([
        str(BIN / "lerobot-train"), "--policy.type=class_diffusion", f"--policy.encoder_path={encoder}",
        f"--dataset.repo_id={repo_id}", f"--dataset.root={root}", "--policy.push_to_hub=false",
        "--policy.device=cpu", "--batch_size=4", "--steps=2", "--save_freq=2", "--num_workers=0",
        "--policy.down_dims=[16,32,64]", "--policy.diffusion_step_embed_dim=16", f"--output_dir={out}",
    ])  # fmt: skip
    dp_ckpt = out / "checkpoints" / "last" / "pretrained_model"
    cfg = json.loads((dp_ckpt / "config.json").read_text())
    assert (
        cfg["type"] == "class_diffusion" and cfg["num_inference_steps"] == 16 and cfg["n_action_steps"] == 12
    )
    assert cfg["noise_scheduler_type"] == "DDIM" and cfg["prediction_type"] == "epsilon"
    # The encoder moved (lr 1e-5) but started from CLASS: its weights are still close to the export's.
    dp = load_file(dp_ckpt / "model.safetensors")
    cls = load_file(encoder / "model.safetensors")
    dp_keys = [k for k in dp if k.startswith("diffusion.rgb_encoder") and k.endswith("backbone.0.weight")]
    assert dp_keys
    for k in dp_keys:
        assert (dp[k] - cls["rgb.backbone.0.weight"]).abs().max() < 1e-3
    evaluate(dp_ckpt, tmp_path / "eval_dp", "--env.type=pusht", "--env.episode_length=4")


@pytest.mark.slow
def test_online_pair_mode_trains(pusht_dataset, tmp_path):
    """pair_mode=online: no cache file; each batch's DTW on the fly inside lerobot-train."""
    repo_id, root = pusht_dataset
    out = tmp_path / "train_online"
    cache_dir = tmp_path / "pair_cache"
    in_root = sorted((root / "class_pairs").glob("*")) if (root / "class_pairs").exists() else []
    ckpt, proc = train(repo_id, root, out, "--policy.pair_mode=online", "--policy.online_sample_size=64",
                       "--policy.resize_shape=[32,32]", "--policy.resnet_stages=2", "--log_freq=1",
                       f"--policy.pair_cache_dir={cache_dir}", with_output=True)  # fmt: skip
    cfg = json.loads((ckpt / "config.json").read_text())
    assert cfg["pair_mode"] == "online" and cfg["pair_cache_dir"] == str(cache_dir)
    # No cache file: neither in the configured cache folder nor in the dataset's own.
    assert not cache_dir.exists()
    now = sorted((root / "class_pairs").glob("*")) if (root / "class_pairs").exists() else []
    assert now == in_root
    # The positives came from the online statistics, and the contrastive loss was logged.
    log = proc.stdout + proc.stderr
    assert "Online pairs: threshold" in log and "from 64 sampled frames" in log


@pytest.mark.slow
def test_lerobot_train_on_two_processes(pusht_dataset, pusht_meta, tmp_path):
    """lerobot-train under torchrun (2 CPU processes, gloo; `accelerate launch --multi_gpu` starts the same
    on GPUs): both ranks train on one pair cache file, equal to a single-process build, and the checkpoint
    written by rank 0 acts with the held-out best tau_nn."""
    from conftest import tiny_config

    from lerobot_class.data import load_dataset_pairs

    repo_id, root = pusht_dataset
    cache_dir, out = tmp_path / "pairs", tmp_path / "train"
    proc = run([
        str(BIN / "torchrun"), "--standalone", "--nproc_per_node=2", str(BIN / "lerobot-train"),
        "--policy.type=class_knn", f"--dataset.repo_id={repo_id}", f"--dataset.root={root}",
        "--policy.push_to_hub=false", "--policy.pretrained_backbone_weights=null", "--policy.device=cpu",
        "--batch_size=8", "--steps=2", "--save_freq=2", "--num_workers=0", f"--output_dir={out}",
        "--policy.pair_quantile=0.05", "--policy.k_nn=4", "--policy.spatial_softmax_num_keypoints=8",
        "--policy.resize_shape=[32,32]", "--policy.resnet_stages=2", f"--policy.pair_cache_dir={cache_dir}",
        "--policy.tau_nn_from_heldout=true",
    ])  # fmt: skip
    assert "Effective batch size: 8 x 2 = 16" in proc.stdout + proc.stderr  # two ranks trained
    files = sorted(p.name for p in cache_dir.iterdir())
    assert len(files) == 1 and files[0].endswith(".npz"), files  # one cache, no leftover temporary file
    _, single = load_dataset_pairs(
        tiny_config(pusht_meta, pair_cache_dir=str(tmp_path / "single")), pusht_meta
    )
    _, shared = load_dataset_pairs(tiny_config(pusht_meta, pair_cache_dir=str(cache_dir)), pusht_meta)
    np.testing.assert_array_equal(shared.i, single.i)
    np.testing.assert_array_equal(shared.j, single.j)
    np.testing.assert_array_equal(shared.weight, single.weight)
    ckpt = out / "checkpoints" / "last" / "pretrained_model"
    report = json.loads((ckpt / "heldout_retrieval.json").read_text())
    assert json.loads((ckpt / "config.json").read_text())["tau_nn"] == report["tau_nn_sweep"]["best_tau_nn"]


@pytest.fixture(scope="module")
def fetch_ckpt(tmp_path_factory):
    pytest.importorskip("gymnasium_robotics")
    from lerobot_class.demos.record import record

    root = tmp_path_factory.mktemp("datasets") / "fetch_tiny"
    record("fetch_push", root=root, repo_id="local/fetch_tiny", num_episodes=2, seed=0, max_steps=20, progress=False,
           driver="random")  # fmt: skip
    out = tmp_path_factory.mktemp("train_fetch") / "out"
    return train("local/fetch_tiny", root, out, "--policy.resize_shape=[48,48]")


@pytest.mark.slow
@pytest.mark.parametrize("env_type", ["fetch_push_dyn_cam"])
def test_train_then_eval_fetch(fetch_ckpt, env_type, tmp_path):
    info = evaluate(fetch_ckpt, tmp_path / "eval", f"--env.type={env_type}", "--env.episode_length=5")
    assert info["per_group"][env_type]["n_episodes"] == info["overall"]["n_episodes"]


def test_record_push_to_hub_keeps_our_card(tmp_path, monkeypatch):
    """`lerobot-class record --push_to_hub=true`: the card LeRobot uploads is ours (the Hub calls are faked)."""
    from lerobot_class import cli

    sent: dict[str, str] = {}

    class FakeHfApi:
        def __init__(self, *args, **kwargs):
            pass

        def create_repo(self, repo_id, **kwargs):
            sent["repo_id"] = repo_id

        def upload_folder(self, folder_path, **kwargs):
            sent["folder README.md"] = (Path(folder_path) / "README.md").read_text()

        def create_branch(self, *args, **kwargs):
            pass

        def create_tag(self, *args, **kwargs):
            pass

        def delete_tag(self, *args, **kwargs):
            pass

    def fake_upload_file(path_or_fileobj, path_in_repo, repo_id, **kwargs):
        sent[path_in_repo] = Path(path_or_fileobj).read_text()

    monkeypatch.setattr("lerobot.datasets.lerobot_dataset.HfApi", FakeHfApi)
    monkeypatch.setattr("huggingface_hub.repocard.upload_file", fake_upload_file)
    monkeypatch.setattr("huggingface_hub.repocard.RepoCard.validate", lambda self, repo_type=None: None)
    root = tmp_path / "rec"
    assert cli.main(["record", "--task=pusht", "--driver=random", "--dataset.num_episodes=1", "--max_steps=6", "--seed=4",
                     f"--dataset.root={root}", "--dataset.repo_id=someone/pusht_class", "--push_to_hub=true"]) == 0  # fmt: skip
    assert sent["repo_id"] == "someone/pusht_class"
    card = sent["README.md"]  # what card.push_to_hub uploads last, replacing the folder's README
    local = (root / "README.md").read_text()
    assert card == local == sent["folder README.md"]
    assert "Recorded with `lerobot-class record --task=pusht --seed=4" in card
    assert "- expert: random-walk driver" in card and "- episodes: 1 recorded, 0 dropped" in card
    assert "This dataset was created using [LeRobot]" in card  # LeRobot's own template and metadata
    assert '"total_episodes": 1' in card
    assert "- CLASS" in card and "- pusht" in card and "license: apache-2.0" in card
