"""Push-T's mirror symmetry: every demonstration has an exact twin, reflected across the goal's axis.

gym_pusht's goal T sits at (256, 256) at 45 degrees, so its stem lies on the arena's anti-diagonal. The
reflection (x, y) -> (512 - y, 512 - x) maps onto themselves the goal, the T (symmetric about its stem), the
square arena (to one pixel) and the frictionless, mass-symmetric physics; a block at angle theta goes to
pi/2 - theta. A reflected demonstration is therefore one the task could have produced: replayed from the
reflected start, its reflected actions push the block to the same coverage (tests/envs_and_demos/test_pusht_mirror.py).

Doubling demonstrations this way widens what a kNN bank covers, for any learner, without new recordings;
`benchmarks/imitability.py --mirror` measures what it buys the state oracle. The dataset transform works on
any Push-T LeRobotDataset (recorded here or the Hub's human `lerobot/pusht`): images are reflected in pixel
space, where the map is an anti-transpose (gym_pusht draws x to the right and y down, no flip).
"""

from __future__ import annotations

import logging
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from tqdm.auto import tqdm

from ..atomic import atomic_folder

logger = logging.getLogger(__name__)

ARENA = 512.0  # gym_pusht's world and action frame: [0, 512]^2, goal at (256, 256, pi/4)
POINT_FEATURES = ("action", "observation.state")  # (x, y) in the arena frame: the target and the agent


def mirror_points(xy: np.ndarray) -> np.ndarray:
    """(..., 2) arena points reflected across the goal's axis: (x, y) -> (512 - y, 512 - x)."""
    xy = np.asarray(xy)
    return np.stack([ARENA - xy[..., 1], ARENA - xy[..., 0]], axis=-1).astype(xy.dtype, copy=False)


def mirror_angle(theta: np.ndarray | float) -> np.ndarray | float:
    """The block angle of the reflected pose: pi/2 - theta (the T's own mirror symmetry absorbs the flip)."""
    return np.pi / 2 - theta


def mirror_image(image: np.ndarray) -> np.ndarray:
    """A square (H, W, C) top-down frame reflected like `mirror_points`: pixel (r, c) <- (W-1-c, H-1-r)."""
    image = np.asarray(image)
    if image.ndim != 3 or image.shape[0] != image.shape[1]:
        raise ValueError(f"The Push-T mirror needs square (H, W, C) frames, got shape {image.shape}.")
    return np.ascontiguousarray(image[::-1, ::-1].transpose(1, 0, 2))


@dataclass(frozen=True)
class MirrorReport:
    root: Path
    source_episodes: int
    episodes: int
    frames: int


def check_mirrorable(features: dict) -> list[str]:
    """The camera keys of a Push-T dataset's features; a ValueError names any feature with no known mirror."""
    from lerobot.utils.constants import DEFAULT_FEATURES

    cameras = []
    for key, ft in features.items():
        if key in DEFAULT_FEATURES:
            continue
        if ft["dtype"] in ("image", "video"):
            cameras.append(key)
        elif key in POINT_FEATURES:
            if tuple(ft["shape"]) != (2,):
                raise ValueError(
                    f"The Push-T mirror reflects '{key}' as an arena point (x, y), but it has shape "
                    f"{tuple(ft['shape'])}: this is not a Push-T dataset (2-D targets and agent position)."
                )
        else:
            raise ValueError(
                f"The Push-T mirror has no reflection for feature '{key}' (only {list(POINT_FEATURES)} and "
                "camera frames). Drop that feature from the dataset, or mirror it yourself."
            )
    if "action" not in features:
        raise ValueError(
            "The dataset has no 'action' feature: there is nothing to mirror a demonstration by."
        )
    return cameras


def mirror_frame(frame: dict, cameras: list[str]) -> dict:
    """One frame dict (uint8 HWC cameras, float arrays elsewhere) reflected; other entries copied."""
    out = dict(frame)
    for key in POINT_FEATURES:
        if key in frame:
            out[key] = mirror_points(frame[key])
    for key in cameras:
        out[key] = mirror_image(frame[key])
    return out


def mirror_dataset(
    repo_id: str,
    root: str | Path,
    out_repo_id: str,
    out_root: str | Path,
    progress: bool = True,
) -> MirrorReport:
    """Write a new dataset holding every episode of `root` followed by its mirror twin (2N episodes).

    Twins sit next to their originals, so a held-out split by episode order (the policy's retrieval metric)
    holds out both. The result is built beside `out_root` and moved in whole: a killed run leaves nothing
    that looks like a dataset.
    """
    from lerobot.datasets import LeRobotDataset
    from lerobot.utils.constants import DEFAULT_FEATURES

    from .record import save_episode

    out_root = Path(out_root)
    if out_root.exists():
        raise FileExistsError(
            f"{out_root} exists; choose another --output.root (the mirror never overwrites)."
        )
    source = LeRobotDataset(repo_id, root=root, video_backend="pyav")
    meta = source.meta
    cameras = check_mirrorable(meta.features)
    features = {
        k: {f: v[f] for f in ("dtype", "shape", "names") if f in v}
        for k, v in meta.features.items()
        if k not in DEFAULT_FEATURES
    }
    keys = list(features)
    bounds = list(zip(meta.episodes["dataset_from_index"], meta.episodes["dataset_to_index"], strict=True))
    with atomic_folder(out_root, create=False) as tmp:
        out = LeRobotDataset.create(
            out_repo_id,
            fps=meta.fps,
            features=features,
            root=tmp,
            robot_type=meta.robot_type,
            use_videos=bool(meta.video_keys),
        )
        frames_written = 0
        for start, stop in tqdm(bounds, desc="Mirroring episodes", disable=not progress):
            items = [source[i] for i in range(int(start), int(stop))]
            frames = [{k: _to_numpy(item[k], k in cameras) for k in keys} for item in items]
            task = items[0]["task"]
            save_episode(out, frames, task)
            save_episode(out, [mirror_frame(f, cameras) for f in frames], task)
            frames_written += 2 * len(frames)
        out.finalize()
    logger.info(
        "Mirrored %d episodes of %s into %s (%d episodes)", len(bounds), root, out_root, 2 * len(bounds)
    )
    return MirrorReport(out_root, len(bounds), 2 * len(bounds), frames_written)


def _to_numpy(value, camera: bool) -> np.ndarray:
    """A dataset item's tensor as the writer takes it: cameras back to uint8 HWC (exact for PNG frames)."""
    array = value.numpy() if hasattr(value, "numpy") else np.asarray(value)
    if camera:
        return np.clip(np.rint(array.transpose(1, 2, 0) * 255.0), 0, 255).astype(np.uint8)
    return array
