"""How reliably a study's final policies juggle: `python -m benchmark.analysis.reliability`.

    python -m benchmark.analysis.reliability study=v1_thesis --learners ereps cmaes --rollouts 100 \
        --num-threads 1 --out results/train/v1/reliability/study.json

The protocol's success (10 of 10 evaluations at the limit) is one binomial draw: a policy at the
limit in 95 % of rollouts passes it 60 % of the time. This measures the share itself: each
episodic run's final policy on `--rollouts` fresh noisy rollouts (benchmark.seeds.reliability_seed)
at the run's physics (or `--physics`), set-up noise and time limit: its final mean, or a contextual
run's mu + K phi at each rollout's measured release (its row says "policy": "contextual"; a row
without it is a mean's); with --also-mu, a contextual run's mu alone too (K = 0, the plain task's
rollouts on the same seeds: "policy": "mu", summarised as "<learner> (mu, K = 0)"), which says what
the learned gain adds: `contextual_vs_mu` pairs the two policies' rollouts by seed and counts
those at the limit with one only, with McNemar's exact p-value. The share, its Wilson interval
and p^k; per learner the policies at >= 90 % / 99 %, the median share and the mean duration. Inputs as for benchmark.report
(`--learners`, `--seeds`). Runs that change the model or task are refused, step-based runs
skipped. Resumable: --out is rewritten after every policy; a row there (same run file, rollouts,
seeds, physics, policy) is kept.
"""

from __future__ import annotations

import argparse
import json
import statistics
import sys
from pathlib import Path
from typing import Any

import numpy as np

from benchmark.cli import ConfigError, argparse_command, check_writable
from benchmark.common import ContextualPolicy, machine, repo_relative, wilson_interval, write_json
from benchmark.seeds import RELIABILITY_ROLLOUTS_MAX, reliability_seed
from benchmark.study import parse_seeds
from envs.config import PHYSICS_VERSIONS

THRESHOLDS = (0.9, 0.99)


ENV_CHANGING = ("env.model.", "env.task.", "env.model_noise", "model_noise", "experiment=robust")


def _check_reconstructible(run: Any) -> "ContextualPolicy | None":
    """The fresh rollouts run the run's physics version, set-up noise and time limit (its summary
    holds them) on that version's nominal model: refuse a run whose overrides changed the model or
    the task, or drew models, which the summary does not hold. Returns the run's contextual policy
    (None for a plain run), which a contextual run's summary holds whole."""
    overrides = run.summary.learner_metrics.get("job_overrides") or []  # the per-run file's
    touched = [o for o in overrides if o.lstrip("+~").startswith(ENV_CHANGING)]
    if touched:
        raise ConfigError(f"{run.path}: its overrides {touched} change the model or task; benchmark.analysis.reliability "
                          "runs the run's physics version, noise and time limit only")
    return ContextualPolicy.of(run.summary, run.path)


def row_key(run_file: str, rollouts: int, first_seed: int, physics: str, policy: str = "mean") -> tuple:
    """The resume key of a row: (run file, rollouts, first seed, physics), and the policy kind when
    it is not the mean ("contextual"), so that a mean-policy row of a contextual run is not reused."""
    key = (repo_relative(run_file), rollouts, first_seed, physics)
    return key if policy == "mean" else (*key, policy)


def measure(run: Any, rollouts: int, env: Any, physics: str | None = None,
            policy: "ContextualPolicy | None" = None, mu_of_contextual: bool = False) -> dict[str, Any]:
    """`rollouts` fresh rollouts of the run's final policy on `env` (the run's noise and time limit,
    and its physics unless `physics` names another: env_for): its final mean, or for a contextual
    run (`policy`, from _check_reconstructible) mu + K phi at each rollout's measured release (the
    contextual env's contexts, on env_for's contextual env); env.evaluate does not advance the env's
    seed, so envs are shared. mu_of_contextual: the row is a contextual run's mu on the plain env
    (policy None), marked "policy": "mu"."""
    s = run.summary
    first = reliability_seed(run.seed, 0)  # rollout j: first + j (reliability_seed(seed, j))
    if policy is None:
        theta = np.asarray(s.final_mean, dtype=float)
    else:
        if not hasattr(env, "contexts"):
            raise ValueError(f"{run.path}: a contextual run's policy needs the contextual env (env_for), got {env!r}")
        theta = policy.thetas(env.contexts(range(first, first + rollouts)), env.action_spec_unbatched)
    try:
        durations = env.evaluate(theta, rollouts=rollouts, seed=first, duration=float(s.time_limit))["duration"]
    except ValueError as exc:
        if policy is None or policy.out_of_bounds == "clip":
            raise
        raise ConfigError(f"{run.path}: {exc} (its out_of_bounds is {policy.out_of_bounds!r}: the contextual "
                          "policy is not projected onto the parameter box)") from exc
    at = int((durations >= float(s.time_limit) - 1e-9).sum())
    p = at / rollouts
    lo, hi = wilson_interval(at, rollouts)
    k = int(s.eval_rollouts)
    kind = {"policy": "mu"} if mu_of_contextual else \
        {} if policy is None else {"policy": "contextual", "context_noise": policy.context_noise}
    return {"learner": run.learner, "seed": run.seed, "run_file": repo_relative(run.path), **kind,
            "physics": physics or s.physics or "v0",
            "trained_physics": s.physics or "v0",
            "time_limit": float(s.time_limit), "rollouts": rollouts, "first_seed": first,
            "at_limit": at, "share_at_limit": p, "wilson_95": [lo, hi],
            "mean_duration": float(durations.mean()), "durations": durations.tolist(),
            "protocol_eval_rollouts": k, "protocol_final_success": bool(s.final_success),
            "protocol_final_success_fraction": s.final_success_fraction,
            "p_pass_all_k": p ** k}


def env_for(s: Any, envs: dict[str, Any], num_threads: int | None, physics: str | None = None,
            policy: "ContextualPolicy | None" = None) -> Any:
    """The simulated env of s's physics (or `physics`), noise and time limit (s: a run summary, or
    anything with those three fields), from `envs` (built and added on first use; the caller
    closes them). For a contextual run's `policy`: the contextual env with its context noise."""
    from envs.episodic import JugglingEpisodicEnv

    physics = physics or s.physics or "v0"
    parts = [physics, s.noise, float(s.time_limit)]
    if policy is not None:  # a contextual env per context noise
        parts.append({"context_noise": policy.context_noise})
    key = json.dumps(parts, sort_keys=True)
    if key not in envs:
        kwargs = dict(population=1, noise=dict(s.noise), time_limit=float(s.time_limit), num_threads=num_threads,
                      physics=physics)
        envs[key] = JugglingEpisodicEnv(**kwargs) if policy is None else policy.env(**kwargs)
    return envs[key]


def group(row: dict[str, Any]) -> str:
    """The summary a row belongs to: its learner, or "<learner> (mu, K = 0)" for a contextual run's mu."""
    return f"{row['learner']} (mu, K = 0)" if row.get("policy") == "mu" else row["learner"]


def summarise(rows: list[dict[str, Any]]) -> dict[str, Any]:
    shares = [r["share_at_limit"] for r in rows]
    out: dict[str, Any] = {"seeds": [r["seed"] for r in rows], "n": len(rows),
                           "median_share_at_limit": statistics.median(shares),
                           "mean_duration": float(np.mean([r["mean_duration"] for r in rows])),
                           "share_at_limit_per_seed": shares,
                           "expected_protocol_success_rate": float(np.mean([r["p_pass_all_k"] for r in rows])),
                           "observed_protocol_success_rate": float(np.mean([r["protocol_final_success"]
                                                                            for r in rows]))}
    for t in THRESHOLDS:
        n_ok = sum(x >= t for x in shares)
        out[f"policies_at_least_{t:g}"] = {"count": n_ok, "wilson_95": list(wilson_interval(n_ok, len(rows)))}
    return out


def contextual_vs_mu(rows: list[dict[str, Any]]) -> dict[str, Any]:
    """Per contextual learner with --also-mu rows: the rollouts paired by seed (the same set-up, so
    the same release), those at the limit with mu + K phi only and with mu only, and the exact
    two-sided binomial p-value of that split (McNemar's exact test: with K adding nothing, each
    discordant rollout goes either way with probability 1/2)."""
    from scipy.stats import binomtest

    out: dict[str, Any] = {}
    mu = {(r["learner"], r["seed"], r["first_seed"], r["rollouts"], r["physics"]): r
          for r in rows if r.get("policy") == "mu"}
    for r in rows:
        m = mu.get((r["learner"], r["seed"], r["first_seed"], r["rollouts"], r["physics"]))
        if r.get("policy") != "contextual" or m is None:
            continue
        limit = float(r["time_limit"]) - 1e-9
        c = out.setdefault(r["learner"], {"seeds": [], "rollouts": 0, "contextual_only": 0, "mu_only": 0})
        c["seeds"].append(r["seed"])
        for x, y in zip(r["durations"], m["durations"]):
            c["rollouts"] += 1
            c["contextual_only"] += int(x >= limit > y)
            c["mu_only"] += int(y >= limit > x)
    for c in out.values():
        n = c["contextual_only"] + c["mu_only"]
        c["p_value"] = float(binomtest(c["contextual_only"], n).pvalue) if n else 1.0
    return out


def paired_table(pairs: dict[str, dict[str, Any]]) -> str:
    head = ("| contextual learner | seeds | paired rollouts | at the limit with mu + K phi only | with mu only | "
            "exact p |\n|---|---|---|---|---|---|\n")
    return head + "\n".join(f"| {name} | {len(c['seeds'])} | {c['rollouts']} | {c['contextual_only']} | "
                            f"{c['mu_only']} | {c['p_value']:.2g} |" for name, c in pairs.items()) + "\n"


def table(learners: dict[str, dict[str, Any]]) -> str:
    head = ("| learner | seeds | policies >= 90 % at the limit | >= 99 % | median share | protocol success "
            "(observed) | mean p^k (expected) | mean duration (s) |\n|---|---|---|---|---|---|---|---|\n")
    rows = []
    for name, c in learners.items():
        a, b = c["policies_at_least_0.9"], c["policies_at_least_0.99"]
        rows.append(f"| {name} | {c['n']} | {a['count']}/{c['n']} [{a['wilson_95'][0]:.0%}, {a['wilson_95'][1]:.0%}] | "
                    f"{b['count']}/{c['n']} | {c['median_share_at_limit']:.2f} | "
                    f"{c['observed_protocol_success_rate']:.0%} | {c['expected_protocol_success_rate']:.0%} | "
                    f"{c['mean_duration']:.2f} |")
    return head + "\n".join(rows) + "\n"


@argparse_command
def main(argv: list[str] | None = None) -> dict[str, Any]:
    from benchmark.report import load_runs

    argv = sys.argv[1:] if argv is None else argv
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0],
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("inputs", nargs="+", metavar="study=<name>",
                    help="studies: study=<name> (results/studies/<name>), study=<folder>, or a study.json")
    ap.add_argument("--learners", nargs="+", default=None, metavar="KEY",
                    help="only these learners (a key, or <study>:<key> where two studies share it)")
    ap.add_argument("--rollouts", type=int, default=100,
                    help=f"fresh rollouts per policy (1 to {RELIABILITY_ROLLOUTS_MAX})")
    ap.add_argument("--seeds", default=None, metavar="0-9", help="only these seeds (e.g. 0-9 or 0,3)")
    ap.add_argument("--physics", default=None, metavar="VERSION",
                    help="run every policy on this physics version (default: each run's own), e.g. the "
                         "policies learned on v1 on v2")
    ap.add_argument("--num-threads", type=int, default=None, help="simulation threads (default: every CPU)")
    ap.add_argument("--also-mu", action="store_true",
                    help="also run each contextual run's mu alone (K = 0) on the plain task, same seeds")
    ap.add_argument("--out", type=Path, required=True, help="the JSON (rewritten after every policy; resumable)")
    args = ap.parse_args(argv)
    if not 1 <= args.rollouts <= RELIABILITY_ROLLOUTS_MAX:
        raise ConfigError(f"--rollouts must lie in [1, {RELIABILITY_ROLLOUTS_MAX}], got {args.rollouts}")
    if args.num_threads is not None and args.num_threads < 1:
        raise ConfigError(f"--num-threads must be >= 1, got {args.num_threads}")
    if args.physics is not None and args.physics not in PHYSICS_VERSIONS:
        raise ConfigError(f"--physics must be one of {sorted(PHYSICS_VERSIONS)}, got {args.physics!r}")
    seeds = None if args.seeds is None else set(parse_seeds(args.seeds, "--seeds"))
    check_writable(args.out, field="--out", suffixes=(".json",))
    learners, _, _ = load_runs(args.inputs, args.learners)
    runs, skipped, policies = [], [], {}
    for name, rs in learners.items():
        for r in rs:
            if seeds is not None and r.seed not in seeds:
                continue
            if r.summary is None:
                skipped.append({"learner": name, "seed": r.seed, "why": f"the run failed: {r.error}"})
            elif r.summary.kind != "episodic" or r.summary.final_mean is None:
                skipped.append({"learner": name, "seed": r.seed, "why": f"{r.summary.kind} run: no parameter vector"})
            else:
                policies[r.path] = _check_reconstructible(r)
                runs.append(r)
    if not runs:
        raise ConfigError("no episodic run with a final mean policy in the inputs")
    old: dict[tuple, dict] = {}
    if args.out.is_file():
        try:
            for row in json.loads(args.out.read_text()).get("policies", []):
                old[row_key(row["run_file"], row["rollouts"], row["first_seed"], row["physics"],
                            row.get("policy", "mean"))] = row
        except (ValueError, KeyError, AttributeError):
            raise ConfigError(f"--out = {str(args.out)!r} exists and is not a benchmark.analysis.reliability JSON") from None
    report: dict[str, Any] = {
        "what": "final mean policies' share of fresh noisy rollouts at the time limit (benchmark.analysis.reliability)",
        "command": "python -m benchmark.analysis.reliability " + " ".join(argv), "machine": machine(),
        "rollouts_per_policy": args.rollouts, "skipped": skipped, "policies": [], "complete": False}
    envs: dict[str, Any] = {}  # one per (physics, noise, time limit), built when first needed
    try:
        for r in runs:
            policy = policies[r.path]
            kinds = ["mean"] if policy is None else ["contextual", "mu"] if args.also_mu else ["contextual"]
            for kind in kinds:
                key = row_key(r.path, args.rollouts, reliability_seed(r.seed, 0),
                              args.physics or r.summary.physics or "v0", kind)
                use = policy if kind == "contextual" else None
                row = old.get(key) or measure(r, args.rollouts,
                                              env_for(r.summary, envs, args.num_threads, args.physics, use),
                                              args.physics, use, mu_of_contextual=kind == "mu")
                report["policies"].append(row)
                write_json(args.out, report)  # a kill leaves the last complete file
                print(f"{group(row)} seed {r.seed} on {row['physics']}: {row['at_limit']}/{row['rollouts']} at "
                      f"{row['time_limit']:g} s (protocol: {row['protocol_final_success_fraction']})", flush=True)
    finally:
        for env in envs.values():
            env.close()
    report["learners"] = {name: summarise([p for p in report["policies"] if group(p) == name])
                          for name in dict.fromkeys(group(p) for p in report["policies"])}
    report["table"] = table(report["learners"])
    pairs = contextual_vs_mu(report["policies"])
    if pairs:  # what the learned gain adds, rollout by rollout
        report["contextual_vs_mu"] = pairs
        report["table"] += "\n" + paired_table(pairs)
    report["complete"] = True
    write_json(args.out, report)
    print(report["table"])
    return report


if __name__ == "__main__":
    main()
