"""What training under drawn models buys: `python -m benchmark.analysis.robustness_report`.

    python -m benchmark.analysis.robustness_report \
        randomised=v1_model_noise:cmaes_small \
        nominal=results/train/v1/model_noise/nominal_cmaes \
        --out results/train/v1/model_noise/report_cmaes.json

Each NAME=SOURCE is one condition: STUDY:LEARNER, a learner of a benchmark.study study (STUDY: a
study name, results/studies/<name>, or a study folder; read with benchmark.study.read_study)
whose per-run files carry the run's `robustness` (train's end-of-run evaluation,
+experiment=robust), or a directory of benchmark.analysis.robustness JSONs (seed<s>.json: a policy per
file, e.g. the final means of a nominal study). Per condition, over its policies: the nominal mean
duration (median), for every parameter and shift the median fraction of it kept, the worst kept
per policy, and the share of policies that keep at least `--keep` (default 0.5: half the nominal
mean) under every shift, with a Wilson 95 % interval; once over every policy and once over the
juggling ones (nominal mean at least `--min-nominal` s: a policy that drops after 2 s has little
to lose). JSON and a markdown table.
"""

from __future__ import annotations

import argparse
import json
import statistics
import sys
from pathlib import Path
from typing import Any

from benchmark.cli import ConfigError, argparse_command, check_writable
from benchmark.common import machine, wilson_interval


def load_condition(source: str) -> list[dict[str, Any]]:
    """The robustness results of one condition (one dict per policy, with its `seed` if known):
    STUDY:LEARNER (a study's per-run files) or a directory of robustness JSONs."""
    path = Path(source)
    if ":" in source and not path.is_dir():
        from benchmark.study import read_study

        study, _, learner = source.rpartition(":")
        data, runs = read_study(study)
        if learner not in runs:
            raise ConfigError(f"{source}: study {study!r} has no learner {learner!r} (its learners: {sorted(runs)})")
        out = [{**s["robustness"], "policy_file": str(f), "trained_final_success": s.get("final_success"),
                "trained_final_mean_duration": s.get("final_mean_duration")}
               for f, s in runs[learner] if s.get("robustness")]
    elif path.is_dir():
        out = [{**json.loads(f.read_text()), "policy_file": str(f)} for f in sorted(path.glob("seed*.json"))]
    else:
        raise ConfigError(f"{source}: neither STUDY:LEARNER (a study's learner) nor a directory of robustness JSONs")
    if not out:
        raise ConfigError(f"{source}: no robustness results found")
    return out


def summarise(results: list[dict[str, Any]], keep: float) -> dict[str, Any]:
    params = sorted({p for r in results for p in r["shifts"]})
    kept: dict[str, dict[str, float]] = {}
    for p in params:
        shifts = sorted({row["shift"] for r in results for row in r["shifts"].get(p, [])})
        kept[p] = {f"{s:+.0%}": statistics.median(row["kept"] for r in results for row in r["shifts"].get(p, [])
                                                   if row["shift"] == s) for s in shifts}
    worst = [r["worst_kept"] for r in results]
    ok = sum(w >= keep for w in worst)
    lo, hi = wilson_interval(ok, len(worst))
    return {"policies": len(results), "nominal_mean_duration_median": statistics.median(r["nominal_mean_duration"] for r in results),
            "median_kept": kept, "worst_kept_per_policy": worst, "keep_threshold": keep,
            "policies_keeping_threshold": ok, "share_keeping_threshold": ok / len(worst), "wilson_95": [lo, hi],
            "rollouts_per_model": sorted({r["rollouts"] for r in results}),
            "physics": sorted({r.get("physics") for r in results}),
            "policy_files": [r["policy_file"] for r in results]}


def table(report: dict[str, Any]) -> str:
    conds = report["conditions"]
    cols = sorted({(p, s) for c in conds.values() for p, d in c["median_kept"].items() for s in d})
    head = ("| condition | policies | nominal mean (median, s) | keep >= {k:g} under every shift | "
            .format(k=next(iter(conds.values()))["keep_threshold"])
            + " | ".join(f"{p} {s}" for p, s in cols) + " |\n" + "|---" * (4 + len(cols)) + "|\n")
    rows = []
    for name, c in conds.items():
        lo, hi = c["wilson_95"]
        rows.append(f"| {name} | {c['policies']} | {c['nominal_mean_duration_median']:.2f} | "
                    f"{c['policies_keeping_threshold']}/{c['policies']} [{lo:.0%}, {hi:.0%}] | "
                    + " | ".join(f"{c['median_kept'].get(p, {}).get(s, float('nan')):.2f}" for p, s in cols) + " |")
    return head + "\n".join(rows) + "\n"


@argparse_command
def main(argv: list[str] | None = None) -> dict[str, Any]:
    argv = sys.argv[1:] if argv is None else argv
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0], formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("conditions", nargs="+",
                    help="NAME=STUDY:LEARNER (a study's learner) or NAME=DIR (a directory of robustness JSONs)")
    ap.add_argument("--keep", type=float, default=0.5, help="the fraction of the nominal mean to keep")
    ap.add_argument("--min-nominal", type=float, default=9.0,
                    help="s: the policies whose nominal mean reaches this are the juggling ones")
    ap.add_argument("--out", type=Path, required=True, help="the report JSON")
    args = ap.parse_args(argv)
    if not 0 < args.keep <= 1:
        raise ConfigError(f"--keep must lie in (0, 1], got {args.keep}")
    if not args.min_nominal >= 0:
        raise ConfigError(f"--min-nominal must be >= 0 s, got {args.min_nominal}")
    check_writable(args.out, field="--out", suffixes=(".json",))
    conds = {}
    for spec in args.conditions:
        name, sep, path = spec.partition("=")
        if not sep or not name or not path:
            raise ConfigError(f"condition {spec!r}: expected NAME=STUDY:LEARNER or NAME=DIR")
        results = load_condition(path)
        conds[name] = summarise(results, args.keep)
        juggling = [r for r in results if r["nominal_mean_duration"] >= args.min_nominal]
        if juggling:
            conds[f"{name}, nominal >= {args.min_nominal:g} s"] = summarise(juggling, args.keep)
    report = {"what": "one-parameter robustness of trained policies per training condition "
                      "(benchmark.analysis.robustness_report)",
              "command": "python -m benchmark.analysis.robustness_report " + " ".join(argv), "machine": machine(),
              "conditions": conds}
    report["table"] = table(report)
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(report, indent=2) + "\n")
    print(report["table"])
    return report


if __name__ == "__main__":
    main()
