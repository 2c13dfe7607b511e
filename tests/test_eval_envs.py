"""The project's env types under lerobot-eval's async vector env (`--eval.batch_size` > 1).

lerobot-eval reads each sub-env's `task_description` with `env.call` on every step; an `AsyncVectorEnv`
worker that raises on it shuts down, and the next step fails. LeRobot picks async envs with a batch of
0.7 x the CPU count by default, so on a machine with 3+ cores this is the path every user takes.
Reference: LeRobot's own env factory (what lerobot-eval calls) and the task strings the recorder writes.
"""

from __future__ import annotations

import os

os.environ.setdefault("MUJOCO_GL", "egl")

import numpy as np  # noqa: E402
import pytest  # noqa: E402

from lerobot_class.demos.record import TASKS  # noqa: E402

# env type -> (config kwargs that keep it cheap, the recording task whose frames it evaluates)
ENV_TYPES = {
    "pusht_rand_color": ({}, "pusht"),
    "aloha_fast": ({"observation_height": 48, "observation_width": 64}, "aloha_transfer_cube"),
    "aloha_dyn_cam": ({"observation_height": 48, "observation_width": 64}, "aloha_transfer_cube"),
    "fetch_push": ({}, "fetch_push"),
    "fetch_push_dyn_cam": ({}, "fetch_push"),
}


@pytest.mark.parametrize("env_type", sorted(ENV_TYPES))
def test_async_eval_env_reports_its_task_and_keeps_stepping(env_type):
    from lerobot.envs.configs import EnvConfig
    from lerobot.envs.factory import make_env

    import lerobot_class.envs.configs  # noqa: F401  (registers the env types)

    if env_type.startswith("fetch"):
        pytest.importorskip("gymnasium_robotics")
    kwargs, recorded_task = ENV_TYPES[env_type]
    cfg = EnvConfig.get_choice_class(env_type)(**kwargs)
    envs = make_env(cfg, n_envs=2, use_async_envs=True)
    vec = next(iter(next(iter(envs.values())).values()))
    try:
        assert type(vec).__name__ == "AsyncVectorEnv"
        vec.reset(seed=[0, 1])
        # The instruction the recorded frames carry, from both workers.
        assert list(vec.call("task_description")) == [TASKS[recorded_task].description] * 2
        _, reward, _, _, _ = vec.step(vec.action_space.sample())  # the workers survived the call
        assert np.asarray(reward).shape == (2,)
        assert list(vec.call("task_description")) == [TASKS[recorded_task].description] * 2
    finally:
        vec.close()
