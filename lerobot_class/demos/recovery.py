"""Crash recovery of a recording: the sidecar that makes it resumable, and the check that drops a torn tail.

Durability: an episode counts as recorded only once LeRobot has closed its data file, its video and its row of
meta/episodes (the dataset is finalised after every episode; the next one is appended by
`LeRobotDataset.resume`, into new files). A run killed at any moment leaves its finished episodes intact plus
at most a torn tail (files of the in-flight episode), which the next run detects and drops.
"""

from __future__ import annotations

import json
import logging
import shutil
from dataclasses import asdict, dataclass, field
from pathlib import Path

from ..atomic import fsync_dir, write_json

logger = logging.getLogger(__name__)

SIDECAR = "meta/class_record.json"
COMMITTED = "meta/class_record_committed.json"  # info.json + stats.json as of the last durable episode


class RecordingNotResumableError(RuntimeError):
    """A recording root whose durable episodes cannot be trusted; the message names the root and the problem."""


@dataclass
class RecordState:
    """The sidecar that makes a recording resumable and refuses to mix two different recordings.

    `next_seed` is the seed of the episode being attempted; it only advances once that episode is durable
    (or dropped), so a resumed recording tries exactly the seeds an uninterrupted one would.
    """

    task: str
    variant: str | None
    driver: str
    seed: int
    max_steps: int
    next_seed: int = 0
    recorded: int = 0
    dropped: int = 0
    seeds: list[int] = field(default_factory=list)
    image_size: list[int] | None = None  # [height, width] of a sized camera; None for fixed-size tasks
    video: bool = True  # cameras as AV1 video (False: PNG images in the parquet files)
    render: dict[str, int] = field(default_factory=dict)  # render-only env settings (evaluate with the same)

    def same_recording(self, other: RecordState) -> bool:
        keys = ("task", "variant", "driver", "seed", "max_steps", "image_size", "video", "render")
        return all(getattr(self, k) == getattr(other, k) for k in keys)


def read_state(root: Path) -> RecordState | None:
    path = root / SIDECAR
    if not path.exists():
        return None
    try:
        return RecordState(**json.loads(path.read_text()))
    except (ValueError, TypeError) as err:
        raise RecordingNotResumableError(
            f"{root} cannot be resumed: its recording sidecar {path} is unreadable ({err}). "
            "Delete the root or choose another --dataset.root."
        ) from err


INFO_JSON, STATS_JSON, TASKS_PARQUET = "meta/info.json", "meta/stats.json", "meta/tasks.parquet"
EPISODES_PARQUET = "meta/episodes/chunk-{chunk_index:03d}/file-{file_index:03d}.parquet"


def snapshot_committed(root: Path) -> None:
    """Keep info.json + stats.json as of the last durable episode: LeRobot rewrites both in place while saving
    the next one, and a kill then can leave them torn or counting an episode that never became durable."""
    write_json(
        root / COMMITTED,
        {
            "info": json.loads((root / INFO_JSON).read_text()),
            "stats": json.loads((root / STATS_JSON).read_text()),
        },
    )


def _not_resumable(root: Path, what: str) -> RecordingNotResumableError:
    return RecordingNotResumableError(
        f"{root} cannot be resumed: {what}. Its intact episodes cannot be told apart from damaged ones; "
        "delete the root (or choose another --dataset.root) and record again."
    )


def durable_episodes(root: Path) -> list[dict]:
    """The rows of meta/episodes, in order, from its readable files; a torn last file is a tail (ignored)."""
    import pyarrow.parquet as pq

    files = sorted((root / "meta" / "episodes").glob("chunk-*/file-*.parquet"))
    rows: list[dict] = []
    torn: Path | None = None
    for path in files:
        try:
            names = [n for n in pq.read_schema(path).names if not n.startswith("stats/")]
            table = pq.read_table(path, columns=names)
        except Exception as err:  # no footer (killed while writing), truncated...
            if torn is None:
                torn = path
                logger.debug("Unreadable episodes file %s: %s", path, err)
                continue
        if torn is not None:
            raise _not_resumable(
                root, f"{torn.relative_to(root)} is unreadable but later episode files exist"
            )
        rows.extend(table.to_pylist())
    for k, row in enumerate(rows):
        start = rows[k - 1]["dataset_to_index"] if k else 0
        if row["episode_index"] != k or row["dataset_from_index"] != start:
            raise _not_resumable(
                root,
                f"meta/episodes is not a contiguous run of episodes (row {k}: episode {row['episode_index']}, "
                f"frames from {row['dataset_from_index']}, expected episode {k} from {start})",
            )
    return rows


def _episode_files(root: Path, rows: list[dict]) -> tuple[dict[Path, int], dict[Path, float], set[Path]]:
    """(data file -> frames, video file -> seconds, episodes files) that the durable rows refer to."""
    info = json.loads((root / INFO_JSON).read_text()) if (root / INFO_JSON).exists() else {}
    data_tpl = info.get("data_path", "data/chunk-{chunk_index:03d}/file-{file_index:03d}.parquet")
    video_tpl = info.get("video_path", "videos/{video_key}/chunk-{chunk_index:03d}/file-{file_index:03d}.mp4")
    video_keys = [
        k[len("videos/") : -len("/chunk_index")]
        for k in (rows[0] if rows else {})
        if k.startswith("videos/") and k.endswith("/chunk_index")
    ]
    data: dict[Path, int] = {}
    videos: dict[Path, float] = {}
    episodes: set[Path] = set()
    for row in rows:
        path = root / data_tpl.format(chunk_index=row["data/chunk_index"], file_index=row["data/file_index"])
        data[path] = data.get(path, 0) + row["length"]
        episodes.add(
            root
            / EPISODES_PARQUET.format(
                chunk_index=row["meta/episodes/chunk_index"], file_index=row["meta/episodes/file_index"]
            )
        )
        for key in video_keys:
            path = root / video_tpl.format(
                video_key=key,
                chunk_index=row[f"videos/{key}/chunk_index"],
                file_index=row[f"videos/{key}/file_index"],
            )
            videos[path] = max(videos.get(path, 0.0), row[f"videos/{key}/to_timestamp"])
    return data, videos, episodes


def _check_episode_files(root: Path, rows: list[dict], fps: float) -> None:
    """Every durable episode's data and video files exist and hold its frames; else not resumable."""
    import pyarrow.parquet as pq
    from lerobot.datasets.video_utils import get_video_duration_in_s

    data, videos, _ = _episode_files(root, rows)
    for path, frames in data.items():
        try:
            stored = pq.ParquetFile(path).metadata.num_rows
        except Exception as err:
            raise _not_resumable(
                root, f"the data file {path.relative_to(root)} is missing or unreadable ({err})"
            ) from err
        if stored != frames:
            raise _not_resumable(
                root, f"{path.relative_to(root)} holds {stored} frames, its episodes {frames}"
            )
    for path, seconds in videos.items():
        try:
            duration = get_video_duration_in_s(path)
        except Exception as err:
            raise _not_resumable(
                root, f"the video {path.relative_to(root)} is missing or unreadable ({err})"
            ) from err
        if duration + 1.5 / fps < seconds:
            raise _not_resumable(
                root, f"{path.relative_to(root)} lasts {duration:.2f} s, its episodes {seconds:.2f} s"
            )


def drop_torn_tail(root: Path, rows: list[dict]) -> list[Path]:
    """Delete what the durable episodes do not refer to (the in-flight episode's files); returns them."""
    data, videos, episodes = _episode_files(root, rows)
    keep = set(data) | set(videos) | episodes
    torn = [
        p
        for pattern in ("data/**/*.parquet", "videos/**/*.mp4", "meta/episodes/**/*.parquet")
        for p in root.glob(pattern)
        if p not in keep
    ]
    if any(p.is_file() for p in (root / "images").rglob("*")):  # frames staged for a video (LeRobot
        torn.append(root / "images")  # leaves the empty folders behind after every episode)
    torn += [p for p in root.iterdir() if p.is_dir() and p.name.startswith("tmp")]  # LeRobot's encoding dirs
    for path in torn:
        logger.warning("Dropping %s: left by an episode that never became durable", path.relative_to(root))
        if path.is_dir():
            shutil.rmtree(path)
        else:
            path.unlink()
    if torn:
        fsync_dir(root)
    return torn


def recover_recording(root: str | Path, state: RecordState) -> int:
    """Make `root` hold exactly its durable episodes and bring `state` in line; returns their number.

    The dataset's own metadata is the truth: the episodes listed by readable meta/episodes files whose data
    and videos are complete. Files of an episode that never became durable are deleted, info.json / stats.json
    restored to the last durable episode, and an episode that became durable just before the kill (while the
    sidecar still lagged) is counted. Raises RecordingNotResumableError, naming the root and the problem, when
    the durable part itself is damaged or does not match the sidecar.
    """
    root = Path(root)
    rows = durable_episodes(root)
    n = len(rows)
    if n not in (state.recorded, state.recorded + 1):
        raise _not_resumable(
            root,
            f"its sidecar counts {state.recorded} recorded episodes but the dataset's durable metadata "
            f"(meta/episodes) lists {n} (a recording killed before lerobot_class made each episode durable?)",
        )
    if n == 0:
        return 0
    try:
        info = json.loads((root / INFO_JSON).read_text())
        json.loads((root / STATS_JSON).read_text())
    except (OSError, ValueError):
        info = None
    if (
        info is None
        or info.get("total_episodes") != n
        or info.get("total_frames") != rows[-1]["dataset_to_index"]
    ):
        try:
            snapshot = json.loads((root / COMMITTED).read_text())
        except (OSError, ValueError):
            snapshot = {}
        snap_info = snapshot.get("info", {})
        if (
            snap_info.get("total_episodes") != n
            or snap_info.get("total_frames") != rows[-1]["dataset_to_index"]
        ):
            raise _not_resumable(
                root, f"meta/info.json does not describe its {n} durable episodes, and no snapshot does"
            )
        logger.warning("Restoring %s and %s to the last durable episode", INFO_JSON, STATS_JSON)
        write_json(root / INFO_JSON, snap_info, indent=4)
        write_json(root / STATS_JSON, snapshot["stats"], indent=4)
        info = snap_info
    _check_episode_files(root, rows, float(info.get("fps", 1)))
    drop_torn_tail(root, rows)
    if n == state.recorded + 1:  # durable just before the kill; its seed is the one being attempted
        state.seeds.append(state.next_seed)
        state.recorded, state.next_seed = n, state.next_seed + 1
    write_json(root / SIDECAR, asdict(state))
    return n
