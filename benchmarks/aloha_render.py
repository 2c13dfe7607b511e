"""Steps/s of Aloha transfer-cube envs: stock gym_aloha, top-only at 480x640, top-only at reduced sizes.

All envs are reset with the same seed and stepped in lockstep with the scripted expert's actions (so the
arms move and the cube is picked up, as in a real rollout); each ``step`` call is timed on its own, so
load on a shared machine hits every row alike. Rows:

- stock: ``gym_aloha/AlohaTransferCube-v0`` (renders 3 cameras at 480x640, returns ``top``);
- top 480x640: the top-only env at the stock size (today's ``aloha_fast``; pixels equal the stock env's);
- top HxW: the top-only env rendering directly at HxW (shadow map scaled with the image);
- top HxW, 4096 shadow: the same with the stock shadow map, to show what the scaled map buys;
- top HxW, no shadows: ``shadow_size=0`` (opt-in: a flatter image than the stock one);
- top HxW, no anti-aliasing: ``multisamples=0`` (opt-in: harder edges);
- top HxW, flat: both (what `benchmarks/success.py --scale cpu` records and evaluates Aloha with);
- no camera: ``obs_type="agent_pos"``, physics only.

Checked on every step: the full physics state (qpos, qvel, act) of every env equals the stock env's, the
480x640 top image equals the stock one, and each image has its requested shape. Exit status 1 otherwise.
The last lines estimate render+physics time to record 50 demos and evaluate 50 episodes per size.

    MUJOCO_GL=egl python benchmarks/aloha_render.py                  # 50 steps, 240x320 120x160 96x128
    MUJOCO_GL=egl python benchmarks/aloha_render.py --quick --out=/tmp/aloha_render.md
"""

from __future__ import annotations

import argparse
import os
import tempfile
import time
from pathlib import Path

os.environ.setdefault("MUJOCO_GL", "egl")

import gym_aloha  # noqa: E402,F401  (registers gym_aloha/*)
import gymnasium  # noqa: E402
import numpy as np  # noqa: E402

from lerobot_class.demos.aloha_expert import plan_transfer_cube  # noqa: E402
from lerobot_class.envs.aloha_fast import STOCK_SHADOW_SIZE, make_aloha_env, scaled_shadow_size  # noqa: E402

STOCK, TODAY = "stock (3 cameras)", "top 480x640"
EVAL_STEPS = 400  # LeRobot's Aloha episode length


def _size(text: str) -> tuple[int, int]:
    height, width = (int(v) for v in text.lower().split("x"))
    return height, width


def _state(env: gymnasium.Env) -> np.ndarray:
    return env.unwrapped._env.physics.get_state()


def build_envs(sizes: list[tuple[int, int]]) -> dict[str, tuple[gymnasium.Env, tuple[int, int] | None]]:
    """name -> (env, expected top image size or None)."""
    kw = {"max_episode_steps": EVAL_STEPS}
    envs = {
        STOCK: (
            gymnasium.make("gym_aloha/AlohaTransferCube-v0", obs_type="pixels_agent_pos", **kw),
            (480, 640),
        ),
        TODAY: (make_aloha_env(cameras=("top",), **kw), (480, 640)),
    }
    for h, w in sizes:
        sized = {"observation_height": h, "observation_width": w, **kw}
        envs[f"top {h}x{w}"] = (make_aloha_env(**sized), (h, w))
        if scaled_shadow_size(h, w) != STOCK_SHADOW_SIZE:
            envs[f"top {h}x{w}, {STOCK_SHADOW_SIZE} shadow"] = (
                make_aloha_env(shadow_size=STOCK_SHADOW_SIZE, **sized),
                (h, w),
            )
        envs[f"top {h}x{w}, no shadows"] = (make_aloha_env(shadow_size=0, **sized), (h, w))
        envs[f"top {h}x{w}, no anti-aliasing"] = (make_aloha_env(multisamples=0, **sized), (h, w))
        envs[f"top {h}x{w}, flat"] = (make_aloha_env(shadow_size=0, multisamples=0, **sized), (h, w))
    envs["no camera"] = (make_aloha_env(obs_type="agent_pos", **kw), None)
    return envs


def run(steps: int, seed: int, sizes: list[tuple[int, int]]) -> tuple[dict[str, float], list[str]]:
    """Steps/s per env name and the list of failed checks (empty when all agree)."""
    actions = plan_transfer_cube(seed).joint_actions[:steps]
    envs = build_envs(sizes)
    failures: list[str] = []

    def check(obs: dict, t: int) -> None:
        ref_state, ref_top = _state(envs[STOCK][0]), obs[STOCK]["pixels"]["top"]
        for name, (env, size) in envs.items():
            if not np.array_equal(_state(env), ref_state):
                failures.append(f"step {t}: {name} physics state differs from stock")
            if size is not None and obs[name]["pixels"]["top"].shape != (*size, 3):
                failures.append(f"step {t}: {name} image shape {obs[name]['pixels']['top'].shape}")
        if not np.array_equal(obs[TODAY]["pixels"]["top"], ref_top):
            failures.append(f"step {t}: {TODAY} top image differs from stock")

    obs = {name: env.reset(seed=seed)[0] for name, (env, _) in envs.items()}
    check(obs, 0)
    elapsed = dict.fromkeys(envs, 0.0)
    for t, action in enumerate(actions, start=1):
        for name, (env, _) in envs.items():
            t0 = time.perf_counter()
            obs[name] = env.step(action)[0]
            elapsed[name] += time.perf_counter() - t0
        check(obs, t)
    for env, _ in envs.values():
        env.close()
    return {name: steps / seconds for name, seconds in elapsed.items()}, failures


def demo_steps(num: int, seed: int = 0) -> int:
    """Steps the recorder takes for `num` expert demos (each stops at success), from the render-free env."""
    env = make_aloha_env(obs_type="agent_pos", max_episode_steps=EVAL_STEPS)
    total = 0
    for s in range(seed, seed + num):
        env.reset(seed=s)
        t = 0
        for action in plan_transfer_cube(s).joint_actions:
            t += 1
            if env.step(action)[4]["is_success"]:
                break
        total += t
    env.close()
    return total


def report(rates: dict[str, float], steps: int, seed: int, n_demos: int, n_demo_steps: int) -> str:
    lines = [
        f"{steps} expert steps (seed {seed}) per env, stepped in lockstep; render + physics only.",
        "",
        "| env | steps/s | x stock | x top 480x640 |",
        "|---|---:|---:|---:|",
    ]
    for name, rate in rates.items():
        lines.append(f"| {name} | {rate:.2f} | {rate / rates[STOCK]:.2f} | {rate / rates[TODAY]:.2f} |")
    eval_steps = 50 * EVAL_STEPS
    lines += [
        "",
        f"Estimated env time: record 50 demos ({n_demo_steps * 50 // n_demos} steps, measured on "
        f"{n_demos} seeds) / evaluate 50 episodes ({eval_steps} steps, worst case 400 each):",
        "",
    ]
    for name, rate in rates.items():
        if name.startswith("top") or name == STOCK:
            record_min = n_demo_steps * 50 / n_demos / rate / 60
            lines.append(f"- {name}: {record_min:.1f} min / {eval_steps / rate / 60:.1f} min")
    return "\n".join(lines) + "\n"


def _write_atomic(path: Path, text: str) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.")
    with os.fdopen(fd, "w") as f:
        f.write(text)
    os.replace(tmp, path)


def main() -> None:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--steps", type=int, default=50, help="steps per env (at most 400)")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--sizes", type=_size, nargs="+", default=[(240, 320), (120, 160), (96, 128)],
                        metavar="HxW", help="reduced sizes to time")  # fmt: skip
    parser.add_argument("--demo-seeds", type=int, default=10, help="seeds whose demo lengths are counted")
    parser.add_argument("--quick", action="store_true", help="3 steps, one reduced size (smoke test)")
    parser.add_argument("--out", type=Path, default=None, help="also write the table (markdown) here")
    args = parser.parse_args()
    if args.quick:
        args.steps, args.sizes, args.demo_seeds = 3, [(120, 160)], 1
    if not 0 < args.steps <= EVAL_STEPS:
        parser.error(f"--steps must be in [1, {EVAL_STEPS}]")

    rates, failures = run(args.steps, args.seed, args.sizes)
    text = report(rates, args.steps, args.seed, args.demo_seeds, demo_steps(args.demo_seeds, args.seed))
    text += "\nchecks: " + ("all physics states identical to stock, 480x640 top identical" if not failures
                            else f"{len(failures)} FAILED: " + "; ".join(failures[:5])) + "\n"  # fmt: skip
    print(text, end="")
    if args.out is not None:
        _write_atomic(args.out, text)
    if failures:
        raise SystemExit(1)


if __name__ == "__main__":
    main()
