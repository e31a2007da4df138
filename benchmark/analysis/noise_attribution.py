"""Which part of the set-up noise makes good policies drop: `python -m benchmark.analysis.noise_attribution`.

    python -m benchmark.analysis.noise_attribution results/train/v1/reliability/study.json --min-share 0.8 --out results/t

Takes benchmark.analysis.reliability JSONs and the policies among them that reach the time limit
in at least --min-share but not all of their rollouts; per set-up noise draw, statistics over the
failed rollouts (no simulation) and counterfactuals (every failed rollout again with each noise
group switched off). Resumable. The details: HELP (`--help`).
"""

from __future__ import annotations

import argparse
import json
import math
import sys
from pathlib import Path
from typing import Any

import numpy as np

from benchmark.cli import ConfigError, argparse_command, check_writable
from benchmark.common import machine, repo_file, wilson_interval, write_json

GROUPS = ("init_qpos", "release_pos", "release_vel", "release_time")
TAIL = 1.5

#: the command's --help: what it reads, computes, refuses and writes
HELP = """Which part of the set-up noise makes good policies drop: `python -m benchmark.analysis.noise_attribution`.

    python -m benchmark.analysis.noise_attribution results/train/v1/reliability/study.json \
        --min-share 0.8 --out results/train/v1/reliability/noise_attribution.json

Takes benchmark.analysis.reliability JSONs (every final mean policy's fresh rollouts, their seeds and
durations; each row names the study's per-run file its policy comes from, results/studies/<study>/
<learner>/seed<N>.json) and the policies among them that reach the time limit in at least
--min-share but not all of their rollouts. Every rollout's set-up noise is a fixed sequence of standard-normal draws
(envs.physics_loop.setup_draws: 4 arm joints, ball 2's release position and velocity in x, y, z,
its release time) scaled by the noise config's stds, so both analyses below use the very set-ups
the reliability rollouts had:

1. Statistics (no simulation): per draw, its mean over the failed rollouts (with its standard
   error; over all rollouts it is about 0), and the failure rate of the rollouts whose draw lies
   below -1.5, within +-1.5, and above +1.5 (Wilson 95 %).
2. Counterfactuals: every failed rollout again, once with each of the four noise groups switched
   off (its std 0; the other groups' draws stay the same), and once unchanged (the check that the
   set-up and the failure are reproduced bit for bit). A group whose removal rescues most failed
   set-ups is where the failures come from; the task is chaotic, so any change rescues some.

Resumable: --out is rewritten after every policy, and a policy already in it is not rerun.
"""


def draw_names() -> list[str]:
    """One name per standard-normal draw, in envs.physics_loop.SETUP_DRAWS order."""
    from envs.physics_loop import SETUP_DRAWS

    axes = {"init_qpos": ["q0", "q1", "q2", "q3"], "release_pos": ["x", "y", "z"], "release_vel": ["x", "y", "z"]}
    return [f"{name}.{a}" if name in axes else name for name, n in SETUP_DRAWS for a in axes.get(name, [""] * n)]


def draws(seed: int) -> np.ndarray:
    from envs.physics_loop import setup_draws

    return np.concatenate(list(setup_draws(int(seed)).values()))


def statistics_of(rows: list[dict[str, Any]]) -> dict[str, Any]:
    """Part 1 over the rollouts of these reliability rows (pooled)."""
    z, failed = [], []
    for r in rows:
        for j, d in enumerate(r["durations"]):
            z.append(draws(r["first_seed"] + j))
            failed.append(d < r["time_limit"] - 1e-9)
    z, failed = np.array(z), np.array(failed)
    out: dict[str, Any] = {"rollouts": int(len(failed)), "failed": int(failed.sum()), "draws": {}}
    for i, name in enumerate(draw_names()):
        zf = z[failed, i]
        bins = {"below": z[:, i] < -TAIL, "within": np.abs(z[:, i]) <= TAIL, "above": z[:, i] > TAIL}
        out["draws"][name] = {
            "mean_failed": float(zf.mean()) if len(zf) else None,
            "se_failed": float(zf.std(ddof=1) / math.sqrt(len(zf))) if len(zf) > 1 else None,
            "mean_abs_failed": float(np.abs(zf).mean()) if len(zf) else None,
            **{f"failure_rate_{k}": {"n": int(m.sum()), "failed": int(failed[m].sum()),
                                     "rate": float(failed[m].mean()) if m.any() else None,
                                     "wilson_95": list(wilson_interval(int(failed[m].sum()), int(m.sum())))}
               for k, m in bins.items()}}
    return out


def counterfactuals(row: dict[str, Any], run: dict[str, Any], envs: dict[str, Any],
                    num_threads: int | None) -> dict[str, Any]:
    """Part 2 for one policy: its failed rollouts rerun unchanged and with each group off (on
    benchmark.analysis.reliability.env_for's envs, one per physics, noise and time limit, shared)."""
    from types import SimpleNamespace

    from benchmark.analysis.reliability import env_for
    from benchmark.common import ContextualPolicy

    limit = float(row["time_limit"])
    seeds = [row["first_seed"] + j for j, d in enumerate(row["durations"]) if d < limit - 1e-9]
    theta = np.asarray(run["final_mean"], dtype=float)
    # a contextual row's policy answers each rollout's measured release (mu + K phi), on the
    # contextual env of its context noise: with a group off, the release it measures changes too
    policy = ContextualPolicy.from_record(run, row["run_file"]) if row.get("policy") == "contextual" else None
    out: dict[str, Any] = {"run_file": row["run_file"], "learner": row["learner"], "seed": row["seed"],
                           "share_at_limit": row["share_at_limit"], "failed_seeds": seeds}
    for off in ("unchanged", *GROUPS):
        noise = dict(run["noise"])
        if off != "unchanged":
            noise[f"{off}_std"] = 0.0
        env = env_for(SimpleNamespace(physics=run.get("physics"), noise=noise, time_limit=limit), envs, num_threads,
                      policy=policy)
        if policy is None:
            thetas = np.repeat(theta[None], len(seeds), axis=0)
        else:
            thetas = policy.thetas(env.contexts(seeds), env.action_spec_unbatched).numpy()
        res = env.sim.rollout(thetas, seeds=seeds, duration=limit)
        d = np.asarray(res.metrics()["duration"], dtype=float)
        out[off] = {"durations": d.tolist(), "rescued": int((d >= limit - 1e-9).sum())}
    return out


def table(rep: dict[str, Any]) -> str:
    st = rep["statistics"]
    lines = [f"Over {st['rollouts']} fresh rollouts of {len(rep['policies'])} policies ({st['failed']} failed):", "",
             "| draw | mean over failed (SE) | failure rate, draw < -1.5 | within +-1.5 | > +1.5 |",
             "|---|---|---|---|---|"]
    for name, d in st["draws"].items():
        cell = lambda b: (f"{b['rate']:.1%} ({b['failed']}/{b['n']})" if b["rate"] is not None else "n/a")  # noqa: E731
        lines.append(f"| {name} | {d['mean_failed']:+.2f} ({d['se_failed']:.2f}) | {cell(d['failure_rate_below'])} | "
                     f"{cell(d['failure_rate_within'])} | {cell(d['failure_rate_above'])} |")
    cf = rep["counterfactuals"]
    n = sum(len(c["failed_seeds"]) for c in cf.values())
    lines += ["", f"The {n} failed set-ups again (rescued: reaches the limit):", "",
              "| noise group off | rescued |", "|---|---|"]
    for off in ("unchanged", *GROUPS):
        k = sum(c[off]["rescued"] for c in cf.values())
        lo, hi = wilson_interval(k, n)
        lines.append(f"| {off if off != 'unchanged' else 'none (the same set-up: the check)'} | "
                     f"{k}/{n}, {k / max(n, 1):.0%} [{lo:.0%}, {hi:.0%}] |")
    return "\n".join(lines) + "\n"


@argparse_command
def main(argv: list[str] | None = None) -> dict[str, Any]:
    argv = sys.argv[1:] if argv is None else argv
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0],
                                 formatter_class=argparse.RawDescriptionHelpFormatter, epilog=HELP)
    ap.add_argument("inputs", nargs="+", type=Path, help="benchmark.analysis.reliability JSONs")
    ap.add_argument("--min-share", type=float, default=0.8,
                    help="policies reaching the limit in at least this share (and not in all) of their rollouts")
    ap.add_argument("--learners", nargs="*", default=None, help="only these learners (default: all)")
    ap.add_argument("--num-threads", type=int, default=None, help="simulation threads (default: every CPU)")
    ap.add_argument("--out", type=Path, required=True, help="the JSON (rewritten after every policy; resumable)")
    args = ap.parse_args(argv)
    if not 0.0 <= args.min_share < 1.0:
        raise ConfigError(f"--min-share must lie in [0, 1), got {args.min_share}")
    if args.num_threads is not None and args.num_threads < 1:
        raise ConfigError(f"--num-threads must be >= 1, got {args.num_threads}")
    check_writable(args.out, field="--out", suffixes=(".json",))
    rows = []
    for path in args.inputs:
        try:
            rel = json.loads(path.read_text())
            policies = rel["policies"]
        except (OSError, ValueError, KeyError, TypeError):
            raise ConfigError(f"{path}: not a benchmark.analysis.reliability JSON (no 'policies')") from None
        rows += [r for r in policies if args.min_share <= r["share_at_limit"] < 1.0
                 and (args.learners is None or r["learner"] in args.learners)]
    if not rows:
        raise ConfigError(f"no policy with a share at the limit in [{args.min_share}, 1) in the inputs")
    old = {}
    if args.out.is_file():
        try:
            old = json.loads(args.out.read_text())["counterfactuals"]
        except (ValueError, KeyError):
            raise ConfigError(f"--out = {str(args.out)!r} exists and is not a "
                              "benchmark.analysis.noise_attribution JSON") from None
    rep: dict[str, Any] = {
        "what": "which set-up noise component the good policies' failed rollouts come from "
                "(benchmark.analysis.noise_attribution)",
        "command": "python -m benchmark.analysis.noise_attribution " + " ".join(argv), "machine": machine(),
        "inputs": [str(p) for p in args.inputs], "min_share": args.min_share, "tail": TAIL,
        "draw_names": draw_names(),
        "policies": [{"run_file": r["run_file"], "learner": r["learner"], "seed": r["seed"],
                      "policy": r.get("policy", "mean"), "share_at_limit": r["share_at_limit"]} for r in rows],
        "statistics": statistics_of(rows), "counterfactuals": {}, "complete": False}
    envs: dict[str, Any] = {}  # benchmark.analysis.reliability.env_for's, built when first needed
    try:
        for r in rows:
            # a mean policy's key is file@seed; a contextual run's rows add their policy (contextual, mu)
            key = f"{r['run_file']}@{r['first_seed']}" + (f"@{r['policy']}" if r.get("policy", "mean") != "mean" else "")
            if key not in old:
                run = json.loads(repo_file(r["run_file"]).read_text())
                old[key] = counterfactuals(r, run, envs, args.num_threads)
            rep["counterfactuals"][key] = old[key]
            write_json(args.out, rep)
            c = old[key]
            print(f"{r['learner']} seed {r['seed']} ({r['share_at_limit']:.2f}): {len(c['failed_seeds'])} failed; "
                  "rescued " + ", ".join(f"{g} {c[g]['rescued']}" for g in ("unchanged", *GROUPS)), flush=True)
    finally:
        for env in envs.values():
            env.close()
    rep["table"] = table(rep)
    rep["complete"] = True
    write_json(args.out, rep)
    print(rep["table"])
    return rep


if __name__ == "__main__":
    main()
