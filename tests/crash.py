"""The environment of a benchmark.train subprocess that kills itself in or after an update
(tests/crash_hook/sitecustomize.py), for the tests that resume a killed run."""

from __future__ import annotations

import os
from pathlib import Path

HOOK = Path(__file__).resolve().parent / "crash_hook"
AFTER_UPDATE = "BENCH_CRASH_AFTER_UPDATE"  # killed right after the update's checkpoint
IN_UPDATE = "BENCH_CRASH_IN_UPDATE"  # killed after the update's rollouts are logged, before its checkpoint


def killed(where: str, update: int, base: dict[str, str] | None = None) -> dict[str, str]:
    """`base` (default: this process's environment) with the hook on PYTHONPATH and `where`
    (AFTER_UPDATE or IN_UPDATE) set to `update`."""
    if where not in (AFTER_UPDATE, IN_UPDATE):
        raise ValueError(f"where must be {AFTER_UPDATE!r} or {IN_UPDATE!r}, got {where!r}")
    env = dict(os.environ if base is None else base)
    env["PYTHONPATH"] = os.pathsep.join(p for p in (str(HOOK), env.get("PYTHONPATH", "")) if p)
    env[where] = str(update)
    return env
