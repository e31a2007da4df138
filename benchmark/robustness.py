"""How much of its juggling does a policy keep when the model moves? `python -m benchmark.robustness`

One model parameter at a time is scaled by 1 + s for every s in `shifts` (controller gains,
the funnel's sliding friction, ball mass and radius, the contacts' time constant, the
launcher's release height); each shifted model runs `rollouts` noisy rollouts with the seeds of
the nominal model's. Reported per parameter and shift: the mean duration and the fraction of the
nominal mean it keeps. JSON (the command, the machine, the physics version) and a figure.
"""

from __future__ import annotations

import dataclasses
import sys
from pathlib import Path
from typing import Any

import hydra
import numpy as np
from omegaconf import DictConfig, OmegaConf

from benchmark.cli import ConfigError, as_config_error, check_command, check_writable, hydra_command  # noqa: E402
from benchmark.schemas import RobustnessConfig  # noqa: E402,F401  (registers the config schemas)
from benchmark.common import machine, output_path, resolve_theta, write_json

CONFIG_DIR = str(Path(__file__).resolve().parents[1] / "configs")
PARAMETERS = ("controller.kp", "controller.kd", "funnel.friction", "ball.mass", "ball.radius",
              "contact.timeconst", "task.release.height")


def shifted(model_cfg, task_cfg, name: str, shift: float):
    """(ModelConfig, TaskConfig) with parameter `name` scaled by 1 + shift."""
    f = 1.0 + shift
    if name == "controller.kp":
        return dataclasses.replace(model_cfg, controller=dataclasses.replace(
            model_cfg.controller, kp=tuple(k * f for k in model_cfg.controller.kp))), task_cfg
    if name == "controller.kd":
        return dataclasses.replace(model_cfg, controller=dataclasses.replace(
            model_cfg.controller, kd=tuple(k * f for k in model_cfg.controller.kd))), task_cfg
    if name == "funnel.friction":
        fr = model_cfg.funnel.friction
        return dataclasses.replace(model_cfg, funnel=dataclasses.replace(
            model_cfg.funnel, friction=(fr[0] * f, *fr[1:]))), task_cfg
    if name == "ball.mass":
        return dataclasses.replace(model_cfg, ball=dataclasses.replace(model_cfg.ball, mass=model_cfg.ball.mass * f)), task_cfg
    if name == "ball.radius":
        return dataclasses.replace(model_cfg, ball=dataclasses.replace(model_cfg.ball, radius=model_cfg.ball.radius * f)), task_cfg
    if name == "contact.timeconst":
        def scale(sr):
            return (sr[0] * f, sr[1]) if sr[0] > 0 else sr  # direct (-k, -b) contacts: not a time constant
        return dataclasses.replace(
            model_cfg, ball=dataclasses.replace(model_cfg.ball, solref=scale(model_cfg.ball.solref)),
            funnel=dataclasses.replace(model_cfg.funnel, solref=scale(model_cfg.funnel.solref)),
            floor=dataclasses.replace(model_cfg.floor, solref=scale(model_cfg.floor.solref))), task_cfg
    if name == "task.release.height":
        rel = task_cfg.release
        return model_cfg, dataclasses.replace(task_cfg, release=dataclasses.replace(rel, height=rel.height * f))
    raise ConfigError(f"parameters: unknown parameter {name!r}; allowed {list(PARAMETERS)}")


def check_shifts_and_parameters(shifts, parameters, prefix: str = "", error: type = ConfigError
                                ) -> tuple[list[float], list[str]]:
    """The shifts (at least one, each a number in (-0.5, 0.5)) and the parameters (at least one of
    PARAMETERS; None: all of them), checked for this command and for train's `robustness`
    (prefix "robustness."); `error` names the field."""
    shifts = list(shifts or [])
    if not shifts or any(isinstance(x, bool) or not isinstance(x, (int, float)) or not -0.5 < x < 0.5 for x in shifts):
        raise error(f"{prefix}shifts must be a non-empty list of numbers in (-0.5, 0.5), got {shifts!r}")
    params = list(PARAMETERS) if parameters is None else list(parameters)
    bad = [p for p in params if p not in PARAMETERS]
    if bad or not params:
        raise error(f"{prefix}parameters: unknown {bad}; allowed a non-empty list of {list(PARAMETERS)}")
    return [float(x) for x in shifts], params


def shifted_evaluation(theta: np.ndarray, model_cfg, task_cfg, parameters, shifts, seeds, num_threads=None,
                       model_noise=None, report=None) -> dict[str, Any]:
    """Mean duration of `theta` over `seeds` on the nominal model and on every (parameter,
    shift) model of `shifted`; rows per parameter with the fraction of the nominal mean kept.
    Every shifted model is built (and refused if out of range) before any simulation. The
    rollouts are cut at task_cfg.time_limit; model_noise (envs.model_noise) draws around each."""
    from envs.simulate import Simulator

    models = {(p, s): shifted(model_cfg, task_cfg, p, s) for p in parameters for s in shifts}
    thetas = np.tile(np.asarray(theta, dtype=np.float64).reshape(1, -1), (len(seeds), 1))

    def mean_duration(mc, tc) -> float:
        sim = Simulator(mc, tc, num_threads=num_threads, model_noise=model_noise)
        try:
            return float(sim.rollout(thetas, seeds=list(seeds)).duration.mean())
        finally:
            sim.close()

    nominal = mean_duration(model_cfg, task_cfg)
    rows: dict[str, list] = {}
    for (p, s), (mc, tc) in models.items():
        m = mean_duration(mc, tc)
        rows.setdefault(p, []).append({"shift": s, "mean_duration": m, "kept": m / nominal if nominal > 0 else float("nan")})
        if report is not None:
            report(p, s, rows[p][-1])
    return {"nominal_mean_duration": nominal, "shifts": rows,
            "worst_kept": min(r["kept"] for rs in rows.values() for r in rs)}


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

    theta, name = resolve_theta(cfg.policy, cfg.params)
    if not (isinstance(cfg.rollouts, int) and cfg.rollouts >= 1):
        raise ConfigError(f"rollouts must be an integer >= 1, got {cfg.rollouts!r}")
    shifts, parameters = check_shifts_and_parameters(list(cfg.shifts), list(cfg.parameters))
    physics = cfg.physics or DEFAULT_PHYSICS
    model_cfg, task_cfg = physics_configs(physics)
    noise = OmegaConf.to_container(cfg.noise, resolve=True)
    task_cfg = dataclasses.replace(task_cfg, noise=task_config(noise=noise).noise, time_limit=float(cfg.duration))
    out = output_path(cfg.out, "robustness.json")
    seeds = list(range(int(cfg.seed), int(cfg.seed) + int(cfg.rollouts)))
    with as_config_error():  # model_noise: envs.model_noise's checks
        from envs.model_noise import check_against_model, resolve_model_noise

        model_noise = resolve_model_noise(OmegaConf.to_container(cfg.model_noise, resolve=True))
        check_against_model(model_noise, model_cfg)

    def report(p, s, row):
        print(f"{p:22s} {s * 100:+5.1f} %: mean {row['mean_duration']:6.2f} s, kept {row['kept']:.2f}", flush=True)

    with as_config_error():  # every shifted model is built (and refused if out of range) before any simulation
        for p in parameters:
            for s in shifts:
                check_against_model(model_noise, shifted(model_cfg, task_cfg, p, s)[0])
    ev = shifted_evaluation(theta, model_cfg, task_cfg, parameters, shifts, seeds, cfg.num_threads,
                            model_noise, report)
    nominal, rows = ev["nominal_mean_duration"], ev["shifts"]
    result = {"what": "mean duration kept under one-parameter model shifts (benchmark.robustness)",
              "command": "python -m benchmark.robustness " + " ".join(sys.argv[1:]), "machine": machine(),
              "policy": name, "theta": theta.tolist(), "physics": physics, "noise": noise,
              **({} if model_noise.is_none else {"model_noise": dataclasses.asdict(model_noise)}),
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
