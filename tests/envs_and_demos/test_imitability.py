"""The imitability benchmark: its oracle acts through class_knn's own retrieval, on a real recording."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch

ROOT = Path(__file__).resolve().parents[2]

pytest.importorskip("gym_pusht")
import imitability  # noqa: E402

from lerobot_class import retrieval  # noqa: E402


def test_oracle_uses_the_policy_retrieval_and_equals_a_literal_knn() -> None:
    assert imitability.knn_action_chunk is retrieval.knn_action_chunk
    task = imitability.make_task("pusht", "feedback")
    demos = imitability.record_demos(task, 1, dart=0.0, seed=2)
    assert len(demos.keys) == 1 and demos.expert_success == 1.0
    bank = imitability.OracleBank.build(demos, chunk=16)
    states, actions = np.concatenate(demos.keys), demos.actions[0]
    query = states[7] + np.array([3.0, -2.0, 1.0, 0.0, 0.0, 0.0])
    got = bank.act(query, k=5, tau=0.01)

    # Literal: min-max to [-1, 1], each dimension onto a circle, cosine, top-5, softmax(sim / tau) of chunks.
    lo, hi = states.min(0), states.max(0)
    span = np.where(hi - lo > 1e-12, hi - lo, 1.0)

    def circle(x):
        z = np.clip(2 * (x - lo) / span - 1, -1.5, 1.5) * np.pi / 2
        return np.concatenate([np.cos(z), np.sin(z)])

    keys = np.stack([circle(s) for s in states])
    q = circle(query)
    sims = keys @ q / (np.linalg.norm(keys, axis=1) * np.linalg.norm(q))
    top = np.argsort(-sims, kind="stable")[:5]
    w = np.exp((sims[top] - sims[top].max()) / 0.01)
    w /= w.sum()
    chunks = np.stack([actions[np.minimum(np.arange(i, i + 16), len(actions) - 1)] for i in top])
    np.testing.assert_allclose(got, np.einsum("k,kta->ta", w, chunks), rtol=1e-9, atol=1e-6)
    assert torch.is_tensor(bank.keys) and bank.keys.shape == (len(states), 12)


@pytest.mark.parametrize("mode", ["agent", "block"])
def test_relative_chunks_start_from_the_query_agent(mode: str) -> None:
    """Chunks stored relative to the frame's agent (and block angle) are replayed from the query's agent."""
    task = imitability.make_task("pusht", "smooth")
    demos = imitability.record_demos(task, 1, dart=0.0, seed=2)
    bank = imitability.OracleBank.build(demos, chunk=16, frame=task.chunk_frame(mode))
    states, actions = np.concatenate(demos.keys), demos.actions[0]
    query = states[7] + np.array([2.0, -1.0, 0.0, 0.0, 0.0, 0.0])  # the agent moved, same block pose
    q = imitability.circle_keys(query[None], bank.key_lo, bank.key_span)  # the keys the first test checks
    nearest = int(np.argmax(bank.keys.numpy() @ q[0]))
    chunk = actions[np.minimum(np.arange(nearest, nearest + 16), len(actions) - 1)]
    angle_q, angle_n = np.arctan2(query[5], query[4]), np.arctan2(states[nearest][5], states[nearest][4])
    turn = angle_q - angle_n if mode == "block" else 0.0
    rot = np.array([[np.cos(turn), -np.sin(turn)], [np.sin(turn), np.cos(turn)]])
    expected = query[:2] + (chunk - states[nearest][:2]) @ rot.T
    np.testing.assert_allclose(bank.act(query, k=1, tau=0.01), expected, atol=1e-6)


def test_dart_labels_are_clean_and_execution_is_noisy() -> None:
    """DART: the recorded label is the expert's action in the visited state, the executed one is perturbed."""
    task = imitability.make_task("pusht", "feedback")
    clean = imitability.record_demos(task, 1, dart=0.0, seed=3, max_tries=1)
    noisy = imitability.record_demos(task, 1, dart=8.0, seed=3, max_tries=1)
    if not noisy.keys:
        pytest.skip("the noisy episode failed; nothing to compare")
    assert not np.allclose(clean.keys[0][5], noisy.keys[0][5])  # the noise moved the states
    from lerobot_class.demos.pusht_feedback import PushTFeedbackExpert

    state = noisy.keys[0][10]
    label = PushTFeedbackExpert().target(state[:2], np.array([*state[2:4], np.arctan2(state[5], state[4])]))
    np.testing.assert_allclose(noisy.actions[0][10], label, atol=1e-6)


@pytest.mark.slow
def test_quick_run_prints_one_row_per_task() -> None:
    proc = subprocess.run(
        [sys.executable, str(ROOT / "benchmarks" / "imitability.py"), "--quick", "--tasks", "pusht,aloha_transfer_cube"],
        capture_output=True, text=True, timeout=900,
    )  # fmt: skip
    assert proc.returncode == 0, proc.stderr[-3000:]
    rows = [
        line for line in proc.stdout.splitlines() if line.startswith("| pusht") or line.startswith("| aloha")
    ]
    assert len(rows) == 4, proc.stdout  # pusht smooth, feedback and planner; aloha
    cells = [[c.strip() for c in row.strip("|").split("|")] for row in rows]
    assert all(c[1] == "2" for c in cells)  # two demonstrations each
    assert cells[-1][0] == "aloha_transfer_cube" and cells[-1][3] == "100%"  # its open-loop plan never fails


def test_pose_error_key_is_the_smooth_experts_error_and_the_agent_in_the_block_frame() -> None:
    """`--key error`: (goal - centroid in body axes, ANGLE_PX x angle error, agent in the block's frame)."""
    from lerobot_class.demos.pusht_feedback import read_pusht_state
    from lerobot_class.demos.pusht_smooth import body_error

    task = imitability.make_task("pusht", "smooth", "error")
    rows, expected = [], []
    for seed in (0, 5, 9):
        task.reset(seed)
        for _ in range(3):
            task.step(task.expert_action())
        agent, pose = read_pusht_state(task.env)
        e_t, e_r = body_error(pose)  # the expert's own (scalar) computation
        c, s = np.cos(pose[2]), np.sin(pose[2])
        d = agent - pose[:2]
        rows.append(task._key())
        expected.append([*e_t, imitability.ANGLE_PX * e_r, c * d[0] + s * d[1], -s * d[0] + c * d[1]])
    np.testing.assert_allclose(task.features(np.stack(rows)), np.array(expected), atol=1e-9)


def test_length_scale_keys_retrieve_by_pixel_distance() -> None:
    """With one length scale, class_knn's cosine equals mean cos(dx / L), and the 1-NN is the nearest in px."""
    task = imitability.make_task("pusht", "smooth", "error")
    demos = imitability.record_demos(task, 2, dart=0.0, seed=2)
    length = 150.0
    bank = imitability.OracleBank.build(
        demos, chunk=16, frame=task.chunk_frame("block"), features=task.features, length_scale=length
    )
    states = np.concatenate(demos.keys)
    x = task.features(states)
    query = states[11] + np.array([4.0, -3.0, 0.0, 0.0, 2.0, 1.0])
    q = task.features(query[None])[0]
    sims = bank.keys.numpy() @ bank.embed(query[None])[0] / x.shape[1]
    np.testing.assert_allclose(sims, np.cos((x - q) / length).mean(1), atol=1e-12)
    nearest = int(np.argmin(((x - q) ** 2).sum(1)))
    assert int(np.argmax(sims)) == nearest
    # The chunk that comes back is that neighbour's, replayed from the query's agent in the query's block frame.
    origin, rot = task.chunk_frame("block")(np.stack([states[nearest], query]))
    actions = np.concatenate(demos.actions)
    episode_end = len(demos.actions[0]) if nearest < len(demos.actions[0]) else len(actions)
    chunk = actions[np.minimum(np.arange(nearest, nearest + 16), episode_end - 1)]
    expected = origin[1] + (chunk - origin[0]) @ rot[0] @ rot[1].T
    np.testing.assert_allclose(bank.act(query, k=1, tau=0.01), expected, atol=1e-6)


def test_fetch_relative_key_is_the_expert_offsets_and_ignores_where_on_the_table() -> None:
    """`--tasks fetch_push --key relative`: block - gripper (xyz) and goal - block (xy), read from the simulator;
    a query translated as a whole retrieves what the untranslated one does (the absolute key loses it)."""
    pytest.importorskip("gymnasium_robotics")
    task = imitability.make_task("fetch_push", key="relative")
    demos = imitability.record_demos(task, 2, dart=0.0, seed=0)
    states = np.concatenate(demos.keys)
    raw = task.env.unwrapped
    obs = raw._get_obs()  # the last recorded episode's final state, as the simulator holds it
    grip, block, goal = obs["observation"][0:3], obs["observation"][3:6], raw.goal
    np.testing.assert_allclose(
        task.features(task._key(obs)[None])[0], [*(block - grip), *(goal[:2] - block[:2])], atol=1e-12
    )

    relative = imitability.OracleBank.build(demos, chunk=16, features=task.features)
    i = 5
    shifted = states[i] + np.tile([0.15, -0.15, 0.0], 3)[:8]  # gripper, block and goal moved together
    chunk = demos.actions[0][np.minimum(np.arange(i, i + 16), len(demos.actions[0]) - 1)]
    np.testing.assert_allclose(relative.act(states[i], k=1, tau=0.01), chunk, atol=1e-6)  # itself
    np.testing.assert_allclose(relative.act(shifted, k=1, tau=0.01), chunk, atol=1e-6)
    absolute = imitability.OracleBank.build(demos, chunk=16)  # the same query under the absolute key
    assert int(np.argmax(absolute.keys.numpy() @ absolute.embed(shifted[None])[0])) != i
    with pytest.raises(ValueError, match="absolute or relative"):
        imitability.make_task("fetch_push", key="error")
