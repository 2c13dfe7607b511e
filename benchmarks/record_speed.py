"""Wall time of `record` with the simulator one episode ahead of the writer (`overlap=True`, the default)
against one episode at a time (`overlap=False`), in the same run, on the same seeds.

Each repeat records every task twice into fresh roots, alternating which mode goes first, so load on a
shared machine hits both alike. Checked: both modes write the same dataset (every parquet column, PNG
bytes included, and every video file byte for byte) and the same recording sidecar. Exit status 1 otherwise.

    MUJOCO_GL=egl python benchmarks/record_speed.py                       # fetch_push 100, pusht 20, aloha 10
    MUJOCO_GL=egl python benchmarks/record_speed.py --tasks fetch_push --episodes 20 --repeats 1
    MUJOCO_GL=egl python benchmarks/record_speed.py --quick --out=/tmp/record_speed.md   # a smoke run

`--quick` records 2 random-walk episodes of 40 steps a task: it checks that both modes write the same data,
and its times say nothing of the expert's recordings.
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import sys
import tempfile
import time
from pathlib import Path

os.environ.setdefault("MUJOCO_GL", "egl")

import pyarrow.parquet as pq  # noqa: E402

from lerobot_class.demos.record import SIDECAR, record  # noqa: E402

# The recordings the product makes: the quickstart's FetchPush (PNG frames), Push-T and Aloha as
# benchmarks/success.py records them (AV1 video; Aloha rendered at 120x160).
TASKS = {
    "fetch_push": dict(episodes=100, video=False),
    "pusht": dict(episodes=20),
    "aloha_transfer_cube": dict(episodes=10, image_size=(120, 160)),
}


def _record(task: str, root: Path, episodes: int, overlap: bool, **kwargs) -> float:
    shutil.rmtree(root, ignore_errors=True)
    start = time.perf_counter()
    record(task, root=root, repo_id=f"local/{task}", num_episodes=episodes, seed=0, progress=False,
           overlap=overlap, **kwargs)  # fmt: skip
    return time.perf_counter() - start


def _contents(root: Path) -> dict[str, object]:
    """What a recording holds: each data file's table, each video's bytes, the sidecar."""
    out: dict[str, object] = {"sidecar": json.loads((root / SIDECAR).read_text())}
    for path in sorted((root / "data").rglob("*.parquet")):
        out[str(path.relative_to(root))] = pq.read_table(path).to_pylist()
    for path in sorted(root.glob("videos/**/*.mp4")):
        out[str(path.relative_to(root))] = path.read_bytes()
    return out


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--tasks", nargs="+", default=list(TASKS), choices=list(TASKS))
    parser.add_argument("--episodes", type=int, help="episodes a recording (default: per task, above)")
    parser.add_argument("--repeats", type=int, default=2)
    parser.add_argument("--quick", action="store_true", help="2 random-walk episodes a task (a smoke run)")
    parser.add_argument("--out", type=Path, help="also write the table to this markdown file")
    args = parser.parse_args()
    episodes_arg, repeats = (2, 1) if args.quick else (args.episodes, args.repeats)
    smoke = {"driver": "random", "max_steps": 40} if args.quick else {}
    lines = [
        "| task | episodes | one at a time (s) | overlapped (s) | ratio | same data |",
        "|---|---:|---:|---:|---:|---|",
    ]
    print("\n".join(lines), flush=True)
    ok = True
    with tempfile.TemporaryDirectory() as tmp:
        for task in args.tasks:
            kwargs = {**TASKS[task], **smoke}
            default_episodes = kwargs.pop("episodes")  # the rest are record()'s own settings
            episodes = episodes_arg or default_episodes
            times: dict[bool, list[float]] = {False: [], True: []}
            same = True
            for repeat in range(repeats):
                order = (False, True) if repeat % 2 == 0 else (True, False)
                for overlap in order:
                    root = Path(tmp) / f"{task}_{int(overlap)}"
                    times[overlap].append(_record(task, root, episodes, overlap, **kwargs))
                same &= _contents(Path(tmp) / f"{task}_0") == _contents(Path(tmp) / f"{task}_1")
            base, new = min(times[False]), min(times[True])  # the best of the repeats: the least disturbed
            ok &= same
            lines.append(f"| {task} | {episodes} | {base:.1f} | {new:.1f} | {base / new:.2f}x | {same} |")
            print(lines[-1], flush=True)
    if args.out:
        args.out.write_text("\n".join(lines) + "\n")
    return 0 if ok else 1


if __name__ == "__main__":
    sys.exit(main())
