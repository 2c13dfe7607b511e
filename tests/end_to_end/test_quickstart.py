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
           "--steps=2", "--eval.n_episodes=1", "--head=mlp", "--head_steps=2"]  # fmt: skip
    temp = Path(tempfile.gettempdir())  # this worker's own (conftest): no other test writes there meanwhile
    before = set(temp.glob("tmp*.json"))
    proc = subprocess.run(cmd, capture_output=True, text=True, timeout=1500)
    assert proc.returncode == 0, proc.stdout[-2000:] + proc.stderr[-4000:]
    # LeRobot's checkpoint loads leave a tmp*.json each: the quickstart's commands keep theirs in folders it removes.
    assert set(temp.glob("tmp*.json")) == before, sorted(set(temp.glob("tmp*.json")) - before)
    result = json.loads((out / "quickstart_result.json").read_text())
    assert result["task"] == "fetch_push"
    for method in ("class_knn", "knn_random", "class_mlp"):
        info = json.loads((out / f"{method}_eval" / "eval_info.json").read_text())["overall"]
        assert result[method]["success_rate"] == info["pc_success"] and info["n_episodes"] == 1
    # --head=mlp: class_mlp trained on the CLASS checkpoint's (frozen) encoder, and its rate in the summary
    mlp_cfg = json.loads(
        (out / "class_mlp" / "checkpoints" / "last" / "pretrained_model" / "config.json").read_text()
    )
    assert mlp_cfg["type"] == "class_mlp" and mlp_cfg["freeze_encoder"] is True
    train_cfg = out / "class_mlp" / "checkpoints" / "last" / "pretrained_model" / "train_config.json"
    assert json.loads(train_cfg.read_text())["steps"] == 2  # --head_steps reached lerobot-train
    assert mlp_cfg["resnet_stages"] == 2 and mlp_cfg["projection_dim"] == 64  # the CLASS encoder's spec
    assert f'"class_mlp_success_%": {result["class_mlp"]["success_rate"]}' in proc.stdout
    # The summary printed last is the same figures, and the CLASS run carries its held-out metric.
    assert f'"class_knn_success_%": {result["class_knn"]["success_rate"]}' in proc.stdout
    heldout = result["class_knn"]["heldout_retrieval"]
    assert heldout["trained"]["n_queries"] > 0 and heldout["untrained"]["chunk_mae"] > 0


def test_quickstart_variant_records_and_evaluates_in_the_variant(tmp_path, monkeypatch):
    """`--variant=dyn_cam` records in Dyn-Cam and evaluates in its env with the fixed preset's recipe. The stages
    themselves are the real ones (the test above, test_e2e's fetch_push_dyn_cam); here, what each is handed. An
    unknown variant is named with the valid ones."""
    from types import SimpleNamespace

    from lerobot_class import quickstart as qs
    from lerobot_class.demos import record as record_module

    calls = {}

    def fake_record(task, **kwargs):
        calls["record"] = (task, kwargs)
        return SimpleNamespace(recorded=kwargs["num_episodes"], dropped=0)

    def fake_train(name, **kwargs):
        calls["train"] = kwargs
        return tmp_path

    def fake_eval(checkpoint, eval_dir, preset, *args, **kwargs):
        calls["eval"] = preset
        return {"success_rate": 0.0, "videos": [], "checkpoint": str(checkpoint)}

    monkeypatch.setattr(record_module, "record", fake_record)
    monkeypatch.setattr(qs, "train", fake_train)
    monkeypatch.setattr(qs, "eval_report", fake_eval)
    result = qs.quickstart(output_dir=tmp_path, variant="dyn_cam", baseline=False)
    task, kwargs = calls["record"]
    assert task == "fetch_push" and kwargs["variant"] == "dyn_cam" and result["variant"] == "dyn_cam"
    assert "dyn_cam" in str(kwargs["root"])  # never resumed into a fixed-camera recording's folder
    assert calls["eval"].env_args[0] == "--env.type=fetch_push_dyn_cam"
    assert calls["train"]["preset"].policy_args == qs.PRESETS["fetch_push"].policy_args  # the fixed recipe
    with pytest.raises(ValueError, match=r"valid variants: \['dyn_cam'\]"):
        qs.quickstart(output_dir=tmp_path, variant="rand_color")
