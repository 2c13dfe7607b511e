"""Steps/s of the FetchPush image env with MuJoCo's anti-aliasing (the default) and without (`multisamples=0`).

Both envs are reset with the same seeds and stepped in lockstep with the scripted expert's actions (computed on
the default env), each `step` timed on its own, so load on a shared machine hits both rows alike. Checked on
every step: the two envs' states (`agent_pos`) are equal and each frame has the 96x96x3 shape; exit status 1
otherwise. A step here is what recording and lerobot-eval pay per frame: physics plus one render.

    MUJOCO_GL=egl python benchmarks/fetch_render.py                  # 5 episodes of 50 steps
    MUJOCO_GL=egl python benchmarks/fetch_render.py --quick --out=/tmp/fetch_render.md
"""

from __future__ import annotations

import argparse
import os
import time
from pathlib import Path

os.environ.setdefault("MUJOCO_GL", "egl")

import numpy as np  # noqa: E402
from common import machine

from lerobot_class.atomic import write_text  # noqa: E402
from lerobot_class.demos.fetch_expert import FetchPushExpert  # noqa: E402
from lerobot_class.envs.fetch import IMAGE_SIZE, MAX_STEPS, make_fetch_env  # noqa: E402

DEFAULT, FLAT = "anti-aliased (MuJoCo's 4 samples, the default)", "no anti-aliasing (multisamples=0)"


def run(episodes: int, steps: int) -> tuple[dict[str, float], list[str]]:
    """Steps/s per row and the failed checks (empty when the envs agree)."""
    envs = {DEFAULT: make_fetch_env(), FLAT: make_fetch_env(multisamples=0)}
    spent, failures, shape = dict.fromkeys(envs, 0.0), [], (IMAGE_SIZE, IMAGE_SIZE, 3)
    expert = FetchPushExpert()
    for seed in range(episodes):
        obs = {name: env.reset(seed=seed)[0] for name, env in envs.items()}
        expert.reset(envs[DEFAULT])
        for t in range(steps):
            action = expert.act(envs[DEFAULT])
            for name, env in envs.items():
                start = time.perf_counter()
                obs[name], *_ = env.step(action)
                spent[name] += time.perf_counter() - start
                if obs[name]["pixels"].shape != shape:
                    failures.append(f"{name}: frame {obs[name]['pixels'].shape} at seed {seed} step {t}")
            if not np.array_equal(obs[DEFAULT]["agent_pos"], obs[FLAT]["agent_pos"]):
                failures.append(f"states differ at seed {seed} step {t}")
    for env in envs.values():
        env.close()
    return {name: episodes * steps / s for name, s in spent.items()}, failures


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--episodes", type=int, default=5)
    parser.add_argument("--steps", type=int, default=MAX_STEPS, help="steps per episode")
    parser.add_argument("--quick", action="store_true", help="1 episode of 5 steps (a smoke run)")
    parser.add_argument("--out", type=Path, help="also write the table here")
    args = parser.parse_args()
    if args.quick:
        args.episodes, args.steps = 1, 5
    rates, failures = run(args.episodes, args.steps)
    base = rates[DEFAULT]
    lines = [
        f"FetchPush image env, {args.episodes} episodes x {args.steps} expert steps, {machine()}",
        "",
        "| render | steps/s | x default |",
        "|---|---:|---:|",
        *(f"| {name} | {rate:.1f} | {rate / base:.2f} |" for name, rate in rates.items()),
        "",
        "states identical step for step" if not failures else f"FAILED: {failures[:5]}",
    ]
    text = "\n".join(lines)
    print(text)
    if args.out:
        write_text(args.out, text + "\n")
    return 1 if failures else 0


if __name__ == "__main__":
    raise SystemExit(main())
