"""How much of its juggling does a policy keep when the model moves? `python -m benchmark.analysis.robustness`

One model parameter at a time is scaled by 1 + s for every s in `shifts` (envs.model_shift:
controller gains, the funnel's sliding friction, ball mass and radius, the contacts' time
constant, the launcher's release height); each shifted model runs `rollouts` noisy rollouts with
the seeds of the nominal model's. Reported per parameter and shift: the mean duration and the fraction of the
nominal mean it keeps. JSON (the command, the machine, the physics version) and a figure.
"""

from __future__ import annotations

import dataclasses
import sys
from pathlib import Path
from typing import Any

import hydra
from omegaconf import DictConfig, OmegaConf

from benchmark.cli import as_config_error, check_command, check_writable, hydra_command  # noqa: E402
from benchmark.analysis.schemas import RobustnessConfig  # noqa: E402  (registers the config schemas)
from benchmark.common import machine, output_path, resolve_theta, write_json
from envs.model_shift import shifted, shifted_evaluation


def figure(result: dict, path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(7, 4))
    for name, rows in result["shifts"].items():
        s = [r["shift"] * 100 for r in rows]
        ax.plot(s, [r["kept"] for r in rows], marker="o", label=name)
    ax.axhline(1.0, color="k", lw=0.5)
    ax.axhline(0.5, color="k", lw=0.5, ls=":")
    ax.set_xlabel("parameter shift (%)")
    ax.set_ylabel("mean duration kept (fraction of nominal)")
    ax.set_title(f"{result['policy']} on physics {result['physics']}: nominal {result['nominal_mean_duration']:.2f} s "
                 f"({result['rollouts']} rollouts, {result['duration']:g} s cut)", fontsize=9)
    ax.legend(fontsize=7, ncol=2)
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=110)
    plt.close(fig)


def run(cfg: DictConfig) -> dict[str, Any]:
    from envs.config import DEFAULT_PHYSICS, physics_configs, task_config
    from envs.model_noise import check_against_model, resolve_model_noise

    theta, name = resolve_theta(cfg.policy, cfg.params)
    shifts, parameters = [float(x) for x in cfg.shifts], list(cfg.parameters)  # RobustnessConfig has checked them
    physics = cfg.physics or DEFAULT_PHYSICS
    model_cfg, task_cfg = physics_configs(physics)
    noise = OmegaConf.to_container(cfg.noise, resolve=True)
    task_cfg = dataclasses.replace(task_cfg, noise=task_config(noise=noise).noise, time_limit=float(cfg.duration))
    out = output_path(cfg.out, "robustness.json")
    seeds = list(range(int(cfg.seed), int(cfg.seed) + int(cfg.rollouts)))
    model_noise = resolve_model_noise(OmegaConf.to_container(cfg.model_noise, resolve=True))

    def report(p, s, row):
        print(f"{p:22s} {s * 100:+5.1f} %: mean {row['mean_duration']:6.2f} s, kept {row['kept']:.2f}", flush=True)

    with as_config_error():  # every shifted model is built (and refused if out of range) before any simulation
        for p in parameters:
            for s in shifts:
                check_against_model(model_noise, shifted(model_cfg, task_cfg, p, s)[0])
    ev = shifted_evaluation(theta, model_cfg, task_cfg, parameters, shifts, seeds, cfg.num_threads,
                            model_noise, report)
    nominal, rows = ev["nominal_mean_duration"], ev["shifts"]
    result = {"what": "mean duration kept under one-parameter model shifts (benchmark.analysis.robustness)",
              "command": "python -m benchmark.analysis.robustness " + " ".join(sys.argv[1:]), "machine": machine(),
              "policy": name, "theta": theta.tolist(), "physics": physics, "noise": noise,
              **({} if model_noise.is_none else {"model_noise": model_noise.as_dict()}),
              "rollouts": int(cfg.rollouts), "duration": float(cfg.duration), "seed": int(cfg.seed),
              "nominal_mean_duration": nominal, "shifts": rows,
              "worst_kept": ev["worst_kept"]}
    write_json(out, result)
    figure(result, Path(hydra.utils.to_absolute_path(cfg.figure)) if cfg.figure else out.with_suffix(".png"))
    print(f"nominal {nominal:.2f} s; worst kept {result['worst_kept']:.2f}; wrote {out}")
    return result


@hydra_command("robustness")
def main(cfg: DictConfig) -> None:
    check_command(cfg, RobustnessConfig)
    out = check_writable(output_path(cfg.out, "robustness.json"))  # before any rollout
    check_writable(hydra.utils.to_absolute_path(cfg.figure) if cfg.figure else out.with_suffix(".png"), field="figure")
    run(cfg)


if __name__ == "__main__":
    main()
