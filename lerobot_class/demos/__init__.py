"""Scripted experts and the recorder that turns their episodes into LeRobotDatasets."""
