"""Evaluate a named policy or a saved vector: N noisy rollouts, a table and a JSON file.

    python -m benchmark.evaluate policy=hand_tuned rollouts=30 duration=10 noise=default seed=0
    python -m benchmark.evaluate params=runs/ereps/summary.json rollouts=30 duration=120

params= takes a vector file (.json list, .npy, .pt tensor), a JSON with theta / mean / final_mean
(a run's summary.json, an evaluate.json), a training checkpoint (checkpoints/update_NNNNNN.pt: its
learner's mean) or a run directory (benchmark.common.load_params). A contextual run's summary.json
(or its run directory) is its contextual policy (benchmark.common.ContextualPolicy): each rollout
runs mu + K phi at the release the contextual env, with the run's context noise, reports for it.
The output path is checked before the first rollout, and the table is printed before the JSON is
written.
"""

from __future__ import annotations


import numpy as np
from hydra.core.hydra_config import HydraConfig
from omegaconf import DictConfig, OmegaConf

from benchmark.cli import as_config_error, check_command, check_writable, hydra_command
from benchmark.common import load_contextual, machine, noise_choice, output_path, resolve_theta, write_json
from benchmark.schemas import EvaluateConfig
from envs.episodic import JugglingEpisodicEnv
from envs.policy import PolicyParameterError


def evaluate(cfg: DictConfig) -> dict:
    check_command(cfg, EvaluateConfig)  # every key and range (EvaluateConfig.__post_init__)
    with as_config_error():
        contextual = load_contextual(cfg.params) if cfg.params else None  # None: a vector or a named policy
        theta, name = ((contextual.mean, str(cfg.params)) if contextual is not None
                       else resolve_theta(cfg.policy, cfg.params, cfg.physics))
    noise, noise_name = noise_choice(cfg)
    kwargs = dict(population=1, noise=noise, time_limit=float(cfg.duration), num_threads=cfg.num_threads,
                  physics=cfg.physics, model=OmegaConf.to_container(cfg.model), task=OmegaConf.to_container(cfg.task),
                  model_noise=OmegaConf.to_container(cfg.model_noise, resolve=True))
    env = JugglingEpisodicEnv(**kwargs) if contextual is None else contextual.env(**kwargs)
    try:
        physics = env.physics
        run = theta
        if contextual is not None:  # each rollout's theta at its measured release (on its drawn model, if any)
            run = contextual.thetas(env.contexts(range(cfg.seed, cfg.seed + cfg.rollouts)), env.action_spec_unbatched)
        with as_config_error(PolicyParameterError):  # the env checks theta before the first rollout
            m = env.evaluate(run, rollouts=cfg.rollouts, seed=cfg.seed, duration=float(cfg.duration))
    finally:
        env.close()
    d = m["duration"]
    drawn = {}  # with model_noise only: the spec and each rollout's drawn model
    if "model" in m:
        drawn = {"model_noise": env.model_noise.as_dict(),
                 "models": {k: v.reshape(len(d), -1).tolist() for k, v in m["model"].items()}}
    per_rollout = {}  # a contextual policy's record, each rollout's context and theta (theta: mu)
    if contextual is not None:
        per_rollout = {"contextual_policy": contextual.as_dict(), "contexts": m["context"].tolist(),
                       "thetas": run.tolist()}
    return {
        "policy": name, "theta": theta.tolist(), "physics": physics,
        "model_overrides": OmegaConf.to_container(cfg.model), "task_overrides": OmegaConf.to_container(cfg.task),
        "rollouts": cfg.rollouts, "duration_limit": float(cfg.duration),
        "noise": noise_name, "noise_config": noise, "seed": cfg.seed, "seeds": m["seeds"].tolist(),
        "durations": d.tolist(), "catches": m["catches"].astype(int).tolist(),
        "peak_acc_g": m["peak_acc_g"].tolist(), "torque_limit_fraction": m["torque_limit_fraction"].tolist(),
        "clips": m["clips"].astype(int).tolist(),
        "mean_duration": float(d.mean()), "median_duration": float(np.median(d)),
        "std_duration": float(d.std()), "mean_catches": float(m["catches"].mean()),
        "full_length": int((d >= float(cfg.duration) - 1e-9).sum()),
        "over_90s": int((d > 90.0).sum()),
        "command": "python -m benchmark.evaluate " + " ".join(_overrides()), "machine": machine(),
        **drawn, **per_rollout,
    }


def _overrides() -> list[str]:
    try:
        return list(HydraConfig.get().overrides.task)
    except ValueError:
        return []


def print_table(r: dict, flush: bool = False) -> None:
    print(f"policy {r['policy']}: {r['rollouts']} rollouts of <= {r['duration_limit']:g} s, noise={r['noise']}, "
          f"physics {r['physics']}")
    if "contextual_policy" in r:
        print("contextual: each rollout runs mu + K phi at its measured release (context noise "
              + ", ".join(f"{k} {v:g}" for k, v in r["contextual_policy"]["context_noise"].items()) + ")")
    print(f"{'#':>4s}{'seed':>8s}{'duration s':>12s}{'catches':>9s}{'peak g':>8s}{'at limit':>10s}{'clips':>7s}")
    for i in range(r["rollouts"]):
        print(f"{i:4d}{r['seeds'][i]:8d}{r['durations'][i]:12.3f}{r['catches'][i]:9d}"
              f"{r['peak_acc_g'][i]:8.1f}{r['torque_limit_fraction'][i]:10.3f}{r['clips'][i]:7d}")
    print(f"mean duration {r['mean_duration']:.3f} s (median {r['median_duration']:.3f}), mean catches "
          f"{r['mean_catches']:.2f}, full length {r['full_length']}/{r['rollouts']}", flush=flush)


@hydra_command("evaluate")
def main(cfg: DictConfig) -> None:
    out = check_writable(output_path(cfg.out, "evaluate.json"))  # before any rollout
    r = evaluate(cfg)
    print_table(r, flush=True)  # before the write: a failing write loses no result
    write_json(out, r)
    print(f"wrote {out}")


if __name__ == "__main__":
    main()
