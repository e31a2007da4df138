"""Commands that measure the robot adapter or make its test data, each writing what it found:

    python -m envs.hardware.tools.twin            env=wam against the sim twin equals env=sim
    python -m envs.hardware.tools.bench_latency   abort latency and heartbeat gap during a validate
    python -m envs.hardware.tools.record OUT      mocap replay frames of a simulated rollout

They import both sides and the backends; neither side imports them.
"""

from __future__ import annotations

import json
from pathlib import Path


def write_result(result: dict, out: str | None) -> None:
    """Print `result` as JSON and, with `out`, write it there too (its directory made)."""
    text = json.dumps(result, indent=1)
    if out:
        Path(out).parent.mkdir(parents=True, exist_ok=True)
        Path(out).write_text(text + "\n")
    print(text)
