"""Times stock gym_aloha AlohaTransferCube-v0 against the top-only fast env, and checks they agree.

Both envs are reset with the same seed and stepped in lockstep with the scripted expert's actions (so
the arms move and the cube is picked up, as in a real rollout); each ``step`` call is timed on its own.
The ``top`` images and ``agent_pos`` of every step (and the reset images) must be identical.

    MUJOCO_GL=egl python benchmarks/aloha_render.py --steps 20
"""

from __future__ import annotations

import argparse
import os
import time

os.environ.setdefault("MUJOCO_GL", "egl")

import gym_aloha  # noqa: E402,F401  (registers gym_aloha/*)
import gymnasium  # noqa: E402
import numpy as np  # noqa: E402

from lerobot_class.demos.aloha_expert import plan_transfer_cube  # noqa: E402
from lerobot_class.envs.aloha_fast import make_aloha_env  # noqa: E402


def main() -> None:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--steps", type=int, default=20, help="steps per env (at most 400)")
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args()

    plan = plan_transfer_cube(args.seed)
    if not 0 < args.steps <= len(plan):
        parser.error(f"--steps must be in [1, {len(plan)}]")
    actions = plan.joint_actions[: args.steps]

    envs = {
        "stock": gymnasium.make(
            "gym_aloha/AlohaTransferCube-v0", obs_type="pixels_agent_pos", max_episode_steps=400
        ),
        "fast (top only)": make_aloha_env(cameras=("top",), max_episode_steps=400),
        "fast (no camera)": make_aloha_env(obs_type="agent_pos", max_episode_steps=400),
    }
    obs = {name: env.reset(seed=args.seed)[0] for name, env in envs.items()}
    same_top = bool(np.array_equal(obs["stock"]["pixels"]["top"], obs["fast (top only)"]["pixels"]["top"]))
    same_pos = True
    elapsed = dict.fromkeys(envs, 0.0)
    for action in actions:
        for name, env in envs.items():
            t0 = time.perf_counter()
            obs[name] = env.step(action)[0]
            elapsed[name] += time.perf_counter() - t0
        stock, fast = obs["stock"], obs["fast (top only)"]
        same_top &= bool(np.array_equal(stock["pixels"]["top"], fast["pixels"]["top"]))
        same_pos &= bool(np.array_equal(stock["agent_pos"], fast["agent_pos"]))
        same_pos &= bool(np.array_equal(stock["agent_pos"], obs["fast (no camera)"]["agent_pos"]))

    rates = {name: args.steps / seconds for name, seconds in elapsed.items()}
    print(f"{args.steps} expert steps, seed {args.seed}")
    for name, rate in rates.items():
        print(f"  {name:<17} {rate:8.2f} steps/s  ({rates[name] / rates['stock']:.2f}x stock)")
    print(f"top images identical: {same_top}; agent_pos identical: {same_pos}")
    for env in envs.values():
        env.close()
    if not (same_top and same_pos):
        raise SystemExit(1)


if __name__ == "__main__":
    main()
