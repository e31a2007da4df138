"""How much the controller model changes outcomes: PD inside MuJoCo's step against a torque ZOH.

    python -m benchmark.controller_model [--policies expert_init hand_tuned <params file> ...]
        [--rollouts 100] [--physics v1] [--out results/controller_model.json]

The WAM's controller is a 500 Hz loop: the PD + gravity-compensation torque is computed from the
measured state every 2 ms and held until the next tick ([thesis] 4.1, facts sheet). The suite
(physics v1) keeps the PD inside MuJoCo's step: the position and velocity actuators compute
kp (q_ref - q) + kd (qd_ref - qd) from the state of every 1 ms physics step, with the set-point
(q_ref, qd_ref) held over the `physics.substeps` steps of a 2 ms tick. That keeps a rollout in C.

This command measures what that choice costs, on the same noisy set-ups (seeds 0 .. rollouts-1):
  pd_in_step   the suite's simulator, as every command runs it;
  torque_zoh   the WAM's loop exactly: at each 2 ms tick the PD torque is computed from the state
               at the tick and held over the tick's physics steps (the actuators are turned into
               motors carrying that torque). A reference only: it makes one Python call per tick
               (about 20x slower), which is why the suite does not run it. Gravity compensation
               stays MuJoCo's (`actuatorgravcomp`, from the current configuration at every
               physics step; it changes by a fraction of a per cent of itself within 2 ms), and
               the joint torque limits clip the sum as before.
For each policy: mean duration and mean catches with bootstrap 95 % intervals, and whether the
two models agree within them (the convergence study's verdict, benchmark.convergence.agrees:
the intervals overlap, the durations' widened by one 2 ms tick).
"""

from __future__ import annotations

import argparse
import copy
import sys
import time
from pathlib import Path
from typing import Any

import mujoco
import numpy as np

from benchmark.cli import argparse_command, check_writable
from benchmark.common import machine, resolve_theta, write_json
from benchmark import convergence
from envs.config import DEFAULT_PHYSICS, physics_configs, resolve_task_config
from envs.physics_loop import ChunkRunner, MetricAccumulator, RolloutCursor
from envs.policy import PolicyConfig, control_sequence
from envs.simulate import Simulator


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


RESAMPLES = 2000  # bootstrap resamples (benchmark.convergence's default)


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
    """(this command's record, benchmark.convergence's cell): the same bootstrap intervals."""
    cell = convergence.summarise(durations, catches.astype(float), RESAMPLES)
    return {"mean_duration": cell["mean_duration"], "duration_ci95": list(cell["ci_duration"]),
            "mean_catches": cell["mean_catches"], "catches_ci95": list(cell["ci_catches"]),
            "durations": durations.tolist(), "catches": catches.astype(int).tolist()}, cell


@argparse_command
def main(argv: list[str] | None = None) -> dict[str, Any]:
    argv = sys.argv[1:] if argv is None else argv
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0],
                                formatter_class=argparse.RawDescriptionHelpFormatter, epilog=__doc__)
    p.add_argument("--policies", nargs="+", default=["expert_init", "hand_tuned"],
                   help="named policies (expert_init, hand_tuned, hand_tuned@v0) or params files")
    p.add_argument("--rollouts", type=int, default=100, help="noisy rollouts per policy and model (>= 2)")
    p.add_argument("--duration", type=float, default=10.0, help="s per rollout (> 0)")
    p.add_argument("--physics", default=DEFAULT_PHYSICS, help="the physics version (v1 | v0)")
    p.add_argument("--out", type=Path, default=Path("results/controller_model.json"))
    args = p.parse_args(argv)
    if args.rollouts < 2:
        raise SystemExit(f"--rollouts must be >= 2 (bootstrap intervals), got {args.rollouts}")
    if not args.duration > 0:
        raise SystemExit(f"--duration must be > 0 s, got {args.duration}")
    check_writable(args.out, field="--out", suffixes=(".json",))
    try:
        model_cfg, task_cfg = physics_configs(args.physics)
    except ValueError as exc:
        raise SystemExit(f"--physics: {exc}") from None
    task = resolve_task_config(task_cfg, "default", args.duration)
    thetas = []
    for name in args.policies:
        is_file = Path(name).exists()
        thetas.append(resolve_theta(None if is_file else name, name if is_file else None, args.physics))
    sim = Simulator(model_cfg, task, PolicyConfig(), num_threads=1)
    seeds = list(range(args.rollouts))
    rows = []
    try:
        for theta, name in thetas:
            t0 = time.perf_counter()
            a = sim.rollout(theta[None].repeat(len(seeds), 0), seeds=seeds)
            t1 = time.perf_counter()
            b = zoh_rollouts(sim, theta, seeds, args.duration)
            t2 = time.perf_counter()
            pd, pd_cell = summarise(a.duration, a.catches)
            zoh, zoh_cell = summarise(b["duration"], b["catches"])
            agree = convergence.agrees(pd_cell, zoh_cell)  # the convergence study's verdict
            rows.append({"policy": name, "pd_in_step": pd, "torque_zoh": zoh, "agree_within_ci95": agree,
                         "wall_seconds": {"pd_in_step": t1 - t0, "torque_zoh": t2 - t1}})
            print(f"{name}: PD in step {pd['mean_duration']:.2f} s {pd['mean_catches']:.2f} catches | torque ZOH "
                  f"{zoh['mean_duration']:.2f} s {zoh['mean_catches']:.2f} catches | agree: {agree}", flush=True)
    finally:
        sim.close()
    result = {"what": "PD inside MuJoCo's step (the suite) against the WAM's 2 ms torque zero-order hold",
              "command": "python -m benchmark.controller_model " + " ".join(argv), "physics": args.physics,
              "timestep": model_cfg.physics.timestep, "substeps": model_cfg.physics.substeps,
              "rollouts": args.rollouts, "duration": args.duration, "noise": "default",
              "policies": rows, "all_agree": all(r["agree_within_ci95"] for r in rows), "machine": machine()}
    write_json(args.out, result)
    print(f"wrote {args.out}")
    return result


if __name__ == "__main__":
    main()
