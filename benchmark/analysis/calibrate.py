"""Calibrate the contact model to the thesis's observations: `python -m benchmark.analysis.calibrate`.

Every combination of the `axes` of configs/calibrate.yaml (contact time constant and damping
ratio, ball-on-funnel sliding and rolling friction, the launcher) is built on `base` (a
converged physics step, benchmark.analysis.convergence) and scored against four physical facts
of the thesis (catches, rebound, settling, accelerations: `score`), never against a learning
result. A candidate passes when it meets all four. Among those that pass, the chosen one has its
mean catches nearest the middle of the thesis's range (2), ties broken by the smaller floor
rebound. results/calibration.json keeps every candidate with its scores and the command; the
chosen one is made the default physics (v1) in envs/config.py by hand, each field's comment
naming this file.
"""

from __future__ import annotations

import copy
import dataclasses
import itertools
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
from benchmark.analysis.schemas import CalibrateConfig  # noqa: E402  (registers the config schemas)
from benchmark.common import machine, resolve_theta

CATCH_RANGE = (1.0, 3.0)
MIN_SHARE_TWO = 1.0 / 3.0
MAX_REBOUND = 0.02
MAX_P99_G = 10.0


def _set(tree: dict, dotted: str, value: Any) -> None:
    keys = dotted.split(".")
    for k in keys[:-1]:
        tree = tree.setdefault(k, {})
    tree[keys[-1]] = value


def candidate_overrides(base: dict, axes: dict, values: tuple) -> tuple[dict, dict]:
    """(ModelConfig overrides, TaskConfig overrides) of one grid point."""
    model = copy.deepcopy(base)
    task: dict = {}
    for name, value in zip(axes, values):
        if name == "contact.solref":
            for part in ("ball", "funnel", "floor"):
                _set(model, f"{part}.solref", list(value))
        elif name.startswith("task."):
            _set(task, name[len("task."):], value)
        else:
            _set(model, name, value)
    return model, task


def funnel_acc_p99(sim, theta: np.ndarray, seconds: float) -> float:
    """99th percentile (g) of the funnel's acceleration, from its velocity at the control ticks."""
    res = sim.rollout(theta[None], duration=seconds, record=True, early_stop=False)
    sub = sim.substeps
    vel = res.sensordata[0, sub - 1::sub, sim.ix.s_funnel_vel]  # after each control tick
    acc = np.linalg.norm(np.diff(vel, axis=0), axis=1) / (sim.dt * sub) / abs(sim.model_cfg.physics.gravity)
    return float(np.percentile(acc, 99))


def score(version: str, model_over: dict, task_over: dict, cfg: DictConfig, noise: dict,
          hold_time: float) -> dict[str, Any]:
    """The scores of one candidate against the thesis's observations; it passes when it meets all four:

      (a) expert_init under default noise makes 1 to 3 catches on average, and at least a third of
          its rollouts make 2 or more ([thesis] 6.2: "initially the robot on average achieves
          between 1 to 3 repeated catches")
      (b) a ball dropped 1 m onto the floor or into the still funnel rebounds less than 2 cm
          ([thesis] 5.2: the sand-filled balls do not bounce)
      (c) a ball landing 3 cm off the funnel's axis settles on the axis within the pattern's hold
          time ([thesis] 5.2: the funnel slides the balls to the identical position on each catch)
      (d) the 99th percentile of the funnel's acceleration, at the 500 Hz control rate, stays at
          or below 10 g for the juggling policies ([thesis] 6: accelerations up to 8 g)
    """
    from envs.centring import rebound_test, settle_test
    from envs.config import physics_configs, task_config
    from envs.policies import named
    from envs.simulate import Simulator

    mcfg, tc = physics_configs(version, model=model_over, task=task_over)
    base_task = tc
    tc = dataclasses.replace(tc, noise=task_config(noise=noise).noise, time_limit=float(cfg.duration))
    sim = Simulator(mcfg, tc, num_threads=cfg.num_threads)
    try:
        seeds = list(range(int(cfg.seed), int(cfg.seed) + int(cfg.rollouts)))
        res = sim.rollout(np.tile(named("expert_init").numpy(), (len(seeds), 1)), seeds=seeds)
        quiet = Simulator(mcfg, base_task, num_threads=1)  # noise-free
        try:
            p99 = {p: funnel_acc_p99(quiet, resolve_theta(p, None)[0], float(cfg.acc_seconds)) for p in cfg.acc_policies}
        finally:
            quiet.close()
    finally:
        sim.close()
    floor, funnel = rebound_test(mcfg, "floor"), rebound_test(mcfg, "funnel")
    settle = settle_test(mcfg, offset=0.03, tolerance=float(cfg.settle_tolerance))
    s = {
        "a_mean_catches": float(res.catches.mean()), "a_share_two_or_more": float((res.catches >= 2).mean()),
        "a_mean_duration": float(res.duration.mean()),
        "b_floor_rebound_m": floor["rebound_m"], "b_funnel_rebound_m": funnel["rebound_m"],
        "c_worst_settle_s": settle["worst_settle_s"], "c_hold_time_s": hold_time,
        "d_p99_acc_g": p99,
    }
    s["pass"] = {
        "a": CATCH_RANGE[0] <= s["a_mean_catches"] <= CATCH_RANGE[1] and s["a_share_two_or_more"] >= MIN_SHARE_TWO,
        "b": s["b_floor_rebound_m"] < MAX_REBOUND and s["b_funnel_rebound_m"] < MAX_REBOUND,
        "c": s["c_worst_settle_s"] <= hold_time,
        "d": all(v <= MAX_P99_G for v in p99.values()),
    }
    s["passes"] = all(s["pass"].values())
    s["catches"] = res.catches.tolist()
    return s


def choose(candidates: list[dict]) -> dict | None:
    ok = [c for c in candidates if c["scores"]["passes"]]
    if not ok:
        return None
    return min(ok, key=lambda c: (abs(c["scores"]["a_mean_catches"] - 2.0), c["scores"]["b_floor_rebound_m"]))


def _write(path: Path, data: dict) -> None:
    tmp = path.with_suffix(path.suffix + ".tmp")
    tmp.write_text(json.dumps(data, indent=1))
    os.replace(tmp, path)


def run(cfg: DictConfig) -> dict[str, Any]:
    from envs.config import physics_configs
    from envs.policies import named
    from envs.policy import PolicyConfig

    base = OmegaConf.to_container(cfg.base, resolve=True)
    version = base.pop("physics_version", "v0")  # the candidates' base: a physics version
    axes = {ax["field"]: ax["values"] for ax in OmegaConf.to_container(cfg.axes, resolve=True)}
    noise = OmegaConf.to_container(cfg.noise, resolve=True)
    th = named("expert_init").numpy()
    hold = float(cfg.hold_time) if cfg.hold_time is not None else float(PolicyConfig().period / 2 - th[20])
    grid = list(itertools.product(*axes.values()))
    # every candidate is built (refused if out of range) before any simulation
    points = [candidate_overrides(base, axes, values) for values in grid]
    for model_over, task_over in points:
        physics_configs(version, model=model_over, task=task_over)
    out = Path(hydra.utils.to_absolute_path(cfg.out))
    out.parent.mkdir(parents=True, exist_ok=True)
    data = json.loads(out.read_text()) if out.exists() else {}
    done = {json.dumps([c["model"], c["task"]], sort_keys=True): c for c in data.get("candidates", [])
            if (c["rollouts"], c["seed"]) == (cfg.rollouts, cfg.seed)}
    candidates = list(data.get("candidates", []))
    for values, (model_over, task_over) in zip(grid, points):
        key = json.dumps([model_over, task_over], sort_keys=True)
        if key in done:
            continue
        t0 = time.time()
        s = score(version, model_over, task_over, cfg, noise, hold)
        cand = {"axes": dict(zip(axes, values)), "model": model_over, "task": task_over,
                "rollouts": int(cfg.rollouts), "seed": int(cfg.seed), "scores": s,
                "wall_seconds": round(time.time() - t0, 1)}
        candidates.append(cand)
        done[key] = cand
        print(f"{json.dumps(cand['axes'])}: catches {s['a_mean_catches']:.2f} (>=2: {s['a_share_two_or_more']:.2f}), "
              f"rebound floor {s['b_floor_rebound_m'] * 100:.1f} cm funnel {s['b_funnel_rebound_m'] * 100:.1f} cm, "
              f"settle {s['c_worst_settle_s']:.3f} s, p99 {max(s['d_p99_acc_g'].values()):.1f} g -> "
              f"{'PASS' if s['passes'] else 'fail ' + ''.join(k for k, v in s['pass'].items() if not v)}", flush=True)
        data.update({"candidates": candidates})
        _write(out, data)
    chosen = choose(candidates) if cfg.choose else None
    data.update({
        "what": "contact and launcher calibration against the thesis's observations (benchmark.analysis.calibrate)",
        "command": "python -m benchmark.analysis.calibrate " + " ".join(sys.argv[1:]),
        "machine": machine(), "noise": noise, "physics_version": version, "base": base, "axes": axes,
        "hold_time_s": hold,
        "targets": {"a": f"mean catches in {list(CATCH_RANGE)}, share >= 2 catches >= {MIN_SHARE_TWO:.3f}",
                    "b": f"rebound < {MAX_REBOUND} m (1 m drop onto floor and into the funnel)",
                    "c": "worst settle time of a ball landing 3 cm off the axis <= hold time",
                    "d": f"p99 funnel acceleration <= {MAX_P99_G} g"},
        "candidates": candidates, "passing": sum(c["scores"]["passes"] for c in candidates),
        "chosen": chosen,
    })
    _write(out, data)
    return data


@hydra_command("calibrate")
def main(cfg: DictConfig) -> None:
    check_command(cfg, CalibrateConfig)
    check_writable(hydra.utils.to_absolute_path(cfg.out))  # before any rollout
    data = run(cfg)
    print(f"{data['passing']} of {len(data['candidates'])} candidates pass; chosen: "
          f"{json.dumps(data['chosen']['axes']) if data['chosen'] else None}")


if __name__ == "__main__":
    main()
