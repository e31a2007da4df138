"""Durable records on both sides of the protocol: everything is on disk (fsync) before it counts.

Server (`RolloutStore`, under server.store_dir):
    rollouts/<id>.msgpack   the full reply of each executed rollout (logs included), written to a
                            temporary file, fsynced, renamed and the directory fsynced, before
                            the reply is sent; an execute with a stored id returns it unexecuted
    events.jsonl            one line per event: started, completed, aborted, corrupted, rejected,
                            interrupted (a started id with no result after a restart)

Client (`ClientJournal`, under the env's journal_dir):
    rollouts.jsonl          one line per rollout result received (id, digest, status, metrics,
                            reasons); a rollout id found here is not sent again
    logs/<id>.msgpack       the logs of that rollout as received
"""

from __future__ import annotations

import os
import threading
import time
from pathlib import Path

from envs.durable import append_line, read_lines, write_durable
from envs.hardware.protocol import ROLLOUT_ID_RE, pack, unpack_reply


def _fname(rollout_id: str) -> str:
    # ids match [A-Za-z0-9._:-]: '~' never occurs in one, so this map is one-to-one; anything
    # else (a newline, a slash) never becomes a file name
    if not isinstance(rollout_id, str) or not ROLLOUT_ID_RE.fullmatch(rollout_id):
        raise ValueError(f"invalid rollout id {rollout_id!r}: must match {ROLLOUT_ID_RE.pattern}")
    return rollout_id.replace(":", "~") + ".msgpack"


class RolloutStore:
    """The server's store. Thread-safe."""

    def __init__(self, root: str | os.PathLike):
        self.root = Path(root)
        (self.root / "rollouts").mkdir(parents=True, exist_ok=True)
        self.events = self.root / "events.jsonl"
        self._lock = threading.RLock()  # mark_corrupted calls put and event under it
        # ids started by an earlier server process that never completed: it died mid-rollout
        started, finished = set(), set()
        # the status summary, kept up to date by event() (status never re-reads the file)
        self._counts: dict[str, int] = {}
        for e in read_lines(self.events):
            self._counts[e.get("event")] = self._counts.get(e.get("event"), 0) + 1
            if e.get("event") == "started":
                started.add(e["rollout_id"])
            elif e.get("event") in ("completed", "aborted", "interrupted", "failed", "rejected"):
                finished.add(e["rollout_id"])
        for rid in sorted(started - finished):
            if not self.path(rid).exists():
                self.event("interrupted", rid, note="started by an earlier server process, no result stored "
                           "(the server stopped mid-rollout); a repeated request executes it again")

    def path(self, rollout_id: str) -> Path:
        return self.root / "rollouts" / _fname(rollout_id)

    def get(self, rollout_id: str) -> dict | None:
        p = self.path(rollout_id)
        if not p.exists():
            return None
        return unpack_reply(p.read_bytes())

    def put(self, rollout_id: str, result: dict) -> None:
        with self._lock:
            write_durable(self.path(rollout_id), pack(result))

    def mark_corrupted(self, rollout_id: str, reason: str) -> dict | None:
        """The operator's mark: the stored reply becomes `corrupted` with "operator: <reason>"
        among its reasons (a replayed execute returns it so), on disk with a `corrupted` event.
        None if the id has no stored result. Marking twice changes nothing more."""
        with self._lock:
            stored = self.get(rollout_id)
            if stored is None:
                return None
            tag = f"operator: {reason}"
            reasons = list(stored["result"].get("reasons") or [])
            if tag in reasons:  # put and the status change go together: marked already
                return stored
            stored = {"status": "corrupted", "result": {**stored["result"], "reasons": reasons + [tag]}}
            self.put(rollout_id, stored)
            self.event("corrupted", rollout_id, by="operator", reason=reason)
        return stored

    def event(self, event: str, rollout_id: str | None, **info) -> None:
        with self._lock:
            append_line(self.events, {"event": event, "rollout_id": rollout_id, "wall_time": time.time(), **info})
            self._counts[event] = self._counts.get(event, 0) + 1

    def summary(self) -> dict[str, int]:
        """Events of each kind in events.jsonl (counted once at start-up, then kept by event())."""
        with self._lock:
            return dict(self._counts)

    def completed_count(self) -> int:
        with self._lock:
            return self._counts.get("completed", 0)

    def completed_ids(self) -> list[str]:
        """Reads the whole file: for tools and tests, never on the server's request path."""
        return [e["rollout_id"] for e in read_lines(self.events) if e.get("event") == "completed"]


class ClientJournal:
    """The client's journal: results received, so a restarted client does not ask again."""

    def __init__(self, root: str | os.PathLike):
        self.root = Path(root)
        (self.root / "logs").mkdir(parents=True, exist_ok=True)
        self.file = self.root / "rollouts.jsonl"
        self._records = {r["rollout_id"]: r for r in read_lines(self.file) if "rollout_id" in r}

    def get(self, rollout_id: str) -> dict | None:
        return self._records.get(rollout_id)

    def put(self, record: dict, logs: dict | None = None) -> None:
        rid = record["rollout_id"]
        if logs is not None:
            write_durable(self.root / "logs" / _fname(rid), pack(logs))
        append_line(self.file, record)
        self._records[rid] = record

    def note(self, **info) -> None:
        """A line that is not a result (operator answers, corrupted repeats, reasons)."""
        append_line(self.root / "events.jsonl", {"wall_time": time.time(), **info})

    def run_id(self, default: str) -> str:
        """The run id kept with this journal: `default` the first time, the stored one after."""
        f = self.root / "run_id"
        if f.exists():
            return f.read_text().strip()
        write_durable(f, default.encode())
        return default

    def __len__(self) -> int:
        return len(self._records)
