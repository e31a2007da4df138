"""The offline search that produced `envs.policies.hand_tuned()`; rerun it to reproduce the vector.

CMA-ES (pycma) from the facts-sheet via-points (`expert_init()`), maximising the mean juggling
duration over `seeds_per_eval` noisy set-ups (noise=default) with a `time_limit` s cut, averaged
with the noise-free set-up's duration (`--noise-free-weight`, so the vector juggles there too). Writes the
chosen vector, the search's budget and its history to envs/hand_tuned.json, which
`envs.policies.hand_tuned()` reads.

    python -m benchmark.analysis.tune_hand_tuned --iterations 150 --time-limit 10

This is a tool of the benchmark's authors, not a learner of the benchmark: the learners start
from `expert_init()`, never from this vector.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import time
from pathlib import Path

import cma
import numpy as np

from benchmark.common import machine
from envs.config import physics_configs, task_config
from envs.policies import expert_init
from envs.policy import LOWER, UPPER, PolicyParameterError, validate
from envs.simulate import Simulator


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--iterations", type=int, default=150)
    ap.add_argument("--popsize", type=int, default=25)
    ap.add_argument("--sigma", type=float, default=0.005, help="initial step, rad and s ([facts]: 0.02 is too wide)")
    ap.add_argument("--seeds-per-eval", type=int, default=4)
    ap.add_argument("--time-limit", type=float, default=10.0)
    ap.add_argument("--seed", type=int, default=1)
    ap.add_argument("--x0", type=str, default=None, help="JSON file with a start vector (default: expert_init)")
    ap.add_argument("--select-rollouts", type=int, default=30,
                    help="noisy rollouts that pick the final vector among the best sample and the mean")
    ap.add_argument("--noise-free-weight", type=float, default=0.5,
                    help="weight of the noise-free rollout in a candidate's score (the rest: noisy mean)")
    ap.add_argument("--physics", type=str, default="v0", help="the physics version (envs.config.PHYSICS_VERSIONS)")
    ap.add_argument("--out", type=str, default=None, help="default: envs/hand_tuned.json (v0), envs/hand_tuned_<physics>.json")
    ap.add_argument("--num-threads", type=int, default=None, help="C threads per batch (default: every CPU)")
    args = ap.parse_args(argv)
    if args.out is None:
        args.out = "envs/hand_tuned.json" if args.physics == "v0" else f"envs/hand_tuned_{args.physics}.json"

    model_cfg, task_cfg = physics_configs(args.physics)
    sim = Simulator(model_cfg, dataclasses.replace(task_cfg, noise=task_config(noise="default").noise,
                                                   time_limit=args.time_limit), num_threads=args.num_threads)
    x0 = np.asarray(json.loads(Path(args.x0).read_text())["theta"]) if args.x0 else expert_init().numpy()
    es = cma.CMAEvolutionStrategy(x0, args.sigma, {
        "popsize": args.popsize, "seed": args.seed, "verbose": -9, "verb_log": 0,
        "bounds": [list(LOWER), list(UPPER)], "tolflatfitness": 10**9, "tolfun": 0, "tolfunhist": 0})
    best = (-1.0, x0)
    rollouts, t0, history = 0, time.time(), []
    eval_seed = 10_000
    for it in range(args.iterations):
        xs = es.ask()
        scores = np.zeros(len(xs))
        ok = []
        for i, x in enumerate(xs):
            try:
                validate(x)
                ok.append(i)
            except PolicyParameterError:
                scores[i] = -1.0  # an invalid vector (e.g. timings out of order) scores below any rollout
        if ok:
            k = args.seeds_per_eval + 1  # column 0: the noise-free set-up
            thetas = np.repeat(np.stack([xs[i] for i in ok]), k, axis=0)
            seeds = []
            for _ in ok:
                seeds += [None] + list(range(eval_seed, eval_seed + args.seeds_per_eval))
                eval_seed += args.seeds_per_eval
            res = sim.rollout(thetas, seeds=seeds)
            rollouts += len(thetas)
            d = res.duration.reshape(len(ok), k)
            w = args.noise_free_weight
            scores[ok] = w * d[:, 0] + (1 - w) * d[:, 1:].mean(axis=1)
        es.tell(xs, (-scores).tolist())
        i_best = int(np.argmax(scores))
        if scores[i_best] > best[0]:
            best = (float(scores[i_best]), np.asarray(xs[i_best]))
        history.append({"iteration": it, "rollouts": rollouts, "max": float(scores.max()),
                        "mean": float(scores.mean()), "best_so_far": best[0], "sigma": float(es.sigma)})
        print(f"it {it:4d} rollouts {rollouts:6d} mean {scores.mean():6.2f} max {scores.max():6.2f} "
              f"best {best[0]:6.2f} sigma {es.sigma:.4f} {time.time() - t0:7.1f}s", flush=True)
    # selection: the best sample and the search distribution's mean, each on fresh noisy seeds
    candidates = {"best_sample": best[1], "search_mean": np.asarray(es.mean)}
    selection = {}
    for name, x in candidates.items():
        try:
            validate(x)
        except PolicyParameterError:
            continue
        res = sim.rollout(np.tile(x, (args.select_rollouts + 1, 1)),
                          seeds=[None] + list(range(10**6, 10**6 + args.select_rollouts)))
        rollouts += args.select_rollouts + 1
        selection[name] = {"theta": x.tolist(), "noise_free_duration": float(res.duration[0]),
                           "noise_free_catches": int(res.catches[0]),
                           "mean_duration": float(res.duration[1:].mean()),
                           "full": int((res.duration[1:] >= args.time_limit).sum())}
    # a vector that juggles the whole time limit noise-free first, then the best noisy mean
    chosen = max(selection, key=lambda k: (selection[k]["noise_free_duration"] >= args.time_limit,
                                           selection[k]["mean_duration"]))
    Path(args.out).parent.mkdir(parents=True, exist_ok=True)
    Path(args.out).write_text(json.dumps({
        "theta": selection[chosen]["theta"], "physics": args.physics, "time_limit": args.time_limit,
        "chosen": chosen, "selection": selection,
        "rollouts_used": rollouts, "iterations": args.iterations, "wall_seconds": time.time() - t0,
        "command": "python -m benchmark.analysis.tune_hand_tuned " + " ".join(
            f"--{k.replace('_', '-')} {v}" for k, v in vars(args).items() if v is not None),
        "machine": machine(),
        "history": history}, indent=1))
    print(f"chosen {chosen}: noise-free {selection[chosen]['noise_free_duration']:.2f} s, "
          f"{selection[chosen]['mean_duration']:.2f} s mean over "
          f"{args.select_rollouts} noisy rollouts; wrote {args.out}")

if __name__ == "__main__":
    main()
