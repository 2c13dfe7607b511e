"""The benchmark scripts run end to end on tiny configurations (their numbers are not asserted)."""

from __future__ import annotations

import csv
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]


@pytest.mark.slow
def test_success_benchmark_tiny(tmp_path):
    out = tmp_path / "success"
    proc = subprocess.run([sys.executable, str(ROOT / "benchmarks" / "success.py"), "--tiny", f"--out-dir={out}"],
                          capture_output=True, text=True, timeout=1200)  # fmt: skip
    assert proc.returncode == 0, proc.stdout[-2000:] + proc.stderr[-4000:]
    rows = list(csv.DictReader((out / "results.csv").open()))
    assert {r["method"] for r in rows} == {"class_knn", "knn_random", "class_dp"}
    assert all(0.0 <= float(r["success"]) <= 100.0 for r in rows)
    assert "| pusht | class_knn |" in (out / "results.md").read_text()
    assert (out / "success_vs_step.png").stat().st_size > 0


@pytest.mark.slow
@pytest.mark.parametrize(
    "script,expected",
    [("inference.py", ["| 2,000 | exact |", "Diffusion Policy"]), ("pair_cache.py", ["speed-up", "recall"])],
)
def test_quick_benchmarks_write_their_table(script, expected, tmp_path):
    out = tmp_path / "table.md"
    proc = subprocess.run([sys.executable, str(ROOT / "benchmarks" / script), "--quick", f"--out={out}"],
                          capture_output=True, text=True, timeout=600)  # fmt: skip
    assert proc.returncode == 0, proc.stderr[-4000:]
    text = out.read_text()
    assert all(e in text for e in expected)
