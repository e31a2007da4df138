"""The server's store (`RolloutStore`, under server.store_dir, made 0700, files 0600, whatever the
umask): everything is on disk (fsync) before it counts.

    rollouts/<id>.msgpack   each executed rollout's full reply, with an HMAC-SHA256 under
                            integrity.key; written and fsynced before the reply is sent
    events.jsonl            one fsynced line per event (started, completed, aborted, ...); a
                            torn last line is cut off (kept in events.torn) before every append
    fallback                where a result goes when rollouts/ cannot take it (read-only, full):
                            `fallback_dir/<hash of the store path>/`, moved into rollouts/ later

Crash-only: the `started` line is on disk before anything moves, and a rollout id with a
completed, stored, fallback or kept result is never executed again.

    python -m envs.hardware.server.journal seal STORE_DIR   (results of a store without HMACs)
"""

from __future__ import annotations

import hashlib
import hmac
import json
import logging
import os
import secrets
import tempfile
import threading
import time
from collections import deque
from pathlib import Path

from envs.hardware.journal_files import (FILE_MODE, append_repaired, repair_tail, rollout_file_name, write_all,
                                         write_private)
from envs.hardware.keys import check_dir, check_private, make_private_dir
from envs.hardware.protocol import pack, unpack_reply

log = logging.getLogger("envs.hardware.server")

MAGIC = b"WAMR1\n"  # a stored result: MAGIC, 64 hex digits of HMAC-SHA256, "\n", the msgpack reply
PENDING_MAX = 10000  # journal lines kept in memory while events.jsonl cannot be written


class StorageError(OSError):
    """The store cannot write what must be on disk before the server goes on."""


class IntegrityError(ValueError):
    """A stored result whose HMAC does not hold (edited, truncated, or not written by this store)."""


def _read_events(path: Path) -> list[dict]:
    if not path.exists():
        return []
    out = []
    for line in path.read_bytes().split(b"\n"):
        try:
            e = json.loads(line)
        except (json.JSONDecodeError, UnicodeDecodeError):
            continue
        if isinstance(e, dict):
            out.append(e)
    return out


def default_fallback_dir() -> Path:
    return Path(tempfile.gettempdir()) / f"juggling-wam-fallback-{os.getuid()}"


class RolloutStore:
    """The server's store. Thread-safe.

    fault: None, or why the store cannot write (events.jsonl or rollouts/); while it is set the
    server takes no motion. healthy() retries (the pending journal lines, a probe file) at most
    every `probe_interval` s and clears it once both can be written again."""

    def __init__(self, root: str | os.PathLike, fallback_dir: str | os.PathLike | None = None,
                 probe_interval: float = 0.25):
        self.root = make_private_dir(root)
        self.rollouts = make_private_dir(self.root / "rollouts")
        check_dir(self.root, "store_dir")
        self.events = self.root / "events.jsonl"
        self.torn = self.root / "events.torn"
        fb_root = make_private_dir(Path(fallback_dir) if fallback_dir else default_fallback_dir())
        tag = hashlib.sha256(str(self.root.resolve()).encode()).hexdigest()[:16]
        self.fallback = make_private_dir(fb_root / tag)
        self._key = self._integrity_key()
        self._lock = threading.RLock()  # mark_corrupted calls put and event under it
        self._pending: deque[str] = deque()
        self.pending_dropped = 0
        self.fault: str | None = None
        self._probe_interval, self._last_probe = probe_interval, 0.0
        self._kept: dict[str, dict] = {}  # results that rollouts/ could not take, by id
        self.executed: dict[str, str | None] = {}  # every id that moved to completion here: digest
        repair_tail(self.events, self.torn)
        # ids started by an earlier server process that never completed: it died mid-rollout
        started, finished = set(), set()
        # the status summary, kept up to date by event() (status never re-reads the file)
        self._counts: dict[str, int] = {}
        for e in _read_events(self.events):
            kind, rid = e.get("event"), e.get("rollout_id")
            self._counts[kind] = self._counts.get(kind, 0) + 1
            if kind == "started":
                started.add(rid)
            elif kind in ("completed", "aborted", "interrupted", "failed", "rejected"):
                finished.add(rid)
            if kind == "completed" and isinstance(rid, str):
                self.executed[rid] = e.get("digest")
        for f in self.rollouts.glob("*.msgpack"):
            self.executed.setdefault(f.name[:-len(".msgpack")].replace("~", ":"), None)
        self._recover_fallback()
        for rid in sorted(r for r in started - finished if isinstance(r, str)):
            if rid not in self.executed:
                self.event("interrupted", rid, note="started by an earlier server process, no result stored "
                           "(the server stopped mid-rollout); a repeated request executes it again")

    # ------------------------------------------------------------------ integrity
    def _integrity_key(self) -> bytes:
        f = self.root / "integrity.key"
        if not f.exists():
            try:
                fd = os.open(f, os.O_WRONLY | os.O_CREAT | os.O_EXCL, FILE_MODE)
            except FileExistsError:
                pass
            else:
                try:
                    os.fchmod(fd, FILE_MODE)
                    write_all(fd, secrets.token_hex(32).encode())
                    os.fsync(fd)
                finally:
                    os.close(fd)
        check_private(f)
        key = f.read_bytes().strip()
        if len(key) < 32:
            raise ValueError(f"'{f}' holds no integrity key (delete it only if the store is empty)")
        return key

    def _seal(self, reply: dict) -> bytes:
        data = pack(reply)
        return MAGIC + hmac.new(self._key, data, hashlib.sha256).hexdigest().encode() + b"\n" + data

    def _open(self, blob: bytes, where) -> dict:
        head = len(MAGIC) + 65
        if not blob.startswith(MAGIC) or len(blob) < head or blob[head - 1:head] != b"\n":
            raise IntegrityError(f"{where} carries no integrity check")
        mac, data = blob[len(MAGIC):head - 1], blob[head:]
        if not hmac.compare_digest(mac, hmac.new(self._key, data, hashlib.sha256).hexdigest().encode()):
            raise IntegrityError(f"{where} fails its integrity check (edited, torn, or from another store)")
        return unpack_reply(data)

    # ------------------------------------------------------------------ results
    def path(self, rollout_id: str) -> Path:
        return self.rollouts / rollout_file_name(rollout_id)

    def is_executed(self, rollout_id: str) -> bool:
        with self._lock:
            return rollout_id in self.executed or rollout_id in self._kept

    def get(self, rollout_id: str) -> dict | None:
        """The stored (or kept, or fallback) reply; None if there is none; IntegrityError if the
        file does not verify."""
        with self._lock:
            kept = self._kept.get(rollout_id)
        if kept is not None:
            return kept
        unreadable = None
        for p in (self.path(rollout_id), self.fallback / rollout_file_name(rollout_id)):
            try:
                blob = p.read_bytes()
            except FileNotFoundError:
                continue
            except OSError as e:  # cannot tell whether it is stored: never taken for "not stored"
                unreadable = unreadable or e
                continue
            return self._open(blob, f"stored result '{p.name}'")
        if unreadable is not None:
            raise StorageError(f"the store cannot read rollouts/: {type(unreadable).__name__}: {unreadable}")
        return None

    def put(self, rollout_id: str, result: dict) -> None:
        with self._lock:
            write_private(self.path(rollout_id), self._seal(result))
            self._kept.pop(rollout_id, None)
            self.executed.setdefault(rollout_id, result.get("result", {}).get("digest"))

    def save_result(self, rollout_id: str, result: dict) -> dict:
        """put(), or if rollouts/ cannot take it: keep the reply in memory and write it to the
        fallback directory. Returns the `storage` record for the reply."""
        with self._lock:
            self.executed[rollout_id] = result.get("result", {}).get("digest")
            try:
                self.put(rollout_id, result)
                return {"stored": True}
            except OSError as e:
                err = f"{type(e).__name__}: {e}"
            self.fault = f"the store cannot write rollouts/: {err}"
            self._kept[rollout_id] = result
            rec = {"stored": False, "error": err, "kept": "memory", "fallback_path": None}
            if isinstance(result.get("result"), dict):
                result["result"].update(stored=False, storage=rec)
            fb = self.fallback / rollout_file_name(rollout_id)
            try:
                write_private(fb, self._seal(result))
                rec.update(kept="memory and fallback", fallback_path=str(fb))
            except OSError as e:
                rec["fallback_error"] = f"{type(e).__name__}: {e}"
            log.error("result of %s NOT stored (%s); kept in %s", rollout_id, err, rec["kept"])
            return rec

    def _recover_fallback(self) -> None:
        for f in sorted(self.fallback.glob("*.msgpack")):
            rid = f.name[:-len(".msgpack")].replace("~", ":")
            try:
                reply = self._open(f.read_bytes(), f"fallback result '{f.name}'")
            except (OSError, IntegrityError, ValueError) as e:
                log.error("fallback result %s not recovered: %s", f, e)
                continue
            self.executed.setdefault(rid, reply.get("result", {}).get("digest"))
            if self.path(rid).exists():
                continue
            try:
                self.put(rid, reply)
                f.unlink()
                log.warning("recovered the result of %s from the fallback directory into the store", rid)
            except OSError as e:
                log.error("fallback result of %s stays in %s: %s", rid, f, e)

    def seal_legacy(self) -> list[str]:
        """Seal the results in rollouts/ written without an integrity check (by a server before
        the HMAC): each is read, must be a reply with a result, and is written back sealed. For
        an operator who trusts those files; returns the ids sealed."""
        done = []
        with self._lock:
            for f in sorted(self.rollouts.glob("*.msgpack")):
                blob = f.read_bytes()
                if blob.startswith(MAGIC):
                    continue
                reply = unpack_reply(blob)
                if not isinstance(reply.get("result"), dict) or "status" not in reply:
                    raise ValueError(f"'{f}' is not a stored reply: not sealed")
                write_private(f, self._seal(reply))
                done.append(f.name[:-len(".msgpack")].replace("~", ":"))
        return done

    def mark_corrupted(self, rollout_id: str, reason: str, max_reasons: int | None = None) -> dict | None:
        """The operator's mark: the stored reply becomes `corrupted` with "operator: <reason>"
        among its reasons (a replayed execute returns it so), on disk with a `corrupted` event.
        None if the id has no stored result. Marking twice changes nothing more. ValueError
        when the rollout carries `max_reasons` operator reasons already."""
        with self._lock:
            stored = self.get(rollout_id)
            if stored is None:
                return None
            tag = f"operator: {reason}"
            reasons = list(stored["result"].get("reasons") or [])
            if tag in reasons:  # put and the status change go together: marked already
                return stored
            if max_reasons is not None and sum(r.startswith("operator: ") for r in reasons) >= max_reasons:
                raise ValueError(f"rollout {rollout_id} carries {max_reasons} operator reasons already")
            stored = {"status": "corrupted", "result": {**stored["result"], "reasons": reasons + [tag]}}
            self.put(rollout_id, stored)
            self.event("corrupted", rollout_id, by="operator", reason=reason)
        return stored

    # ------------------------------------------------------------------ the journal
    def event(self, event: str, rollout_id: str | None, required: bool = False, **info) -> None:
        """Append one event. If events.jsonl cannot be written the line waits in memory (in
        order, at most PENDING_MAX) and the store is at fault; with `required` (the `started`
        line before a motion) it raises StorageError instead and nothing waits."""
        line = json.dumps({"event": event, "rollout_id": rollout_id, "wall_time": time.time(), **info},
                          sort_keys=True) + "\n"
        with self._lock:
            try:
                append_repaired(self.events, [*self._pending, line], self.torn)
                self._pending.clear()
            except OSError as e:
                self.fault = f"the store cannot write events.jsonl: {type(e).__name__}: {e}"
                log.error("journal line not written (%s): %s", self.fault, line.strip()[:300])
                if required:
                    raise StorageError(self.fault) from e
                self._pending.append(line)
                while len(self._pending) > PENDING_MAX:
                    self._pending.popleft()
                    self.pending_dropped += 1
            self._counts[event] = self._counts.get(event, 0) + 1

    def healthy(self, force: bool = False) -> str | None:
        """None if the store can write; else why not. Retries at most every probe_interval s."""
        with self._lock:
            if self.fault is None:
                return None
            now = time.monotonic()
            if not force and now - self._last_probe < self._probe_interval:
                return self.fault
            self._last_probe = now
            try:
                append_repaired(self.events, list(self._pending), self.torn)
                self._pending.clear()
                probe = self.rollouts / ".probe"
                write_private(probe, b"x" * 4096)
                probe.unlink()
                for rid, reply in list(self._kept.items()):  # kept results go in as soon as they fit
                    res = {k: v for k, v in reply["result"].items() if k != "storage"}
                    self.put(rid, {**reply, "result": {**res, "stored": True}})
                    try:
                        (self.fallback / rollout_file_name(rid)).unlink()
                    except OSError:
                        pass
            except OSError as e:
                self.fault = f"the store cannot write: {type(e).__name__}: {e}"
                return self.fault
            log.warning("the store can write again: motions are accepted")
            self.fault = None
            return None

    def summary(self) -> dict[str, int]:
        """Events of each kind (counted once at start-up, then kept by event())."""
        with self._lock:
            return dict(self._counts)

    def completed_count(self) -> int:
        with self._lock:
            return self._counts.get("completed", 0)

    def completed_ids(self) -> list[str]:
        """Reads the whole file: for tools and tests, never on the server's request path."""
        return [e["rollout_id"] for e in _read_events(self.events) if e.get("event") == "completed"]


def main(argv=None) -> None:
    """python -m envs.hardware.server.journal seal STORE_DIR: seal the results an earlier server wrote
    without an integrity check (run it with the server stopped, only for files you trust)."""
    import argparse

    ap = argparse.ArgumentParser(prog="python -m envs.hardware.server.journal", description=main.__doc__.splitlines()[0])
    ap.add_argument("command", choices=["seal"])
    ap.add_argument("store_dir")
    a = ap.parse_args(argv)
    ids = RolloutStore(a.store_dir).seal_legacy()
    print(f"sealed {len(ids)} stored results in {a.store_dir}")


if __name__ == "__main__":
    main()
