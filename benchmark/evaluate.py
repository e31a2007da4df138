"""Evaluate a named policy or a saved vector: N noisy rollouts, a table and a JSON file.

    python -m benchmark.evaluate policy=hand_tuned rollouts=30 duration=10 noise=default seed=0
    python -m benchmark.evaluate params=runs/ereps/summary.json rollouts=30 duration=120
"""

from __future__ import annotations


import hydra
import numpy as np
from hydra.core.hydra_config import HydraConfig
from omegaconf import DictConfig, OmegaConf

from benchmark.common import machine, noise_choice, output_path, resolve_theta, write_json
import benchmark.schemas  # noqa: F401,E402  (registers this command's schema)
from envs.episodic import JugglingEpisodicEnv
from envs.policy import validate


def check(cfg: DictConfig) -> None:
    if not (isinstance(cfg.rollouts, int) and cfg.rollouts >= 1):
        raise ValueError(f"rollouts must be an integer >= 1, got {cfg.rollouts!r}")
    if not (isinstance(cfg.duration, (int, float)) and cfg.duration > 0):
        raise ValueError(f"duration must be a number of seconds > 0, got {cfg.duration!r}")
    if not isinstance(cfg.seed, int):
        raise ValueError(f"seed must be an integer, got {cfg.seed!r}")


def evaluate(cfg: DictConfig) -> dict:
    check(cfg)
    theta, name = resolve_theta(cfg.policy, cfg.params, cfg.physics)
    theta = validate(theta)
    noise, noise_name = noise_choice(cfg)
    env = JugglingEpisodicEnv(population=1, noise=noise, time_limit=float(cfg.duration),
                              num_threads=cfg.num_threads, physics=cfg.physics,
                              model=OmegaConf.to_container(cfg.model), task=OmegaConf.to_container(cfg.task))
    try:
        physics = env.physics
        m = env.evaluate(theta, rollouts=cfg.rollouts, seed=cfg.seed, duration=float(cfg.duration))
    finally:
        env.close()
    d = m["duration"]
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
    }


def _overrides() -> list[str]:
    try:
        return list(HydraConfig.get().overrides.task)
    except ValueError:
        return []


def print_table(r: dict) -> None:
    print(f"policy {r['policy']}: {r['rollouts']} rollouts of <= {r['duration_limit']:g} s, noise={r['noise']}, "
          f"physics {r['physics']}")
    print(f"{'#':>4s}{'seed':>8s}{'duration s':>12s}{'catches':>9s}{'peak g':>8s}{'at limit':>10s}{'clips':>7s}")
    for i in range(r["rollouts"]):
        print(f"{i:4d}{r['seeds'][i]:8d}{r['durations'][i]:12.3f}{r['catches'][i]:9d}"
              f"{r['peak_acc_g'][i]:8.1f}{r['torque_limit_fraction'][i]:10.3f}{r['clips'][i]:7d}")
    print(f"mean duration {r['mean_duration']:.3f} s (median {r['median_duration']:.3f}), mean catches "
          f"{r['mean_catches']:.2f}, full length {r['full_length']}/{r['rollouts']}")


@hydra.main(config_path="../configs", config_name="evaluate", version_base="1.3")
def main(cfg: DictConfig) -> None:
    r = evaluate(cfg)
    out = write_json(output_path(cfg.out, "evaluate.json"), r)
    print_table(r)
    print(f"wrote {out}")


if __name__ == "__main__":
    main()
