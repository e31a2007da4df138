"""Does the simulation's outcome depend on the integration step? `python -m benchmark.analysis.convergence`

For every contact family x integrator x (physics.timestep, physics.substeps) of
configs/convergence.yaml and every policy, `rollouts` noisy rollouts of `duration` s (the same
seeds in every cell): mean juggling duration and mean catches, each with a bootstrap 95 %
interval. The task is chaotic, so single trajectories always diverge when the step changes; the
statistics over many noisy rollouts are what must not. A step is *converged* for a family when,
for every policy, its intervals of the mean duration (widened by one 2 ms control tick, the
duration's resolution) and of the mean catches overlap those of the next finer step.
"""

from __future__ import annotations

import dataclasses
import json
import os
import sys
import time
from pathlib import Path
from typing import Any

import hydra
import numpy as np
from omegaconf import DictConfig, OmegaConf

from benchmark.cli import check_command, check_writable, hydra_command  # noqa: E402
from benchmark.analysis.schemas import ConvergenceConfig  # noqa: E402  (registers the config schemas)
from benchmark.common import machine, resolve_theta


def bootstrap_ci(x: np.ndarray, resamples: int = 2000, seed: int = 0) -> tuple[float, float]:
    """Percentile bootstrap 95 % interval of the mean of x."""
    x = np.asarray(x, dtype=np.float64)
    if x.size == 0:
        return float("nan"), float("nan")
    rng = np.random.default_rng(seed)
    means = x[rng.integers(0, x.size, size=(resamples, x.size))].mean(axis=1)
    lo, hi = np.percentile(means, [2.5, 97.5])
    return float(lo), float(hi)


#: a `policies` entry ending in one of these is a file (benchmark.common.load_params), else a name
PARAMS_SUFFIXES = (".json", ".npy", ".pt")


def resolve_policy(policy: str, physics: str | None = None) -> np.ndarray:
    """The 21-vector of a `policies` entry: a saved vector, run summary or checkpoint when it ends
    in PARAMS_SUFFIXES, else a named policy (expert_init, hand_tuned, hand_tuned@v2; a bare
    hand_tuned is the one of `physics`, default the newest version). Errors: ConfigError."""
    is_file = policy.endswith(PARAMS_SUFFIXES)
    return resolve_theta(None if is_file else policy, policy if is_file else None, physics)[0]


def cell_key(family: str, integrator: str, timestep: float, substeps: int, policy: str) -> str:
    return f"{family}|{integrator}|{timestep:g}|{substeps}|{policy}"


def summarise(durations: np.ndarray, catches: np.ndarray, resamples: int) -> dict[str, Any]:
    return {"mean_duration": float(np.mean(durations)), "ci_duration": bootstrap_ci(durations, resamples),
            "mean_catches": float(np.mean(catches)), "ci_catches": bootstrap_ci(catches, resamples)}


# a duration is a count of control ticks: intervals are widened by one tick before comparing,
# so that two samples whose rollouts all drop within a tick of each other (a zero-width
# interval) are not called different
TICK = 0.002


def agrees(a: dict, b: dict) -> bool:
    """The 95 % intervals of cells a and b overlap, for the mean duration (each widened by one
    2 ms control tick) and for the mean catches."""
    def overlap(ca, cb, pad):
        return ca[0] - pad <= cb[1] + pad and cb[0] - pad <= ca[1] + pad
    return overlap(a["ci_duration"], b["ci_duration"], TICK) and overlap(a["ci_catches"], b["ci_catches"], 0.0)


def verdicts(cells: dict, families, integrators, steps, policies) -> dict[str, Any]:
    """Per family, integrator and step: converged (agrees with the next finer step for every policy
    that has both cells)."""
    out: dict[str, Any] = {}
    for fam in families:
        for integ in integrators:
            for (dt, sub), (dt2, sub2) in zip(steps[:-1], steps[1:]):
                per_policy = {}
                for pol in policies:
                    a = cells.get(cell_key(fam, integ, dt, sub, pol))
                    b = cells.get(cell_key(fam, integ, dt2, sub2, pol))
                    per_policy[pol] = None if a is None or b is None else agrees(a, b)
                known = [v for v in per_policy.values() if v is not None]
                # over the policies that have both cells (a family run before a policy was added
                # is compared on the others; None: no policy has both)
                out[f"{fam}|{integ}|{dt:g}|{sub}"] = {
                    "finer": f"{dt2:g}|{sub2}", "per_policy": per_policy, "policies_compared": len(known),
                    "converged": all(known) if known else None}
    return out


def family_agreement(cells: dict, families, integrators, steps, policies) -> dict[str, Any]:
    """Per pair of families, integrator and step: do their outcome statistics agree (agrees) for
    every policy that both have? A cheaper contact model keeps the physics of a reference family
    where they agree at the steps that matter."""
    out: dict[str, Any] = {}
    fams = list(families)
    for i, f in enumerate(fams):
        for g in fams[i + 1:]:
            for integ in integrators:
                for dt, sub in steps:
                    per_policy = {}
                    for pol in policies:
                        a = cells.get(cell_key(f, integ, dt, sub, pol))
                        b = cells.get(cell_key(g, integ, dt, sub, pol))
                        if a is not None and b is not None:
                            per_policy[pol] = agrees(a, b)
                    if per_policy:
                        out[f"{f}~{g}|{integ}|{dt:g}|{sub}"] = {"per_policy": per_policy,
                                                                 "agree": all(per_policy.values())}
    return out


def chosen_steps(verd: dict, families, integrators, steps) -> dict[str, Any]:
    """Per family and integrator: the coarsest step converged twice over (it agrees with the next
    finer step, and that one with the one after), as [timestep, substeps]; None if none is."""
    out: dict[str, Any] = {}
    for fam in families:
        for integ in integrators:
            chosen = None
            for (dt, sub), (dt2, sub2) in zip(steps[:-2], steps[1:-1]):
                a = verd.get(f"{fam}|{integ}|{dt:g}|{sub}", {}).get("converged")
                b = verd.get(f"{fam}|{integ}|{dt2:g}|{sub2}", {}).get("converged")
                if a and b:
                    chosen = [dt, sub]
                    break
            out[f"{fam}|{integ}"] = chosen
    return out


def import_cells(out: Path, sources: list[Path], families: list[str] | None = None,
                 policies: list[str] | None = None, steps: list | None = None) -> int:
    """Copy the cells of other convergence files (runs made side by side, each with its own
    `out`) into `out`, keeping those already there: a run of this command with `out` then
    computes the verdicts over all of them. `families`, `policies`, `steps` ([timestep,
    substeps] pairs): only these (None: all). Cells from files made
    before cells named their controller get it from their family's physics version. Returns
    the number of cells added; `out` lists its sources under `imported_from`."""
    from envs.config import physics_configs

    data = json.loads(out.read_text()) if out.exists() else {}
    cells = data.setdefault("cells", {})
    added = 0
    for src in sources:
        other = json.loads(Path(src).read_text())
        overrides = other.get("family_overrides", {})
        for key, cell in other.get("cells", {}).items():
            if key in cells or (families is not None and cell["family"] not in families):
                continue
            if policies is not None and cell["policy"] not in policies:
                continue
            if steps is not None and [float(cell["timestep"]), int(cell["substeps"])] not in \
                    [[float(dt), int(sub)] for dt, sub in steps]:
                continue
            if "controller" not in cell:
                over = json.loads(json.dumps(overrides.get(cell["family"], {})))
                version = over.pop("physics_version", "v0")
                cell = {**cell, "controller": physics_configs(version, model=over)[0].controller.loop}
            cells[key] = cell
            added += 1
        for fam in {c["family"] for c in other.get("cells", {}).values()}:
            if (families is None or fam in families) and fam in overrides:
                data.setdefault("family_overrides", {}).setdefault(fam, overrides[fam])
        data.setdefault("imported_from", [])
        if str(src) not in data["imported_from"]:
            data["imported_from"].append(str(src))
    _write(out, data)
    return added


def _write(path: Path, data: dict) -> None:
    tmp = path.with_suffix(path.suffix + ".tmp")
    tmp.write_text(json.dumps(data, indent=1))
    os.replace(tmp, path)


def figure(data: dict, path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fams, integs, pols = data["families"], data["integrators"], data["policies"]
    steps = data["steps"]
    fig, axes = plt.subplots(2, len(fams) * len(integs), figsize=(3.2 * len(fams) * len(integs), 5.5),
                             squeeze=False, sharex=True)
    x = np.array([dt for dt, _ in steps]) * 1e3
    for c, (fam, integ) in enumerate((f, i) for f in fams for i in integs):
        for row, stat in enumerate(("duration", "catches")):
            ax = axes[row, c]
            for pol in pols:
                cells = [data["cells"].get(cell_key(fam, integ, dt, sub, pol)) for dt, sub in steps]
                pts = [(xx, cc) for xx, cc in zip(x, cells) if cc is not None]
                if not pts:
                    continue
                xs = np.array([p[0] for p in pts])
                m = np.array([p[1][f"mean_{stat}"] for p in pts])
                ci = np.array([p[1][f"ci_{stat}"] for p in pts])
                ax.errorbar(xs, m, yerr=[m - ci[:, 0], ci[:, 1] - m], marker="o", capsize=3,
                            label=Path(pol).stem if "/" in pol else pol)
            ax.set_xscale("log", base=2)
            ax.invert_xaxis()
            if row == 0:
                ax.set_title(f"{fam}, {integ}", fontsize=9)
            if c == 0:
                ax.set_ylabel("mean duration (s)" if stat == "duration" else "mean catches")
            if row == 1:
                ax.set_xlabel("physics step (ms)")
    axes[0, 0].legend(fontsize=7)
    fig.suptitle(f"{data['rollouts']} noisy rollouts per point, {data['duration']:g} s cut, 95 % bootstrap intervals",
                 fontsize=10)
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=110)
    plt.close(fig)


def run(cfg: DictConfig) -> dict[str, Any]:
    """Every cell not on file yet, then the verdicts over every cell on file.

    A family is a physics version with ModelConfig overrides, so the controller is an axis like the
    contacts: `controller: {loop: torque_hold}` runs the WAM's held 500 Hz torque
    (envs.torque_hold), `pd_in_step` (v0's and v1's) the PD inside every physics step; each cell
    records its controller loop. For each family, `chosen_step` is the coarsest step that agrees
    with the next finer step and whose finer step agrees with the one after it (None: no such step
    among those run); `family_agreement` compares every two families at the same step (does a
    cheaper contact model keep a reference family's statistics?).

    Writes `out` (JSON: every cell with its per-rollout durations and catches, the verdicts, the
    command and the machine) after every cell, so a killed run resumes where it stopped (cells
    already there with the same rollouts, seed and duration are skipped), and `figure` (PNG).
    """
    from envs.config import physics_configs, task_config
    from envs.simulate import Simulator

    families = OmegaConf.to_container(cfg.families, resolve=True)
    steps = [(float(dt), int(sub)) for dt, sub in cfg.steps]
    integrators = list(cfg.integrators)
    policies = [str(p) for p in cfg.policies]
    thetas = {p: resolve_policy(p) for p in policies}
    only = list(cfg.only) if cfg.get("only") else list(families)  # ConvergenceConfig checks the names
    noise = OmegaConf.to_container(cfg.noise, resolve=True)
    out = Path(hydra.utils.to_absolute_path(cfg.out))
    out.parent.mkdir(parents=True, exist_ok=True)
    data = json.loads(out.read_text()) if out.exists() else {}
    cells = data.get("cells", {})
    # every configuration is built (and refused if out of range) before any simulation
    configs = {}
    for fam in only:
        for integ in integrators:
            for dt, sub in steps:
                over = json.loads(json.dumps(families[fam]))
                version = over.pop("physics_version", "v0")  # the family's base: a physics version
                over.setdefault("physics", {}).update({"timestep": dt, "substeps": sub, "integrator": integ})
                configs[(fam, integ, dt, sub)] = physics_configs(version, model=over)
    seeds = list(range(int(cfg.seed), int(cfg.seed) + int(cfg.rollouts)))
    for (fam, integ, dt, sub), (mcfg, tc) in configs.items():
        tc = dataclasses.replace(tc, noise=task_config(noise=noise).noise, time_limit=float(cfg.duration))
        todo = [p for p in policies
                if (c := cells.get(cell_key(fam, integ, dt, sub, p))) is None
                or (c["rollouts"], c["seed"], c["duration_limit"]) != (cfg.rollouts, cfg.seed, cfg.duration)]
        if not todo:
            continue
        sim = Simulator(mcfg, tc, num_threads=cfg.num_threads)
        try:
            for pol in todo:
                t0 = time.time()
                res = sim.rollout(np.tile(thetas[pol], (len(seeds), 1)), seeds=seeds)
                cell = {"family": fam, "controller": mcfg.controller.loop, "integrator": integ, "timestep": dt,
                        "substeps": sub, "policy": pol,
                        "rollouts": int(cfg.rollouts), "seed": int(cfg.seed), "duration_limit": float(cfg.duration),
                        **summarise(res.duration, res.catches, int(cfg.bootstrap)),
                        "durations": res.duration.round(6).tolist(), "catches": res.catches.tolist(),
                        "torque_limit_fraction": float(np.mean(res.torque_limit_fraction)),
                        "simulated_seconds": float(res.simulated_steps.sum() * dt),
                        "wall_seconds": round(time.time() - t0, 2)}
                cells[cell_key(fam, integ, dt, sub, pol)] = cell
                print(f"{fam:8s} {mcfg.controller.loop:11s} {integ:12s} dt={dt * 1e3:g} ms x{sub}  {pol:40s} duration {cell['mean_duration']:6.2f} "
                      f"[{cell['ci_duration'][0]:.2f}, {cell['ci_duration'][1]:.2f}] s  catches "
                      f"{cell['mean_catches']:5.2f}  ({cell['wall_seconds']:.0f} s)", flush=True)
                data.update({"cells": cells})
                _write(out, data)
        finally:
            sim.close()
    # the families on file and those of this run (not the config's other families, which have no cells here)
    all_families = sorted({c["family"] for c in cells.values()} | set(only))
    # the verdicts and the figure cover every cell on file, also those of earlier runs' settings
    policies = policies + [p for p in dict.fromkeys(c["policy"] for c in cells.values()) if p not in policies]
    integrators = integrators + [i for i in dict.fromkeys(c["integrator"] for c in cells.values())
                                 if i not in integrators]
    # every step on file, coarsest first: a verdict compares a step with the next finer one run
    steps = sorted({(float(dt), int(sub)) for dt, sub in steps} |
                   {(float(c["timestep"]), int(c["substeps"])) for c in cells.values()}, key=lambda x: -x[0])
    data.update({
        "what": "outcome statistics of the juggling simulation against the physics step (benchmark.analysis.convergence)",
        "command": "python -m benchmark.analysis.convergence " + " ".join(sys.argv[1:]),
        "machine": machine(), "noise": noise, "rollouts": int(cfg.rollouts), "duration": float(cfg.duration),
        "seed": int(cfg.seed), "steps": steps, "integrators": integrators, "policies": policies,
        "families": [f for f in all_families if f in families] + [f for f in all_families if f not in families],
        "family_overrides": {**data.get("family_overrides", {}), **{f: families[f] for f in only}},
        "cells": cells,
        "verdicts": verdicts(cells, all_families, integrators, steps, policies),
    })
    data["chosen_step"] = chosen_steps(data["verdicts"], all_families, integrators, steps)
    data["family_agreement"] = family_agreement(cells, all_families, integrators, steps, policies)
    _write(out, data)
    if cfg.figure:
        figure(data, Path(hydra.utils.to_absolute_path(cfg.figure)))
    return data


@hydra_command("convergence")
def main(cfg: DictConfig) -> None:
    check_command(cfg, ConvergenceConfig)
    check_writable(hydra.utils.to_absolute_path(cfg.out))  # before any rollout
    if cfg.figure:
        check_writable(hydra.utils.to_absolute_path(cfg.figure), field="figure", suffixes=(".png", ".pdf", ".svg"))
    data = run(cfg)
    for k, v in data["verdicts"].items():
        print(f"{k:40s} -> {v['finer']:14s} converged: {v['converged']}")


if __name__ == "__main__":
    main()
