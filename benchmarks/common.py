"""What every benchmark script shares: the line that names the box and the commit a table was measured on.

Scripts run as `python benchmarks/<name>.py`, so this folder is on `sys.path` and `from common import machine`
needs no path edit; the tests find it through pytest's `pythonpath` setting (pyproject.toml).
"""

from __future__ import annotations

import os
import platform
import subprocess
from pathlib import Path


def cpu_model() -> str:
    """The CPU's model name (`platform.processor()` is empty on most Linux boxes; /proc/cpuinfo is not)."""
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or platform.machine()


def commit() -> str:
    """The checkout's short commit, with `+dirty` when the tree has uncommitted changes ('unknown' outside git)."""
    root = Path(__file__).resolve().parents[1]
    try:
        sha = subprocess.run(
            ["git", "rev-parse", "--short", "HEAD"], cwd=root, capture_output=True, text=True, check=True
        ).stdout.strip()
        dirty = subprocess.run(
            ["git", "status", "--porcelain", "--untracked-files=no"], cwd=root, capture_output=True, text=True
        ).stdout.strip()
    except (OSError, subprocess.CalledProcessError):
        return "unknown"
    return f"{sha}+dirty" if dirty else sha


def machine() -> str:
    """'<CPU model>, <n> CPUs, commit <sha>': the box and code a table was measured on, for its caption."""
    return f"{cpu_model()}, {os.cpu_count()} CPUs, commit {commit()}"
