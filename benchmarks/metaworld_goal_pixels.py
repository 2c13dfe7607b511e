"""How many pixels MetaWorld's goal marker covers in the corner2 frame at each render size.

The goal of reach and push is a 2 cm site sphere; an image policy can only act on it if the frame shows it.
Each count is the frame with the goal site opaque against the same frame (same state) with it transparent.

    python benchmarks/metaworld_goal_pixels.py                 # reach-v3, push-v3 at 64, 96, 128; seeds 0-4
"""

from __future__ import annotations

import argparse
import os

import numpy as np
from common import machine

os.environ.setdefault("MUJOCO_GL", "egl")


def goal_pixels(task: str, size: int, seed: int) -> int:
    from lerobot_class.envs.metaworld_fast import FastMetaworldEnv

    env = FastMetaworldEnv(
        task, observation_height=size, observation_width=size, shadow_size=0, multisamples=0
    )
    try:
        env.reset(seed=seed)
        model = env._env.model
        rgba = model.site_rgba[model.site("goal").id]
        shown = env.render().astype(int)
        alpha, rgba[3] = rgba[3], 0.0
        hidden = env.render().astype(int)
        rgba[3] = alpha
        return int((np.abs(shown - hidden).sum(-1) > 30).sum())
    finally:
        env.close()


def main() -> None:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--tasks", nargs="+", default=["reach-v3", "push-v3"])
    parser.add_argument("--sizes", nargs="+", type=int, default=[64, 96, 128])
    parser.add_argument("--seeds", type=int, default=5)
    args = parser.parse_args()
    print(f"{machine()}; goal-marker pixels of the corner2 frame, flat render, seeds 0-{args.seeds - 1}\n")
    print("| task | size | pixels per seed |\n|---|---:|---|")
    for task in args.tasks:
        for size in args.sizes:
            counts = [goal_pixels(task, size, s) for s in range(args.seeds)]
            print(f"| {task} | {size}x{size} | {', '.join(map(str, counts))} |")


if __name__ == "__main__":
    main()
