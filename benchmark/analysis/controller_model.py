"""The controller model, its outcomes and its cost: the PD inside MuJoCo's step against the
WAM's held 500 Hz torque.

    python -m benchmark.analysis.controller_model [--policies expert_init hand_tuned <params file> ...]
        [--rollouts 100] [--physics v1] [--out results/controller_model.json]
    python -m benchmark.analysis.controller_model --cost --configs v1 v1,controller.loop=torque_hold v2 ...

The outcome mode runs `controller.loop` pd_in_step and torque_hold on the same noisy set-ups of
one physics version and says whether their mean duration and catches agree; the cost mode times
configurations on the same rollouts, interleaved round by round, and profiles one rollout of
each by MuJoCo's stage timers. The details: HELP (`--help`).
"""

from __future__ import annotations

import argparse
import copy
import dataclasses
import sys
import time
from pathlib import Path
from typing import Any

import mujoco
import numpy as np

from benchmark.cli import argparse_command, check_writable
from benchmark.common import machine, resolve_theta, write_json
from benchmark.analysis import convergence
from envs.config import DEFAULT_PHYSICS, physics_configs, resolve_task_config
from envs.physics_loop import ChunkRunner, MetricAccumulator, RolloutCursor
from envs.policy import PolicyConfig, control_sequence
from envs.simulate import Simulator

#: the command's --help: what it reads, computes, refuses and writes
HELP = """The controller model, its outcomes and its cost: the PD inside MuJoCo's step against the
WAM's held 500 Hz torque.

    python -m benchmark.analysis.controller_model [--policies expert_init hand_tuned <params file> ...]
        [--rollouts 100] [--physics v1] [--out results/controller_model.json]
    python -m benchmark.analysis.controller_model --cost --configs v1 v1,controller.loop=torque_hold v2 ...
        [--policy hand_tuned@v1] [--rollouts 10] [--rounds 3] [--profile-seconds 3]
        [--out results/physics_v2/cost.json]

The WAM's controller is a 500 Hz loop: the PD + gravity-compensation torque is computed from the
measured state every 2 ms and held until the next tick ([thesis] 5.1). Two models
of it, `controller.loop` (envs.config):
  pd_in_step   MuJoCo's position and velocity actuators compute kp (q_ref - q) + kd (qd_ref - qd)
               (+ gravity compensation) from the state of every physics step, with the set-point
               held over the `physics.substeps` steps of a tick (physics v0, v1);
  torque_hold  the WAM's loop exactly: the torque is computed from the state at the tick's start
               and held over the tick's physics steps (envs.torque_hold, inside MuJoCo's step).
The outcome mode runs both on the same noisy set-ups (seeds 0 .. rollouts-1) of one physics
version: mean duration and mean catches with bootstrap 95 % intervals, and whether the two agree
within them (benchmark.analysis.convergence.agrees). `zoh_rollouts` is an independent reference of the
hold, one Python call per tick (gravity compensation MuJoCo's, from every step's configuration).

The cost mode runs each configuration (a physics version, then dotted ModelConfig fields:
`v1,controller.loop=torque_hold,physics.timestep=0.0005,physics.substeps=4`) on the same
rollouts (one policy, noisy seeds 0 .. rollouts-1, early stop as the learners run them, one
thread), the configurations interleaved round by round so that a change of the machine's load
falls on all alike: wall time per simulated second and per physics step (median over rounds),
and each configuration's ratio to the first. It then profiles one rollout per configuration
(`--profile-seconds`, noise-free, stepped by mj_step with MuJoCo's per-stage timers, data.timer,
read through a C clock): microseconds per step in each stage, contacts and constraint rows per
step, solver iterations.
"""


def zoh_model(model: mujoco.MjModel) -> mujoco.MjModel:
    """A copy of the juggling model whose actuators p0..p3 are motors (ctrl = joint torque) and
    whose velocity actuators v0..v3 do nothing: the torque is computed outside and held."""
    zoh = copy.copy(model)
    for i in range(zoh.nu):
        name = mujoco.mj_id2name(zoh, mujoco.mjtObj.mjOBJ_ACTUATOR, i)
        zoh.actuator_biasprm[i, :] = 0.0
        zoh.actuator_gainprm[i, :] = 0.0
        zoh.actuator_ctrllimited[i] = 0
        if name.startswith("p"):
            zoh.actuator_gainprm[i, 0] = 1.0  # force = ctrl
    return zoh


RESAMPLES = 2000  # bootstrap resamples (benchmark.analysis.convergence's default)


def pd_torque(ctrl_tick: np.ndarray, q: np.ndarray, qd: np.ndarray, kp: np.ndarray, kd: np.ndarray) -> np.ndarray:
    """The PD law of the position + velocity actuators: kp (q_ref - q) + kd (qd_ref - qd)."""
    return kp * (ctrl_tick[:4] - q) + kd * (ctrl_tick[4:] - qd)


def zoh_rollouts(sim: Simulator, theta: np.ndarray, seeds: list[int], duration: float) -> dict[str, np.ndarray]:
    """Rollouts of theta with the torque computed at each control tick and held (see the module doc)."""
    model = zoh_model(sim.model)
    data = mujoco.MjData(model)
    sub, dt = sim.substeps, sim.dt
    n_steps = int(round(duration / dt))
    n_steps -= n_steps % sub  # whole ticks
    kp = np.asarray(sim.model_cfg.controller.kp)
    kd = np.asarray(sim.model_cfg.controller.kd)
    ctrl_ref, _ = control_sequence(theta, n_steps, dt, sim.policy_cfg, warn=False, substeps=sub)
    runner = ChunkRunner(model, sub)
    layout = sim.ix.state
    metrics = MetricAccumulator(len(seeds), sim.ix, sim.model_cfg, sim.task_cfg)
    durations = np.zeros(len(seeds))
    held = np.zeros((1, sub, model.nu))
    sd = np.empty((n_steps, model.nsensordata))
    try:
        for r, seed in enumerate(seeds):
            cur = RolloutCursor(sim.initial_state(seed), model.nv, n_steps, sim.task_cfg.reward_threshold, layout)
            counted = 0
            while cur.going_on:
                s = cur.state[0]
                held[0, :, :4] = pd_torque(ctrl_ref[cur.start], layout.arm_positions(s), layout.arm_velocities(s),
                                           kp, kd)
                chunk = cur.advance(runner, data, held)
                sd[counted:counted + chunk.counted] = chunk.sensordata[:chunk.counted]
                counted += chunk.counted
            # the metrics once per rollout (per tick they would cost more than the physics)
            metrics.update(np.array([r]), sd[None, :counted], np.ones((1, counted), dtype=bool))
            durations[r] = cur.steps_juggled() * dt
    finally:
        runner.close()
    return {"duration": durations, **metrics.result()}


def summarise(durations: np.ndarray, catches: np.ndarray) -> tuple[dict[str, Any], dict[str, Any]]:
    """(this command's record, benchmark.analysis.convergence's cell): the same bootstrap intervals."""
    cell = convergence.summarise(durations, catches.astype(float), RESAMPLES)
    return {"mean_duration": cell["mean_duration"], "duration_ci95": list(cell["ci_duration"]),
            "mean_catches": cell["mean_catches"], "catches_ci95": list(cell["ci_catches"]),
            "durations": durations.tolist(), "catches": catches.astype(int).tolist()}, cell


def parse_config(spec: str) -> tuple[Any, Any, str]:
    """(ModelConfig, TaskConfig, spec) of 'version[,dotted.field=value,...]' (values in YAML)."""
    import yaml

    version, *fields = [x.strip() for x in spec.split(",") if x.strip()]
    over: dict[str, Any] = {}
    for f in fields:
        key, sep, value = f.partition("=")
        if not sep:
            raise SystemExit(f"--configs: '{f}' in '{spec}' is not field=value")
        tree = over
        *path, last = key.split(".")
        for k in path:
            tree = tree.setdefault(k, {})
        parsed = yaml.safe_load(value)
        if isinstance(parsed, str):  # YAML 1.1 reads 1e-6 as a string
            try:
                parsed = float(parsed)
            except ValueError:
                pass
        tree[last] = parsed
    try:
        mc, tc = physics_configs(version, model=over)
    except ValueError as exc:
        raise SystemExit(f"--configs '{spec}': {exc}") from None
    return mc, tc, spec


_CLOCK_SOURCE = r"""
#define _POSIX_C_SOURCE 199309L
#include <time.h>
double juggling_clock_us(void) {
  struct timespec t;
  clock_gettime(CLOCK_MONOTONIC, &t);
  return 1e6 * (double) t.tv_sec + 1e-3 * (double) t.tv_nsec;
}
"""
TIMERS = ("STEP", "FORWARD", "POSITION", "POS_KINEMATICS", "POS_INERTIA", "POS_COLLISION", "COL_BROAD",
          "COL_NARROW", "POS_MAKE", "POS_PROJECT", "VELOCITY", "ACTUATION", "CONSTRAINT", "ADVANCE")


def profile(mc, tc, theta: np.ndarray, seconds: float) -> dict[str, Any]:
    """One noise-free rollout of `seconds` stepped by mj_step with MuJoCo's stage timers on:
    microseconds per step in each stage, and what the contact solver had to do per step."""
    import ctypes

    from envs.model import Indices, build_model
    from envs.physics_loop import initial_state
    from envs.torque_hold import compile_library

    lib = ctypes.CDLL(str(compile_library(_CLOCK_SOURCE, "clock")))
    model = build_model(mc)
    data = mujoco.MjData(model)
    ix = Indices(model)
    state = initial_state(model, data, mc, tc, PolicyConfig(), None, ix)
    dt, sub = mc.physics.timestep, mc.physics.substeps
    n = int(round(seconds / dt))
    ctrl, _ = control_sequence(theta, n, dt, PolicyConfig(), warn=False, substeps=sub)
    mujoco.mj_setState(model, data, state, mujoco.mjtState.mjSTATE_FULLPHYSICS)
    ncon = nefc = niter = 0
    mujoco.set_mjcb_time(lib.juggling_clock_us)
    try:
        for k in range(n):
            data.ctrl[:] = ctrl[k]
            mujoco.mj_step(model, data)
            ncon += data.ncon
            nefc += data.nefc
            niter += int(data.solver_niter[0])
    finally:
        mujoco.set_mjcb_time(None)
    stages = {}
    for name in TIMERS:
        t = data.timer[getattr(mujoco.mjtTimer, f"mjTIMER_{name}")]
        stages[name.lower()] = float(t.duration) / n
    return {"steps": n, "us_per_step": stages, "contacts_per_step": ncon / n, "constraint_rows_per_step": nefc / n,
            "solver_iterations_per_step": niter / n}


def cost(specs: list[str], policy: str, rollouts: int, rounds: int, duration: float,
         profile_seconds: float) -> dict[str, Any]:
    """The cost mode (see the module doc): every configuration on the same rollouts, interleaved."""
    configs = [parse_config(sp) for sp in specs]
    theta, name = resolve_theta(None if Path(policy).exists() else policy, policy if Path(policy).exists() else None)
    seeds = list(range(rollouts))
    sims = [Simulator(mc, resolve_task_config(tc, "default", duration), PolicyConfig(), num_threads=1)
            for mc, tc, _ in configs]
    walls = [[] for _ in configs]
    sim_seconds, steps, outcomes = [0.0] * len(configs), [0] * len(configs), [None] * len(configs)
    try:
        for sim in sims:  # warm up: plugin, model caches, first-touch memory
            sim.rollout(theta[None], seeds=[0], duration=0.2)
        for _ in range(rounds):
            for c, sim in enumerate(sims):
                t0 = time.perf_counter()
                r = sim.rollout(np.tile(theta, (rollouts, 1)), seeds=seeds)
                walls[c].append(time.perf_counter() - t0)
                steps[c] = int(r.simulated_steps.sum())
                sim_seconds[c] = steps[c] * sim.dt
                outcomes[c] = {"mean_duration": float(r.duration.mean()), "mean_catches": float(r.catches.mean())}
    finally:
        for sim in sims:
            sim.close()
    rows = []
    for c, (mc, tc, spec) in enumerate(configs):
        wall = float(np.median(walls[c]))
        rows.append({"config": spec, "controller": mc.controller.loop, "timestep": mc.physics.timestep,
                     "substeps": mc.physics.substeps, "n_panels": mc.funnel.n_panels, "condim": mc.ball.condim,
                     "cone": mc.physics.cone, "wall_seconds": walls[c], "simulated_seconds": sim_seconds[c],
                     "physics_steps": steps[c], "wall_per_simulated_second": wall / sim_seconds[c],
                     "us_per_physics_step": 1e6 * wall / steps[c], **outcomes[c]})
    first = rows[0]["wall_per_simulated_second"]
    for r in rows:
        r["ratio_to_first"] = r["wall_per_simulated_second"] / first
    if profile_seconds > 0:
        for r, (mc, tc, _) in zip(rows, configs):
            r["profile"] = profile(mc, tc, theta, profile_seconds)
    return {"policy": name, "rollouts": rollouts, "rounds": rounds, "duration": duration, "noise": "default",
            "configs": rows}


@argparse_command
def main(argv: list[str] | None = None) -> dict[str, Any]:
    argv = sys.argv[1:] if argv is None else argv
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0],
                                formatter_class=argparse.RawDescriptionHelpFormatter, epilog=HELP)
    p.add_argument("--policies", nargs="+", default=["expert_init", "hand_tuned"],
                   help="named policies (expert_init, hand_tuned, hand_tuned@v0) or params files")
    p.add_argument("--rollouts", type=int, default=None,
                   help="noisy rollouts per policy and model (>= 2; default 100; --cost: per round, default 10)")
    p.add_argument("--duration", type=float, default=10.0, help="s per rollout (> 0)")
    p.add_argument("--physics", default=DEFAULT_PHYSICS, help="the physics version (v1 | v0 | v2)")
    p.add_argument("--cost", action="store_true", help="measure the cost of --configs instead of outcomes")
    p.add_argument("--configs", nargs="+", default=["v1", "v1,controller.loop=torque_hold"],
                   help="--cost: version[,dotted.field=value,...] per configuration; ratios are to the first")
    p.add_argument("--policy", default="hand_tuned@v1", help="--cost: the policy whose rollouts are timed")
    p.add_argument("--rounds", type=int, default=3, help="--cost: interleaved repetitions (median)")
    p.add_argument("--profile-seconds", type=float, default=3.0, help="--cost: s of the profiled rollout (0: none)")
    p.add_argument("--out", type=Path, default=None,
                   help="default results/controller_model.json (--cost: results/physics_v2/cost.json)")
    args = p.parse_args(argv)
    rollouts = args.rollouts if args.rollouts is not None else (10 if args.cost else 100)
    if rollouts < (1 if args.cost else 2):
        raise SystemExit(f"--rollouts must be >= 2 (bootstrap intervals), got {rollouts}")
    if not args.duration > 0:
        raise SystemExit(f"--duration must be > 0 s, got {args.duration}")
    out = args.out or Path("results/physics_v2/cost.json" if args.cost else "results/controller_model.json")
    check_writable(out, field="--out", suffixes=(".json",))
    if args.cost:
        if args.rounds < 1:
            raise SystemExit(f"--rounds must be >= 1, got {args.rounds}")
        result = {"what": "cost per simulated second of physics configurations, side by side (interleaved rounds)",
                  "command": "python -m benchmark.analysis.controller_model " + " ".join(argv),
                  **cost(args.configs, args.policy, rollouts, args.rounds, args.duration, args.profile_seconds),
                  "machine": machine()}
        for r in result["configs"]:
            print(f"{r['config']:70s} {r['us_per_physics_step']:7.1f} us/step  "
                  f"{r['wall_per_simulated_second']:.3f} s/sim s  x{r['ratio_to_first']:.2f}", flush=True)
        write_json(out, result)
        print(f"wrote {out}")
        return result
    try:
        model_cfg, task_cfg = physics_configs(args.physics)
    except ValueError as exc:
        raise SystemExit(f"--physics: {exc}") from None
    task = resolve_task_config(task_cfg, "default", args.duration)
    hold_cfg = dataclasses.replace(model_cfg, controller=dataclasses.replace(model_cfg.controller, loop="torque_hold"))
    pd_cfg = dataclasses.replace(model_cfg, controller=dataclasses.replace(model_cfg.controller, loop="pd_in_step"))
    thetas = []
    for name in args.policies:
        is_file = Path(name).exists()
        thetas.append(resolve_theta(None if is_file else name, name if is_file else None, args.physics))
    sim = Simulator(pd_cfg, task, PolicyConfig(), num_threads=1)
    hold = Simulator(hold_cfg, task, PolicyConfig(), num_threads=1)
    seeds = list(range(rollouts))
    rows = []
    try:
        for theta, name in thetas:
            t0 = time.perf_counter()
            a = sim.rollout(theta[None].repeat(len(seeds), 0), seeds=seeds)
            t1 = time.perf_counter()
            b = hold.rollout(theta[None].repeat(len(seeds), 0), seeds=seeds)
            t2 = time.perf_counter()
            pd, pd_cell = summarise(a.duration, a.catches)
            zoh, zoh_cell = summarise(b.duration, b.catches)
            agree = convergence.agrees(pd_cell, zoh_cell)  # the convergence study's verdict
            rows.append({"policy": name, "pd_in_step": pd, "torque_hold": zoh, "agree_within_ci95": agree,
                         "wall_seconds": {"pd_in_step": t1 - t0, "torque_hold": t2 - t1}})
            print(f"{name}: PD in step {pd['mean_duration']:.2f} s {pd['mean_catches']:.2f} catches | torque hold "
                  f"{zoh['mean_duration']:.2f} s {zoh['mean_catches']:.2f} catches | agree: {agree}", flush=True)
    finally:
        sim.close()
        hold.close()
    result = {"what": "PD inside MuJoCo's step against the WAM's held 500 Hz torque, same physics otherwise",
              "command": "python -m benchmark.analysis.controller_model " + " ".join(argv), "physics": args.physics,
              "timestep": model_cfg.physics.timestep, "substeps": model_cfg.physics.substeps,
              "rollouts": rollouts, "duration": args.duration, "noise": "default",
              "policies": rows, "all_agree": all(r["agree_within_ci95"] for r in rows), "machine": machine()}
    write_json(out, result)
    print(f"wrote {out}")
    return result


if __name__ == "__main__":
    main()
