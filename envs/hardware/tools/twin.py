"""Measure the twin: env=wam against the sim backend over loopback vs the simulation env.

    python -m envs.hardware.tools.twin --rollouts 25 --time-limit 10 --noise default --out results/hardware/twin.json

Runs `--rollouts` exploration samples around expert_init (std 0.005) through
WamEpisodicEnv -> loopback ZeroMQ -> WamServer(SimBackend), and the same thetas and seeds
through JugglingEpisodicEnv; reports whether every metric is equal, and the wall time per
rollout of each path (the protocol's overhead: safety checks, logs, fsync, msgpack).
"""

from __future__ import annotations

import argparse
import os
import platform
import tempfile
import time
from pathlib import Path

import numpy as np
import torch
from tensordict import TensorDict

from envs.hardware.tools import write_result


def measure(rollouts: int, time_limit: float, noise: str, seed: int = 0, std: float = 0.005) -> dict:
    from envs.config import task_config
    from envs.episodic import JugglingEpisodicEnv
    from envs.hardware.backends.sim import SimBackend
    from envs.hardware.client.env import WamEpisodicEnv
    from envs.hardware.safety import SafetyChecker
    from envs.hardware.server.server import WamServer
    from envs.policies import expert_init
    from envs.policy import LOWER, UPPER

    rng = np.random.default_rng(seed)
    # exploration around expert_init, where learners start (also on the robot)
    th = np.clip(expert_init().numpy()[None] + std * rng.standard_normal((rollouts, 21)), LOWER, UPPER)
    action = TensorDict({"action": torch.as_tensor(th)}, [rollouts])
    with tempfile.TemporaryDirectory() as d:
        backend = SimBackend(task_cfg=task_config(noise=noise, time_limit=time_limit))
        srv = WamServer(backend, SafetyChecker(), Path(d) / "store", bind="tcp://127.0.0.1:*", pub_bind=None,
                        max_time_limit=time_limit).start()
        try:
            env = WamEpisodicEnv(rollouts, noise=noise, seed=seed, address=f"tcp://127.0.0.1:{srv.port}",
                                 time_limit=time_limit, operator="auto", journal_dir=str(Path(d) / "journal"))
            t0 = time.perf_counter()
            a = env.step(action)["next"]
            t_wam = time.perf_counter() - t0
            reply_bytes = sum(f.stat().st_size for f in (Path(d) / "store" / "rollouts").iterdir())
            env.close()
        finally:
            srv.stop()
    sim = JugglingEpisodicEnv(rollouts, noise=noise, seed=seed, time_limit=time_limit, num_threads=1)
    t0 = time.perf_counter()
    b = sim.step(action)["next"]
    t_sim = time.perf_counter() - t0
    sim.close()
    keys = ("duration", "catches", "peak_acc_g", "torque_limit_fraction", "clips", "seed")
    equal = {k: bool(torch.equal(a[k], b[k])) for k in keys}
    d = a["duration"].flatten().numpy()
    return {"rollouts": rollouts, "time_limit": time_limit, "noise": noise, "seed": seed, "std": std,
            "equal": equal, "all_equal": all(equal.values()),
            "max_abs_duration_difference": float((a["duration"] - b["duration"]).abs().max()),
            "mean_duration": float(d.mean()), "fraction_at_limit": float((d >= time_limit - 1e-9).mean()),
            "wall_seconds_per_rollout_wam": t_wam / rollouts, "wall_seconds_per_rollout_sim_1thread": t_sim / rollouts,
            "stored_reply_bytes_per_rollout": reply_bytes / rollouts}


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(prog="python -m envs.hardware.tools.twin", description=__doc__.splitlines()[0])
    ap.add_argument("--rollouts", type=int, default=25)
    ap.add_argument("--time-limit", type=float, default=10.0)
    ap.add_argument("--noise", default="default", choices=["none", "default"])
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--out", default=None)
    a = ap.parse_args(argv)
    if a.rollouts < 1 or not a.time_limit > 0:
        raise SystemExit("--rollouts must be >= 1 and --time-limit > 0")
    res = measure(a.rollouts, a.time_limit, a.noise, a.seed)
    import mujoco
    out = {"command": f"python -m envs.hardware.tools.twin --rollouts {a.rollouts} --time-limit {a.time_limit} "
                      f"--noise {a.noise} --seed {a.seed}",
           "machine": {"platform": platform.platform(), "cpu_count": os.cpu_count(), "mujoco": mujoco.__version__,
                       "torch": torch.__version__},
           **res}
    write_result(out, a.out)


if __name__ == "__main__":
    main()
