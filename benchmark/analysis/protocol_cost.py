"""What the thesis protocol costs on each physics version: `python -m benchmark.analysis.protocol_cost`.

Runs `benchmark.train` (eREPS, the thesis protocol: 20 updates of 25 rollouts and 10 evaluations
each, 10 s cut) once per physics version and repeat, interleaved (v0, v1, v0, v1, ...) so that
the shared machine's load falls on both alike, and reports each run's wall time, the simulated
seconds it stepped and the ratio of the medians (v1 / v0). results/protocol_cost.json.

    python -m benchmark.analysis.protocol_cost --repeats 2 --versions v0 v1 --out results/protocol_cost.json
"""

from __future__ import annotations

import argparse
import json
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from benchmark.common import machine


def one_run(version: str, seed: int, extra: list[str]) -> dict:
    with tempfile.TemporaryDirectory() as d:
        cmd = [sys.executable, "-m", "benchmark.train", "algo=ereps", f"seed={seed}", f"env.physics={version}",
               "progress=false", f"hydra.run.dir={d}", *extra]
        t0 = time.perf_counter()
        p = subprocess.run(cmd, capture_output=True, text=True)
        wall = time.perf_counter() - t0
        if p.returncode != 0:
            raise RuntimeError(f"{' '.join(cmd)} failed:\n{p.stderr[-2000:]}")
        s = json.loads((Path(d) / "summary.json").read_text())
    return {"physics": version, "seed": seed, "wall_seconds": wall, "experience_seconds": s["experience_seconds"],
            "final_mean_duration": s["final_mean_duration"], "rollouts_used": s["rollouts_used"]}


def main(argv=None) -> dict:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--versions", nargs="+", default=["v0", "v1"])
    ap.add_argument("--repeats", type=int, default=2)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--out", default="results/protocol_cost.json")
    ap.add_argument("extra", nargs="*", help="more benchmark.train overrides (after --)")
    args = ap.parse_args(argv)
    if args.repeats < 1:
        ap.error(f"--repeats must be >= 1, got {args.repeats}")
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    runs = []
    for r in range(args.repeats):
        for v in args.versions:
            runs.append(one_run(v, args.seed, args.extra))
            print(json.dumps(runs[-1]), flush=True)
    med = {v: statistics.median(x["wall_seconds"] for x in runs if x["physics"] == v) for v in args.versions}
    # the cost of one simulated second of learning rollouts (the protocol's wall time also pays
    # for the evaluations, which last about as long as the learning rollouts)
    per_s = {v: statistics.median(x["wall_seconds"] / x["experience_seconds"] for x in runs if x["physics"] == v)
             for v in args.versions}
    base = args.versions[0]
    result = {"what": "wall time of the thesis protocol (benchmark.train algo=ereps) per physics version, "
                      "interleaved runs on one machine", "command": "python -m benchmark.analysis.protocol_cost " +
              " ".join(argv if argv is not None else sys.argv[1:]), "machine": machine(), "runs": runs,
              "median_wall_seconds": med, "median_wall_per_experience_second": per_s,
              "ratio_to_" + base: {v: med[v] / med[base] for v in args.versions},
              "ratio_per_experience_second_to_" + base: {v: per_s[v] / per_s[base] for v in args.versions}}
    out.write_text(json.dumps(result, indent=1))
    print(json.dumps(result["ratio_to_" + base]))
    return result


if __name__ == "__main__":
    main()
