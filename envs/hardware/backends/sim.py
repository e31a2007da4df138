"""`SimBackend` (backend=sim): the MuJoCo twin behind the protocol, with test fault injection.

It runs envs.physics_loop's physics and initial state for the checked control sequence, with
the simulator's metrics; its stop and watchdog hooks are envs.hardware.backends.watchdog's.
"""

from __future__ import annotations

import json
import os
import threading
import time

import mujoco
import numpy as np

from envs.config import ModelConfig, TaskConfig
from envs.hardware.backends.base import Aborted
from envs.hardware.backends.watchdog import LocalWatchdogBackend, StopSignal, Watchdog, _Box
from envs.hardware.safety import CheckedTrajectory
from envs.hardware.tracking import N_BALLS, Track, subsample
from envs.model import Indices, build_model
from envs.policy import PolicyConfig
from envs.physics_loop import ChunkRunner, MetricAccumulator, RolloutCursor, initial_state, noise_seed

INJECTABLE = ("mocap_lost", "release_not_detected", "ball_count")


class SimBackend(LocalWatchdogBackend):
    """The MuJoCo twin: the same physics, initial state and metrics as envs.simulate.Simulator.

    For a checked trajectory of theta and a rollout seed it gives bit for bit the simulator's
    duration (tests/test_hardware.py): the physics starts from `envs.simulate.initial_state`
    (seed, the server's noise config) and steps the checked control array in MuJoCo's C rollout
    in chunks, stopping after the chunk in which a ball dropped, exactly as Simulator.rollout.

    mocap: the ball positions after every physics step, timestamps t_k = (k + 1) dt (a 500 Hz
    "mocap"), so the reward over mocap timestamps equals the simulator's duration. The real
    system's 120 Hz is available for dry runs with `mocap_rate` (its duration is reported as
    `duration_mocap`; it differs from the 500 Hz one by less than a frame).

    realtime_factor: 0 runs as fast as possible; 1 paces rollouts and moves to wall-clock time
    (as a robot takes), used by the fault tests.

    The watchdog hooks: the loop checks a `StopSignal` (the abort request, stop(), the
    watchdog) after every chunk and every 5 ms while it paces, so a chunk (`chunk_seconds`,
    0.05 s) is the most motion between two checks, and the time one chunk
    takes to compute is the most a check is late by; a stop is recorded in `stops`
    (and as a JSON line in `trip_log`, if set) with the arm's joints, and the arm holds until
    the next watchdog_arm(). In this process the watchdog cannot outlive the server: for that
    the twin runs in its own process (envs.hardware.backends.twin_process.TwinProcess).

    `inject`: test faults, a list of
    {"seed": S, "reason": one of INJECTABLE, "times": k}: the first k executions of that seed
    get mocap frames that the server's automatic checks flag.
    """

    name = "sim"

    def __init__(self, model_cfg: ModelConfig | None = None, task_cfg: TaskConfig | None = None,
                 policy_cfg: PolicyConfig | None = None, realtime_factor: float = 0.0,
                 mocap_rate: float | None = None, initial_q=None, inject=None,
                 chunk_seconds: float = 0.05, trip_log: str | None = None, watchdog: Watchdog | None = None,
                 stop_reason=None, on_check=None):
        self.model_cfg = model_cfg or ModelConfig()
        self.task_cfg = task_cfg or TaskConfig()
        self.policy_cfg = policy_cfg or PolicyConfig()
        if not realtime_factor >= 0:
            raise ValueError(f"backend.realtime_factor must be >= 0, got {realtime_factor}")
        if mocap_rate is not None and not mocap_rate > 0:
            raise ValueError(f"backend.mocap_rate must be > 0 Hz or null, got {mocap_rate}")
        self.realtime_factor = float(realtime_factor)
        self.mocap_rate = mocap_rate
        self.model = build_model(self.model_cfg)
        self.ix = Indices(self.model)
        self.dt = float(self.model.opt.timestep)
        self.chunk_steps = max(1, int(round(chunk_seconds / self.dt)))
        self._data = mujoco.MjData(self.model)
        self._scratch = mujoco.MjData(self.model)
        self._runner = ChunkRunner(self.model, self.chunk_steps)  # the simulator's chunk runner
        # The first start state computes (and caches) where ball 1 settles in the funnel, a
        # simulation of ~0.5 s wall time in which no watchdog check runs: done here, before the
        # twin is ready, so that every rollout's first check comes within one chunk of its start.
        initial_state(self.model, self._scratch, self.model_cfg, self.task_cfg, self.policy_cfg, None)
        q0 = self.policy_cfg.stroke_q0 if initial_q is None else initial_q
        self.q = np.asarray(q0, dtype=np.float64).copy()
        self.executions = 0  # rollouts run (the twin's arm moved)
        self.moves = 0
        self.inject = []
        for item in inject or []:
            item = dict(item)
            if item.get("reason") not in INJECTABLE:
                raise ValueError(f"backend.inject reason must be one of {INJECTABLE}, got {item.get('reason')!r}")
            self.inject.append({"seed": int(item["seed"]), "reason": item["reason"], "times": int(item.get("times", 1))})
        self._lock = threading.Lock()
        self.watchdog = watchdog or Watchdog()
        self._stop_reason = stop_reason if stop_reason is not None else _Box("")
        self._on_check = on_check
        self._tripped: str | None = None
        self.trip_log = trip_log
        self.stops: list[dict] = []  # every stop of the arm: reason, wall time, joints, sim time done
        self._sim_time = 0.0  # seconds of the running trajectory stepped so far

    @property
    def pace(self) -> float:
        return self.realtime_factor

    def record(self, event: str, reason: str) -> dict:
        rec = {"event": event, "reason": reason, "wall_time": time.time(), "monotonic": time.monotonic(),
               "q": self.measured_joints().tolist(), "sim_time": self._sim_time, "pid": os.getpid()}
        self.stops.append(rec)
        if self.trip_log:
            fd = os.open(self.trip_log, os.O_WRONLY | os.O_CREAT | os.O_APPEND, 0o600)  # private whatever the umask
            try:
                os.write(fd, (json.dumps(rec) + "\n").encode())
                os.fsync(fd)
            finally:
                os.close(fd)
        return rec

    def _signal(self, abort) -> StopSignal:
        """The loop's stop signal; refuses to start while a stop or trip holds the arm."""
        if self._tripped:
            raise Aborted(f"held: {self._tripped}")
        if self._stop_reason.value:
            raise Aborted(f"held: stop: {self._stop_reason.value}")
        return StopSignal(abort, self.watchdog, self._stop_reason, self._on_check)

    def info(self) -> dict:
        with self._lock:
            return {"backend": self.name, "executions": self.executions, "moves": self.moves,
                    "noise": {k: float(v) for k, v in vars(self.task_cfg.noise).items()},
                    "time_limit": self.task_cfg.time_limit, "reward_threshold": self.task_cfg.reward_threshold}

    def measured_joints(self) -> np.ndarray:
        with self._lock:
            return self.q.copy()

    def set_measured(self, q) -> None:
        with self._lock:
            self.q = np.asarray(q, dtype=np.float64).copy()

    def _pace(self, t_wall0: float, sim_seconds: float, abort) -> None:
        self._sim_time = sim_seconds
        if self.realtime_factor > 0:
            wait = t_wall0 + sim_seconds * self.realtime_factor - time.monotonic()
            if wait > 0:
                (abort.wait(wait) if abort is not None else time.sleep(wait))
        if abort is not None and abort.is_set():
            reason = getattr(abort, "reason", None) or "abort"
            if reason.startswith(("watchdog", "stop")):  # the arm stops here and holds
                if reason.startswith("watchdog"):
                    self._tripped = reason
                self.record("watchdog_stop" if reason.startswith("watchdog") else "stop", reason)
            raise Aborted(reason)

    def move(self, traj: CheckedTrajectory, abort: threading.Event | None = None) -> None:
        traj.verify()
        if traj.kind != "move":
            raise ValueError("move() takes a checked move trajectory")
        abort = self._signal(abort)
        t0 = time.monotonic()
        n = traj.n_steps
        for start in range(0, n, self.chunk_steps):
            stop = min(n, start + self.chunk_steps)
            self._pace(t0, stop * self.dt, abort)
            with self._lock:
                self.q = np.array(traj.q[stop - 1])
        with self._lock:
            self.moves += 1

    def execute(self, traj: CheckedTrajectory, seed: int | None, time_limit: float,
                abort: threading.Event | None = None, early_stop: bool = True) -> dict:
        traj.verify()
        if traj.kind != "rollout":
            raise ValueError("execute() takes a checked rollout trajectory")
        abort = self._signal(abort)
        model, ix, dt, lay = self.model, self.ix, self.dt, self.ix.state
        sub = self.model_cfg.physics.substeps
        if abs(traj.dt - dt * sub) > 1e-12:
            raise ValueError(f"the trajectory's tick {traj.dt} s is not this model's control period {dt * sub} s")
        state = initial_state(model, self._scratch, self.model_cfg, self.task_cfg, self.policy_cfg,
                              noise_seed(self.task_cfg, seed))
        n_steps = traj.n_steps * sub  # physics steps: each control tick held over `sub` of them
        cursor = RolloutCursor(state, model.nv, n_steps, self.task_cfg.reward_threshold, lay, early_stop)
        acc = MetricAccumulator(1, ix, self.model_cfg, self.task_cfg)
        q_log, qd_log, tau_log, ball_log = [], [], [], []
        t_wall0 = time.monotonic()
        with self._lock:
            self.executions += 1
        while cursor.going_on:
            m = min(self.chunk_steps, n_steps - cursor.start)
            ticks = np.arange(cursor.start, cursor.start + m) // sub
            ch = cursor.advance(self._runner, self._data, np.asarray(traj.ctrl)[ticks][None])
            q_log.append(lay.arm_positions(ch.states).copy())
            qd_log.append(lay.arm_velocities(ch.states).copy())
            tau_log.append(ch.sensordata[:, ix.s_tau].copy())
            # ball positions from the state after each step (sensors are evaluated before it)
            ball_log.append(lay.ball_positions(ch.states).copy())
            acc.update(np.array([0]), ch.sensordata[None], (np.arange(m) < ch.counted)[None])
            with self._lock:
                self.q = lay.arm_positions(ch.states[-1]).copy()
            self._pace(t_wall0, cursor.start * dt, abort)
        k_end = cursor.steps_juggled()
        steps = sum(len(x) for x in q_log)
        t = (np.arange(steps) + 1) * dt  # the time after each step: the mocap timestamps
        balls = np.concatenate(ball_log)
        mocap = Track(t, balls, np.ones((steps, N_BALLS), bool), np.arange(steps))
        self._inject_faults(seed, mocap)
        res = acc.result()
        metrics = {"sim_duration": float(k_end * dt), "catches": int(res["catches"][0]),
                   "peak_acc_g": float(res["peak_acc_g"][0]),
                   "torque_limit_fraction": float(res["torque_limit_fraction"][0])}
        out = {"logs": {"t": t, "q": np.concatenate(q_log), "qd": np.concatenate(qd_log),
                        "tau": np.concatenate(tau_log)},
               "mocap": mocap.to_dict(), "metrics": metrics}
        if self.mocap_rate:
            out["mocap_subsampled"] = subsample(mocap, self.mocap_rate).to_dict()
        return out

    def close(self) -> None:
        self._runner.close()

    def _inject_faults(self, seed, mocap: Track) -> None:
        for item in self.inject:
            if seed is not None and item["seed"] == int(seed) and item["times"] > 0:
                item["times"] -= 1
                t = mocap.t
                if item["reason"] == "mocap_lost":
                    mocap.valid[(t > 0.2) & (t < 0.4)] = False
                elif item["reason"] == "release_not_detected":
                    mocap.pos[t <= 0.35, 1] = mocap.pos[0, 1]  # the ball still hangs in the launcher
                elif item["reason"] == "ball_count":
                    mocap.valid[t <= 0.1, 0] = False
