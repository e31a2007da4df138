"""Does this machine simulate the same physics as another? `python -m benchmark.analysis.cross_machine`.

The physics fingerprint's outcome hash (benchmark.common.physics_fingerprint) is bit-exact, and
so it differs between CPU kinds; benchmark.study reuses a per-run file made on any machine by its
job definition, which is machine-independent (the resolved training config and the MuJoCo
version), and records the CPU kind it ran on (machine.cpu). This command checks that reuse on
evidence: it reruns, here, committed `benchmark.evaluate` JSONs made on another machine (each
holds its own command: policy, rollouts, seeds, time limit, noise) and compares rollout by
rollout: durations and catches (the outcomes a learner sees) and the peak acceleration (a float
of the whole trajectory, whose last bits show the machines' rounding).

    python -m benchmark.analysis.cross_machine results/train/v1/reliability/hand_tuned_10s.json \
        results/train/v1/reliability/expert_init_10s.json --out results/cross_machine_v1.json

The JSON records both machines; `same_outcomes` is true where every rollout's duration and
catches are equal.
"""

from __future__ import annotations

import argparse
import json
import shlex
import subprocess
import sys
import tempfile
from pathlib import Path
from typing import Any

from benchmark.cli import ConfigError, argparse_command, check_writable
from benchmark.common import machine, write_json


def rerun_command(reference: dict[str, Any], path: Path, out: Path) -> list[str]:
    """The reference's `benchmark.evaluate` command line, writing to `out` instead."""
    cmd = shlex.split(str(reference.get("command") or ""))
    if cmd[:3] != ["python", "-m", "benchmark.evaluate"]:
        raise ConfigError(f"{path}: its command is {reference.get('command')!r}; a reference is the JSON of "
                          "`python -m benchmark.evaluate ... out=FILE` (its `command` field)")
    return [sys.executable, "-m", "benchmark.evaluate",
            *[a for a in cmd[3:] if not a.startswith(("out=", "progress="))], f"out={out}"]


def compare(ref: dict[str, Any], here: dict[str, Any]) -> dict[str, Any]:
    """Rollout-by-rollout comparison of two evaluations of one command."""
    n = len(ref["durations"])
    if len(here["durations"]) != n:
        raise ConfigError(f"the rerun has {len(here['durations'])} rollouts, the reference {n}")
    pairs = lambda k: list(zip(ref[k], here[k]))  # noqa: E731
    equal = {k: sum(a == b for a, b in pairs(k)) for k in ("durations", "catches", "peak_acc_g")}
    acc = [abs(a - b) for a, b in pairs("peak_acc_g")]
    return {
        "rollouts": n,
        "durations_equal": equal["durations"],
        "catches_equal": equal["catches"],
        "full_length": [ref["full_length"], here["full_length"]],
        "mean_duration": [ref["mean_duration"], here["mean_duration"]],
        "peak_acc_g_bit_equal": equal["peak_acc_g"],
        "peak_acc_g_max_abs_diff": max(acc) if acc else 0.0,
        "same_outcomes": equal["durations"] == n and equal["catches"] == n,
    }


@argparse_command
def main(argv: list[str] | None = None) -> dict[str, Any]:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0],
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("references", nargs="+", type=Path, help="benchmark.evaluate JSONs made on another machine")
    p.add_argument("--out", type=Path, required=True, help="the comparison JSON")
    args = p.parse_args(sys.argv[1:] if argv is None else argv)
    check_writable(args.out, field="--out", suffixes=(".json",))
    refs = []
    for path in args.references:
        try:
            ref = json.loads(path.read_text())
        except (OSError, json.JSONDecodeError) as exc:
            raise ConfigError(f"reference {path}: not a readable JSON ({type(exc).__name__}: {exc})") from None
        missing = [k for k in ("durations", "catches", "peak_acc_g", "full_length", "mean_duration") if k not in ref]
        if missing:
            raise ConfigError(f"reference {path}: no {', '.join(missing)}; a reference is a benchmark.evaluate JSON")
        refs.append((path, ref))
    result: dict[str, Any] = {"what": __doc__.split("\n\n")[0], "machine": machine(), "comparisons": []}
    with tempfile.TemporaryDirectory() as tmp:
        for i, (path, ref) in enumerate(refs):
            out = Path(tmp) / f"{i}.json"
            cmd = rerun_command(ref, path, out)
            r = subprocess.run(cmd, capture_output=True, text=True)
            if r.returncode != 0:
                raise ConfigError(f"reference {path}: its rerun failed: {r.stderr.strip().splitlines()[-1:]}")
            c = {"reference": str(path), "command": ref["command"], "reference_machine": ref.get("machine"),
                 **compare(ref, json.loads(out.read_text()))}
            result["comparisons"].append(c)
            print(f"{path}: {c['durations_equal']}/{c['rollouts']} durations and {c['catches_equal']}/{c['rollouts']} "
                  f"catches equal, peak acceleration bit-equal in {c['peak_acc_g_bit_equal']}/{c['rollouts']} "
                  f"(max |diff| {c['peak_acc_g_max_abs_diff']:.2g} g)", flush=True)
    result["same_outcomes"] = all(c["same_outcomes"] for c in result["comparisons"])
    write_json(args.out, result)
    print(f"wrote {args.out}", flush=True)
    return result


if __name__ == "__main__":
    main()
