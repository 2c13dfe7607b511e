"""`--robot.type=fetch_push_sim`: the config of the simulated FetchPush robot (light: no simulator import)."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

from lerobot.robots.config import RobotConfig

# The defaults repeat lerobot_class.envs.fetch's IMAGE_SIZE, FPS and MAX_STEPS (tests/deployment/test_robot.py checks them):
# importing that module here would load gymnasium at plugin registration.
DEFAULT_SIM_ID = "fetch_push_sim"


@RobotConfig.register_subclass("fetch_push_sim")
@dataclass(kw_only=True)
class FetchPushSimConfig(RobotConfig):
    """The FetchPush simulator behind LeRobot's Robot interface (see `fetch_push_sim.FetchPushSim`).

    Episode `i` since connect is the env reset with `seed + i`, as lerobot-eval seeds episode `i` of
    `--seed`: the same seeds give the same episodes in both.
    """

    #: first episode's reset seed (lerobot-eval's default `--seed` is 1000)
    seed: int = 1000
    #: None: the fixed camera; "dyn_cam": the camera moving on a sphere (paper Appendix E.1)
    variant: str | None = None
    #: steps per episode (the env's own time limit, lerobot-eval's `--env.episode_length`)
    episode_steps: int = 50
    #: the control rate the data is recorded at (sim steps are 0.04 s); pass the same `--fps` / `--dataset.fps`
    fps: int = 25
    image_size: int = 96
    #: anti-aliasing samples (None: MuJoCo's 4; 0: none): render with the setting the training data used
    multisamples: int | None = None
    #: the camera's name: the dataset key is `observation.images.<camera_key>`
    camera_key: str = "front"
    #: True: start the next seed's episode as soon as one ends (base rollouts, lerobot-record). False: hold the
    #: final state (actions ignored) until LeRobot's "return to initial position" between episodes (episodic
    #: rollouts), so that every recorded episode is exactly one simulator episode.
    auto_reset: bool = True
    #: end an episode at its first success (lerobot-eval does not: it runs the whole episode)
    end_on_success: bool = False
    #: a JSON-lines file that gets one line per finished episode (seed, success, steps)
    results_path: Path | None = None
    #: the name under which the connected simulator is found by `--teleop.type=fetch_push_expert`
    sim_id: str = DEFAULT_SIM_ID

    def __post_init__(self) -> None:
        super().__post_init__()
        if self.variant not in (None, "dyn_cam"):
            raise ValueError(f"Unknown FetchPush variant {self.variant!r}; valid: [None, 'dyn_cam'].")
        if self.episode_steps < 1:
            raise ValueError(f"episode_steps must be >= 1, got {self.episode_steps}")
