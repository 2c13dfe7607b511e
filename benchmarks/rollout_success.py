"""class_knn's FetchPush success through `lerobot-rollout` on the simulated robot vs `lerobot-eval`, same seeds.

Why: the deployment path (`lerobot-rollout --robot.type=fetch_push_sim`, LeRobot's control loop, robot features
and processors) must act as the evaluation path does; on the same N seeded episodes the two success rates (and
each episode's success) should agree, any gap being the deployment path's.

Seeds: lerobot-eval resets episode i with `--seed + i`; the robot resets its episode i with `--robot.seed + i`.
The rollout uses the episodic strategy (it resets the policy at each episode, as lerobot-eval does; the base
strategy never does) with `--robot.auto_reset=false`, so each recorded episode is one whole simulator episode.

    python benchmarks/rollout_success.py --checkpoint outputs/quickstart/class_knn/checkpoints/last/pretrained_model
    python benchmarks/rollout_success.py --quick          # smoke run: a tiny checkpoint, 2 episodes
"""

from __future__ import annotations

import argparse
import json
import logging
import os
import shutil
import sys
import tempfile
from dataclasses import replace
from pathlib import Path

from common import machine

logger = logging.getLogger("rollout_success")

FPS, EPISODE_STEPS = 25, 50


def build_checkpoint(out: Path, episodes: int | None, steps: int | None) -> Path:
    """A class_knn checkpoint by the quickstart's FetchPush recipe (its preset; fewer episodes/steps if given)."""
    from lerobot_class.demos.record import record
    from lerobot_class.quickstart import PRESETS, train

    preset = PRESETS["fetch_push"]
    if steps is not None:
        preset = replace(preset, batch_size=min(preset.batch_size, 8))
    data, repo_id = out / "fetch_push_demos", "local/fetch_push_demos"
    if not data.exists():
        record("fetch_push", root=data, repo_id=repo_id, num_episodes=episodes or preset.episodes, seed=0,
               progress=False, **preset.record_kwargs)  # fmt: skip
    extra = ("--policy.heldout_fraction=0",) if steps is not None else ()
    checkpoints = train(
        "class_knn", data, repo_id, out, preset, steps or preset.steps, "cpu", None, extra=extra
    )
    return checkpoints / "last" / "pretrained_model"


def image_key(checkpoint: Path) -> str:
    """The policy's camera key (the rollout maps the robot's `observation.images.front` onto it)."""
    features = json.loads((checkpoint / "config.json").read_text())["input_features"]
    return next(k for k, v in features.items() if v["type"] == "VISUAL")


def run_rollout(
    checkpoint: Path, work: Path, n: int, seed: int, episode_time_s: float, device: str
) -> list[dict]:
    """`lerobot-rollout --strategy.type=episodic` over n episodes; the robot's per-episode results."""
    from lerobot_class.quickstart import run_entry_point

    results = work / "rollout_results.jsonl"
    results.unlink(missing_ok=True)
    shutil.rmtree(work / "rollout_dataset", ignore_errors=True)
    key = image_key(checkpoint)
    rename = (
        [] if key == "observation.images.front" else [f'--rename_map={{"observation.images.front": "{key}"}}']
    )
    run_entry_point([
        sys.executable, "-m", "lerobot.scripts.lerobot_rollout", "--strategy.type=episodic",
        f"--policy.path={checkpoint}", f"--policy.device={device}", "--robot.type=fetch_push_sim",
        f"--robot.seed={seed}", f"--robot.episode_steps={EPISODE_STEPS}", "--robot.auto_reset=false",
        f"--robot.results_path={results}", f"--robot.calibration_dir={work / 'calibration'}", f"--fps={FPS}",
        "--play_sounds=false", "--dataset.repo_id=local/rollout_success", f"--dataset.root={work / 'rollout_dataset'}",
        "--dataset.single_task=push the block to the goal", f"--dataset.num_episodes={n}",
        f"--dataset.episode_time_s={episode_time_s}", "--dataset.reset_time_s=0", f"--dataset.fps={FPS}",
        "--dataset.push_to_hub=false", *rename,
    ], log=work / "rollout.log")  # fmt: skip
    rows = [json.loads(line) for line in results.read_text().splitlines()]
    return [r for r in rows if r["steps"] > 0][:n]


def run_eval(checkpoint: Path, work: Path, n: int, seed: int, device: str) -> list[dict]:
    """`lerobot-eval --env.type=fetch_push` over the same n seeds; its per-episode results."""
    from lerobot_class.quickstart import run_entry_point

    out = work / "eval"
    shutil.rmtree(out, ignore_errors=True)
    run_entry_point([
        sys.executable, "-m", "lerobot.scripts.lerobot_eval", f"--policy.path={checkpoint}",
        f"--policy.device={device}", "--env.type=fetch_push", f"--env.episode_length={EPISODE_STEPS}",
        f"--eval.n_episodes={n}", "--eval.batch_size=1", "--eval.use_async_envs=false", f"--seed={seed}",
        f"--output_dir={out}",
    ], log=work / "eval.log")  # fmt: skip
    successes = json.loads((out / "eval_info.json").read_text())["per_task"][0]["metrics"]["successes"]
    return [
        {"seed": seed + i, "success": bool(s)} for i, s in enumerate(successes)
    ]  # batch 1: episode i, seed+i


def main(argv: list[str] | None = None) -> dict:
    """Both success rates, their difference and the per-seed agreement (printed as JSON, returned)."""
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument(
        "--checkpoint", type=Path, help="class_knn pretrained_model folder (default: build one)"
    )
    parser.add_argument("--episodes", type=int, default=20, help="seeded episodes in each path")
    parser.add_argument("--seed", type=int, default=1000, help="episode i uses seed + i in both paths")
    parser.add_argument("--episode-time-s", type=float, default=3.5,
                        help="wall-clock seconds of a rollout episode (>= 50 ticks at 25 Hz; the robot holds after)")  # fmt: skip
    parser.add_argument("--work-dir", type=Path, help="folder for datasets, logs and the built checkpoint")
    parser.add_argument("--device", default="cpu")
    parser.add_argument("--quick", action="store_true", help="smoke run: tiny checkpoint, 2 episodes")
    args = parser.parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(message)s")
    os.environ.setdefault("MUJOCO_GL", "egl")
    n = 2 if args.quick else args.episodes
    work = args.work_dir or Path(tempfile.mkdtemp(prefix="rollout_success_"))
    work.mkdir(parents=True, exist_ok=True)
    checkpoint = args.checkpoint or build_checkpoint(
        work, episodes=4 if args.quick else None, steps=2 if args.quick else None
    )
    rollout = run_rollout(checkpoint, work, n, args.seed, args.episode_time_s, args.device)
    evaluation = run_eval(checkpoint, work, n, args.seed, args.device)
    by_seed = {int(e["seed"]): bool(e["success"]) for e in evaluation}
    incomplete = [r["seed"] for r in rollout if not r["complete"]]
    if incomplete:
        logger.warning("Rollout episodes cut short (raise --episode-time-s): seeds %s", incomplete)
    rollout_rate = 100.0 * sum(r["success"] for r in rollout) / max(len(rollout), 1)
    eval_rate = 100.0 * sum(by_seed.values()) / max(len(by_seed), 1)
    summary = {
        "checkpoint": str(checkpoint),
        "episodes": n,
        "seeds": [args.seed, args.seed + n - 1],
        "rollout_success_%": rollout_rate,
        "eval_success_%": eval_rate,
        "difference_points": rollout_rate - eval_rate,
        "same_outcome_episodes": sum(by_seed.get(r["seed"]) == r["success"] for r in rollout),
        "rollout_episodes_cut_short": len(incomplete),
        "machine": machine(),
    }
    print(json.dumps(summary, indent=2))
    return summary


if __name__ == "__main__":
    main()
