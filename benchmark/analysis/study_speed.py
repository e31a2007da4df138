"""What the study command costs: parallel against sequential, and skipping finished jobs.

    python -m benchmark.analysis.study_speed [--out results/study_speed.json] [--rounds 2]

An 8-job study (CMA-ES and random search x 4 seeds, the thesis protocol cut to 4 updates of 25
rollouts of 10 s) is run by `benchmark.study` through its real command line with one job at a
time (launcher.workers=1) and with the default local launcher (CPUs // threads jobs at a time),
alternately, each into fresh folders, `rounds` times; the ratio of their wall times is the
speed-up, measured side by side in one run so that the machine's load is shared. Then the
finished study is run again (every job skipped) and `dry_run=true` answers on the largest
committed study; both are timed as whole commands, with the interpreter's start-up (the imports
of `benchmark.study`) timed apart.
"""

from __future__ import annotations

import argparse
import json
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

STUDY = """note: study_speed's benchmark study (8 jobs)
seeds: 0-3
overrides: [updates=4, eval_rollouts=5]
learners:
  cmaes: {algo: cmaes}
  random: {algo: random}
"""


def timed(args: list[str], cwd: Path) -> tuple[float, subprocess.CompletedProcess]:
    t0 = time.perf_counter()
    p = subprocess.run(args, cwd=cwd, capture_output=True, text=True)
    if p.returncode != 0:
        raise SystemExit(f"{' '.join(args)} failed:\n{p.stderr[-3000:]}")
    return time.perf_counter() - t0, p


def main(argv: list[str] | None = None) -> dict:
    from benchmark.common import code_version, machine
    from benchmark.study import read_study, study_names

    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--out", type=Path, default=Path("results/study_speed.json"))
    ap.add_argument("--rounds", type=int, default=2)
    args = ap.parse_args(argv)
    repo = Path(__file__).resolve().parents[2]
    tmp = Path(tempfile.mkdtemp(prefix="study_speed_"))
    (tmp / "conf" / "study").mkdir(parents=True)
    (tmp / "conf" / "study" / "speed8.yaml").write_text(STUDY)
    base = [sys.executable, "-m", "benchmark.study", "study=speed8", f"hydra.searchpath=[file://{tmp / 'conf'}]"]
    walls: dict[str, list[float]] = {"sequential": [], "parallel": []}
    try:
        for r in range(args.rounds):
            for kind, extra in (("sequential", ["launcher.workers=1"]), ("parallel", [])):
                out, runs = tmp / f"{kind}{r}", tmp / f"{kind}{r}_runs"
                wall, _ = timed([*base, f"out={out}", f"runs={runs}", *extra], repo)
                walls[kind].append(wall)
                print(f"round {r}: {kind} {wall:.1f} s", flush=True)
        same = all(json.loads((tmp / f"{k}{r}" / "study.json").read_text())["learners"]
                   == json.loads((tmp / "sequential0" / "study.json").read_text())["learners"]
                   for k in walls for r in range(args.rounds))
        skip, p = timed([*base, f"out={tmp / 'parallel0'}", f"runs={tmp / 'parallel0_runs'}"], repo)
        startup, _ = timed([sys.executable, "-c", "import benchmark.study, benchmark.train"], repo)
        largest = max((n for n in study_names() if (repo / "results" / "studies" / n / "study.json").exists()),
                      key=lambda n: sum(len(v) for v in read_study(repo / "results" / "studies" / n)[1].values()))
        jobs = sum(len(v) for v in read_study(repo / "results" / "studies" / largest)[1].values())
        dry, dp = timed([sys.executable, "-m", "benchmark.study", f"study={largest}", "dry_run=true"], repo)
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
    ratios = [p / s for p, s in zip(walls["parallel"], walls["sequential"])]
    res = {
        "command": "python -m benchmark.analysis.study_speed " + " ".join(argv or sys.argv[1:]),
        "what": "an 8-job study run with one job at a time and with the default local launcher, alternately",
        "machine": machine(), "code": code_version(),
        "wall_seconds": walls, "parallel_over_sequential": ratios, "target_parallel_over_sequential": 0.55,
        "same_results": same,
        "rerun_of_the_finished_study_seconds": skip, "python_startup_with_imports_seconds": startup,
        "skip_seconds_per_job": max(0.0, skip - startup) / 8, "target_skip_seconds_per_job": 1.0,
        "dry_run": {"study": largest, "jobs": jobs, "seconds": dry, "all_done": f"{jobs} done of {jobs}" in dp.stdout,
                    "target_seconds": 10.0},
    }
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(res, indent=1) + "\n")
    print(json.dumps({k: res[k] for k in ("wall_seconds", "parallel_over_sequential", "skip_seconds_per_job",
                                          "dry_run")}, indent=1))
    return res


if __name__ == "__main__":
    main()
