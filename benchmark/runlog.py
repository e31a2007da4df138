"""What a training run leaves in its run directory, written so that a killed run loses nothing.

    log = RunLog(run_dir, resume=False)
    log.rollout({"update": 0, "index": 3, "theta": [...], "duration": 2.1, ...})  # one JSON line
    log.scalars(step, {"charts/mean_duration": 2.1, ...})                       # TensorBoard
    log.save_checkpoint(update, state_dict)                                     # atomic
    update, state = log.load_checkpoint() or (None, None)
    log.write_summary({...})                                                    # summary.json
    log.close()

Files under run_dir:
    rollouts.jsonl            one JSON object per line, flushed and fsynced as it is written
    tensorboard/              TensorBoard event files (scalars)
    checkpoints/update_NNNNNN.pt   one per update: {"update", "state", "rollouts_lines", "scalar_step"}
    summary.json              written at the end
"""

from __future__ import annotations

import io
import json
import math
import os
import re
from pathlib import Path
from typing import Any

import numpy as np
import torch

from envs.durable import write_durable

ROLLOUTS = "rollouts.jsonl"
SUMMARY = "summary.json"
CHECKPOINTS = "checkpoints"
TENSORBOARD = "tensorboard"
_CKPT_RE = re.compile(r"^update_(\d+)\.pt$")


def to_jsonable(value: Any) -> Any:
    """Tensors, numpy arrays and scalars as plain lists/numbers; nan/inf as None (strict JSON)."""
    if isinstance(value, torch.Tensor):
        value = value.detach().cpu().numpy()
    if isinstance(value, np.ndarray):
        return [to_jsonable(v) for v in value.tolist()] if value.ndim else to_jsonable(value.item())
    if isinstance(value, np.generic):
        return to_jsonable(value.item())
    if isinstance(value, float):
        return value if math.isfinite(value) else None
    if isinstance(value, dict):
        return {str(k): to_jsonable(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [to_jsonable(v) for v in value]
    return value


def dumps(record: Any) -> str:
    """One JSON line; floats keep their full repr so a resumed run writes identical bytes."""
    return json.dumps(to_jsonable(record), allow_nan=False, separators=(", ", ": "))


def checkpoint_paths(run_dir: str | os.PathLike) -> list[Path]:
    """The checkpoints under run_dir/checkpoints, oldest first."""
    d = Path(run_dir) / CHECKPOINTS
    if not d.is_dir():
        return []
    found = [(int(m.group(1)), p) for p in d.iterdir() if (m := _CKPT_RE.match(p.name))]
    return [p for _, p in sorted(found)]


def read_latest_checkpoint(run_dir: str | os.PathLike) -> tuple[int, dict[str, Any]] | None:
    """(update, state) of run_dir's latest checkpoint without opening the run (nothing written)."""
    paths = checkpoint_paths(run_dir)
    if not paths:
        return None
    ckpt = torch.load(paths[-1], map_location="cpu", weights_only=False)
    return int(ckpt["update"]), ckpt["state"]


def holds_run(run_dir: str | os.PathLike) -> list[str]:
    """What of a run run_dir already holds (rollouts.jsonl, summary.json, checkpoints/)."""
    d = Path(run_dir)
    found = [n for n in (ROLLOUTS, SUMMARY) if (d / n).exists()]
    return found + ([CHECKPOINTS] if checkpoint_paths(d) else [])


class RunLog:
    """The run directory's logs: rollouts.jsonl, TensorBoard scalars, checkpoints, summary.json.

    Resuming (resume=True): the last checkpoint says how many lines rollouts.jsonl had when it was
    written; lines after that (rollouts of the update that was cut short, and a torn last line) are
    dropped, and TensorBoard events after the checkpoint's last scalar step are purged, so the resumed
    run rewrites exactly what the killed one lost. Without a checkpoint the run starts afresh.
    resume=False on a directory that already holds a run raises instead of mixing two runs.

    Checkpoints are written with torch.save and envs.durable.write_durable (tmp file, fsync, rename,
    fsync of the directory) and read with torch.load(weights_only=False): they hold pickled learner
    and RNG states, so load only your own.
    """

    def __init__(self, run_dir: str | os.PathLike, resume: bool = False, keep_checkpoints: int | None = None):
        if keep_checkpoints is not None and (not isinstance(keep_checkpoints, int) or keep_checkpoints < 1):
            raise ValueError(f"keep_checkpoints must be None (keep all) or an int >= 1 (got {keep_checkpoints!r})")
        self.run_dir = Path(run_dir)
        self.run_dir.mkdir(parents=True, exist_ok=True)
        self.ckpt_dir = self.run_dir / CHECKPOINTS
        self.rollouts_path = self.run_dir / ROLLOUTS
        self.keep_checkpoints = keep_checkpoints
        self.resumed_from: int | None = None
        self._scalar_step = -1  # the largest step passed to scalars()
        purge_step = None

        if resume:
            ckpt = self._read_latest()
            if ckpt is None:
                self._clear_run()
            else:
                self.resumed_from = int(ckpt["update"])
                self._truncate_rollouts(int(ckpt["rollouts_lines"]))
                self._scalar_step = int(ckpt["scalar_step"])
                purge_step = self._scalar_step + 1
                # checkpoints newer than the one we resume from cannot exist (it is the latest)
        else:
            existing = [p for p in (self.rollouts_path, self.run_dir / SUMMARY) if p.exists()]
            if existing or self._checkpoint_paths():
                raise FileExistsError(
                    f"run_dir {self.run_dir} already holds a run ({', '.join(p.name for p in existing) or CHECKPOINTS}); "
                    "pass resume=True to continue it, or choose another directory")
        self._rollout_lines = self._count_lines() if self.rollouts_path.exists() else 0
        self._rollouts_file = open(self.rollouts_path, "a", encoding="utf-8")
        self._purge_step = purge_step
        self._writer = None  # TensorBoard writer, made on first use (its import is slow)

    # --- rollouts.jsonl ---------------------------------------------------------------------

    def rollout(self, record: dict[str, Any]) -> None:
        """Append one JSON line to rollouts.jsonl, flushed and fsynced."""
        self.rollouts([record])

    def rollouts(self, records: list[dict[str, Any]]) -> None:
        """Append several JSON lines with one flush and fsync."""
        if not records:
            return
        text = "".join(dumps(r) + "\n" for r in records)
        self._rollouts_file.write(text)
        self._rollouts_file.flush()
        os.fsync(self._rollouts_file.fileno())
        self._rollout_lines += len(records)

    @property
    def rollout_lines(self) -> int:
        """Lines in rollouts.jsonl so far."""
        return self._rollout_lines

    def read_rollouts(self) -> list[dict[str, Any]]:
        """All records in rollouts.jsonl (e.g. to rebuild counters after a resume)."""
        self._rollouts_file.flush()
        with open(self.rollouts_path, encoding="utf-8") as f:
            return [json.loads(line) for line in f if line.strip()]

    # --- TensorBoard ------------------------------------------------------------------------

    def scalars(self, step: int, values: dict[str, Any]) -> None:
        """Write TensorBoard scalars at `step` (non-finite and non-numeric values are skipped)."""
        if self._writer is None:
            from torch.utils.tensorboard import SummaryWriter

            self._writer = SummaryWriter(log_dir=str(self.run_dir / TENSORBOARD), purge_step=self._purge_step)
        step = int(step)
        for tag, value in values.items():
            v = to_jsonable(value)
            if isinstance(v, bool):
                v = float(v)
            if isinstance(v, (int, float)) and math.isfinite(v):
                self._writer.add_scalar(tag, float(v), global_step=step)
        self._writer.flush()
        self._scalar_step = max(self._scalar_step, step)

    # --- checkpoints ------------------------------------------------------------------------

    def save_checkpoint(self, update: int, state_dict: dict[str, Any]) -> Path:
        """Atomically write checkpoints/update_NNNNNN.pt; call it after the update's rollouts are logged."""
        if isinstance(update, bool) or not isinstance(update, (int, np.integer)) or update < 0:
            raise ValueError(f"update must be an int >= 0 (got {update!r})")
        self.ckpt_dir.mkdir(exist_ok=True)
        payload = {"update": int(update), "state": state_dict,
                   "rollouts_lines": self._rollout_lines, "scalar_step": self._scalar_step}

        buf = io.BytesIO()
        torch.save(payload, buf)
        path = self.ckpt_dir / f"update_{int(update):06d}.pt"
        write_durable(path, buf.getvalue())
        if self.keep_checkpoints is not None:
            for old in self._checkpoint_paths()[:-self.keep_checkpoints]:
                old.unlink(missing_ok=True)
        return path

    def load_checkpoint(self) -> tuple[int, dict[str, Any]] | None:
        """(update, state_dict) of the latest checkpoint, or None if there is none."""
        ckpt = self._read_latest()
        return None if ckpt is None else (int(ckpt["update"]), ckpt["state"])

    # --- summary ----------------------------------------------------------------------------

    def write_summary(self, summary: dict[str, Any]) -> Path:
        """Atomically write summary.json (sorted keys, strict JSON)."""
        text = json.dumps(to_jsonable(summary), indent=2, sort_keys=True, allow_nan=False) + "\n"
        path = self.run_dir / SUMMARY
        write_durable(path, text.encode("utf-8"))
        return path

    def write_json(self, name: str, data: dict[str, Any]) -> Path:
        """Atomically write another JSON file into the run directory (e.g. timing.json)."""
        text = json.dumps(to_jsonable(data), indent=2, sort_keys=True, allow_nan=False) + "\n"
        path = self.run_dir / name
        write_durable(path, text.encode("utf-8"))
        return path

    def close(self) -> None:
        if not self._rollouts_file.closed:
            self._rollouts_file.close()
        if self._writer is not None:
            self._writer.close()
            self._writer = None

    def __enter__(self) -> "RunLog":
        return self

    def __exit__(self, *exc: Any) -> None:
        self.close()

    # --- internals --------------------------------------------------------------------------

    def _checkpoint_paths(self) -> list[Path]:
        if not self.ckpt_dir.is_dir():
            return []
        found = [(int(m.group(1)), p) for p in self.ckpt_dir.iterdir() if (m := _CKPT_RE.match(p.name))]
        return [p for _, p in sorted(found)]

    def _read_latest(self) -> dict[str, Any] | None:
        paths = self._checkpoint_paths()
        if not paths:
            return None
        return torch.load(paths[-1], map_location="cpu", weights_only=False)

    def _count_lines(self) -> int:
        with open(self.rollouts_path, "rb") as f:
            return sum(1 for line in f if line.endswith(b"\n"))

    def _truncate_rollouts(self, keep: int) -> None:
        if not self.rollouts_path.exists():
            if keep:
                raise RuntimeError(f"checkpoint expects {keep} lines in {self.rollouts_path}, which is missing")
            return
        with open(self.rollouts_path, "rb") as f:
            lines = f.readlines()
        complete = [ln for ln in lines if ln.endswith(b"\n")]
        if len(complete) < keep:
            raise RuntimeError(f"{self.rollouts_path} has {len(complete)} complete lines, "
                               f"but the last checkpoint was written after {keep}")
        write_durable(self.rollouts_path, b"".join(complete[:keep]))

    def _clear_run(self) -> None:
        for p in (self.rollouts_path, self.run_dir / SUMMARY):
            p.unlink(missing_ok=True)
        tb = self.run_dir / TENSORBOARD
        if tb.is_dir():
            for p in tb.iterdir():
                if p.is_file():
                    p.unlink()
