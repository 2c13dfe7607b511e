"""Pre/post-processing of class_knn: LeRobot's default steps.

Inputs: rename -> batch dim -> device -> normalise (images mean/std: ImageNet stats by LeRobot's default
`use_imagenet_stats`; state and action min-max to [-1, 1], as the reference implementation). Outputs:
unnormalise the retrieved chunk's actions -> CPU.
"""

from __future__ import annotations

from typing import Any

import torch
from lerobot.processor import PolicyAction, PolicyProcessorPipeline, make_default_pre_post_processors

from .configuration_class_knn import ClassKnnConfig


def make_class_knn_pre_post_processors(
    config: ClassKnnConfig,
    dataset_stats: dict[str, dict[str, torch.Tensor]] | None = None,
) -> tuple[
    PolicyProcessorPipeline[dict[str, Any], dict[str, Any]],
    PolicyProcessorPipeline[PolicyAction, PolicyAction],
]:
    return make_default_pre_post_processors(config, dataset_stats)


def normalizer_stats(preprocessor: PolicyProcessorPipeline) -> dict[str, dict[str, Any]]:
    """The statistics a (loaded) preprocessor normalises with: a checkpoint's own, whatever dataset it now reads."""
    for step in preprocessor.steps:
        if getattr(step, "stats", None):
            return step.stats
    raise ValueError("This preprocessor has no normalisation step with statistics.")
