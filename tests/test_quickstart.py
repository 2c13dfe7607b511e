"""`lerobot-class quickstart` (the README's main job) runs end to end on a tiny size and reports what
lerobot-eval measured for CLASS and for the untrained-encoder baseline."""

from __future__ import annotations

import json
import subprocess
import sys
import tempfile
from pathlib import Path

import pytest

pytest.importorskip("gymnasium_robotics")


@pytest.mark.slow
def test_quickstart_tiny(tmp_path):
    out = tmp_path / "qs"
    cmd = [sys.executable, "-m", "lerobot_class.cli", "quickstart", f"--output_dir={out}", "--dataset.num_episodes=3",
           "--steps=2", "--eval.n_episodes=1"]  # fmt: skip
    temp = Path(tempfile.gettempdir())  # this worker's own (conftest): no other test writes there meanwhile
    before = set(temp.glob("tmp*.json"))
    proc = subprocess.run(cmd, capture_output=True, text=True, timeout=1500)
    assert proc.returncode == 0, proc.stdout[-2000:] + proc.stderr[-4000:]
    # LeRobot's checkpoint loads leave a tmp*.json each: the quickstart's commands keep theirs in folders it removes.
    assert set(temp.glob("tmp*.json")) == before, sorted(set(temp.glob("tmp*.json")) - before)
    result = json.loads((out / "quickstart_result.json").read_text())
    assert result["task"] == "fetch_push"
    for method in ("class_knn", "knn_random"):
        info = json.loads((out / f"{method}_eval" / "eval_info.json").read_text())["overall"]
        assert result[method]["success_rate"] == info["pc_success"] and info["n_episodes"] == 1
    # The summary printed last is the same figures, and the CLASS run carries its held-out metric.
    assert f'"class_knn_success_%": {result["class_knn"]["success_rate"]}' in proc.stdout
    heldout = result["class_knn"]["heldout_retrieval"]
    assert heldout["trained"]["n_queries"] > 0 and heldout["untrained"]["chunk_mae"] > 0
