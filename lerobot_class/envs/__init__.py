"""Simulated tasks: faster renderers, heterogeneous (visual-shift) variants, and their LeRobot env configs."""
