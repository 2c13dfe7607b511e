"""Simulated tasks: faster renderers, heterogeneous (visual-shift) variants, and their LeRobot env configs."""

from __future__ import annotations

import numbers


def check_render_setting(name: str, value: object, hint: str) -> None:
    """A render-only env setting (shadow map size, anti-aliasing samples) is None or an int >= 0."""
    if value is not None and (
        isinstance(value, bool) or not isinstance(value, numbers.Integral) or value < 0
    ):
        raise ValueError(f"{name} must be an int >= 0 or None ({hint}), got {value!r}")
