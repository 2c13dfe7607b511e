"""benchmarks/online_quality.py: its pair-quality numbers against a literal loop, and a --quick run."""

from __future__ import annotations

import importlib.util
import os
import re
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from aeon.distances import dtw_distance

from lerobot_class.pairs import action_windows, find_positive_pairs
from lerobot_class.pairs.online import OnlinePairs

ROOT = Path(__file__).resolve().parents[2]
SCRIPT = ROOT / "benchmarks" / "online_quality.py"


def load_benchmark():
    spec = importlib.util.spec_from_file_location("online_quality", SCRIPT)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def literal_quality(windows, pairs, online, batches):
    """Recall, precision and Pearson r by explicit loops, with aeon's DTW and dict/set lookups.

    aeon's and torch's DTW may differ in the last bit, and a sampled pair's own distance is one of the
    online CDF's steps: compare with a tolerance far below any gap between distinct distances.
    """
    tol = 1e-9
    exact = {(int(i), int(j)): float(w) for i, j, w in zip(pairs.i, pairs.j, pairs.weight, strict=True)}
    sorted_pos = list(online.positive_distances)
    tp = n_exact = n_online = 0
    xs, ys = [], []
    for rows in batches:
        for a in range(len(rows)):
            for b in range(a + 1, len(rows)):
                key = (min(rows[a], rows[b]), max(rows[a], rows[b]))
                d = dtw_distance(windows[rows[a]].T, windows[rows[b]].T)
                in_exact = key in exact and key[0] != key[1]
                in_online = d <= online.threshold + tol
                tp += in_exact and in_online
                n_exact += in_exact
                n_online += in_online
                if in_exact or in_online:
                    xs.append(exact[key] if in_exact else 0.0)
                    below = sum(1 for v in sorted_pos if v <= d + tol)
                    ys.append(1.0 - below / len(sorted_pos) if in_online else 0.0)
    mx, my = sum(xs) / len(xs), sum(ys) / len(ys)
    cov = sum((x - mx) * (y - my) for x, y in zip(xs, ys, strict=True))
    vx = sum((x - mx) ** 2 for x in xs)
    vy = sum((y - my) ** 2 for y in ys)
    return tp / n_exact, tp / n_online, cov / (vx * vy) ** 0.5, n_exact, n_online


@pytest.mark.parametrize("scale", [None, (0.5, 2.0)])
def test_batch_quality_matches_a_literal_loop(scale):
    bench = load_benchmark()
    rng = np.random.default_rng(3)
    episode_index = np.repeat(np.arange(4), [9, 7, 8, 6])
    actions = np.cumsum(rng.normal(size=(len(episode_index), 2)), axis=0) * 0.3
    horizon, quantile = 4, 0.1
    scale = None if scale is None else np.asarray(scale)
    windows = action_windows(actions, episode_index, horizon)  # unscaled: the benchmark applies the scale
    scaled = action_windows(actions, episode_index, horizon, scale)  # what the literal loop compares
    pairs = find_positive_pairs(actions, episode_index, horizon, quantile, scale=scale, engine="aeon")
    # A small sample: its threshold differs from the exact one, so recall and precision are not trivially 1.
    online = OnlinePairs.from_sample(
        actions, episode_index, horizon, quantile, scale=scale, sample_size=12, seed=1
    )
    assert online.threshold != pytest.approx(pairs.threshold)
    batches = [np.sort(rng.choice(len(windows), size=10, replace=False)) for _ in range(6)]

    got = bench.batch_quality(windows, bench.ExactSet(pairs), {12: online}, batches)[12]
    recall, precision, r, n_exact, n_online = literal_quality(scaled, pairs, online, batches)
    assert (got["n_exact"], got["n_online"]) == (n_exact, n_online)
    assert got["recall"] == pytest.approx(recall)
    assert got["precision"] == pytest.approx(precision)
    assert got["pearson"] == pytest.approx(r)

    # Over all pairs: the same measure with every pair i < j as the one "batch".
    everything = bench.all_pair_quality(windows, bench.ExactSet(pairs), {12: online})[12]
    all_rows = [np.arange(len(windows))]
    recall, precision, r, n_exact, n_online = literal_quality(scaled, pairs, online, all_rows)
    assert (everything["n_exact"], everything["n_online"]) == (n_exact, n_online) and n_exact == len(pairs)
    assert everything["recall"] == pytest.approx(recall)
    assert everything["precision"] == pytest.approx(precision)
    assert everything["pearson"] == pytest.approx(r)
    assert everything["recall"] < 1.0 or everything["precision"] < 1.0  # the case exercises a disagreement


@pytest.mark.slow
def test_quick_run_prints_a_table(tmp_path):
    out = tmp_path / "table.md"
    env = {**os.environ, "OMP_NUM_THREADS": "1", "MKL_NUM_THREADS": "1", "HF_HUB_OFFLINE": "1"}
    proc = subprocess.run(
        [sys.executable, str(SCRIPT), "--quick", f"--work-dir={tmp_path / 'work'}", f"--out={out}"],
        capture_output=True,
        text=True,
        cwd=ROOT,
        env=env,
        timeout=900,
    )
    assert proc.returncode == 0, proc.stderr[-3000:]
    table = out.read_text()
    rows = [line for line in table.splitlines() if re.match(r"^\| \d+ \|", line)]
    assert len(rows) == 4  # 2 sample sizes x (batches, all pairs)
    for row in rows:
        recall, precision = (float(c) for c in row.strip("|").split("|")[7:9])
        assert 0.0 <= recall <= 1.0 and 0.0 <= precision <= 1.0
    assert re.search(r"\| online \| \d\.\d{4} \|", table) and re.search(
        r"\| untrained \| \d\.\d{4} \|", table
    )
