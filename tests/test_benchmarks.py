"""The benchmark scripts run end to end on tiny configurations (their numbers are not asserted)."""

from __future__ import annotations

import csv
import json
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]


@pytest.mark.slow
def test_success_benchmark_tiny(tmp_path):
    """The whole protocol at a tiny size, on Push-T doubled by its mirror twins (`--mirror`): every method reads
    the doubled dataset, the oracle's bank holds the twins too, and the table says so."""
    out = tmp_path / "success"
    proc = subprocess.run([sys.executable, str(ROOT / "benchmarks" / "success.py"), "--tiny", "--mirror",
                           f"--out-dir={out}"], capture_output=True, text=True, timeout=1200)  # fmt: skip
    assert proc.returncode == 0, proc.stdout[-2000:] + proc.stderr[-4000:]
    rows = list(csv.DictReader((out / "results.csv").open()))
    assert {r["method"] for r in rows} == {"class_knn", "knn_random", "class_dp", "oracle"}
    assert all("mirror twins" in r["note"] for r in rows)
    info = json.loads((out / "datasets" / "pusht_mirror" / "meta" / "info.json").read_text())
    assert info["total_episodes"] == 4  # the tiny scale's 2 demonstrations and their twins
    for method in ("class_knn", "knn_random", "class_dp"):
        cfg = (
            out
            / "runs"
            / f"pusht-{method}-s0"
            / "checkpoints"
            / "last"
            / "pretrained_model"
            / "train_config.json"
        )
        assert json.loads(cfg.read_text())["dataset"]["repo_id"] == "local/bench_pusht_mirror", method
    (oracle,) = [r for r in rows if r["method"] == "oracle"]
    assert 0.0 <= float(oracle["success"]) <= 100.0 and 0.0 <= float(oracle["max_reward"]) <= 1.0
    # Every other row is what lerobot-eval itself wrote for that checkpoint (eval_info.json), not a made-up figure.
    for r in rows:
        if r["method"] == "oracle":
            continue
        run_dir = out / "runs" / f"{r['task']}-{r['method']}-s{r['seed']}"
        (eval_dir,) = [
            d for d in run_dir.glob("eval_*") if int(d.name.removeprefix("eval_")) == int(r["step"])
        ]
        overall = json.loads((eval_dir / "eval_info.json").read_text())["overall"]
        assert float(r["success"]) == pytest.approx(overall["pc_success"]), r
        assert float(r["max_reward"]) == pytest.approx(overall["avg_max_reward"]), r
    # The table's "success max" is the max over checkpoints, averaged over seeds, of those rows.
    knn = [r for r in rows if r["task"] == "pusht" and r["method"] == "class_knn"]
    seeds = {r["seed"] for r in knn}
    best = sum(max(float(r["success"]) for r in knn if r["seed"] == s) for s in seeds) / len(seeds)
    assert f"| pusht | class_knn | {best:.1f} |" in (out / "results.md").read_text()
    assert (out / "success_vs_step.png").stat().st_size > 0


@pytest.mark.slow
@pytest.mark.parametrize(
    "script,expected",
    [
        ("bank_build.py", ["| in-memory gather |", "Both banks are equal"]),
        ("inference.py", ["| 2,000 | exact |", "Diffusion Policy"]),
        ("pair_cache.py", ["speed-up", "recall"]),
        (
            "step_profile.py",
            [
                "| channels_last |",
                "| resnet_stages=3 (stride 16; another trunk) |",
                "| resnet_stages=2 (stride 8; the quickstart's trunk) |",
                "in convolution kernels",
            ],
        ),
        ("train_speed.py", ["| bf16+crop+CL |", "vs baseline", "NN is a positive"]),
    ],
)
def test_quick_benchmarks_write_their_table(script, expected, tmp_path):
    out = tmp_path / "table.md"
    proc = subprocess.run([sys.executable, str(ROOT / "benchmarks" / script), "--quick", f"--out={out}"],
                          capture_output=True, text=True, timeout=600)  # fmt: skip
    assert proc.returncode == 0, proc.stderr[-4000:]
    text = out.read_text()
    assert all(e in text for e in expected)
