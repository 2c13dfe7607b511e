"""`lerobot-class`: LeRobot-style dotted flags parsed by draccus, every flag documented, bad values named."""

from __future__ import annotations

import dataclasses
import re

import pytest

from lerobot_class import cli


def _leaf_flags(cls: type, prefix: str = "") -> list[str]:
    flags = []
    for f in dataclasses.fields(cls):
        if dataclasses.is_dataclass(f.type if isinstance(f.type, type) else None):
            flags += _leaf_flags(f.type, f"{prefix}{f.name}.")
        elif isinstance(f.default_factory, type) and dataclasses.is_dataclass(f.default_factory):
            flags += _leaf_flags(f.default_factory, f"{prefix}{f.name}.")
        else:
            flags.append(f"--{prefix}{f.name}")
    return flags


@pytest.mark.parametrize("command", list(cli.COMMANDS))
def test_help_lists_every_flag_with_its_doc(command, capsys):
    with pytest.raises(SystemExit) as exit_info:
        cli.parse([command, "--help"])
    assert exit_info.value.code == 0
    text = capsys.readouterr().out
    flags = _leaf_flags(cli.COMMANDS[command][0])
    assert len(flags) >= 4
    body = text[text.index("options:") :]
    for flag in flags:
        # the flag's entry: from the flag to the next flag; it must carry a sentence and the default
        match = re.search(rf"\n\s+{re.escape(flag)} [^\n]*\n?(.*?)(?=\n\s+--|\n\n|\Z)", body, re.S)
        assert match, (command, flag)
        entry = match.group(0)
        assert "(default:" in entry and re.search(r"[A-Za-z]{4,}.*[A-Za-z]{4,}", entry.split(flag, 1)[1]), (
            entry
        )


def test_one_spelling_per_concept():
    """The dataset is `--dataset.*` everywhere, checkpoints `--policy.path`, outputs `--output_dir`, and the pair
    settings as on lerobot-train (`--policy.pair_quantile`, ...)."""
    flags = {name: set(_leaf_flags(cls)) for name, (cls, _) in cli.COMMANDS.items()}
    for name in ("record", "pairs", "bank"):
        assert {"--dataset.repo_id", "--dataset.root"} <= flags[name], name
    assert "--policy.path" in flags["bank"] and "--policy.path" in flags["export"]
    assert all("--output_dir" in flags[name] for name in ("bank", "export", "quickstart"))
    from lerobot_class import ClassKnnConfig

    policy_fields = {f.name for f in dataclasses.fields(ClassKnnConfig)}
    pair_flags = {f.removeprefix("--policy.") for f in flags["pairs"] if f.startswith("--policy.")}
    assert pair_flags <= policy_fields
    everything = set().union(*flags.values())
    assert not [f for f in everything if "-" in f.removeprefix("--")]  # no --dashed-names beside dotted ones


def test_flags_parse_into_the_config():
    run, cfg = cli.parse(["pairs", "--dataset.repo_id=local/x", "--policy.pair_quantile=0.1", "--policy.dtw_scale=[1,0.5]",
                          "--num_shards=3", "--merge=true"])  # fmt: skip
    assert run is cli.run_pairs
    assert (cfg.dataset.repo_id, cfg.policy.pair_quantile, cfg.policy.dtw_scale) == (
        "local/x",
        0.1,
        [1.0, 0.5],
    )
    assert (cfg.num_shards, cfg.merge, cfg.check) == (3, True, False)
    _, cfg = cli.parse(["quickstart", "--dataset.num_episodes=3", "--eval.n_episodes=2", "--baseline=false"])
    assert (cfg.dataset.num_episodes, cfg.eval.n_episodes, cfg.baseline) == (3, 2, False)


@pytest.mark.parametrize(
    ("argv", "message"),
    [
        (["nonsense"], "Unknown command 'nonsense'; valid commands: record, mirror, pairs"),
        (["record", "--image_size=[0,160]"], "--image_size must be"),
        (["pairs", "--num_shards=many"], "num_shards"),
        (["export"], "--policy.path is required"),
        (["bank", "--dataset.root=/nowhere"], "--dataset.repo_id is required"),
    ],
)
def test_bad_flags_are_named(argv, message):
    with pytest.raises(SystemExit, match=re.escape(message)):
        cli.main(argv)


@pytest.mark.parametrize("entry", ["cli", "library"])
def test_record_renders_headless_without_a_gl_backend_set(tmp_path, entry):
    """Recording a MuJoCo task works with MUJOCO_GL unset (EGL, not a display), from `lerobot-class record`
    and from `record()` called in-process (as benchmarks/success.py and the quickstart do)."""
    import json
    import os
    import subprocess
    import sys

    env = {k: v for k, v in os.environ.items() if k != "MUJOCO_GL"}
    env["HF_HUB_OFFLINE"] = "1"
    root = tmp_path / "aloha"
    if entry == "cli":
        cmd = [sys.executable, "-m", "lerobot_class.cli", "record", "--task=aloha_transfer_cube", "--driver=random",
               "--dataset.repo_id=local/aloha", f"--dataset.root={root}", "--dataset.num_episodes=1",
               "--max_steps=3", "--image_size=[48,64]", "--video=false"]  # fmt: skip
    else:
        cmd = [sys.executable, "-c", "from lerobot_class.demos.record import record; "
               f"record('aloha_transfer_cube', root={str(root)!r}, repo_id='local/aloha', num_episodes=1, "
               "driver='random', max_steps=3, image_size=(48, 64), video=False, progress=False)"]  # fmt: skip
    proc = subprocess.run(cmd, capture_output=True, text=True, env=env, timeout=300)
    assert proc.returncode == 0, proc.stderr[-3000:]
    assert json.loads((root / "meta" / "info.json").read_text())["total_frames"] == 3
    # The env renders on the recorder's own thread: its GL context must be freed there, not at exit.
    assert "Exception ignored" not in proc.stderr, proc.stderr[-3000:]
