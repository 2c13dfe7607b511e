"""Imported by LeRobot's plugin discovery (distribution `lerobot_policy_class`); registers every type."""

import lerobot_class  # noqa: F401
