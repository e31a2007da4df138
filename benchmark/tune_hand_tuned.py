"""The offline search that produced `envs.policies.hand_tuned()`; rerun it to reproduce the vector.

CMA-ES (pycma) from the facts-sheet via-points (`expert_init()`), maximising the mean juggling
duration over `seeds_per_eval` noisy set-ups (noise=default) with a `time_limit` s cut. Writes the
best vector and the search's budget to results/hand_tuned_search.json.

    python -m benchmark.tune_hand_tuned --iterations 120 --time-limit 10

This is a tool of the benchmark's authors, not a learner of the benchmark: the learners start
from `expert_init()`, never from this vector.
"""

from __future__ import annotations

import argparse
import json
import platform
import time
from pathlib import Path

import cma
import numpy as np

from envs.config import task_config
from envs.policies import expert_init
from envs.policy import LOWER, UPPER, PolicyParameterError, validate
from envs.simulate import Simulator


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--iterations", type=int, default=120)
    ap.add_argument("--popsize", type=int, default=25)
    ap.add_argument("--sigma", type=float, default=0.005, help="initial step, rad and s ([facts]: 0.02 is too wide)")
    ap.add_argument("--seeds-per-eval", type=int, default=4)
    ap.add_argument("--time-limit", type=float, default=10.0)
    ap.add_argument("--seed", type=int, default=1)
    ap.add_argument("--x0", type=str, default=None, help="JSON file with a start vector (default: expert_init)")
    ap.add_argument("--out", type=str, default="results/hand_tuned_search.json")
    args = ap.parse_args(argv)

    sim = Simulator(task_cfg=task_config(noise="default", time_limit=args.time_limit))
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
            thetas = np.repeat(np.stack([xs[i] for i in ok]), args.seeds_per_eval, axis=0)
            seeds = list(range(eval_seed, eval_seed + len(thetas)))
            eval_seed += len(thetas)
            res = sim.rollout(thetas, seeds=seeds)
            rollouts += len(thetas)
            scores[ok] = res.duration.reshape(len(ok), args.seeds_per_eval).mean(axis=1)
        es.tell(xs, (-scores).tolist())
        i_best = int(np.argmax(scores))
        if scores[i_best] > best[0]:
            best = (float(scores[i_best]), np.asarray(xs[i_best]))
        history.append({"iteration": it, "rollouts": rollouts, "max": float(scores.max()),
                        "mean": float(scores.mean()), "best_so_far": best[0]})
        print(f"it {it:4d} rollouts {rollouts:6d} mean {scores.mean():6.2f} max {scores.max():6.2f} "
              f"best {best[0]:6.2f} sigma {es.sigma:.4f} {time.time() - t0:7.1f}s", flush=True)
        Path(args.out).parent.mkdir(parents=True, exist_ok=True)
        Path(args.out).write_text(json.dumps({
            "theta": best[1].tolist(), "best_mean_duration": best[0], "rollouts_used": rollouts,
            "iterations": it + 1, "wall_seconds": time.time() - t0, "args": vars(args),
            "machine": f"{platform.machine()}, {platform.processor() or 'cpu'}, 2 cores",
            "history": history}, indent=1))


if __name__ == "__main__":
    main()
