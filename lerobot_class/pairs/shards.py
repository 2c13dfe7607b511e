"""Sharded exact pair build: independent shards of anchor rows, merged into exactly the single-build result.

All shards share one global upper bound t_hi (`plan_threshold`, deterministic). Shard k of n holds a
contiguous range of anchor rows i (balanced by pair count) against all j > i and stores every pair with
DTW <= t_hi. If the union holds at least m pairs, its m smallest by (distance, i, j) are exactly the
single-build positives, because every pair outside the union is above t_hi. Shard files are written
atomically with a checksum, so a crashed or corrupt shard is rebuilt and a valid one skipped (resume).
"""

from __future__ import annotations

import hashlib
import json
import logging
import re
from pathlib import Path

import numpy as np

from ..atomic import atomic_file
from .fast import (
    FrameTiles,
    check_m,
    check_windows,
    collect_pairs,
    numba_threads,
    pair_from_index,
    plan,
    select_smallest,
    total_pairs,
)
from .selection import PositivePairs

logger = logging.getLogger(__name__)

SHARD_NAME = "shard-{k:05d}-of-{n:05d}.npz"
SHARD_RE = re.compile(r"^shard-(\d{5,})-of-(\d{5,})\.npz$")
FORMAT_VERSION = 1


class InsufficientPairsError(RuntimeError):
    """The shards' union holds fewer than m pairs: t_hi was too small; rebuild with a larger bound."""


def plan_threshold(windows: np.ndarray, m: int, seed: int = 0) -> float:
    """The global upper bound t_hi every shard uses; deterministic in (windows, m, seed).

    Sampled so that count(d <= t_hi) >= m except with a probability of order 1e-7 (exact when N is small);
    if it ever fails, `merge_shards` raises `InsufficientPairsError` and a larger bound must be used.
    """
    return next(plan(windows, m, seed=seed).bounds())


def shard_rows(n_frames: int, shard_index: int, num_shards: int) -> tuple[int, int]:
    """Anchor rows [lo, hi) of a shard: contiguous, each shard ~P / num_shards pairs."""
    if num_shards < 1 or not 0 <= shard_index < num_shards:
        raise ValueError(
            f"shard_index must lie in [0, {num_shards}), got {shard_index} (num_shards={num_shards})."
        )
    total = total_pairs(n_frames)

    def boundary(k: int) -> int:
        if k <= 0:
            return 0
        if k >= num_shards:
            return n_frames
        return int(pair_from_index(np.array([k * total // num_shards]), n_frames)[0][0])

    return boundary(shard_index), boundary(shard_index + 1)


def windows_digest(windows: np.ndarray) -> str:
    """sha256 of the windows (shape and float64 bytes): shards of different data never merge."""
    w = check_windows(windows)
    h = hashlib.sha256(str(w.shape).encode())
    h.update(memoryview(w).cast("B"))
    return h.hexdigest()


def shard_path(out_dir: str | Path, shard_index: int, num_shards: int) -> Path:
    return Path(out_dir) / SHARD_NAME.format(k=shard_index, n=num_shards)


def _checksum(meta_json: str, i: np.ndarray, j: np.ndarray, d: np.ndarray) -> str:
    h = hashlib.sha256(meta_json.encode())
    for arr in (i, j, d):
        h.update(str(arr.dtype).encode())
        h.update(memoryview(np.ascontiguousarray(arr)).cast("B"))
    return h.hexdigest()


def _read_shard(path: Path) -> tuple[dict, np.ndarray, np.ndarray, np.ndarray]:
    """(metadata, i, j, distance) of a shard file; ValueError if unreadable or its checksum fails."""
    try:
        with np.load(path, allow_pickle=False) as z:
            meta_json = str(z["meta"][()])
            i, j, d = z["i"], z["j"], z["distance"]
            stored = str(z["checksum"][()])
    except Exception as err:  # truncated zip, missing member, bad header...
        raise ValueError(f"Corrupted shard file {path}: cannot be read ({err}).") from err
    if _checksum(meta_json, i, j, d) != stored:
        raise ValueError(f"Corrupted shard file {path}: checksum mismatch.")
    return json.loads(meta_json), i, j, d


def build_shard(
    windows: np.ndarray,
    m: int,
    t_hi: float,
    shard_index: int,
    num_shards: int,
    out_dir: str | Path,
    settings_fingerprint: str = "",
    progress: bool = False,
    n_threads: int | None = None,
) -> Path:
    """Write every pair with DTW <= t_hi whose anchor row lies in this shard; returns the shard's path.

    `settings_fingerprint` (chosen by the caller: dataset, horizon, quantile, scale...) is stored and checked
    by `merge_shards`. An existing valid shard with the same settings is kept (resume); a corrupt or
    mismatching one is rebuilt. The file appears atomically (`lerobot_class.atomic`).
    """
    w = check_windows(windows)
    n = len(w)
    m = check_m(m, n)
    t_hi = float(t_hi)
    if not t_hi >= 0.0:
        raise ValueError(f"t_hi must be a non-negative bound (inf allowed), got {t_hi}.")
    lo, hi = shard_rows(n, shard_index, num_shards)
    meta = {
        "format": FORMAT_VERSION,
        "settings_fingerprint": settings_fingerprint,
        "t_hi": t_hi,
        "m": m,
        "shard_index": shard_index,
        "num_shards": num_shards,
        "n_frames": n,
        "rows": [lo, hi],
        "windows_sha256": windows_digest(w),
    }
    path = shard_path(out_dir, shard_index, num_shards)
    if path.exists():
        try:
            old, *_ = _read_shard(path)
            old.pop("n_pairs", None)
            if old == meta:
                logger.info("Shard %d/%d already built at %s: skipping.", shard_index, num_shards, path)
                return path
            logger.warning("Shard %s was built with other settings: rebuilding.", path)
        except ValueError as err:
            logger.warning("%s Rebuilding it.", err)
    path.parent.mkdir(parents=True, exist_ok=True)
    with numba_threads(n_threads):
        d, i, j = collect_pairs(FrameTiles(w), t_hi, lo, hi, progress=progress, desc=f"shard {shard_index}")
    index_dtype = np.int32 if n < 2**31 else np.int64
    i, j = i.astype(index_dtype, copy=False), j.astype(index_dtype, copy=False)
    meta["n_pairs"] = len(d)
    meta_json = json.dumps(meta, sort_keys=True)
    with atomic_file(path) as f:
        np.savez(
            f,
            meta=np.array(meta_json),
            i=i,
            j=j,
            distance=d,
            checksum=np.array(_checksum(meta_json, i, j, d)),
        )
    logger.info(
        "Shard %d/%d: rows [%d, %d), %d pairs <= %.6g -> %s",
        shard_index,
        num_shards,
        lo,
        hi,
        len(d),
        t_hi,
        path,
    )
    return path


def merge_shards(out_dir: str | Path, settings_fingerprint: str) -> PositivePairs:
    """Exactly the single-build positives from a complete, consistent set of shards in `out_dir`.

    Refuses (ValueError, naming the files) a missing or duplicate shard, shards built with other settings,
    threshold, m, frame count or windows, and a corrupted file; raises `InsufficientPairsError` when the union
    holds fewer than m pairs (rebuild all shards with a larger t_hi).
    """
    out_dir = Path(out_dir)
    files = sorted(p for p in out_dir.glob("shard-*-of-*.npz") if p.is_file())  # copies count as duplicates
    if not files:
        raise FileNotFoundError(f"No shard files (shard-*-of-*.npz) in {out_dir}.")
    shards: dict[int, tuple[Path, np.ndarray, np.ndarray, np.ndarray]] = {}
    ref: tuple[Path, dict] | None = None
    agreed = ("format", "t_hi", "m", "num_shards", "n_frames", "windows_sha256")
    for path in files:
        meta, i, j, d = _read_shard(path)
        if meta.get("settings_fingerprint") != settings_fingerprint:
            raise ValueError(
                f"Shard {path} was built with settings {meta.get('settings_fingerprint')!r}, "
                f"expected {settings_fingerprint!r}: rebuild it or merge the right directory."
            )
        if ref is None:
            ref = (path, meta)
        else:
            diff = [key for key in agreed if meta.get(key) != ref[1].get(key)]
            if diff:
                details = ", ".join(f"{key}: {meta.get(key)!r} vs {ref[1].get(key)!r}" for key in diff)
                raise ValueError(
                    f"Shards {path} and {ref[0]} disagree ({details}): they belong to different builds."
                )
        k = int(meta["shard_index"])
        named = SHARD_RE.match(path.name)
        if named and (int(named.group(1)), int(named.group(2))) != (k, int(meta["num_shards"])):
            raise ValueError(
                f"Shard file {path} holds shard {k} of {meta['num_shards']}: its name does not match."
            )
        if k in shards:
            raise ValueError(f"Duplicate shard {k}: {shards[k][0]} and {path}. Remove one of them.")
        shards[k] = (path, i, j, d)
    assert ref is not None
    meta = ref[1]
    num_shards, n, m, t_hi = (
        int(meta["num_shards"]),
        int(meta["n_frames"]),
        int(meta["m"]),
        float(meta["t_hi"]),
    )
    missing = sorted(set(range(num_shards)) - set(shards))
    if missing:
        names = ", ".join(shard_path(out_dir, k, num_shards).name for k in missing[:10])
        more = f" and {len(missing) - 10} more" if len(missing) > 10 else ""
        raise ValueError(f"Missing {len(missing)} of {num_shards} shards in {out_dir}: {names}{more}.")
    order = range(num_shards)
    d = np.concatenate([shards[k][3] for k in order])
    i = np.concatenate([shards[k][1] for k in order])
    j = np.concatenate([shards[k][2] for k in order])
    if len(d) < m:
        raise InsufficientPairsError(
            f"The {num_shards} shards hold {len(d)} pairs with DTW <= t_hi={t_hi:.6g}, fewer than the m={m} "
            "positives: rerun every shard with a larger t_hi (e.g. twice this one) into a fresh directory."
        )
    logger.info(
        "Merged %d shards: %d pairs <= t_hi=%.6g, keeping the %d smallest", num_shards, len(d), t_hi, m
    )
    return select_smallest(d, i, j, m, n)
