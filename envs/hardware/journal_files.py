"""Crash-safe private files, shared by the server's store (envs.hardware.server.journal) and the
client's journal (envs.hardware.client.journal): a rollout id's file name, an atomic write that
is 0600 from its first byte, and a JSON-lines append that first cuts a torn last line (a crash
or a full disk mid-write), so no line is ever appended onto one.
"""

from __future__ import annotations

import json
import logging
import os
import time
from pathlib import Path

from envs.hardware.protocol import ROLLOUT_ID_RE

log = logging.getLogger("envs.hardware.server")  # the server's log, with its filters

FILE_MODE = 0o600


def rollout_file_name(rollout_id: str) -> str:
    # ids match [A-Za-z0-9._:-]: '~' never occurs in one, so this map is one-to-one; anything
    # else (a newline, a slash) never becomes a file name
    if not isinstance(rollout_id, str) or not ROLLOUT_ID_RE.fullmatch(rollout_id):
        raise ValueError(f"invalid rollout id {rollout_id!r}: must match {ROLLOUT_ID_RE.pattern}")
    return rollout_id.replace(":", "~") + ".msgpack"


def write_all(fd: int, data: bytes) -> None:
    view = memoryview(data)
    while view:
        n = os.write(fd, view)
        view = view[n:]


def write_private(path: Path, data: bytes) -> None:
    """Atomically replace `path` with `data`, mode 0600 from the first byte: a temporary file,
    fsync, rename, fsync of the directory. On any failure the temporary file is removed."""
    path = Path(path)
    tmp = path.with_name(path.name + ".tmp")
    try:
        fd = os.open(tmp, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, FILE_MODE)
        try:
            os.fchmod(fd, FILE_MODE)
            write_all(fd, data)
            os.fsync(fd)
        finally:
            os.close(fd)
        os.replace(tmp, path)
        dfd = os.open(path.parent, os.O_RDONLY)
        try:
            os.fsync(dfd)
        finally:
            os.close(dfd)
    except BaseException:
        try:
            os.unlink(tmp)
        except OSError:
            pass
        raise


def repair_tail(path: Path, torn_to: Path | None = None) -> int:
    """Cut a torn last line (no final newline) off a JSON-lines file; returns the bytes cut.
    The cut bytes are appended to `torn_to` (best effort) for a human to look at."""
    try:
        fd = os.open(path, os.O_RDWR)
    except FileNotFoundError:
        return 0
    try:
        return _repair_fd(fd, torn_to)
    finally:
        os.close(fd)


def _repair_fd(fd: int, torn_to: Path | None) -> int:
    size = os.fstat(fd).st_size
    if size == 0 or os.pread(fd, 1, size - 1) == b"\n":
        return 0
    pos, keep = size, 0
    while pos > 0:
        step = min(65536, pos)
        chunk = os.pread(fd, step, pos - step)
        i = chunk.rfind(b"\n")
        if i >= 0:
            keep = pos - step + i + 1
            break
        pos -= step
    torn = os.pread(fd, size - keep, keep)
    if torn_to is not None:
        try:
            tfd = os.open(torn_to, os.O_WRONLY | os.O_CREAT | os.O_APPEND, FILE_MODE)
            try:
                write_all(tfd, json.dumps({"wall_time": time.time(), "offset": keep,
                                            "torn": torn.decode(errors="replace")}).encode() + b"\n")
            finally:
                os.close(tfd)
        except OSError:
            pass
    os.ftruncate(fd, keep)
    os.fsync(fd)
    log.warning("events journal: cut a torn last line of %d bytes at offset %d", size - keep, keep)
    return size - keep


def append_repaired(path: Path, lines: list[str], torn_to: Path | None = None) -> None:
    """Append whole lines (each ending in a newline) after cutting a torn tail, then fsync."""
    fd = os.open(path, os.O_RDWR | os.O_CREAT | os.O_APPEND, FILE_MODE)
    try:
        _repair_fd(fd, torn_to)
        write_all(fd, "".join(lines).encode())
        os.fsync(fd)
    finally:
        os.close(fd)
