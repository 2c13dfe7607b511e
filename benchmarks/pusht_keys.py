"""What a Push-T encoder's keys retrieve: how far the nearest neighbour's task state is from the query's.

A kNN policy succeeds when the frame it retrieves is in the query's situation. On Push-T that situation is the
block's pose error and where the agent touches it (the imitability benchmark's pose-error key, which a state kNN
imitates at 92 %). This script replays a recorded dataset's episodes in the state-only env (the recorder's
seeds and the dataset's actions; the replayed agent must match `observation.state`), gives every frame that
key, then for each class_knn checkpoint's bank keys finds each held-out frame's nearest neighbour (cosine)
among the other episodes' frames and reports the mean gaps: agent position, block-position error, angle error
(x ANGLE_PX px per radian) and agent position on the block. DTW pair caches get the same gaps over their
positives. No simulator rollout: seconds per checkpoint.

    python benchmarks/pusht_keys.py --root data/pusht206 \
        --checkpoints outputs/class_pusht/checkpoints/last/pretrained_model outputs/knn_random/.../pretrained_model \
        --pairs data/pusht206/class_pairs/pairs-h16-q0.015.npz
"""

from __future__ import annotations

import argparse
import json
from dataclasses import dataclass
from pathlib import Path

import imitability
import numpy as np

GAPS = ("agent position px", "block-position error px", f"angle error x{imitability.ANGLE_PX:g} px/rad",
        "agent on the block px")  # fmt: skip
REPLAY_TOLERANCE_PX = 1e-2


@dataclass
class ReplayedStates:
    """Per dataset row: the agent's position (N, 2), the pose-error key (N, 5) and the episode (N,)."""

    agent: np.ndarray
    key: np.ndarray
    episode_index: np.ndarray


def replay_states(root: str | Path) -> ReplayedStates:
    """Replay every episode of a `lerobot-class record --task=pusht` dataset in the state-only env."""
    from lerobot.datasets import LeRobotDataset

    root = Path(root)
    record_file = root / "meta" / "class_record.json"
    if not record_file.exists():
        raise ValueError(
            f"{record_file} is missing: the replay needs the seeds `lerobot-class record --task=pusht` writes there "
            "(a dataset recorded elsewhere cannot be replayed)."
        )
    seeds = json.loads(record_file.read_text())["seeds"]
    ds = LeRobotDataset("local/replay", root=root)
    cols = ds.hf_dataset.with_format("numpy", columns=["observation.state", "action", "episode_index"])[:]
    state, action = np.asarray(cols["observation.state"], float), np.asarray(cols["action"], float)
    episode = np.asarray(cols["episode_index"], int)
    task = imitability.PushTTask("smooth", key="error")
    stored = np.zeros((len(episode), 6))
    for e in np.unique(episode):
        rows = np.flatnonzero(episode == e)
        k = task.reset(seeds[e])
        for r in rows:
            stored[r] = k
            k, _, _ = task.step(action[r])
    agent, _ = task.agent_and_angle(stored)
    err = np.abs(agent - state[:, :2]).max()
    if err > REPLAY_TOLERANCE_PX:
        raise ValueError(
            f"The replay drifts {err:.3g} px from the dataset's observation.state: the seeds in {record_file} or "
            "the env version do not match the recording."
        )
    return ReplayedStates(agent, task.features(stored), episode)


def gaps(states: ReplayedStates, i: np.ndarray, j: np.ndarray) -> tuple[float, float, float, float]:
    """Mean gaps between frames i and j (rows): see GAPS."""
    d = states.key[i] - states.key[j]
    return (
        float(np.linalg.norm(states.agent[i] - states.agent[j], axis=1).mean()),
        float(np.linalg.norm(d[:, :2], axis=1).mean()),
        float(np.abs(d[:, 2]).mean()),
        float(np.linalg.norm(d[:, 3:5], axis=1).mean()),
    )


def nearest_in_other_episodes(
    keys: np.ndarray, episode_index: np.ndarray, queries: np.ndarray, block: int = 1024
) -> np.ndarray:
    """Row of each query's nearest (cosine) frame among the frames of episodes other than the queries'."""
    z = keys / np.linalg.norm(keys, axis=1, keepdims=True)
    candidates = np.flatnonzero(~np.isin(episode_index, episode_index[queries]))
    if len(candidates) == 0:
        raise ValueError("Every episode holds a query: keep some episodes out of the queries.")
    out = [
        candidates[np.argmax(z[q] @ z[candidates].T, axis=1)]
        for q in np.array_split(queries, max(1, len(queries) // block))
    ]
    return np.concatenate(out)


def heldout_queries(episode_index: np.ndarray, fraction: float) -> np.ndarray:
    """The rows of the episodes class_knn's held-out metric holds out (`heldout.heldout_episodes`)."""
    from lerobot_class.heldout import heldout_episodes

    return np.flatnonzero(np.isin(episode_index, heldout_episodes(episode_index, fraction)))


def bank_keys(checkpoint: str | Path) -> np.ndarray:
    """The bank keys a class_knn checkpoint carries (one row per dataset frame, in dataset order)."""
    from safetensors.numpy import load_file

    path = Path(checkpoint) / "model.safetensors"
    tensors = load_file(path)
    if "bank_keys" not in tensors or not tensors.get("bank_built", np.zeros(())).any():
        raise ValueError(
            f"{path} has no built bank: run `lerobot-class bank --policy.path={checkpoint} ...` first."
        )
    return tensors["bank_keys"].astype(np.float64)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument(
        "--root", type=Path, required=True, help="a Push-T dataset recorded by lerobot-class record"
    )
    parser.add_argument("--checkpoints", nargs="*", default=[], help="class_knn pretrained_model folders")
    parser.add_argument("--pairs", nargs="*", default=[], help="DTW pair caches (.npz) of the same dataset")
    parser.add_argument("--heldout-fraction", type=float, default=0.1)
    args = parser.parse_args()

    from lerobot_class.pairs.cache import read_pairs

    states = replay_states(args.root)
    queries = heldout_queries(states.episode_index, args.heldout_fraction)
    rng = np.random.default_rng(0)
    random_pairs = rng.integers(0, len(states.agent), (2, 200_000))
    rows = [("random pairs", gaps(states, *random_pairs))]
    for path in args.pairs:
        pairs, why = read_pairs(path)
        if pairs is None:
            raise ValueError(f"{path}: {why}")
        rows.append((f"DTW positives {Path(path).name}", gaps(states, pairs.i, pairs.j)))
    for ckpt in args.checkpoints:
        keys = bank_keys(ckpt)
        if len(keys) != len(states.agent):
            raise ValueError(f"{ckpt}: a bank of {len(keys)} frames, the dataset has {len(states.agent)}.")
        nn = nearest_in_other_episodes(keys, states.episode_index, queries)
        rows.append((f"1-NN of held-out frames, {ckpt}", gaps(states, queries, nn)))
    print(f"| {args.root} ({len(queries)} held-out frames) | " + " | ".join(GAPS) + " |")
    print("|---|" + "---:|" * len(GAPS))
    for name, g in rows:
        print(f"| {name} | " + " | ".join(f"{x:.1f}" for x in g) + " |")


if __name__ == "__main__":
    main()
