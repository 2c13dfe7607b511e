"""The on-disk pair cache: fingerprinted, checksummed, written atomically, rebuilt when stale.

A cache is trusted only if its fingerprint (everything the pairs depend on) and its checksum (its own
arrays) both match; anything else (stale settings, a truncated or corrupted file) is logged and rebuilt.
"""

from __future__ import annotations

import hashlib
import json
import logging
from pathlib import Path

import numpy as np

from ..atomic import atomic_file
from .selection import PositivePairs

logger = logging.getLogger(__name__)

CACHE_VERSION = 1
_ARRAYS = ("i", "j", "distance", "weight")


def pair_fingerprint(
    actions: np.ndarray, episode_index: np.ndarray, horizon: int, quantile: float, scale: np.ndarray | None
) -> str:
    """sha256 of everything the positives depend on (the compared actions, episodes and settings)."""
    h = hashlib.sha256()
    h.update(f"class-pairs-v{CACHE_VERSION}|h={horizon}|q={quantile!r}|".encode())
    h.update(np.ascontiguousarray(actions, dtype=np.float64).tobytes())
    h.update(np.ascontiguousarray(episode_index, dtype=np.int64).tobytes())
    if scale is not None:
        h.update(np.ascontiguousarray(scale, dtype=np.float64).tobytes())
    return h.hexdigest()


def _checksum(arrays: dict[str, np.ndarray]) -> str:
    h = hashlib.sha256()
    for name in _ARRAYS:
        h.update(np.ascontiguousarray(arrays[name]).tobytes())
    return h.hexdigest()


def write_pairs(path: str | Path, pairs: PositivePairs, fingerprint: str) -> Path:
    """Write atomically (`lerobot_class.atomic`): a reader sees the old file or the whole new one."""
    path = Path(path)
    arrays = {name: getattr(pairs, name) for name in _ARRAYS}
    meta = {
        "version": CACHE_VERSION,
        "fingerprint": fingerprint,
        "threshold": pairs.threshold,
        "n_frames": pairs.n_frames,
        "checksum": _checksum(arrays),
    }
    with atomic_file(path) as f:
        np.savez(f, meta=np.array(json.dumps(meta)), **arrays)
    return path


def read_pairs(path: str | Path, fingerprint: str | None = None) -> tuple[PositivePairs | None, str]:
    """(pairs, "") if the file is intact and matches `fingerprint`, else (None, why it was not trusted)."""
    path = Path(path)
    if not path.exists():
        return None, "no cache file yet"
    try:
        with np.load(path, allow_pickle=False) as data:
            meta = json.loads(str(data["meta"]))
            arrays = {name: data[name] for name in _ARRAYS}
    except Exception as err:  # truncated zip, bad JSON, missing member...
        return None, f"unreadable cache file ({type(err).__name__}: {err})"
    if meta.get("version") != CACHE_VERSION:
        return None, f"cache version {meta.get('version')} != {CACHE_VERSION}"
    if _checksum(arrays) != meta.get("checksum"):
        return None, "checksum mismatch (corrupted file)"
    if fingerprint is not None and meta.get("fingerprint") != fingerprint:
        return None, "stale cache (actions or pair settings changed)"
    pairs = PositivePairs(
        i=arrays["i"],
        j=arrays["j"],
        distance=arrays["distance"],
        weight=arrays["weight"],
        threshold=float(meta["threshold"]),
        n_frames=int(meta["n_frames"]),
    )
    return pairs, ""


def load_or_build_pairs(
    path: str | Path,
    actions: np.ndarray,
    episode_index: np.ndarray,
    horizon: int,
    quantile: float,
    scale: np.ndarray | None = None,
    engine: str = "auto",
    progress: bool = True,
) -> PositivePairs:
    """The cached positives if valid for these inputs; otherwise build them, write the cache, return them."""
    from . import find_positive_pairs

    fingerprint = pair_fingerprint(actions, episode_index, horizon, quantile, scale)
    pairs, why = read_pairs(path, fingerprint)
    if pairs is not None:
        logger.info(
            "Using the DTW pair cache %s (%d positives, threshold %.4g)", path, len(pairs), pairs.threshold
        )
        return pairs
    logger.info("Building the DTW pair cache %s: %s.", path, why)
    pairs = find_positive_pairs(
        actions, episode_index, horizon, quantile, scale, engine=engine, progress=progress
    )
    write_pairs(path, pairs, fingerprint)
    logger.info("Wrote %d positives (threshold %.4g) to %s", len(pairs), pairs.threshold, path)
    return pairs
