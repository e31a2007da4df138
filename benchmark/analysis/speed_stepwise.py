"""Throughput of the step-based env against raw MuJoCo stepping of the same work.

    python -m benchmark.analysis.speed_stepwise [--batch 32] [--control-hz 50] [--threads N] [--seconds 20]

writes results/speed_stepwise.json. `measure()` is what benchmark.analysis.speed calls.

Method: the env (`JugglingStepEnv`, TorchRL `step_and_maybe_reset`, so finished sub-envs are reset
as a collector does) runs blocks of control steps with a fixed action (zero residual around
hand_tuned by default: the realistic mix of juggling and drops). Every call's input states and
controls are recorded, and right after each block the same (states, controls) chunks are
replayed by a bare `mujoco.rollout.Rollout` with the same thread count: identical physics work,
no Python env around it. Env and raw blocks alternate, so load from other processes on the
machine hits both alike. Reported: simulated seconds per wall second of each, and their ratio.
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import mujoco
import numpy as np
import torch
from mujoco import rollout as mj_rollout

from benchmark.common import machine
from envs.simulate import default_num_threads
from envs.stepwise import JugglingStepEnv


def measure(batch: int = 32, control_hz: int = 50, num_threads: int | None = None, seconds: float = 20.0,
            mode: str = "residual", action: str = "zero", block_steps: int = 25, seed: int = 0) -> dict:
    """Step-env simulated s per wall s vs raw mujoco.rollout on the same chunks; `seconds` of wall time
    in all (about half in each)."""
    if action not in ("zero", "random"):
        raise ValueError(f"action must be 'zero' or 'random', got '{action}'")
    if not seconds > 0:
        raise ValueError(f"seconds must be > 0, got {seconds}")
    num_threads = default_num_threads() if num_threads is None else int(num_threads)
    env = JugglingStepEnv(batch, control_hz=control_hz, mode=mode, num_threads=num_threads, seed=seed)
    core = env.core
    gen = torch.Generator().manual_seed(seed)
    raw_runner = mj_rollout.Rollout(nthread=num_threads if num_threads > 1 else 0)
    datas = [mujoco.MjData(core.model) for _ in range(max(num_threads, 1))]
    models = [core.model] * batch
    n = core.nstep
    nstate = core.states.shape[1]
    out_s = np.empty((batch, n, nstate))
    out_sd = np.empty((batch, n, core.model.nsensordata))
    rec_states = np.empty((block_steps, batch, nstate))
    rec_ctrl = np.empty((block_steps, batch, n, core._ctrl.shape[2]))
    td = env.reset()
    env_wall = raw_wall = 0.0
    env_steps = raw_steps = 0
    episodes = 0
    t_end = time.perf_counter() + seconds
    while time.perf_counter() < t_end or env_steps == 0:
        # env block (recording its inputs costs two copies per step, counted against the env)
        t0 = time.perf_counter()
        for k in range(block_steps):
            if action == "zero":
                a = torch.zeros(batch, 4)
            else:
                a = torch.rand(batch, 4, generator=gen) * 2 - 1
            td["action"] = a
            rec_states[k] = core.states
            out, td = env.step_and_maybe_reset(td)
            rec_ctrl[k] = core._ctrl
            episodes += int(out["next", "done"].sum())
        env_wall += time.perf_counter() - t0
        env_steps += block_steps
        # raw block: the same chunks in bare mujoco.rollout
        t0 = time.perf_counter()
        for k in range(block_steps):
            raw_runner.rollout(models, datas, rec_states[k], rec_ctrl[k], nstep=n, skip_checks=True,
                               state=out_s, sensordata=out_sd)
        raw_wall += time.perf_counter() - t0
        raw_steps += block_steps
    env.close()
    raw_runner.close()
    sim_per_step = batch * n * core.dt
    env_rate = env_steps * sim_per_step / env_wall
    raw_rate = raw_steps * sim_per_step / raw_wall
    return {
        "batch": batch, "control_hz": control_hz, "num_threads": num_threads, "mode": mode, "action": action,
        "physics_steps_per_control_step": n, "control_steps": env_steps, "episodes_finished": episodes,
        "env_sim_seconds_per_wall_second": env_rate, "raw_sim_seconds_per_wall_second": raw_rate,
        "ratio": env_rate / raw_rate,
        "env_control_steps_per_second": env_steps * batch / env_wall,
        "env_wall_seconds": env_wall, "raw_wall_seconds": raw_wall,
        "target_ratio": 0.5,
    }


def main(argv=None) -> dict:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--batch", type=int, default=32)
    p.add_argument("--control-hz", type=int, default=50)
    p.add_argument("--threads", type=int, default=None)
    p.add_argument("--seconds", type=float, default=20.0)
    p.add_argument("--mode", default="residual", choices=["residual", "absolute"])
    p.add_argument("--action", default="zero", choices=["zero", "random"])
    p.add_argument("--out", default="results/speed_stepwise.json")
    args = p.parse_args(argv)
    import sys

    mach = machine()
    res = measure(args.batch, args.control_hz, args.threads, args.seconds, args.mode, args.action)
    doc = {"command": "python -m benchmark.analysis.speed_stepwise " + " ".join(sys.argv[1:] if argv is None else argv),
           "machine": mach, "stepwise": res}
    Path(args.out).parent.mkdir(parents=True, exist_ok=True)
    Path(args.out).write_text(json.dumps(doc, indent=1) + "\n")
    print(json.dumps(res, indent=1))
    return doc


if __name__ == "__main__":
    main()
