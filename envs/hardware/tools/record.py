"""Frames of a simulated rollout in the mocap replay format (how tests/data/hardware was made).

    python -m envs.hardware.tools.record OUT.jsonl [--seed S --rate 120 --duration 2 --occlude 0.5 0.7 --drop-ball 1]
"""

from __future__ import annotations

import argparse

from envs.hardware.tracking import Track, subsample, write_replay


def main(argv=None) -> None:
    rec = ap = argparse.ArgumentParser(prog="python -m envs.hardware.tools.record",
                                      description="frames of a simulated rollout, in the replay format")
    rec.add_argument("out")
    rec.add_argument("--seed", type=int, default=0)
    rec.add_argument("--rate", type=float, default=120.0)
    rec.add_argument("--duration", type=float, default=2.0)
    rec.add_argument("--policy", default="hand_tuned")
    rec.add_argument("--drop-ball", type=int, default=0, help="1 or 2: leave that ball untracked throughout")
    rec.add_argument("--occlude", type=float, nargs=2, default=None, metavar=("FROM", "TO"),
                     help="both balls untracked between these times (s)")
    a = ap.parse_args(argv)
    from envs.config import task_config
    from envs.hardware.backends.sim import SimBackend
    from envs.hardware.safety import SafetyChecker
    from envs.policies import named

    backend = SimBackend(task_cfg=task_config(noise="default", time_limit=a.duration))
    traj = SafetyChecker().check_rollout(named(a.policy).numpy(), a.duration)
    backend.set_measured(traj.q[0])
    meas = backend.execute(traj, a.seed, a.duration, early_stop=False)
    tr = subsample(Track.from_dict(meas["mocap"]), a.rate, start_frame=1000)
    tr.t = tr.t + 12.5  # a mocap clock that did not start with the trajectory
    if a.drop_ball:
        tr.valid[:, a.drop_ball - 1] = False
    if a.occlude:
        tr.valid[(tr.t - 12.5 >= a.occlude[0]) & (tr.t - 12.5 <= a.occlude[1])] = False
    write_replay(a.out, tr)
    print(f"wrote {tr.t.size} frames to {a.out} (simulated {a.policy}, seed {a.seed}, {a.rate} Hz, "
          f"clock offset 12.5 s; sim duration {meas['metrics']['sim_duration']:.3f} s)")


if __name__ == "__main__":
    main()
