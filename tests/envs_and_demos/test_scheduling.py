"""The recorder never leaves the process at the real-time priority that the AV1 encoder sets as root."""

from __future__ import annotations

import os

import pytest


@pytest.mark.skipif(not hasattr(os, "sched_setscheduler"), reason="POSIX scheduling only")
def test_recording_returns_the_process_to_normal_scheduling(tmp_path):
    from lerobot_class.demos.record import record

    try:  # what SVT-AV1 does to the encoding thread when it may
        os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(1))
    except PermissionError:
        pytest.skip("not allowed to set real-time scheduling here (not root)")
    try:
        record("pusht", root=tmp_path / "d", repo_id="local/d", num_episodes=1, driver="random", max_steps=5,
               progress=False)  # fmt: skip
        assert os.sched_getscheduler(0) == os.SCHED_OTHER
    finally:
        os.sched_setscheduler(0, os.SCHED_OTHER, os.sched_param(0))
