"""The dataset card of a recording: what was recorded, with what, and how often the expert succeeded."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING

from ..atomic import write_text

if TYPE_CHECKING:
    from .recovery import RecordState
    from .tasks import TaskSpec


@dataclass
class RecordReport:
    """What a recording reports (and its card states): its root, episodes recorded and dropped, expert success."""

    root: Path
    recorded: int
    dropped: int
    success_rate: float


def dataset_card_kwargs(repo_id: str, spec: TaskSpec, state: RecordState, report: RecordReport) -> dict:
    """Our description and tags, as keyword arguments of LeRobot's `create_lerobot_dataset_card`.

    `LeRobotDataset.push_to_hub(**these)` rebuilds the Hub card from them, so a push keeps our text.
    """
    expert = (
        "random-walk driver (smoke-test data, not demonstrations)"
        if state.driver == "random"
        else (f"lerobot_class scripted {spec.name} expert")
    )
    variant_flag = " --variant=" + state.variant if state.variant else ""
    description = f"""Recorded with `lerobot-class record --task={state.task}{variant_flag} --seed={state.seed} \
--dataset.num_episodes={state.recorded}` (lerobot_policy_class), for CLASS (Contrastive Learning via Action Sequence \
Supervision).

- task: {spec.description}
- expert: {expert}
- variant: {state.variant or "none (fixed)"}
- seeds: first seed {state.seed}, {state.recorded + state.dropped} seeds tried, seeds used: {state.seeds}
- episodes: {state.recorded} recorded, {state.dropped} dropped (expert failures)
- expert success rate: {report.success_rate:.1%}
- fps {spec.fps}, at most {state.max_steps} steps per episode; features: {sorted(spec.features)}
"""
    tags = ["CLASS", spec.name, *([state.variant] if state.variant else [])]
    return {"tags": tags, "license": "apache-2.0", "dataset_description": description}


def write_dataset_card(
    root: Path, repo_id: str, spec: TaskSpec, state: RecordState, report: RecordReport
) -> dict:
    """README.md in the dataset root, built by LeRobot's own card function; returns its keyword arguments.

    Built exactly as `LeRobotDataset.push_to_hub` builds the card it uploads (same template, same
    `meta/info.json`), so the local README and the pushed one are the same text.
    """
    from lerobot.datasets import LeRobotDatasetMetadata
    from lerobot.datasets.utils import create_lerobot_dataset_card

    kwargs = dataset_card_kwargs(repo_id, spec, state, report)
    meta = LeRobotDatasetMetadata(repo_id, root=root)
    card = create_lerobot_dataset_card(dataset_info=meta.info, repo_id=repo_id, **kwargs)
    write_text(Path(root) / "README.md", str(card))
    return kwargs
