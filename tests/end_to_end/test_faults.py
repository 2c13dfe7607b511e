"""Crash safety: real processes killed with SIGKILL mid-write, torn recordings resumed, and a fast subset of
benchmarks/faults.py (real `lerobot-class` subprocesses killed at random moments, then re-run)."""

from __future__ import annotations

import hashlib
import importlib.util
import json
import multiprocessing
import os
import shutil
import signal
import socket
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from lerobot_class import atomic

ROOT = Path(__file__).resolve().parents[2]


def _payload(version: int, size: int = 1 << 20) -> bytes:
    body = np.random.default_rng(version).bytes(size)
    return hashlib.sha256(body).hexdigest().encode() + b"\n" + body


def _valid(data: bytes) -> bool:
    digest, _, body = data.partition(b"\n")
    return hashlib.sha256(body).hexdigest().encode() == digest


def _write_files_forever(path: str) -> None:
    for version in range(1_000_000):
        atomic.write_bytes(path, _payload(version))


def _write_folders_forever(path: str) -> None:
    for version in range(1_000_000):
        with atomic.atomic_folder(path) as tmp:
            for name in ("a.bin", "b.bin", "c.json"):
                (tmp / name).write_bytes(
                    _payload(version, 1 << 18) if name.endswith("bin") else b"%d" % version
                )


def _kill_at_random(target, path: Path, delays: list[float]) -> None:
    ctx = multiprocessing.get_context("fork")
    for delay in delays:
        proc = ctx.Process(target=target, args=(str(path),))
        proc.start()
        time.sleep(delay)
        os.kill(proc.pid, signal.SIGKILL)
        proc.join()
        yield


def test_atomic_file_killed_mid_write_holds_a_whole_version(tmp_path):
    path = tmp_path / "cache.bin"
    delays = list(np.random.default_rng(0).uniform(0.05, 0.6, size=6))
    for _ in _kill_at_random(_write_files_forever, path, delays):
        assert path.exists() and _valid(path.read_bytes()), "a SIGKILLed write left a torn file"
    atomic.write_bytes(path, _payload(99))  # the next write removes what killed writers left
    assert [p.name for p in tmp_path.iterdir()] == ["cache.bin"]


def test_atomic_folder_killed_mid_swap_is_old_or_new_never_a_mix(tmp_path):
    dest = tmp_path / "export"
    delays = list(np.random.default_rng(1).uniform(0.05, 0.6, size=6))
    for _ in _kill_at_random(_write_folders_forever, dest, delays):
        if not dest.exists():  # killed before the first swap
            continue
        files = {p.name: p.read_bytes() for p in dest.iterdir()}
        assert sorted(files) == ["a.bin", "b.bin", "c.json"], f"half folder: {sorted(files)}"
        version = int(files["c.json"])
        assert files["a.bin"] == files["b.bin"] == _payload(version, 1 << 18), "files of two versions mixed"
    with atomic.atomic_folder(dest) as tmp:
        (tmp / "x").write_text("new")
    assert sorted(p.name for p in tmp_path.iterdir()) == ["export"]
    assert [p.name for p in dest.iterdir()] == ["x"]


def test_fallback_swap_cut_short_is_put_back(tmp_path, monkeypatch):
    """Without renameat2 the old folder is moved aside first; a kill right then is undone by the next use."""
    dest = tmp_path / "ckpt"
    dest.mkdir()
    (dest / "weights").write_text("old")
    proc = multiprocessing.get_context("fork").Process(target=os._exit, args=(0,))
    proc.start()
    proc.join()  # a pid that is surely dead: the "killed" writer
    aside = tmp_path / f".ckpt.old-{proc.pid}-deadbeef-{socket.gethostname()}"
    os.rename(dest, aside)  # the state a kill between the two renames leaves
    assert atomic.recover_folder(dest) and (dest / "weights").read_text() == "old" and not aside.exists()
    monkeypatch.setattr(atomic, "_exchange", lambda a, b: False)
    with atomic.atomic_folder(dest, keep_other_files=True) as tmp:
        (tmp / "bank").write_text("new")
    assert {p.name: p.read_text() for p in dest.iterdir()} == {"weights": "old", "bank": "new"}
    assert sorted(p.name for p in tmp_path.iterdir()) == ["ckpt"]


def test_unborn_folder_for_writers_that_make_their_own_root(tmp_path):
    """create=False hands out a path that does not exist yet (LeRobotDataset.create refuses an existing root);
    the folder the block makes there replaces dest, and a failing block leaves dest and no sibling behind."""
    dest = tmp_path / "dataset"
    dest.mkdir()
    (dest / "old").write_text("old")
    with pytest.raises(RuntimeError), atomic.atomic_folder(dest, create=False) as tmp:
        assert not tmp.exists()
        tmp.mkdir()
        (tmp / "half").write_text("half")
        raise RuntimeError("writer died")
    assert [p.name for p in tmp_path.iterdir()] == ["dataset"] and [p.name for p in dest.iterdir()] == ["old"]
    with atomic.atomic_folder(dest, create=False) as tmp:
        assert not tmp.exists()
        tmp.mkdir()
        (tmp / "new").write_text("new")
    assert [p.name for p in tmp_path.iterdir()] == ["dataset"] and [p.name for p in dest.iterdir()] == ["new"]


# ------------------------------------------------------------------------------- torn recordings
KW = dict(repo_id="local/rec", seed=5, driver="random", max_steps=8, progress=False)


def _episodes(root: Path) -> tuple[list[np.ndarray], list[int]]:
    from lerobot.datasets import LeRobotDataset

    ds = LeRobotDataset("local/rec", root=root)
    cols = ds.hf_dataset.with_format("numpy", columns=["action", "episode_index"])[:]
    assert len(cols["action"]) == ds.meta.total_frames
    ds[len(ds) - 1]  # the last video decodes
    seeds = json.loads((root / "meta" / "class_record.json").read_text())["seeds"]
    return [cols["action"][cols["episode_index"] == e] for e in range(ds.meta.total_episodes)], seeds


@pytest.fixture(scope="module")
def uninterrupted(tmp_path_factory):
    from lerobot_class.demos.record import record

    root = tmp_path_factory.mktemp("rec") / "reference"
    record("pusht", root=root, num_episodes=3, **KW)
    return _episodes(root)


def _assert_same(root: Path, reference) -> None:
    actions, seeds = _episodes(root)
    ref_actions, ref_seeds = reference
    assert seeds == ref_seeds and len(actions) == len(ref_actions)
    for got, want in zip(actions, ref_actions, strict=True):
        np.testing.assert_array_equal(got, want)


def test_overlapped_recording_equals_one_at_a_time(tmp_path, uninterrupted):
    """The simulator one episode ahead of the writer (the default) records what one at a time records."""
    from lerobot_class.demos.record import record

    root = tmp_path / "rec"
    record("pusht", root=root, num_episodes=3, overlap=False, **KW)
    _assert_same(root, uninterrupted)


def test_sigterm_stops_a_recording_that_then_resumes(tmp_path):
    """SIGTERM mid-recording (the simulator busy one episode ahead on its thread): the process exits soon,
    and the same command, run again, records what an uninterrupted recording of that length records."""
    import subprocess

    from lerobot_class.demos.record import SIDECAR, record

    root = tmp_path / "rec"
    code = ("import sys; from lerobot_class.demos.record import record; "
            f"record('pusht', root=sys.argv[1], num_episodes=10_000, **{KW!r})")  # fmt: skip
    proc = subprocess.Popen([sys.executable, "-c", code, str(root)], stderr=subprocess.PIPE, text=True)
    deadline = time.monotonic() + 120
    while time.monotonic() < deadline and proc.poll() is None:
        if (root / SIDECAR).exists() and json.loads((root / SIDECAR).read_text())["recorded"] >= 2:
            break
        time.sleep(0.05)
    assert proc.poll() is None, proc.stderr.read()[-3000:]
    proc.send_signal(signal.SIGTERM)
    _, stderr = proc.communicate(timeout=60)
    assert proc.returncode != 0 and "KeyboardInterrupt" in stderr, stderr[-3000:]
    n = json.loads((root / SIDECAR).read_text())["recorded"] + 1
    record("pusht", root=root, num_episodes=n, **KW)
    reference = tmp_path / "reference"
    record("pusht", root=reference, num_episodes=n, **KW)
    _assert_same(root, _episodes(reference))


def _tear_third_episode(root: Path) -> None:
    """What a kill while episode 2 was being saved leaves (LeRobot's write order): staged frames and an
    encoding folder, a data file without footer, info.json/stats.json already counting it, a torn episodes row."""
    (root / "images" / "observation.image" / "episode-000002").mkdir(parents=True)
    (root / "images" / "observation.image" / "episode-000002" / "frame-000000.png").write_bytes(b"\x89PNG")
    (root / "tmpab12cd34").mkdir()
    data = (root / "data" / "chunk-000" / "file-001.parquet").read_bytes()
    (root / "data" / "chunk-000" / "file-002.parquet").write_bytes(data[: len(data) // 2])
    video = root / "videos" / "observation.image" / "chunk-000"
    shutil.copy(video / "file-001.mp4", video / "file-002.mp4")
    eps = (root / "meta" / "episodes" / "chunk-000" / "file-001.parquet").read_bytes()
    (root / "meta" / "episodes" / "chunk-000" / "file-002.parquet").write_bytes(eps[:100])
    info = json.loads((root / "meta" / "info.json").read_text())
    info["total_episodes"] += 1
    info["total_frames"] += 8
    (root / "meta" / "info.json").write_text(json.dumps(info))
    (root / "meta" / "stats.json").write_text('{"action": {"min": [0.0, ')  # torn mid-write


def test_torn_tail_is_dropped_and_the_episode_recorded_again(tmp_path, uninterrupted):
    from lerobot_class.demos.record import record

    root = tmp_path / "rec"
    record("pusht", root=root, num_episodes=2, **KW)
    _tear_third_episode(root)
    record("pusht", root=root, num_episodes=3, **KW)  # the same command: drops the tail, resumes
    _assert_same(root, uninterrupted)
    staged = [p for p in (root / "images").rglob("*") if p.is_file()]  # LeRobot keeps the empty folders
    assert not staged and not (root / "tmpab12cd34").exists()


def test_episode_durable_just_before_the_kill_is_counted_once(tmp_path, uninterrupted):
    """Killed after the episode's commit but before the sidecar caught up: kept, not recorded twice."""
    from lerobot_class.demos.record import SIDECAR, record

    root = tmp_path / "rec"
    record("pusht", root=root, num_episodes=2, **KW)
    state = json.loads((root / SIDECAR).read_text())
    state.update(recorded=1, next_seed=state["next_seed"] - 1, seeds=state["seeds"][:1])
    (root / SIDECAR).write_text(json.dumps(state))
    (root / "meta" / "info.json").write_text("")  # and info.json torn by the next episode's save
    record("pusht", root=root, num_episodes=3, **KW)
    _assert_same(root, uninterrupted)


def test_killed_before_the_first_episode_starts_again(tmp_path, uninterrupted):
    from lerobot_class.demos.record import record

    root = tmp_path / "rec"
    record("pusht", root=root, num_episodes=1, **KW)
    for path in ("meta/episodes", "data", "videos"):  # as if episode 0 never became durable
        shutil.rmtree(root / path)
    state = json.loads((root / "meta" / "class_record.json").read_text())
    state.update(recorded=0, next_seed=5, seeds=[])
    (root / "meta" / "class_record.json").write_text(json.dumps(state))
    record("pusht", root=root, num_episodes=3, **KW)
    _assert_same(root, uninterrupted)


def test_root_that_cannot_be_resumed_gets_a_clear_error(tmp_path):
    """A root torn by the old recorder (sidecar counts episodes, meta/episodes never written): no Hub call."""
    from lerobot_class.demos.record import SIDECAR, record
    from lerobot_class.demos.recovery import RecordingNotResumableError

    root = tmp_path / "rec"
    record("pusht", root=root, num_episodes=2, **KW)
    shutil.rmtree(root / "meta" / "episodes")
    with pytest.raises(RecordingNotResumableError, match=rf"{root} cannot be resumed: .*counts 2 .*lists 0"):
        record("pusht", root=root, num_episodes=3, **KW)
    assert json.loads((root / SIDECAR).read_text())["recorded"] == 2  # nothing was touched


# ------------------------------------------------------------------- benchmarks/faults.py subset
def _faults():
    spec = importlib.util.spec_from_file_location("faults", ROOT / "benchmarks" / "faults.py")
    module = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = module  # dataclasses look their module up there
    spec.loader.exec_module(module)
    return module


def test_fault_commands_leave_no_temp_files():
    """Each command the fault benchmark runs, killed or finished, gets a temp folder that goes when it ends (the
    bank scenario's checkpoint loads left LeRobot's `tmp*.json` in /tmp before)."""
    import tempfile

    faults = _faults()
    temp = Path(tempfile.gettempdir())
    before = set(temp.glob("tmp*.json"))
    leave = (
        "import tempfile; print(tempfile.NamedTemporaryFile(suffix='.json', delete=False).name, flush=True)"
    )
    done = faults.run([sys.executable, "-c", leave])
    left = Path(done.stdout.strip())
    assert done.rc == 0 and left.suffix == ".json" and left.parent != temp and not left.parent.exists()
    killed = faults.run([sys.executable, "-c", leave + "; import time; time.sleep(60)"], kill_after=5)
    left = Path(killed.stdout.strip())
    assert killed.killed and left.suffix == ".json" and not left.parent.exists()
    assert set(temp.glob("tmp*.json")) == before


@pytest.mark.slow
@pytest.mark.parametrize(
    "scenario,trials", [("pairs", 1), ("export", 2), ("bank", 1), ("shard", 1), ("record", 1)]
)
def test_killed_commands_recover(scenario, trials, tmp_path):
    """Real subprocesses SIGKILLed at a seeded random moment, checked, re-run, checked: one trial of each, two of
    `export`, whose second trial replaces an existing export (`benchmarks/faults.py` runs 20 of each)."""
    result = _faults().run_scenario(scenario, tmp_path, trials=trials, quick=True, seed=0)
    assert result.trials == trials
    assert result.lost == 0 and result.recovered == trials, result.notes
