"""Steps/s of LeRobot's stock MetaWorld env (corner2 at 480x480) vs `metaworld_fast` at reduced sizes.

Why: recording and evaluating MetaWorld on a CPU is bound by rendering; this measures, in one run (same
machine load for every row), what rendering at the encoder's size and dropping shadows / anti-aliasing buy.
Every env steps the same scripted-policy episode (seed 0, restarted at success), image observation included.

    OMP_NUM_THREADS=1 MUJOCO_GL=egl python benchmarks/metaworld_speed.py --task push-v3 --steps 200
"""

from __future__ import annotations

import argparse
import logging
import os
import time
import warnings

import numpy as np

logger = logging.getLogger("benchmarks.metaworld_speed")

# (label, FastMetaworldEnv kwargs); None: LeRobot's own MetaworldEnv.
CONFIGS: list[tuple[str, dict | None]] = [
    ("stock lerobot metaworld 480x480", None),
    ("metaworld_fast 480x480", {}),
    ("metaworld_fast 128x128", {"observation_height": 128, "observation_width": 128}),
    ("metaworld_fast 96x96", {"observation_height": 96, "observation_width": 96}),
    ("metaworld_fast 96x96 flat", {"observation_height": 96, "observation_width": 96, "shadow_size": 0,
                                   "multisamples": 0}),
    ("metaworld_fast 64x64 flat", {"observation_height": 64, "observation_width": 64, "shadow_size": 0,
                                   "multisamples": 0}),
]  # fmt: skip


def steps_per_second(env, steps: int) -> float:
    """Steps/s over `steps` scripted-policy steps (the expert reads the raw state; its cost is included)."""
    env.reset(seed=0)
    raw = env._env._get_obs()
    t0 = time.perf_counter()
    for _ in range(steps):
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", UserWarning)
            action = env.expert_policy.get_action(raw)
        _, _, terminated, truncated, _ = env.step(np.asarray(action, dtype=np.float32))
        if terminated or truncated:
            env.reset(seed=0)
        raw = env._env._get_obs()
    return steps / (time.perf_counter() - t0)


def main(argv: list[str] | None = None) -> int:
    os.environ.setdefault("MUJOCO_GL", "egl")
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--task", default="push-v3")
    p.add_argument("--steps", type=int, default=200)
    args = p.parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(message)s")
    from lerobot.envs.metaworld import MetaworldEnv

    from lerobot_class.envs.metaworld_fast import FastMetaworldEnv

    # All envs live at once: MuJoCo's EGL contexts are made once per env and never freed mid-run.
    envs = [
        (label, MetaworldEnv(args.task, obs_type="pixels_agent_pos") if kw is None
         else FastMetaworldEnv(args.task, obs_type="pixels_agent_pos", **kw))
        for label, kw in CONFIGS
    ]  # fmt: skip
    rates = {label: steps_per_second(env, args.steps) for label, env in envs}
    stock = rates[CONFIGS[0][0]]
    print(f"| env ({args.task}, {args.steps} steps, OMP_NUM_THREADS={os.environ.get('OMP_NUM_THREADS')}) "
          "| steps/s | x stock |")  # fmt: skip
    print("|---|---:|---:|")
    for label, rate in rates.items():
        print(f"| {label} | {rate:.1f} | {rate / stock:.2f} |")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
