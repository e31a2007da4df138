"""One model parameter scaled by 1 + shift, and a policy's mean duration on each such model.

`shifted` scales one perturbable parameter (envs.config.PERTURBABLE, by its dotted config name:
controller.kp, funnel.friction, ball.mass, contact.timeconst, task.release.height, ...) in a
(ModelConfig, TaskConfig) pair, through envs.config.scaled, the override path of env.model.*;
`shifted_evaluation` runs the same seeded rollouts on the nominal model and on every (parameter,
shift) model and reports the fraction of the nominal mean duration each keeps. Training's
end-of-run `robustness` and the robustness investigation both measure through here.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from envs.config import PERTURBABLE_BY_NAME, scaled

#: the parameters shifted when none are named (every perturbable one may be named)
PARAMETERS = ("controller.kp", "controller.kd", "funnel.friction", "ball.mass", "ball.radius",
              "contact.timeconst", "task.release.height")


def shifted(model_cfg, task_cfg, name: str, shift: float):
    """(ModelConfig, TaskConfig) with parameter `name` scaled by 1 + shift."""
    if name not in PERTURBABLE_BY_NAME:
        raise ValueError(f"parameters: unknown parameter {name!r}; allowed: {list(PERTURBABLE_BY_NAME)}")
    return scaled(model_cfg, task_cfg, name, 1.0 + shift)


def check_shifts_and_parameters(shifts, parameters) -> tuple[list[float], list[str]]:
    """The shifts (at least one, each a number in (-0.5, 0.5)) and the parameters (at least one
    perturbable parameter; None: PARAMETERS); a ValueError's message starts with the field's name."""
    shifts = list(shifts or [])
    if not shifts or any(isinstance(x, bool) or not isinstance(x, (int, float)) or not -0.5 < x < 0.5 for x in shifts):
        raise ValueError(f"shifts must be a non-empty list of numbers in (-0.5, 0.5) (got {shifts!r})")
    params = list(PARAMETERS) if parameters is None else list(parameters)
    bad = [p for p in params if p not in PERTURBABLE_BY_NAME]
    if bad or not params:
        raise ValueError(f"parameters: unknown {bad}; allowed a non-empty list of {list(PERTURBABLE_BY_NAME)}")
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
