"""Regenerate the golden artifacts of tests/pairs/test_golden.py. Run ONLY when a change of behaviour is intended.

    OMP_NUM_THREADS=1 HF_HUB_OFFLINE=1 python tests/golden/make_golden.py

Writes, under tests/golden/ (< 1 MB in all, committed):
- dataset/: a tiny state-only LeRobotDataset (4 episodes x 60 frames of a smooth seeded random walk);
- checkpoint/: a class_knn checkpoint (state encoder, deterministic seeded init, no training) whose kNN bank
  is built on that dataset, with its pre/post processors, as `lerobot-class bank` writes them;
- actions.npz: query states and the action chunks the checkpoint returns for them (real units);
- pairs.npz: the dataset's normalised actions and their DTW positives (i, j, distance, weight, threshold).
A later change that alters class_knn's actions, its bank or the pair cache makes tests/pairs/test_golden.py fail;
if the change is intended, rerun this script, check the diff of the numbers it prints, and commit.
"""

from __future__ import annotations

import shutil
from pathlib import Path

import numpy as np
import torch

GOLDEN = Path(__file__).resolve().parent
REPO_ID = "local/golden_state"
FPS = 10
EPISODES, FRAMES = 4, 60
HORIZON, QUANTILE = 16, 0.025
FEATURES = {
    "observation.state": {"dtype": "float32", "shape": (2,), "names": {"motors": ["motor_0", "motor_1"]}},
    "action": {"dtype": "float32", "shape": (2,), "names": {"motors": ["motor_0", "motor_1"]}},
}
CONFIG = dict(
    device="cpu",
    pretrained_backbone_weights=None,
    state_hidden_dim=32,
    state_feature_dim=16,
    chunk_size=16,
    n_action_steps=16,
    k_nn=8,
    tau_nn=0.05,
    dtw_horizon=HORIZON,
    pair_quantile=QUANTILE,
    pair_engine="numba",
    push_to_hub=False,
)


def episode(k: int) -> tuple[np.ndarray, np.ndarray]:
    """(states, actions) of episode k: a seeded smooth walk in [0, 512]^2; the state trails the action."""
    rng = np.random.default_rng(1000 + k)
    pos, vel = rng.uniform(128, 384, size=2), np.zeros(2)
    actions = []
    for _ in range(FRAMES):
        vel = 0.8 * vel + 0.2 * rng.normal(size=2) * 15.0
        pos = np.clip(pos + vel, 0, 512)
        actions.append(pos.copy())
    actions = np.asarray(actions, dtype=np.float32)
    states = np.concatenate([actions[:1], actions[:-1]]).astype(np.float32)
    return states, actions


def make_dataset(root: Path) -> None:
    from lerobot.datasets import LeRobotDataset

    ds = LeRobotDataset.create(REPO_ID, fps=FPS, features=FEATURES, root=root, use_videos=False)
    for k in range(EPISODES):
        for state, action in zip(*episode(k), strict=True):
            ds.add_frame({"observation.state": state, "action": action, "task": "golden walk"})
        ds.save_episode()
    ds.finalize()


def golden_config(meta):
    """The checkpoint's config for the golden dataset's features (shared with the test)."""
    from lerobot.configs import FeatureType
    from lerobot.utils.feature_utils import dataset_to_policy_features

    from lerobot_class import ClassKnnConfig

    cfg = ClassKnnConfig(**CONFIG)
    features = dataset_to_policy_features(meta.features)
    cfg.output_features = {k: ft for k, ft in features.items() if ft.type is FeatureType.ACTION}
    cfg.input_features = {k: ft for k, ft in features.items() if k not in cfg.output_features}
    return cfg


def query_states() -> np.ndarray:
    """Dataset states, the same moved a little, and states between the walks: 24 queries."""
    rng = np.random.default_rng(7)
    states = np.concatenate([episode(k)[0][::15] for k in range(EPISODES)])  # 16
    return np.concatenate(
        [states + rng.normal(size=states.shape) * 3.0, rng.uniform(100, 400, size=(8, 2))]
    ).astype(np.float32)


def act(policy, pre, post, states: np.ndarray) -> np.ndarray:
    """Action chunks (B, T, A) in real units for a batch of states, as lerobot-eval's pipeline computes them."""
    batch = pre({"observation.state": torch.from_numpy(states)})
    chunk = policy.predict_action_chunk(batch)
    return post(chunk).detach().cpu().numpy()


def main() -> None:
    from lerobot.datasets import LeRobotDatasetMetadata

    from lerobot_class.bank import bank_dataset
    from lerobot_class.data import pair_inputs
    from lerobot_class.pairs import find_positive_pairs
    from lerobot_class.policies.class_knn.modeling_class_knn import ClassKnnPolicy
    from lerobot_class.policies.class_knn.processor_class_knn import make_class_knn_pre_post_processors

    torch.manual_seed(0)
    data_root, ckpt = GOLDEN / "dataset", GOLDEN / "checkpoint"
    for path in (data_root, ckpt):
        shutil.rmtree(path, ignore_errors=True)
    make_dataset(data_root)
    meta = LeRobotDatasetMetadata(REPO_ID, root=data_root)

    cfg = golden_config(meta)
    policy = ClassKnnPolicy(cfg, dataset_stats=meta.stats).eval()
    pre, post = make_class_knn_pre_post_processors(cfg, meta.stats)
    policy.refresh_bank(bank_dataset(REPO_ID, str(data_root), cfg.chunk_size), pre, progress=False)
    policy.save_pretrained(ckpt)
    pre.save_pretrained(ckpt)
    post.save_pretrained(ckpt)

    states = query_states()
    chunks = act(policy, pre, post, states)
    np.savez(GOLDEN / "actions.npz", states=states, chunks=chunks.astype(np.float32))

    frames, actions, scale = pair_inputs(cfg, meta)
    pairs = find_positive_pairs(actions, frames.episode_index, HORIZON, QUANTILE, scale, engine="aeon")
    np.savez(
        GOLDEN / "pairs.npz",
        actions=actions,
        episode_index=frames.episode_index,
        horizon=HORIZON,
        quantile=QUANTILE,
        i=pairs.i,
        j=pairs.j,
        distance=pairs.distance,
        weight=pairs.weight,
        threshold=pairs.threshold,
    )
    size = sum(p.stat().st_size for p in GOLDEN.rglob("*") if p.is_file())
    print(f"bank {policy.config.bank_size} rows; chunks {chunks.shape}, first {chunks[0, :2].tolist()}")
    print(f"{len(pairs)} positives, threshold {pairs.threshold:.9g}; golden folder {size / 1e3:.0f} kB")


if __name__ == "__main__":
    main()
