"""Crash-safe writes: a file or a whole folder either keeps its old content or has the complete new one.

One pattern for everything the project persists (pair caches, shards, exported encoders, checkpoints, the
recorder's sidecar): write into a temporary sibling (same folder, hence same filesystem), fsync it, then
rename it over the destination and fsync the parent folder. A process killed at any moment (even with
SIGKILL) leaves either the old or the new version, plus at most a hidden temporary sibling that the next
write removes. Folders are swapped in one step with Linux's `renameat2(RENAME_EXCHANGE)`; where that is not
available the old folder is moved aside first and put back by `recover_folder` if the swap was cut short.
"""

from __future__ import annotations

import contextlib
import ctypes
import errno
import json
import logging
import os
import secrets
import shutil
import socket
from collections.abc import Iterator
from pathlib import Path
from typing import IO, Any

logger = logging.getLogger(__name__)

_TMP = "tmp"  # .{name}.tmp-{pid}-{token}: a write in progress (or abandoned by a killed process)
_OLD = "old"  # .{name}.old-{pid}-{token}: the previous folder, moved aside by the fallback swap


def fsync_dir(path: str | Path) -> None:
    """Make a rename or a new entry in `path` durable (a no-op where folders cannot be opened)."""
    try:
        fd = os.open(path, os.O_RDONLY | getattr(os, "O_DIRECTORY", 0))
    except OSError:
        return
    try:
        os.fsync(fd)
    except OSError:
        pass
    finally:
        os.close(fd)


def fsync_tree(path: str | Path) -> None:
    """fsync every file and folder under `path` (and `path` itself): make a finished folder durable."""
    path = Path(path)
    if path.is_file():
        with open(path, "rb") as f:
            os.fsync(f.fileno())
        return
    for folder, _, files in os.walk(path):
        for name in files:
            with contextlib.suppress(OSError), open(os.path.join(folder, name), "rb") as f:
                os.fsync(f.fileno())
        fsync_dir(folder)


def _sibling(path: Path, kind: str) -> Path:
    # The host is part of the name: on a shared filesystem only this machine's dead writers are cleaned.
    return path.with_name(f".{path.name}.{kind}-{os.getpid()}-{secrets.token_hex(4)}-{socket.gethostname()}")


def temp_sibling(path: str | Path) -> Path:
    """A fresh hidden name beside `path` (not created) to build a replacement in; see `replace_folder`."""
    return _sibling(Path(path), _TMP)


def _pid_alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    return True


def _abandoned(path: Path, kind: str) -> list[Path]:
    """Temporary siblings of `path` of this kind whose writing process is gone (killed or crashed)."""
    if not path.parent.is_dir():
        return []
    prefix = f".{path.name}.{kind}-"
    found = []
    for entry in path.parent.iterdir():
        if not entry.name.startswith(prefix):
            continue
        pid, _, rest = entry.name[len(prefix) :].partition("-")
        host = rest.partition("-")[2]
        if (
            pid.isdigit()
            and host == socket.gethostname()
            and int(pid) != os.getpid()
            and not _pid_alive(int(pid))
        ):
            found.append(entry)
    return found


def _remove(path: Path) -> None:
    if path.is_dir() and not path.is_symlink():
        shutil.rmtree(path, ignore_errors=True)
    else:
        path.unlink(missing_ok=True)


def clean_abandoned(path: str | Path) -> None:
    """Delete temporary siblings of `path` left by killed writers (restoring a folder moved aside first)."""
    path = Path(path)
    recover_folder(path)
    for entry in _abandoned(path, _TMP):
        logger.info("Removing %s, left by an interrupted write", entry)
        _remove(entry)


@contextlib.contextmanager
def atomic_file(path: str | Path, mode: str = "wb") -> Iterator[IO[Any]]:
    """Open a temporary sibling of `path` for writing; on success fsync it and rename it over `path`."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    clean_abandoned(path)
    tmp = _sibling(path, _TMP)
    try:
        with open(tmp, mode) as f:
            yield f
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise
    fsync_dir(path.parent)


def write_bytes(path: str | Path, data: bytes) -> Path:
    """Write `data` to `path` atomically and durably."""
    with atomic_file(path, "wb") as f:
        f.write(data)
    return Path(path)


def write_text(path: str | Path, text: str) -> Path:
    return write_bytes(path, text.encode())


def write_json(path: str | Path, payload: Any, indent: int | None = 2) -> Path:
    """Write `payload` as JSON to `path` atomically and durably."""
    return write_text(path, json.dumps(payload, indent=indent))


_RENAME_EXCHANGE = 2
_AT_FDCWD = -100


def _exchange(a: Path, b: Path) -> bool:
    """Swap two existing paths in one atomic step (Linux renameat2); False if unsupported here."""
    try:
        fn = ctypes.CDLL(None, use_errno=True).renameat2
    except (AttributeError, OSError):
        return False
    fn.argtypes = [ctypes.c_int, ctypes.c_char_p, ctypes.c_int, ctypes.c_char_p, ctypes.c_uint]
    if fn(_AT_FDCWD, os.fsencode(a), _AT_FDCWD, os.fsencode(b), _RENAME_EXCHANGE) == 0:
        return True
    err = ctypes.get_errno()
    if err in (errno.ENOSYS, errno.EINVAL, errno.ENOTSUP, errno.EOPNOTSUPP, errno.EXDEV):
        return False
    raise OSError(err, f"renameat2({a}, {b}, RENAME_EXCHANGE) failed: {os.strerror(err)}")


def recover_folder(path: str | Path) -> bool:
    """Put back a folder that an interrupted fallback swap moved aside; True if it did."""
    path = Path(path)
    old = _abandoned(path, _OLD)
    if not old:
        return False
    if path.exists():  # the swap finished; only the clean-up of the old copy was cut short
        for entry in old:
            _remove(entry)
        return False
    newest = max(old, key=lambda p: p.stat().st_mtime)
    os.rename(newest, path)
    fsync_dir(path.parent)
    logger.warning("Restored %s from %s (an interrupted folder swap)", path, newest.name)
    for entry in old:
        if entry != newest:
            _remove(entry)
    return True


def replace_folder(src: str | Path, dest: str | Path) -> None:
    """Move the finished folder `src` to `dest` in one step; the old `dest` (if any) is deleted after."""
    src, dest = Path(src), Path(dest)
    fsync_tree(src)
    if not dest.exists():
        os.rename(src, dest)
    elif _exchange(src, dest):
        _remove(src)  # src now holds the old folder
    else:
        aside = _sibling(dest, _OLD)
        os.rename(dest, aside)
        os.rename(src, dest)
        fsync_dir(dest.parent)
        _remove(aside)
    fsync_dir(dest.parent)


@contextlib.contextmanager
def atomic_folder(dest: str | Path, keep_other_files: bool = False, create: bool = True) -> Iterator[Path]:
    """Yield an empty temporary sibling folder; when the block succeeds it replaces `dest` whole.

    With `keep_other_files`, entries of the old `dest` that the block did not write are copied into the new
    folder first (e.g. a checkpoint's train_config.json when only the weights are rewritten). With
    `create=False` the yielded path does not exist yet, for writers that insist on making their own root
    (`LeRobotDataset.create`); the block must leave a folder there.
    """
    dest = Path(dest)
    dest.parent.mkdir(parents=True, exist_ok=True)
    clean_abandoned(dest)
    tmp = _sibling(dest, _TMP)
    if create:
        tmp.mkdir()
    try:
        yield tmp
        if keep_other_files and dest.is_dir():
            for entry in dest.iterdir():
                target = tmp / entry.name
                if target.exists() or entry.name.startswith("."):
                    continue
                if entry.is_dir() and not entry.is_symlink():
                    shutil.copytree(entry, target, symlinks=True)
                else:
                    shutil.copy2(entry, target, follow_symlinks=False)
        replace_folder(tmp, dest)
    except BaseException:
        _remove(tmp)
        raise
