"""The benchmark scripts run end to end on tiny configurations (their numbers are not asserted)."""

from __future__ import annotations

import csv
import dataclasses
import importlib.util
import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[2]


@dataclasses.dataclass
class _Policy:
    resnet_stages: int = 4


@dataclasses.dataclass
class _Train:  # a nested config parsed as lerobot-train's is (draccus)
    policy: _Policy = dataclasses.field(default_factory=_Policy)


def _success_module():
    spec = importlib.util.spec_from_file_location("success", ROOT / "benchmarks" / "success.py")
    module = importlib.util.module_from_spec(spec)
    sys.modules["success"] = module  # its dataclasses resolve their module by name
    spec.loader.exec_module(module)
    return module


def test_success_flags_reach_recording_training_and_eval():
    """The scale's Aloha render reaches the recorder and lerobot-eval alike (`--render` picks another); a family's
    overrides apply to that family only and yield to the command line; a `--knn-flag` comes after the scale's
    own flag, and LeRobot's parser (draccus) keeps the last of two, so it overrides the scale's."""
    import draccus

    success = _success_module()

    def scale_of(*argv: str):
        scale = success.scale_from_args(
            success.build_parser().parse_args(["--scale=cpu", "--tasks", "aloha", *argv])
        )
        return scale.for_family("aloha")

    flat = scale_of()  # the cpu scale renders Aloha flat, for 3000 steps
    assert flat.render["aloha"] == {"shadow_size": 0, "multisamples": 0}  # what dataset_for records with
    assert (flat.steps, flat.evals, scale_of("--steps=10").steps, scale_of("--evals=3").evals) == (
        3000,
        1,
        10,
        3,
    )
    flags = success.env_flags("aloha", flat)
    for flag in ("--env.type=aloha_fast", "--env.observation_height=120", "--env.shadow_size=0",
                 "--env.multisamples=0"):  # fmt: skip
        assert flag in flags
    stock = scale_of("--render=stock")
    assert not any("shadow" in f or "multisamples" in f for f in success.env_flags("aloha", stock))
    pusht = success.scale_from_args(success.build_parser().parse_args(["--scale=cpu"])).for_family("pusht")
    assert (pusht.steps, pusht.evals, pusht.batch_size) == (6000, 2, 128)  # Push-T's own, evals the scale's
    for method in ("class_knn", "knn_random"):  # the untrained baseline acts with the same trunk
        train = success.train_args(method, "pusht", pusht, 0, "local/x", Path("x"), Path("run"), None, "null")
        assert {"--policy.pair_memory_size=4096", "--policy.resnet_stages=3"} <= set(train), method
    scale = scale_of("--knn-flag=--policy.resnet_stages=3")
    for method in ("class_knn", "knn_random"):
        train = success.train_args(method, "aloha", scale, 0, "local/x", Path("x"), Path("run"), None, "null")
        stages = [a for a in train if a.startswith("--policy.resnet_stages=")]
        assert stages == ["--policy.resnet_stages=2", "--policy.resnet_stages=3"], method
        assert f"--steps={3000 if method == 'class_knn' else 1}" in train
    assert draccus.parse(config_class=_Train, args=stages).policy.resnet_stages == 3


def test_success_commands_leave_no_temp_files(tmp_path, monkeypatch):
    """Each command success.py runs gets a temp folder that goes when it ends: LeRobot 0.6 leaves a `tmp*.json`
    behind every checkpoint load (a Push-T table's evaluations left them in /tmp before). The command here
    leaves one the way LeRobot does; a failing command names itself and its log."""
    import tempfile

    success = _success_module()
    temp = Path(tempfile.gettempdir())
    before = set(temp.glob("tmp*.json"))
    log = tmp_path / "commands.log"
    leave = "import tempfile; print(tempfile.NamedTemporaryFile(suffix='.json', delete=False).name)"
    success.run([sys.executable, "-c", leave], log)
    left = Path(log.read_text().strip())
    assert left.name.startswith("tmp") and left.suffix == ".json" and left.parent != temp
    assert not left.parent.exists()
    assert set(temp.glob("tmp*.json")) == before
    with pytest.raises(RuntimeError, match=r"exited with 3; its output is in .*commands\.log"):
        success.run([sys.executable, "-c", "raise SystemExit(3)"], log)
    # The commands run offline unless the caller says otherwise, and this process's own environment stays as it was.
    monkeypatch.delenv("HF_HUB_OFFLINE", raising=False)
    offline = tmp_path / "offline.log"
    success.run([sys.executable, "-c", "import os; print(os.environ['HF_HUB_OFFLINE'])"], offline)
    assert offline.read_text().strip() == "1" and "HF_HUB_OFFLINE" not in os.environ


def test_success_setting_runs_each_task_as_its_variant():
    success = _success_module()

    def tasks(*argv):
        return success.scale_from_args(success.build_parser().parse_args(["--scale=cpu", *argv])).tasks

    assert tasks("--tasks", "aloha", "pusht", "--setting", "heterogeneous") == (
        "aloha_dyn_cam",
        "pusht_rand_color",
    )
    assert tasks("--tasks", "fetch_push", "--setting", "both") == ("fetch_push", "fetch_push_dyn_cam")
    assert tasks("--tasks", "aloha") == ("aloha",)
    with pytest.raises(SystemExit, match="takes the fixed tasks"):
        tasks("--tasks", "aloha_dyn_cam", "--setting", "heterogeneous")
    # FetchPush's cpu recipe is the quickstart's, fixed and Dyn-Cam alike (the variant only changes the pixels).
    scale = success.scale_from_args(
        success.build_parser().parse_args(["--scale=cpu", "--tasks", "fetch_push"])
    )
    fixed = success.train_args(
        "class_knn", "fetch_push", scale.for_family("fetch_push"), 0, "r", ROOT, ROOT, None, "null"
    )
    dyn = success.train_args(
        "class_knn", "fetch_push_dyn_cam", scale.for_family("fetch_push"), 0, "r", ROOT, ROOT, None, "null"
    )
    assert "--steps=1200" in fixed and "--batch_size=32" in fixed and "--policy.pair_quantile=0.05" in fixed
    assert [a for a in fixed if "tau_nn" not in a] == [a for a in dyn if "tau_nn" not in a]
    assert success.env_flags("fetch_push_dyn_cam", scale) == ["--env.type=fetch_push_dyn_cam"]


def test_success_parametric_rows_share_head_steps_and_the_scratch_twin_has_class_knn_architecture():
    """class_mlp / mlp / dp train for the scale's head steps (5x for the `_5x` rows); mlp builds class_knn's encoder
    architecture (the scale's encoder flags, not its acting ones) from random init; class_mlp takes the encoder."""
    success = _success_module()
    scale = success.scale_from_args(success.build_parser().parse_args(["--scale=cpu", "--tasks", "aloha"]))
    scale = dataclasses.replace(scale.for_family("aloha"), dp_steps=40)
    args = {m: success.train_args(m, "aloha", scale, 0, "r", ROOT, ROOT, Path("enc"), "null")
            for m in ("class_mlp", "mlp", "mlp_5x", "dp", "dp_5x", "class_dp")}  # fmt: skip
    for method, expected in (("class_mlp", 40), ("mlp", 40), ("dp", 40), ("class_dp", 40), ("mlp_5x", 200),
                             ("dp_5x", 200)):  # fmt: skip
        assert f"--steps={expected}" in args[method], method
    assert "--policy.encoder_path=enc" in args["class_mlp"] and "--policy.type=class_mlp" in args["class_mlp"]
    mlp = args["mlp"]
    assert not any(a.startswith("--policy.encoder_path") for a in mlp)
    assert "--policy.resnet_stages=2" in mlp and "--policy.resize_shape=[72,96]" in mlp
    assert "--policy.use_state_in_keys=false" not in mlp  # an acting flag of class_knn, not an encoder field
    assert "--policy.type=diffusion" in args["dp_5x"]


@pytest.mark.slow
def test_success_benchmark_tiny_heterogeneous(tmp_path):
    """`--setting heterogeneous` end to end at the tiny size: recorded in Rand-Color, evaluated in its env."""
    out = tmp_path / "success"
    proc = subprocess.run([sys.executable, str(ROOT / "benchmarks" / "success.py"), "--tiny", "--setting",
                           "heterogeneous", "--methods", "class_knn", "class_mlp", "oracle", f"--out-dir={out}"],
                          capture_output=True, text=True, timeout=1200)  # fmt: skip
    assert proc.returncode == 0, proc.stdout[-2000:] + proc.stderr[-4000:]
    rows = list(csv.DictReader((out / "results.csv").open()))
    assert {(r["task"], r["method"]) for r in rows} == {
        ("pusht_rand_color", "class_knn"),
        ("pusht_rand_color", "class_mlp"),
        ("pusht_rand_color", "class_mlp_knn"),
        ("pusht_rand_color", "oracle"),
    }
    # The parametric head starts from this run's CLASS encoder, and its kNN row from the head's fine-tuned one.
    runs = out / "runs"
    head = json.loads(
        (runs / "pusht_rand_color-class_mlp-s0/checkpoints/last/pretrained_model/config.json").read_text()
    )
    assert head["type"] == "class_mlp" and head["encoder_path"] == str(
        runs / "pusht_rand_color-class_knn-s0/encoder"
    )
    knn = json.loads(
        (runs / "pusht_rand_color-class_mlp_knn-s0/checkpoints/last/pretrained_model/config.json").read_text()
    )
    assert knn["type"] == "class_knn" and knn["optimizer_lr"] == 0
    assert knn["encoder_path"] == str(
        runs / "pusht_rand_color-class_mlp-s0/checkpoints/000002/pretrained_model"
    )
    by_method = {r["method"]: r for r in rows}
    assert float(by_method["class_mlp"]["train_min"]) > float(by_method["class_knn"]["train_min"]) > 0
    assert "2 head steps" in by_method["class_mlp"]["note"]
    sidecar = json.loads((out / "datasets" / "pusht_rand_color" / "meta" / "class_record.json").read_text())
    assert sidecar["variant"] == "rand_color"
    (eval_dir,) = (out / "runs" / "pusht_rand_color-class_knn-s0").glob("eval_*")
    info = json.loads((eval_dir / "eval_info.json").read_text())
    assert list(info["per_group"]) == ["pusht_rand_color"]  # lerobot-eval ran the variant's env
    assert info["overall"]["n_episodes"] == 1


@pytest.mark.slow
def test_success_benchmark_tiny(tmp_path):
    """The whole protocol at a tiny size, on Push-T doubled by its mirror twins (`--mirror`): every method reads
    the doubled dataset, the oracle's bank holds the twins too, and the table says so. knn_random's kind of run
    (a kNN at learning rate 0) is the tiny heterogeneous run's class_mlp_knn row."""
    out = tmp_path / "success"
    proc = subprocess.run([sys.executable, str(ROOT / "benchmarks" / "success.py"), "--tiny", "--mirror",
                           "--methods", "class_knn", "class_dp", "oracle", f"--out-dir={out}"],
                          capture_output=True, text=True, timeout=1200)  # fmt: skip
    assert proc.returncode == 0, proc.stdout[-2000:] + proc.stderr[-4000:]
    rows = list(csv.DictReader((out / "results.csv").open()))
    assert {r["method"] for r in rows} == {"class_knn", "class_dp", "oracle"}
    assert all("mirror twins" in r["note"] for r in rows)
    info = json.loads((out / "datasets" / "pusht_mirror" / "meta" / "info.json").read_text())
    assert info["total_episodes"] == 4  # the tiny scale's 2 demonstrations and their twins
    for method in ("class_knn", "class_dp"):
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
        ("fetch_render.py", ["| no anti-aliasing (multisamples=0) |", "states identical step for step"]),
        ("first_build.py", ["same pairs: True", "| before |", "| now |"]),
        ("latency.py", ["| class_knn | exact | 2,500 |", "| class_knn | faiss | 10,000 |", "| diffusion |"]),
        ("pair_cache.py", ["speed-up", "recall"]),
        (
            "record_speed.py",
            ["| fetch_push | 2 |", "| pusht | 2 |", "| aloha_transfer_cube | 2 |", "x | True |"],
        ),
        (
            "step_profile.py",
            [
                "| channels_last |",
                "| resnet_stages=3 (stride 16; another trunk) |",
                "| resnet_stages=2 (stride 8; the quickstart's trunk) |",
                "in convolution kernels",
            ],
        ),
        ("train_speed.py", ["| bf16+crop+CL |", "vs baseline", "interleaved", "NN is a positive"]),
    ],
)
def test_quick_benchmarks_write_their_table(script, expected, tmp_path):
    out = tmp_path / "table.md"
    proc = subprocess.run([sys.executable, str(ROOT / "benchmarks" / script), "--quick", f"--out={out}"],
                          capture_output=True, text=True, timeout=600)  # fmt: skip
    assert proc.returncode == 0, proc.stderr[-4000:]
    text = out.read_text()
    assert all(e in text for e in expected)
