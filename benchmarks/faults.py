"""Fault injection: real `lerobot-class` processes killed with SIGKILL at random (seeded) moments.

For each scenario a trial runs the real command in a subprocess (its own process group), kills the whole
group with SIGKILL after a random delay, checks what it left on disk, runs the same command again to the end
and checks the result against a reference made by an uninterrupted run in the same session:

- record  `lerobot-class record`: the re-run resumes; every episode reported finished before the kill is
          intact (actions and seed equal the uninterrupted recording's), readable by LeRobotDataset and not
          duplicated; the dataset equals the uninterrupted one episode for episode.
- pairs   `lerobot-class pairs`: a cache file at the final path is always complete (never torn); the re-run
          builds it (or reuses it) and it equals the reference.
- train   the cache build inside `lerobot-train` (class_knn): the same checks on the cache it writes.
- export  `lerobot-class export` (half the trials over an older export): the destination is absent, the old
          export or the new one, whole; never a half folder.
- shard   one shard of `pairs --num_shards=2`: `--merge=true` either succeeds with the reference pairs or refuses
          naming the missing shard; running the shard again completes and the merge equals the reference.
- bank    `lerobot-class bank` in place: the checkpoint stays loadable with the old bank or the new one
          (config and weights of the same one), never a mix; the re-run writes the new one.

    python benchmarks/faults.py                        # >= 20 trials each; record as in the issue (expert
                                                       # Push-T, 8 episodes, kill after 8-20 s)
    python benchmarks/faults.py --quick                # 2 trials each, tiny data (a few minutes)
    python benchmarks/faults.py --trials 5 --only record,export --out faults.md
    python benchmarks/faults.py --only record --trials 3 --kill-window 25 60   # later kills

Prints a markdown table: scenario, trials, killed mid-run, recovered, lost.
"""

from __future__ import annotations

import argparse
import json
import logging
import os
import re
import shutil
import signal
import subprocess
import sys
import tempfile
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

logger = logging.getLogger("faults")

CLI = [sys.executable, "-m", "lerobot_class.cli"]  # the `lerobot-class` console script, same interpreter
TRAIN = [sys.executable, "-m", "lerobot.scripts.lerobot_train"]
SCENARIOS = ("record", "pairs", "train", "export", "shard", "bank")
QUICK_ONLY_SKIPPED = ("train",)  # a lerobot-train start-up costs ~30 s per run on 2 cores


def _env() -> dict[str, str]:
    env = dict(os.environ)
    env.update(HF_HUB_OFFLINE="1", MUJOCO_GL=env.get("MUJOCO_GL", "egl"), PYTHONUNBUFFERED="1")
    env.setdefault("OMP_NUM_THREADS", "1")
    return env


@dataclass
class Run:
    rc: int | None  # None: killed
    stdout: str
    stderr: str
    seconds: float

    @property
    def killed(self) -> bool:
        return self.rc is None


def run(cmd: list[str], kill_after: float | None = None, timeout: float = 1800) -> Run:
    """Run `cmd`; with `kill_after`, SIGKILL its whole process group after that many seconds.

    The command gets a temp folder of its own (`TMPDIR`), removed when it ends, killed or not: LeRobot 0.6 leaves
    a `tmp*.json` behind every checkpoint load (the bank scenario loads one per run)."""
    with (
        tempfile.TemporaryDirectory(prefix="faults_run_") as tmp,
        tempfile.TemporaryFile("w+") as out,
        tempfile.TemporaryFile("w+") as err,
    ):
        t0 = time.perf_counter()
        env = {**_env(), "TMPDIR": tmp}
        proc = subprocess.Popen(cmd, stdout=out, stderr=err, env=env, start_new_session=True)
        try:
            proc.wait(timeout=kill_after if kill_after is not None else timeout)
            rc = proc.returncode
        except subprocess.TimeoutExpired:
            os.killpg(proc.pid, signal.SIGKILL)
            proc.wait()
            rc = None if kill_after is not None else -9
        seconds = time.perf_counter() - t0
        out.seek(0)
        err.seek(0)
        return Run(rc, out.read(), err.read(), seconds)


def must(r: Run, what: str) -> Run:
    if r.rc != 0:
        raise RuntimeError(f"{what} failed (rc {r.rc}):\n{r.stdout[-2000:]}\n{r.stderr[-4000:]}")
    return r


@dataclass
class Result:
    scenario: str
    trials: int = 0
    killed: int = 0  # the kill landed while the command was still running
    recovered: int = 0
    lost: int = 0  # finished work lost / torn state read / half folder seen
    notes: list[str] = field(default_factory=list)

    def row(self) -> str:
        return f"| {self.scenario} | {self.trials} | {self.killed} | {self.recovered} | {self.lost} |"


# ------------------------------------------------------------------------------------------ data
def state_walk(episodes: int, frames: int, seed: int) -> list[tuple[np.ndarray, np.ndarray]]:
    """(states, actions) per episode: seeded smooth walks in [0, 512]^2 (state-only, no video: cheap)."""
    out = []
    for k in range(episodes):
        rng = np.random.default_rng(seed * 1000 + k)
        pos, vel, acts = rng.uniform(128, 384, size=2), np.zeros(2), []
        for _ in range(frames):
            vel = 0.8 * vel + 0.2 * rng.normal(size=2) * 15.0
            pos = np.clip(pos + vel, 0, 512)
            acts.append(pos.copy())
        a = np.asarray(acts, dtype=np.float32)
        out.append((np.concatenate([a[:1], a[:-1]]), a))
    return out


def make_state_dataset(root: Path, repo_id: str, episodes: int, frames: int, seed: int) -> None:
    from lerobot.datasets import LeRobotDataset

    motors = {"motors": ["motor_0", "motor_1"]}
    features = {
        "observation.state": {"dtype": "float32", "shape": (2,), "names": motors},
        "action": {"dtype": "float32", "shape": (2,), "names": motors},
    }
    ds = LeRobotDataset.create(repo_id, fps=10, features=features, root=root, use_videos=False)
    for states, actions in state_walk(episodes, frames, seed):
        for s, a in zip(states, actions, strict=True):
            ds.add_frame({"observation.state": s, "action": a, "task": "walk"})
        ds.save_episode()
    ds.finalize()


def make_checkpoint(out: Path, data_root: Path, repo_id: str, seed: int) -> None:
    """A tiny state-only class_knn checkpoint (seeded init) with its bank and processors."""
    import torch
    from lerobot.configs import FeatureType
    from lerobot.datasets import LeRobotDatasetMetadata
    from lerobot.utils.feature_utils import dataset_to_policy_features

    from lerobot_class import ClassKnnConfig
    from lerobot_class.bank import bank_dataset
    from lerobot_class.policies.class_knn.modeling_class_knn import ClassKnnPolicy
    from lerobot_class.policies.class_knn.processor_class_knn import make_class_knn_pre_post_processors

    torch.manual_seed(seed)
    meta = LeRobotDatasetMetadata(repo_id, root=data_root)
    cfg = ClassKnnConfig(device="cpu", pretrained_backbone_weights=None, state_hidden_dim=32,
                         state_feature_dim=16, k_nn=8, push_to_hub=False)  # fmt: skip
    features = dataset_to_policy_features(meta.features)
    cfg.output_features = {k: ft for k, ft in features.items() if ft.type is FeatureType.ACTION}
    cfg.input_features = {k: ft for k, ft in features.items() if k not in cfg.output_features}
    policy = ClassKnnPolicy(cfg, dataset_stats=meta.stats).eval()
    pre, post = make_class_knn_pre_post_processors(cfg, meta.stats)
    policy.refresh_bank(bank_dataset(repo_id, str(data_root), cfg.chunk_size), pre, progress=False)
    for saver in (policy, pre, post):
        saver.save_pretrained(out)


def folder_digest(folder: Path) -> dict[str, bytes]:
    return {str(p.relative_to(folder)): p.read_bytes() for p in sorted(folder.rglob("*")) if p.is_file()}


# ------------------------------------------------------------------------------------- scenarios
class Scenario:
    """setup() once, then trial(delay) per trial -> (killed, recovered, lost, note)."""

    name = ""

    def __init__(self, work: Path, quick: bool):
        self.work, self.quick = work / self.name, quick
        self.work.mkdir(parents=True, exist_ok=True)
        self.reference_seconds = 1.0

    def setup(self) -> None: ...

    def delay(self, rng: np.random.Generator) -> float:
        """A random kill moment over the reference run (start-up included: crashes happen there too)."""
        return float(rng.uniform(0.3, 1.0) * self.reference_seconds)

    def trial(self, k: int, delay: float) -> tuple[bool, bool, int, str]:
        raise NotImplementedError


class RecordScenario(Scenario):
    name = "record"

    def setup(self) -> None:
        if self.quick:
            self.args = ["--task=pusht", "--driver=random", "--max_steps=50", "--dataset.num_episodes=4"]
        else:  # the measurement
            self.args = ["--task=pusht", "--dataset.num_episodes=8"]
        ref = self.work / "reference"
        shutil.rmtree(ref, ignore_errors=True)
        r = must(run(self.cmd(ref)), "reference recording")
        self.reference_seconds = r.seconds
        self.ref_actions, self.ref_seeds = self.episodes(ref)

    def delay(self, rng: np.random.Generator) -> float:
        return float(rng.uniform(8, 20)) if not self.quick else super().delay(rng)

    def cmd(self, root: Path) -> list[str]:
        return [*CLI, "record", *self.args, f"--dataset.root={root}", "--dataset.repo_id=local/faults_record"]

    @staticmethod
    def episodes(root: Path) -> tuple[list[np.ndarray], list[int]]:
        """Each episode's actions, read through LeRobotDataset (last frame decoded: videos readable)."""
        from lerobot.datasets import LeRobotDataset

        ds = LeRobotDataset("local/faults_record", root=root)
        cols = ds.hf_dataset.with_format("numpy", columns=["action", "episode_index"])[:]
        eps = [cols["action"][cols["episode_index"] == e] for e in range(ds.meta.total_episodes)]
        assert len(cols["action"]) == ds.meta.total_frames, "data rows != total_frames"
        ds[len(ds) - 1]
        seeds = json.loads((root / "meta" / "class_record.json").read_text())["seeds"]
        return eps, seeds

    @staticmethod
    def reported(stderr: str) -> list[int]:
        """Episodes the user was told are finished: the progress bar's count (or the INFO log lines)."""
        bar = [int(n) for n in re.findall(r"Recording \w+:\s*\d+%\|[^|]*\|\s*(\d+)/\d+", stderr)]
        logged = [int(n) + 1 for n in re.findall(r"Episode (\d+) recorded", stderr)]
        return list(range(max([0, *bar, *logged])))

    def trial(self, k: int, delay: float) -> tuple[bool, bool, int, str]:
        root = self.work / f"trial-{k}"
        shutil.rmtree(root, ignore_errors=True)
        first = run(self.cmd(root), kill_after=delay)
        if not first.killed:  # it finished first: the machine is faster now, aim the next kill earlier
            self.reference_seconds = first.seconds
        finished = self.reported(first.stderr)
        again = run(self.cmd(root))
        dropped = len(re.findall(r"Dropping ", again.stderr))
        try:
            must(again, "re-run")
            actions, seeds = self.episodes(root)
        except Exception as err:
            return first.killed, False, len(finished), f"trial {k}: {type(err).__name__}: {str(err)[-300:]}"
        same = [
            e < len(actions)
            and np.array_equal(actions[e], self.ref_actions[e])
            and seeds[e] == self.ref_seeds[e]
            for e in range(len(self.ref_actions))
        ]
        lost = sum(1 for e in finished if not same[e])
        ok = all(same) and len(actions) == len(self.ref_actions)
        note = (
            f"trial {k}: killed at {delay:.1f}s after {len(finished)} episodes, {dropped} torn files dropped"
        )
        shutil.rmtree(root, ignore_errors=True)
        return first.killed, ok, lost, note


class PairsScenario(Scenario):
    name = "pairs"

    def setup(self) -> None:
        self.root = self.work / "dataset"
        if not self.root.exists():
            episodes, frames = (4, 60) if self.quick else (40, 150)
            make_state_dataset(self.root, "local/faults_pairs", episodes, frames, seed=1)
        self.cache = self.root / "class_pairs" / "pairs-h16-q0.025.npz"
        self.clear()
        r = must(run(self.cmd()), "reference pair build")
        self.reference_seconds = r.seconds
        self.ref = self.read()
        assert self.ref is not None

    def cmd(self) -> list[str]:
        return [*CLI, "pairs", "--dataset.repo_id=local/faults_pairs", f"--dataset.root={self.root}",
                "--policy.pair_engine=numba"]  # fmt: skip

    def clear(self) -> None:
        shutil.rmtree(self.root / "class_pairs", ignore_errors=True)

    def read(self):
        from lerobot_class.pairs.cache import read_pairs

        pairs, why = read_pairs(self.cache)
        return pairs if pairs is not None else why

    def same(self, pairs) -> bool:
        return not isinstance(pairs, str) and all(
            np.array_equal(getattr(pairs, a), getattr(self.ref, a)) for a in ("i", "j", "distance", "weight")
        )

    def check_cache_after_kill(self) -> tuple[int, str]:
        """(1 if a torn/wrong cache sits at the final path, else 0; what was found)."""
        if not self.cache.exists():
            return 0, "no cache"
        pairs = self.read()
        return (0, "complete cache") if self.same(pairs) else (1, f"TORN cache at the final path: {pairs}")

    def trial(self, k: int, delay: float) -> tuple[bool, bool, int, str]:
        self.clear()
        first = run(self.cmd(), kill_after=delay)
        torn, found = self.check_cache_after_kill()
        again = run(self.cmd())
        self.reference_seconds = again.seconds  # kill moments follow the machine's current speed
        ok = again.rc == 0 and self.same(self.read())
        return first.killed, ok and not torn, torn, f"trial {k}: killed at {delay:.1f}s, {found}"


class TrainScenario(PairsScenario):
    name = "train"

    def setup(self) -> None:
        super().setup()  # the reference cache of the same dataset and settings, built by `pairs`
        self.clear()
        out = self.work / "train-reference"
        shutil.rmtree(out, ignore_errors=True)
        r = must(run(self.train_cmd(out)), "reference lerobot-train")
        self.reference_seconds = r.seconds
        if not self.same(self.read()):
            raise RuntimeError("lerobot-train built a cache that differs from `lerobot-class pairs`'s")

    def train_cmd(self, out: Path) -> list[str]:
        return [*TRAIN, "--policy.type=class_knn", "--dataset.repo_id=local/faults_pairs",
                f"--dataset.root={self.root}", "--policy.push_to_hub=false", "--policy.device=cpu",
                "--policy.pretrained_backbone_weights=null", "--policy.pair_engine=numba",
                "--policy.state_hidden_dim=32", "--policy.state_feature_dim=16", "--policy.heldout_fraction=0",
                "--steps=2", "--save_freq=2", "--batch_size=8", "--num_workers=0", "--log_freq=1",
                f"--output_dir={out}"]  # fmt: skip

    def trial(self, k: int, delay: float) -> tuple[bool, bool, int, str]:
        self.clear()
        out = self.work / f"train-{k}"
        shutil.rmtree(out, ignore_errors=True)
        first = run(self.train_cmd(out), kill_after=delay)
        torn, found = self.check_cache_after_kill()
        shutil.rmtree(out, ignore_errors=True)
        again = run(self.train_cmd(out))
        self.reference_seconds = again.seconds
        ok = again.rc == 0 and self.same(self.read())
        shutil.rmtree(out, ignore_errors=True)
        return first.killed, ok and not torn, torn, f"trial {k}: killed at {delay:.1f}s, {found}"


class ShardScenario(PairsScenario):
    name = "shard"

    def setup(self) -> None:
        super().setup()
        self.shards = self.cache.with_suffix(".shards")
        self.clear()
        must(run(self.shard_cmd(1)), "shard 1")
        r = must(run(self.shard_cmd(0)), "shard 0")
        self.reference_seconds = r.seconds
        must(run(self.merge_cmd()), "merge")
        if not self.same(self.read()):
            raise RuntimeError("the merged shards differ from the single build")

    def shard_cmd(self, index: int) -> list[str]:
        return [*self.cmd(), "--num_shards=2", f"--shard_index={index}"]

    def merge_cmd(self) -> list[str]:
        return [*self.cmd(), "--num_shards=2", "--merge=true"]

    def trial(self, k: int, delay: float) -> tuple[bool, bool, int, str]:
        self.cache.unlink(missing_ok=True)
        for f in self.shards.glob("shard-00000-*"):
            f.unlink()
        first = run(self.shard_cmd(0), kill_after=delay)
        merge = run(self.merge_cmd())
        named = "shard-00000-of-00002" in merge.stderr + merge.stdout
        merged_ok = merge.rc == 0 and self.same(self.read())
        bad = 0 if (merged_ok or (merge.rc != 0 and named)) else 1  # a wrong merge or an unnamed refusal
        again = run(self.shard_cmd(0))
        self.reference_seconds = again.seconds
        final = run(self.merge_cmd())
        ok = again.rc == 0 and final.rc == 0 and self.same(self.read()) and not bad
        what = "merged" if merged_ok else ("refused, naming shard 0" if named else "BAD")
        return first.killed, ok, bad, f"trial {k}: killed at {delay:.1f}s, merge {what}"


class ExportScenario(Scenario):
    name = "export"

    def setup(self) -> None:
        data = self.work / "dataset"
        if not data.exists():
            make_state_dataset(data, "local/faults_export", 3, 60, seed=2)
        self.ckpt, old_ckpt = self.work / "checkpoint", self.work / "checkpoint-old"
        for path, seed in ((self.ckpt, 0), (old_ckpt, 1)):
            shutil.rmtree(path, ignore_errors=True)
            make_checkpoint(path, data, "local/faults_export", seed)
        self.old, self.new = self.work / "export-old", self.work / "export-new"
        for ck, out in ((old_ckpt, self.old), (self.ckpt, self.new)):
            shutil.rmtree(out, ignore_errors=True)
            r = must(run(self.cmd(ck, out)), "reference export")
        self.reference_seconds = r.seconds
        self.old_files, self.new_files = folder_digest(self.old), folder_digest(self.new)

    def cmd(self, ckpt: Path, out: Path) -> list[str]:
        return [*CLI, "export", f"--policy.path={ckpt}", f"--output_dir={out}"]

    def state_of(self, out: Path) -> str:
        if not out.exists():
            return "absent"
        files = folder_digest(out)
        for name, ref in (("old", self.old_files), ("new", self.new_files)):
            if files.keys() == ref.keys() and all(
                files[f] == ref[f] for f in ref if f.endswith(".safetensors")
            ):
                from lerobot_class.encoder_io import load_encoder

                load_encoder(out)
                return name
        return "HALF"

    def trial(self, k: int, delay: float) -> tuple[bool, bool, int, str]:
        out = self.work / f"out-{k}"
        shutil.rmtree(out, ignore_errors=True)
        if k % 2:
            shutil.copytree(self.old, out)
        first = run(self.cmd(self.ckpt, out), kill_after=delay)
        seen = self.state_of(out)
        leftovers = [p.name for p in out.parent.glob(f".{out.name}.*")]
        again = run(self.cmd(self.ckpt, out))
        self.reference_seconds = again.seconds
        ok = again.rc == 0 and self.state_of(out) == "new" and seen != "HALF"
        ok = ok and not [p for p in out.parent.glob(f".{out.name}.*")]  # the re-run cleaned the temp folder
        shutil.rmtree(out, ignore_errors=True)
        note = f"trial {k}: killed at {delay:.1f}s, destination {seen}, {len(leftovers)} temp folders left"
        return first.killed, ok, int(seen == "HALF"), note


class BankScenario(Scenario):
    name = "bank"

    def setup(self) -> None:
        data = self.work / "dataset"
        self.other = self.work / "dataset-other"  # the bank is rebuilt on another dataset: a different size
        if not data.exists():
            make_state_dataset(data, "local/faults_bank", 4, 60, seed=3)
        if not self.other.exists():
            make_state_dataset(self.other, "local/faults_bank_other", 3, 50, seed=4)
        self.pristine = self.work / "checkpoint"
        shutil.rmtree(self.pristine, ignore_errors=True)
        make_checkpoint(self.pristine, data, "local/faults_bank", 0)
        ref = self.work / "reference" / "pretrained_model"
        shutil.rmtree(ref.parent, ignore_errors=True)
        shutil.copytree(self.pristine, ref)
        r = must(run(self.cmd(ref)), "reference bank")
        self.reference_seconds = r.seconds
        self.old_bank, self.new_bank = self.bank_of(self.pristine), self.bank_of(ref)

    def cmd(self, ckpt: Path) -> list[str]:
        return [*CLI, "bank", f"--policy.path={ckpt}", "--dataset.repo_id=local/faults_bank_other",
                f"--dataset.root={self.other}"]  # fmt: skip

    @staticmethod
    def bank_of(ckpt: Path):
        """(config bank_size, keys, chunks) as a loader sees them; raises if config and weights disagree."""
        from lerobot.policies.factory import make_pre_post_processors

        from lerobot_class.policies.class_knn.modeling_class_knn import ClassKnnPolicy

        policy = ClassKnnPolicy.from_pretrained(str(ckpt), require_bank=True)
        make_pre_post_processors(policy.config, pretrained_path=str(ckpt))
        if policy.config.bank_size != len(policy.bank_keys):
            raise ValueError(f"config bank_size {policy.config.bank_size} != {len(policy.bank_keys)} keys")
        return policy.config.bank_size, policy.bank_keys.numpy().copy(), policy.bank_chunks.numpy().copy()

    def state_of(self, ckpt: Path) -> str:
        try:
            bank = self.bank_of(ckpt)
        except Exception as err:
            return f"BROKEN ({type(err).__name__}: {str(err)[:120]})"
        for name, ref in (("old", self.old_bank), ("new", self.new_bank)):
            if bank[0] == ref[0] and np.array_equal(bank[1], ref[1]) and np.array_equal(bank[2], ref[2]):
                return name
        return "MIXED"

    def trial(self, k: int, delay: float) -> tuple[bool, bool, int, str]:
        ckpt = self.work / f"trial-{k}" / "pretrained_model"
        shutil.rmtree(ckpt.parent, ignore_errors=True)
        shutil.copytree(self.pristine, ckpt)
        first = run(self.cmd(ckpt), kill_after=delay)
        seen = self.state_of(ckpt)
        again = run(self.cmd(ckpt))
        self.reference_seconds = again.seconds
        ok = again.rc == 0 and self.state_of(ckpt) == "new" and seen in ("old", "new")
        shutil.rmtree(ckpt.parent, ignore_errors=True)
        return first.killed, ok, int(seen not in ("old", "new")), f"trial {k}: killed at {delay:.1f}s, {seen}"


CLASSES: dict[str, Callable[[Path, bool], Scenario]] = {
    c.name: c
    for c in (RecordScenario, PairsScenario, TrainScenario, ExportScenario, ShardScenario, BankScenario)
}


def run_scenario(
    name: str, work: Path, trials: int, quick: bool, seed: int = 0, window: tuple[float, float] | None = None
) -> Result:
    """Set up one scenario and run `trials` kill-and-recover trials; seeded kill moments (uniform over
    `window` seconds if given, else over the scenario's own range)."""
    scenario = CLASSES[name](work, quick)
    scenario.setup()
    rng = np.random.default_rng([seed, SCENARIOS.index(name)])
    result = Result(name)
    for k in range(trials):
        delay = float(rng.uniform(*window)) if window else scenario.delay(rng)
        killed, ok, lost, note = scenario.trial(k, delay)
        result.trials += 1
        result.killed += int(killed)
        result.recovered += int(ok)
        result.lost += lost
        result.notes.append(note)
        logger.info("%s %s%s", name, note, "" if ok else "  <-- NOT RECOVERED")
    return result


def table(results: list[Result]) -> str:
    head = [
        "| scenario | trials | killed mid-run | recovered | lost |",
        "|---|---:|---:|---:|---:|",
    ]
    return "\n".join(head + [r.row() for r in results])


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--trials", type=int, default=None, help="trials per scenario (default 20, quick 2)")
    parser.add_argument("--quick", action="store_true", help="tiny data, 2 trials each, no lerobot-train")
    parser.add_argument("--only", default=None, help=f"comma-separated subset of {','.join(SCENARIOS)}")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--kill-window", type=float, nargs=2, default=None, metavar=("LO", "HI"),
                        help="kill after uniform(LO, HI) seconds (default: per scenario; record: 8-20 s)")  # fmt: skip
    parser.add_argument("--work-dir", default=None, help="scratch folder (default: a temporary one)")
    parser.add_argument("--out", default=None, help="also write the markdown table here")
    args = parser.parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(name)s: %(message)s")
    trials = args.trials or (2 if args.quick else 20)
    names = (
        args.only.split(",")
        if args.only
        else [s for s in SCENARIOS if not (args.quick and s in QUICK_ONLY_SKIPPED)]
    )
    unknown = set(names) - set(SCENARIOS)
    if unknown:
        parser.error(f"unknown scenarios {sorted(unknown)}; valid: {list(SCENARIOS)}")
    work = Path(args.work_dir) if args.work_dir else Path(tempfile.mkdtemp(prefix="class-faults-"))
    results = [run_scenario(name, work, trials, args.quick, args.seed, args.kill_window) for name in names]
    text = table(results)
    print(text)
    if args.out:
        Path(args.out).write_text(text + "\n")
    if not args.work_dir:
        shutil.rmtree(work, ignore_errors=True)
    return 0 if all(r.recovered == r.trials and r.lost == 0 for r in results) else 1


if __name__ == "__main__":
    sys.exit(main())
