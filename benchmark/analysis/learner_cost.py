"""What a learner update costs against the rollouts it learns from: `python -m benchmark.analysis.learner_cost`.

The target: a learner update (ask + tell) costs under 5 % of the wall time of the rollouts it
learns from. For each learner this times ask() and tell() over `--updates` updates on synthetic
juggling-like returns, and the simulator on two batches of learning rollouts (the first batch
of a run and a converged run's), and reports the share of each batch. The details: HELP
(`--help`).

    python -m benchmark.analysis.learner_cost --algos turbo cmaes ereps --out results/learner_cost.json
"""

from __future__ import annotations

import argparse
import json
import statistics
import sys
import time
from pathlib import Path

import torch

import algos
from benchmark.cli import argparse_command, check_writable
from benchmark.common import machine

#: the contextual env's context width (envs.contextual.CONTEXT_DIM: ball 2's measured release)
CONTEXT_DIM = 7

#: the command's --help: what it reads, computes, refuses and writes
HELP = """What a learner update costs against the rollouts it learns from: `python -m benchmark.analysis.learner_cost`.

The target: a learner update (ask + tell) costs under 5 % of the wall time of the
rollouts it learns from. For each learner this times ask() and tell() over `--updates` updates
at `--popsize` rollouts per update, from the thesis initialisation (x0 = expert_init, sigma0 =
5 mrad / 5 ms), on synthetic returns (below); then it times the simulator on two batches of
`--popsize` learning rollouts under default noise with the learning time limit (10 s): the
expert initialisation perturbed by sigma0 (the first batch of a run, the cheapest: its
rollouts drop after ~1.6 s) and hand_tuned under the release noise alone (a converged run's
batch: its rollouts juggle the full 10 s). The share is the mean ask + tell per update over
the wall time of a batch, for each batch.

Synthetic returns: a juggling-like duration in [0, 10] s, noisy and capped, of the distance
to a target 6 sigma0 away from x0 (z = (theta - x0) / sigma0, ||z*|| = 6):
clip(10 - ||z - z*||^2 / 8 + N(0, 0.5^2), 0, 10). A learner's cost depends on the returns
only through its own arithmetic (ties, the GP fit's iterations), not on how they were made.
A contextual learner (one with ask_contexts, e.g. creps) is asked and told with synthetic
standardised contexts phi ~ N(0, I) of the contextual env's width (7), and its target moves
with them: z* + A phi for a fixed random A.

    python -m benchmark.analysis.learner_cost --algos turbo cmaes ereps --out results/learner_cost.json
    python -m benchmark.analysis.learner_cost --algos turbo:acquisition=ei --out results/learner_cost_ei.json

Other processes may share the machine: its load average is recorded, and the simulator and
the learners are timed in the same process, one after the other.
"""


def synthetic_returns(params: torch.Tensor, x0: torch.Tensor, sigma0: torch.Tensor, target: torch.Tensor,
                      gen: torch.Generator) -> torch.Tensor:
    z = (params - x0) / sigma0
    noise = 0.5 * torch.randn(params.shape[0], generator=gen, dtype=torch.float64)
    return torch.clamp(10.0 - ((z - target) ** 2).sum(1) / 8.0 + noise, 0.0, 10.0)


def parse_spec(spec: str) -> tuple[str, dict]:
    """`name` or `name:key=value,key=value` (values parsed as YAML, so a list is `key=[3,4,5]`): a
    learner and config."""
    import re

    import yaml

    name, _, rest = spec.partition(":")
    config = {}
    for item in filter(None, re.split(r",(?![^\[]*\])", rest)):  # commas outside brackets
        key, eq, value = item.partition("=")
        if not eq:
            raise SystemExit(f"--algos {spec!r}: expected name:key=value[,key=value] (got {item!r})")
        config[key] = yaml.safe_load(value)
    return name, config


def time_learner(spec: str, x0: torch.Tensor, sigma0: torch.Tensor, popsize: int, updates: int, seed: int) -> dict:
    name, config = parse_spec(spec)
    learner = algos.make(name, x0, sigma0, **{"popsize": popsize, "seed": seed, **config})
    gen = torch.Generator().manual_seed(12345 + seed)
    target = torch.randn(x0.shape[0], generator=gen, dtype=torch.float64)
    target = 6.0 * target / target.norm()
    contextual = hasattr(learner, "ask_contexts")
    if contextual:  # the optimum moves with the context: target + A phi, phi ~ N(0, I) [CONTEXT_DIM]
        gain = torch.randn(x0.shape[0], CONTEXT_DIM, generator=gen, dtype=torch.float64) / CONTEXT_DIM**0.5
    ask, tell, best = [], [], []
    for _ in range(updates):
        if contextual:
            phi = torch.randn(popsize, CONTEXT_DIM, generator=gen, dtype=torch.float64)
        t0 = time.perf_counter()
        params = learner.ask_contexts(phi) if contextual else learner.ask()
        t1 = time.perf_counter()
        returns = synthetic_returns(params, x0, sigma0, target + (phi @ gain.T if contextual else 0.0), gen)
        t2 = time.perf_counter()
        if contextual:
            learner.tell_contexts(phi, params, returns)
        else:
            learner.tell(params, returns)
        t3 = time.perf_counter()
        ask.append(t1 - t0)
        tell.append(t3 - t2)
        best.append(float(returns.mean()))
    total = [a + b for a, b in zip(ask, tell)]
    return {"algo": spec, "updates": updates, "popsize": popsize, **({"contexts": CONTEXT_DIM} if contextual else {}),
            "ask_seconds": ask, "tell_seconds": tell,
            "mean_update_seconds": statistics.fmean(total), "median_update_seconds": statistics.median(total),
            "max_update_seconds": max(total), "synthetic_return_mean_per_update": best}


def time_batch(policy: str, sigma0: torch.Tensor, popsize: int, seed: int, repeats: int, time_limit: float) -> dict:
    from tensordict import TensorDict

    from envs import JugglingEpisodicEnv
    from envs.policies import named

    env = JugglingEpisodicEnv(population=popsize, noise="default", time_limit=time_limit, seed=seed)
    gen = torch.Generator().manual_seed(seed)
    theta = named(policy) + sigma0 * torch.randn(popsize, sigma0.shape[0], generator=gen, dtype=torch.float64)
    walls, experience = [], []
    try:
        for r in range(repeats):
            env.set_seed(seed + 1000 * r)
            t0 = time.perf_counter()
            out = env.step(TensorDict({"action": theta.clone()}, batch_size=[popsize]))["next"]
            walls.append(time.perf_counter() - t0)
            experience.append(float(out["duration"].sum()))
        threads = getattr(env, "num_threads", None)
    finally:
        env.close()
    return {"policy": f"{policy} + N(0, sigma0^2)" if sigma0.abs().sum() > 0 else f"{policy} (release noise only)",
            "rollouts": popsize, "time_limit": time_limit, "num_threads": threads,
            "wall_seconds": walls, "experience_seconds": experience,
            "mean_rollout_seconds": statistics.fmean(experience) / popsize,
            "median_wall_seconds": statistics.median(walls)}


@argparse_command
def main(argv=None) -> dict:
    ap = argparse.ArgumentParser(description=HELP, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--algos", nargs="+", default=["turbo", "cmaes", "ereps"],
                    help="learner names, or name:key=value,... for a config (turbo:acquisition=ei)")
    ap.add_argument("--updates", type=int, default=20)
    ap.add_argument("--popsize", type=int, default=25)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--batch-repeats", type=int, default=1, help="simulator batches timed per policy")
    ap.add_argument("--time-limit", type=float, default=10.0, help="s per learning rollout (the thesis: 10)")
    ap.add_argument("--no-simulator", action="store_true", help="time the learners only (no rollout batches)")
    ap.add_argument("--out", default="results/learner_cost.json")
    args = ap.parse_args(argv)
    for key in ("updates", "popsize", "batch_repeats"):
        if getattr(args, key) < (2 if key == "popsize" else 1):
            raise SystemExit(f"--{key.replace('_', '-')} must be >= {2 if key == 'popsize' else 1} "
                             f"(got {getattr(args, key)})")
    if not 0 < args.time_limit <= 120:
        raise SystemExit(f"--time-limit must be in (0, 120] s (got {args.time_limit})")
    unknown = [a for a in args.algos if parse_spec(a)[0] not in algos.REGISTRY]
    if unknown:
        raise SystemExit(f"--algos {unknown} are not episodic learners; registered: {sorted(algos.REGISTRY)}")
    for spec in args.algos:  # every config is checked before anything is timed
        name, config = parse_spec(spec)
        try:
            algos.make_config(name, **{"popsize": args.popsize, "seed": args.seed, **config})
        except (TypeError, ValueError) as exc:
            raise SystemExit(f"--algos {spec!r}: {exc}") from None
    out = check_writable(args.out, "--out", (".json",))

    from benchmark.trainers import EpisodicTrainer, initial_distribution, one_blas_thread

    torch.set_num_threads(1)  # as benchmark.trainers.EpisodicTrainer runs the learners
    one_blas_thread()
    d = EpisodicTrainer.defaults
    x0, sigma0 = initial_distribution({"policy": d["init.policy"], "std_rad": d["init.std_rad"],
                                       "std_s": d["init.std_s"]})
    start = machine()
    learners = []
    for name in args.algos:
        learners.append(time_learner(name, x0, sigma0, args.popsize, args.updates, args.seed))
        r = learners[-1]
        print(f"{name}: ask + tell {r['mean_update_seconds'] * 1e3:.1f} ms per update (mean; median "
              f"{r['median_update_seconds'] * 1e3:.1f}, max {r['max_update_seconds'] * 1e3:.1f})", flush=True)
    batches = []
    if not args.no_simulator:
        for policy, scale in (("expert_init", 1.0), ("hand_tuned", 0.0)):
            batches.append(time_batch(policy, scale * sigma0, args.popsize, args.seed, args.batch_repeats,
                                      args.time_limit))
            b = batches[-1]
            print(f"{args.popsize} rollouts of {b['policy']}: {b['median_wall_seconds']:.2f} s wall, "
                  f"{b['mean_rollout_seconds']:.2f} s simulated per rollout", flush=True)
    share = {r["algo"]: {b["policy"]: r["mean_update_seconds"] / b["median_wall_seconds"] for b in batches}
             for r in learners}
    for name, s in share.items() if batches else ():
        print(f"{name}: " + ", ".join(f"{v:.2%} of the batch of {k}" for k, v in s.items()))
    result = {"what": "wall time of a learner update (ask + tell) against a batch of learning rollouts "
                      "(the target: under 5 %)",
              "command": "python -m benchmark.analysis.learner_cost " + " ".join(argv if argv is not None else sys.argv[1:]),
              "machine": start, "load_average_at_end": list(__import__("os").getloadavg()),
              "returns": "synthetic: clip(10 - ||z - z*||^2 / 8 + N(0, 0.5^2), 0, 10), z = (theta - x0) / sigma0, "
                         "||z*|| = 6",
              "learners": learners, "batches": batches, "share_of_batch_wall": share}
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps(result, indent=1))
    print(f"wrote {out}")
    return result


if __name__ == "__main__":
    main()
