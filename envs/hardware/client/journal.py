"""The client's journal (`ClientJournal`, under the env's journal_dir): every result is on disk
(fsync) before it counts, and a rollout found here is not sent again.

    rollouts.jsonl      one line per rollout result received (id, digest, status, metrics,
                        reasons); a torn last line is cut before the next append
    logs/<id>.msgpack   the logs of that rollout as received
    events.jsonl        lines that are not results (operator answers, corrupted repeats)
    run_id              the prefix of the run's rollout ids, kept so a resumed run gets the same
"""

from __future__ import annotations

import json
import os
import time
from pathlib import Path

from envs.durable import read_lines, write_durable
from envs.hardware.journal_files import append_repaired, rollout_file_name
from envs.hardware.protocol import pack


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
            write_durable(self.root / "logs" / rollout_file_name(rid), pack(logs))
        append_repaired(self.file, [json.dumps(record, sort_keys=True) + "\n"], self.root / "rollouts.torn")
        self._records[rid] = record

    def note(self, **info) -> None:
        """A line that is not a result (operator answers, corrupted repeats, reasons)."""
        append_repaired(self.root / "events.jsonl", [json.dumps({"wall_time": time.time(), **info}, sort_keys=True)
                                                     + "\n"], self.root / "events.torn")

    def run_id(self, default: str) -> str:
        """The run id kept with this journal: `default` the first time, the stored one after."""
        f = self.root / "run_id"
        if f.exists():
            return f.read_text().strip()
        write_durable(f, default.encode())
        return default

    def __len__(self) -> int:
        return len(self._records)
