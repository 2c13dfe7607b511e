"""Does every FetchPush Dyn-Cam view show the task? The fraction of camera draws that see the gripper, the block
and the goal at every step of an expert episode (MuJoCo segmentation, `envs.fetch.TaskVisibility`).

Rows: the Dyn-Cam rule as built (paths kept only in front of the robot, above the look-at target and within the
paper's polar range for the whole episode; the paper's reference code checks its starts the same way) and, as the
baseline in the same run, the same sphere with every draw kept (the rule before it). Each draw is one reset seed: the block, the goal and the camera path
come from it, and the scripted expert pushes for the env's 50 steps. Exit status 1 when the rule's row is not
100 %.

    MUJOCO_GL=egl python benchmarks/camera_visibility.py --workers 2           # 1000 draws, 200 baseline
    MUJOCO_GL=egl python benchmarks/camera_visibility.py --draws 20 --baseline-draws 20 --out=/tmp/vis.md
"""

from __future__ import annotations

import argparse
import multiprocessing
import os
import time
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path

os.environ.setdefault("MUJOCO_GL", "egl")

from common import machine
from tqdm import tqdm  # noqa: E402

from lerobot_class.atomic import write_text  # noqa: E402
from lerobot_class.demos.fetch_expert import FetchPushExpert  # noqa: E402
from lerobot_class.envs.fetch import MAX_STEPS, DynamicCamera, TaskVisibility, make_fetch_env  # noqa: E402

RULE, ANY = "in front, above the target, in the polar range, whole path (built)", "every draw kept (baseline)"


def count_seen(rule: bool, seeds: range) -> dict[str, int]:
    """Draws (one per reset seed) whose gripper / block / goal / all three are seen at every step; redraws."""
    camera = DynamicCamera() if rule else DynamicCamera(min_front=None, min_above=None)
    env = make_fetch_env(variant="dyn_cam")
    env.dyn_cam = camera
    visibility, expert = TaskVisibility(env), FetchPushExpert()
    always = {"gripper": 0, "block": 0, "goal": 0, "all three": 0, "redraws": 0}
    for seed in tqdm(seeds, desc="rule" if rule else "any", leave=False):
        env.reset(seed=seed)
        expert.reset(env)
        always["redraws"] += camera.redraws
        seen = {part: n > 0 for part, n in visibility().items()}
        for _ in range(MAX_STEPS):
            env.step(expert.act(env))
            seen = {
                part: ok and n > 0 for (part, ok), n in zip(seen.items(), visibility().values(), strict=True)
            }
        for part, ok in seen.items():
            always[part] += ok
        always["all three"] += all(seen.values())
    visibility.close()
    env.close()
    return always


def measure(rule: bool, draws: int, first_seed: int, workers: int) -> dict[str, float]:
    """Fractions of `count_seen` over `draws` seeds, split over `workers` processes (each its own GL context)."""
    seeds = range(first_seed, first_seed + draws)
    chunks = [seeds[w::workers] for w in range(workers)]
    with ProcessPoolExecutor(workers, mp_context=multiprocessing.get_context("spawn")) as pool:
        parts = list(pool.map(count_seen, [rule] * workers, chunks))
    total = {k: sum(p[k] for p in parts) for k in parts[0]}
    fractions = {k: v / draws for k, v in total.items() if k != "redraws"}
    return {**fractions, "redraws per episode": total["redraws"] / draws}


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--draws", type=int, default=1000, help="draws of the rule as built")
    parser.add_argument("--baseline-draws", type=int, default=200)
    parser.add_argument("--first-seed", type=int, default=0)
    parser.add_argument("--workers", type=int, default=1, help="processes (one per core)")
    parser.add_argument("--out", type=Path, help="also write the table here")
    args = parser.parse_args()
    start = time.perf_counter()
    rows = {
        RULE: (args.draws, measure(True, args.draws, args.first_seed, args.workers)),
        ANY: (args.baseline_draws, measure(False, args.baseline_draws, args.first_seed, args.workers)),
    }
    cols = ["all three", "gripper", "block", "goal", "redraws per episode"]
    lines = [
        f"FetchPush Dyn-Cam: draws seeing each part at every step of a {MAX_STEPS}-step expert episode "
        f"({machine()}, {time.perf_counter() - start:.0f} s)",
        "",
        "| camera draws | n | " + " | ".join(cols) + " |",
        "|---|---|" + "---|" * len(cols),
    ]
    for name, (n, row) in rows.items():
        cells = [f"{row[c]:.1%}" if c != "redraws per episode" else f"{row[c]:.2f}" for c in cols]
        lines.append(f"| {name} | {n} | " + " | ".join(cells) + " |")
    built, baseline = rows[RULE][1]["all three"], rows[ANY][1]["all three"]
    lines += ["", f"all three seen, built / baseline: {built / max(baseline, 1e-9):.2f}x"]
    table = "\n".join(lines)
    print(table)
    if args.out:
        write_text(args.out, table + "\n")
    return 0 if built == 1.0 else 1


if __name__ == "__main__":
    raise SystemExit(main())
