"""LeRobot's torchcodec fallback reaches the user as one line, once, wherever a dataset picks its backend."""

from __future__ import annotations

import logging
import subprocess
import sys

from lerobot_class import log_filters


def test_torchcodec_fallback_is_one_line_once(caplog):
    log_filters.install()
    log_filters.install()  # idempotent: one filter
    logger = logging.getLogger(log_filters.TORCHCODEC_LOGGER)
    assert sum(isinstance(f, log_filters.TorchcodecFallback) for f in logger.filters) == 1
    for f in logger.filters:
        if isinstance(f, log_filters.TorchcodecFallback):
            f.said = False
    traceback = "Could not load libtorchcodec.\n  1. FFmpeg is not properly installed\n[end of traceback]"
    with caplog.at_level(logging.WARNING, logger=log_filters.TORCHCODEC_LOGGER):
        for _ in range(3):
            logger.warning(
                f"{traceback}\n'torchcodec' is installed but cannot be loaded. Falling back to 'pyav'."
            )
        logger.warning("an unrelated warning")
    assert [r.getMessage() for r in caplog.records] == [log_filters.ONE_LINE, "an unrelated warning"]


def test_lerobot_dataset_backend_probe_prints_no_traceback():
    """In a fresh interpreter importing the plugin, LeRobot's backend probe leaves at most our one line."""
    code = (
        "import lerobot_policy_class\n"
        "from lerobot.utils.import_utils import get_safe_default_video_backend\n"
        "print(get_safe_default_video_backend()); get_safe_default_video_backend()\n"
    )
    proc = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, proc.stderr[-3000:]
    assert proc.stdout.split()[-1] in ("pyav", "torchcodec")
    assert "Traceback" not in proc.stderr and "libtorchcodec" not in proc.stderr, proc.stderr[-3000:]
    assert proc.stderr.count(log_filters.ONE_LINE) <= 1
