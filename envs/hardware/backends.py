"""Robot-side backends behind the server: the MuJoCo twin and the seam to the real WAM.

A backend executes only `CheckedTrajectory` objects (envs.hardware.safety) and verifies their
digest first, so what moves is exactly what was checked. Interface (what the server calls):

    measured_joints() -> [4]                    current joint positions (rad)
    move(traj, abort)                           a checked slow move (e.g. to the start)
    execute(traj, seed, time_limit, abort)      one rollout -> dict(logs, mocap, metrics)
    info() -> dict                              for the status reply and the heartbeat
    stop(reason)                                stop the arm now and hold it (any thread may call it)
    watchdog_arm(timeout) / watchdog_kick() / watchdog_disarm() / watchdog_tripped()
                                                the robot-side watchdog (PROTOCOL.md section 7)
    close()

`SimBackend` (backend=sim) runs envs.simulate's physics and initial state for the checked
control sequence; `WamBackend` (backend=wam) hands the whole sampled trajectory to a
`WamController` that a lab implements for its real-time loop (libbarrett, ROS, robcom), and
refuses to run until one is configured.
"""

from __future__ import annotations

import concurrent.futures
import importlib
import json
import os
import threading
import time

import mujoco
import numpy as np

from envs.config import ModelConfig, TaskConfig
from envs.hardware.safety import CheckedTrajectory
from envs.hardware.tracking import N_BALLS, FrameSource, Track, subsample
from envs.model import Indices, build_model
from envs.policy import PolicyConfig
from envs.physics_loop import (ChunkRunner, MetricAccumulator, RolloutCursor, count_catches, initial_in_funnel,
                               initial_state, noise_seed)
INJECTABLE = ("mocap_lost", "release_not_detected", "ball_count")


class Aborted(Exception):
    """The rollout was stopped by an abort request, the server's stop or the robot-side watchdog
    (the message says which: "abort", "watchdog: ...", "stop: ...")."""


class OperatorStopped(Aborted):
    """The operator at the robot stopped the rollout (a lab's controller raises it on its stop button)."""


class ControllerLost(Aborted):
    """The controller is frozen, dead or missed a call's deadline: the motion ends here (the
    server stops the arm, the robot side's watchdog holds it) and no motion starts until
    Backend.health() is None again."""


class ReleaseNotDetected(RuntimeError):
    """The launcher ball was not seen falling in time: the rollout did not start, nothing moved."""


class NotConfigured(RuntimeError):
    """The backend cannot run (fails closed): the message says what to configure."""


class _Box:
    """A value holder with the interface of multiprocessing.Value (`.value`), for in-process use."""

    def __init__(self, value):
        self.value = value


class Watchdog:
    """The robot-side watchdog's state: armed with a timeout, kicked by the server, expired when
    no kick came within the timeout. The clock is time.monotonic (CLOCK_MONOTONIC, one clock for
    every process of the machine), so the boxes may be shared memory read by another process."""

    def __init__(self, last_kick=None, timeout=None):
        self.last_kick = last_kick if last_kick is not None else _Box(0.0)
        self.timeout = timeout if timeout is not None else _Box(0.0)  # 0: disarmed

    def arm(self, timeout: float) -> None:
        if not (isinstance(timeout, (int, float)) and 0 < timeout < 3600):
            raise ValueError(f"watchdog timeout must be in (0, 3600) s, got {timeout!r}")
        self.last_kick.value = time.monotonic()
        self.timeout.value = float(timeout)

    def kick(self) -> None:
        self.last_kick.value = time.monotonic()

    def disarm(self) -> None:
        self.timeout.value = 0.0

    def expired(self) -> str | None:
        timeout = self.timeout.value
        if timeout <= 0:
            return None
        age = time.monotonic() - self.last_kick.value
        return f"no kick for {age:.3f} s (timeout {timeout} s)" if age > timeout else None


class StopSignal:
    """What a control loop checks between chunks and while it paces (the `abort` it is given):
    an abort request, a stop by the server, or an expired watchdog. `reason` says which."""

    def __init__(self, abort=None, watchdog: Watchdog | None = None, stop_reason=None, on_check=None):
        self.abort, self.watchdog, self.stop_reason, self.on_check = abort, watchdog, stop_reason, on_check
        self.reason: str | None = None

    def is_set(self) -> bool:
        if self.on_check is not None:
            self.on_check()
        if self.reason is None:
            expired = self.watchdog.expired() if self.watchdog is not None else None
            stop = self.stop_reason.value if self.stop_reason is not None else None
            if expired:
                self.reason = f"watchdog: {expired}"
            elif stop:
                self.reason = f"stop: {stop}"
            elif self.abort is not None and self.abort.is_set():
                self.reason = "abort"
        return self.reason is not None

    def wait(self, seconds: float, slice_s: float = 0.005) -> bool:
        """Sleep up to `seconds`, checking every `slice_s` s; True as soon as it is set."""
        end = time.monotonic() + seconds
        while not self.is_set():
            left = end - time.monotonic()
            if left <= 0:
                return False
            time.sleep(min(slice_s, left))
        return True


class Backend:
    name = "base"
    pace = 1.0  # wall seconds per trajectory second (the executor's deadline); the sim twin: its realtime_factor
    start_wait = 0.0  # s a rollout may wait before the arm moves (the WAM: the release), also in the deadline

    def stop(self, reason: str) -> None:
        """Stop the arm now and hold it; the running move or rollout raises Aborted. Held until
        the next watchdog_arm(). Called by the executor on any exit and by its watchdog."""
        raise NotImplementedError

    def watchdog_arm(self, timeout: float) -> None:
        """From now on the robot side stops and holds the arm if no kick comes within `timeout` s.
        Also releases a hold left by an earlier stop or trip."""
        raise NotImplementedError

    def watchdog_kick(self) -> None:
        raise NotImplementedError

    def watchdog_disarm(self) -> None:
        raise NotImplementedError

    def watchdog_tripped(self) -> str | None:
        """Why the robot side stopped the arm since the last arm (None: it did not)."""
        return None

    def health(self) -> str | None:
        """None while the controller is alive and answers in time; else why not (frozen, dead,
        a call past its deadline). Cheap and non-blocking: status and the heartbeat read it."""
        return None

    def measured_joints(self) -> np.ndarray:
        raise NotImplementedError

    def move(self, traj: CheckedTrajectory, abort: threading.Event) -> None:
        raise NotImplementedError

    def execute(self, traj: CheckedTrajectory, seed: int | None, time_limit: float,
                abort: threading.Event) -> dict:
        raise NotImplementedError

    def last_joints(self) -> np.ndarray:
        """The joints as last measured, for status and heartbeat (must not call the robot while it moves)."""
        return self.measured_joints()

    def info(self) -> dict:
        return {"backend": self.name}

    def close(self) -> None:
        pass


class LocalWatchdogBackend(Backend):
    """The stop and watchdog hooks of a backend whose robot side is a `Watchdog` held here
    (`self.watchdog`), with the stop request in a text box (`self._stop_reason`, `.value`) and the
    watchdog's trip in `self._tripped`: the sim twin, in this process and in a child process."""

    def watchdog_arm(self, timeout: float) -> None:
        self._stop_reason.value = ""
        self._tripped = None
        self._on_arm()
        self.watchdog.arm(timeout)

    def _on_arm(self) -> None:
        """What a subclass does beside clearing the stop and the trip when armed."""

    def watchdog_kick(self) -> None:
        self.watchdog.kick()

    def watchdog_disarm(self) -> None:
        self.watchdog.disarm()

    def watchdog_tripped(self) -> str | None:
        return self._tripped

    def stop(self, reason: str) -> None:
        self._stop_reason.value = str(reason)[:200] or "stop"


# ----------------------------------------------------------------------------- the twin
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
    watchdog) after every chunk and every 5 ms while it paces; a stop is recorded in `stops`
    (and as a JSON line in `trip_log`, if set) with the arm's joints, and the arm holds until
    the next watchdog_arm(). In this process the watchdog cannot outlive the server: for that
    the twin runs in its own process (envs.hardware.twin_process.TwinProcess).

    `inject`: test faults, a list of
    {"seed": S, "reason": one of INJECTABLE, "times": k}: the first k executions of that seed
    get mocap frames that the server's automatic checks flag.
    """

    name = "sim"

    def __init__(self, model_cfg: ModelConfig | None = None, task_cfg: TaskConfig | None = None,
                 policy_cfg: PolicyConfig | None = None, realtime_factor: float = 0.0,
                 mocap_rate: float | None = None, initial_q=None, inject=None,
                 chunk_seconds: float = 0.5, trip_log: str | None = None, watchdog: Watchdog | None = None,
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


# ----------------------------------------------------------------------------- the real WAM
class WamController:
    """The seam a lab implements: its real-time controller for the 4-DoF WAM.

    The server calls these from one thread, one at a time. Implement them on top of libbarrett
    (systems::Ramp + a trajectory input at 500 Hz), a ROS controller (a JointTrajectory with a
    point per 2 ms) or robcom; then set `backend.controller=your_module:YourController`.
    """

    def joint_positions(self) -> np.ndarray:
        """The measured joint positions [4] (rad), now."""
        raise NotImplementedError

    def run(self, ctrl: np.ndarray, dt: float, abort: threading.Event, on_start) -> dict:
        """Execute the whole sampled trajectory: ctrl [n, 8] = (q_ref, qd_ref) per 2 ms tick,
        with the lab's PD + gravity compensation (envs.config.ControllerConfig). Call
        `on_start()` at the first tick (the server reads the mocap clock there). Stop at once
        (hold position) when `abort` is set and return what was measured. Returns
        {"t": [m] s since the first tick, "q": [m, 4], "qd": [m, 4], "tau": [m, 4]}."""
        raise NotImplementedError

    def stop(self) -> None:
        """Hold the current position (called on abort, on errors, by the watchdog and before the
        server exits). Must be safe to call from any thread, also while run() is running."""
        raise NotImplementedError

    # The robot-side watchdog (PROTOCOL.md section 7), enforced by the lab's real-time loop, NOT
    # by the server's Python process: if no kick arrives within the armed timeout (the server
    # was killed, frozen, or stopped kicking because its worker or the client's link failed),
    # the controller stops the arm and holds it until the next watchdog_arm(). ur_rtde's
    # setWatchdog/kickWatchdog and Polymetis's fall-back controller work so.
    def watchdog_arm(self, timeout: float) -> None:
        """Start enforcing: stop and hold if no kick within `timeout` s. Clears an earlier trip."""
        raise NotImplementedError

    def watchdog_kick(self) -> None:
        """The server is alive and every check holds (called every timeout / 4 while armed)."""
        raise NotImplementedError

    def watchdog_disarm(self) -> None:
        """The motion ended normally; stop enforcing (the arm holds at rest)."""
        raise NotImplementedError

    def watchdog_tripped(self) -> str | None:
        """Why the watchdog stopped the arm since the last arm, or None."""
        raise NotImplementedError


WATCHDOG_HOOKS = ("stop", "watchdog_arm", "watchdog_kick", "watchdog_disarm", "watchdog_tripped")


def load_controller(spec: str | None, **kwargs) -> WamController:
    if not spec:
        raise NotConfigured(
            "backend=wam has no real-time controller: implement envs.hardware.backends.WamController "
            "for your robot and set backend.controller=<module>:<Class> (see envs/hardware/PROTOCOL.md). "
            "Refusing to run.")
    if ":" not in spec:
        raise NotConfigured(f"backend.controller must be '<module>:<Class>', got '{spec}'")
    mod, cls = spec.split(":", 1)
    ctrl = getattr(importlib.import_module(mod), cls)(**kwargs)
    if not isinstance(ctrl, WamController):
        raise NotConfigured(f"{spec} is not a subclass of envs.hardware.backends.WamController")
    check_controller(ctrl)
    return ctrl


def check_controller(ctrl: WamController) -> None:
    """Fail closed: a controller without the stop and watchdog hooks may not drive the arm."""
    missing = [h for h in WATCHDOG_HOOKS if getattr(type(ctrl), h) is getattr(WamController, h)]
    if missing:
        raise NotConfigured(f"{type(ctrl).__name__} does not implement {missing} of WamController: the server "
                            "cannot stop the arm on a lost server or link without them (PROTOCOL.md section 7). "
                            "Refusing to run.")


class WamBackend(Backend):
    """The real robot: the lab's WamController for the arm, a FrameSource for the balls.

    With `release_timeout` set, a rollout starts when the mocap sees the launcher ball (ball 2)
    fall by `release_drop` ([thesis] 5.4: the detected release starts the episode); if it is
    not seen within `release_timeout` s the arm does not move and the attempt is corrupted
    (release_not_detected).
    """

    name = "wam"

    def __init__(self, controller: WamController | None, tracking: FrameSource | None,
                 model_cfg: ModelConfig | None = None, task_cfg: TaskConfig | None = None,
                 release_timeout: float | None = 30.0, release_drop: float = 0.02, call_timeout: float = 1.0):
        if controller is None:
            load_controller(None)
        if tracking is None:
            raise NotConfigured("backend=wam needs ball tracking: set backend.tracking.source to natnet "
                                "(OptiTrack) or replay. Refusing to run.")
        check_controller(controller)
        self.controller, self.tracking = controller, tracking
        self.model_cfg = model_cfg or ModelConfig()
        self.task_cfg = task_cfg or TaskConfig()
        self.model = build_model(self.model_cfg)
        self.ix = Indices(self.model)
        self._data = mujoco.MjData(self.model)
        self.executions = 0
        self.moves = 0
        if release_timeout is not None and not release_timeout > 0:
            raise ValueError(f"backend.release_timeout must be > 0 s or null, got {release_timeout}")
        self.release_timeout, self.release_drop = release_timeout, float(release_drop)
        self.start_wait = float(release_timeout or 0.0)
        if not 0 < call_timeout <= 60:
            raise ValueError(f"backend.call_timeout must be in (0, 60] s, got {call_timeout!r}")
        self.call_timeout = float(call_timeout)
        # every controller call runs on a lane thread with a deadline: run() on its own, stop()
        # on its own (it must work while run() runs), the watchdog hooks and queries on a third
        self._lanes = {k: concurrent.futures.ThreadPoolExecutor(1, thread_name_prefix=f"wam-ctrl-{k}")
                       for k in ("run", "stop", "hooks")}
        self._hung: dict[str, tuple[str, concurrent.futures.Future]] = {}
        self._hung_lock = threading.Lock()

    def health(self) -> str | None:
        with self._hung_lock:
            for lane, (name, fut) in list(self._hung.items()):
                if fut.done():  # the late call returned: the controller is back
                    del self._hung[lane]
            if self._hung:
                return "; ".join(f"controller.{name}() has not returned within its deadline"
                                 for name, _ in self._hung.values())
        return None

    def _guard(self, lane: str, name: str, fn, timeout: float | None = None, abort=None, budget=None,
               precheck: bool = True):
        """Run fn() on `lane` with a deadline: `timeout` (default call_timeout), or for run():
        `budget` s, and call_timeout after `abort` is set. A missed deadline: ControllerLost,
        and health() reports it until the call returns."""
        fault = self.health() if precheck else None
        if fault is not None:
            raise ControllerLost(f"controller unavailable: {fault}")
        fut = self._lanes[lane].submit(fn)
        t0, t_abort = time.monotonic(), None
        limit = self.call_timeout if timeout is None else timeout
        while True:
            try:
                return fut.result(0.005 if budget is not None else limit)
            except concurrent.futures.TimeoutError:
                pass
            now = time.monotonic()
            if budget is None:
                late = f"controller.{name}() did not return within {limit} s"
            elif abort is not None and abort.is_set():
                t_abort = t_abort or now
                late = (f"controller.{name}() did not return within {self.call_timeout} s of the stop"
                        if now - t_abort > self.call_timeout else None)
            else:
                late = f"controller.{name}() overran its {budget:.3f} s" if now - t0 > budget else None
            if late:
                with self._hung_lock:
                    self._hung[lane] = (name, fut)
                raise ControllerLost(late)

    def info(self) -> dict:
        return {"backend": self.name, "executions": self.executions, "moves": self.moves,
                "time_limit": self.task_cfg.time_limit, "reward_threshold": self.task_cfg.reward_threshold}

    def stop(self, reason: str) -> None:
        self._guard("stop", "stop", self.controller.stop, precheck=False)  # always tried

    def watchdog_arm(self, timeout: float) -> None:
        self._guard("hooks", "watchdog_arm", lambda: self.controller.watchdog_arm(timeout))

    def watchdog_kick(self) -> None:
        self._guard("hooks", "watchdog_kick", self.controller.watchdog_kick)

    def watchdog_disarm(self) -> None:
        self._guard("hooks", "watchdog_disarm", self.controller.watchdog_disarm)

    def watchdog_tripped(self) -> str | None:
        return self._guard("hooks", "watchdog_tripped", self.controller.watchdog_tripped)

    def close(self) -> None:
        for lane in self._lanes.values():
            lane.shutdown(wait=False, cancel_futures=True)

    def _wait_for_release(self, abort: threading.Event) -> None:
        if self.release_timeout is None:
            return
        deadline = time.monotonic() + self.release_timeout
        z0 = None
        while time.monotonic() < deadline:
            if abort.is_set():
                raise Aborted("aborted while waiting for the release")
            frame = self.tracking.latest()
            if frame is not None and frame[2][1]:
                z = float(frame[1][1, 2])
                z0 = z if z0 is None else max(z0, z)
                if z0 - z >= self.release_drop:
                    return
            else:
                time.sleep(0.001)
        raise ReleaseNotDetected(f"the launcher ball was not seen falling by {self.release_drop} m within "
                                 f"{self.release_timeout} s")

    def measured_joints(self) -> np.ndarray:
        q = np.asarray(self._guard("hooks", "joint_positions", self.controller.joint_positions), dtype=np.float64)
        if q.shape != (4,) or not np.all(np.isfinite(q)):
            raise RuntimeError(f"controller.joint_positions() returned {q!r}, not 4 finite numbers")
        self._q_last = q.copy()
        return q

    def last_joints(self) -> np.ndarray:
        q = getattr(self, "_q_last", None)
        return np.full(4, np.nan) if q is None else q.copy()

    def _run(self, traj: CheckedTrajectory, abort: threading.Event, on_start=lambda: None) -> dict:
        traj.verify()
        budget = traj.n_steps * traj.dt + self.call_timeout
        try:
            logs = self._guard("run", "run", lambda: self.controller.run(np.asarray(traj.ctrl), traj.dt, abort,
                                                                         on_start), abort=abort, budget=budget)
        except BaseException:
            self.stop("run failed")
            raise
        if abort.is_set():
            self.stop("abort")
            raise Aborted(getattr(abort, "reason", None) or "abort")
        tripped = self.watchdog_tripped()
        if tripped:
            raise Aborted(f"watchdog: {tripped}")
        return {k: np.asarray(logs[k], dtype=np.float64) for k in ("t", "q", "qd", "tau")}

    def move(self, traj: CheckedTrajectory, abort: threading.Event) -> None:
        self._run(traj, abort)
        self.moves += 1

    def execute(self, traj: CheckedTrajectory, seed, time_limit: float, abort: threading.Event) -> dict:
        t0 = []
        self.tracking.start()
        try:
            self._wait_for_release(abort)  # raises before anything moves
            logs = self._run(traj, abort, on_start=lambda: t0.append(self.tracking.now()))
        finally:
            track = self.tracking.stop()
        self.executions += 1
        if not t0:
            raise RuntimeError("controller.run() never called on_start(): cannot align the mocap clock")
        track = track.shifted(t0[0])
        return {"logs": logs, "mocap": track.to_dict(),
                "metrics": metrics_from_logs(logs, track, self.model, self.ix, self._data,
                                             self.model_cfg, self.task_cfg)}


def metrics_from_logs(logs: dict, track: Track, model, ix: Indices, data, model_cfg: ModelConfig,
                      task_cfg: TaskConfig) -> dict:
    """The env's metrics from measurements: funnel acceleration from the forward kinematics of
    the measured q (second differences), torque-limit fraction from tau, catches from the ball
    tracks relative to the funnel (the simulator's hysteresis, envs.config.TaskConfig)."""
    q, tau, t = logs["q"], logs["tau"], logs["t"]
    n = q.shape[0]
    funnel = np.zeros((n, 3))
    for k in range(n):
        data.qpos[ix.arm_qpos] = q[k]
        mujoco.mj_kinematics(model, data)
        funnel[k] = data.site_xpos[ix.funnel_site]
    dt = float(np.median(np.diff(t))) if n > 1 else float(model.opt.timestep)
    g = abs(model_cfg.physics.gravity)
    acc = np.zeros(1) if n < 3 else np.linalg.norm(np.diff(funnel, 2, axis=0), axis=1) / dt**2 / g
    lim = np.asarray(model_cfg.controller.torque_limit)
    at_lim = (np.abs(tau) >= lim * (1 - 1e-9)).any(axis=1) if n else np.zeros(0, bool)
    catches = 0
    if n and track.t.size:
        idx = np.clip(np.searchsorted(t, track.t), 0, n - 1)
        # the simulator's catch counter over the mocap frames (untracked frames change nothing)
        dist = np.linalg.norm(track.pos - funnel[idx][:, None, :], axis=2).T  # [balls, frames]
        caught, _ = count_catches(dist, track.valid.T, initial_in_funnel(1)[0],
                                  task_cfg.catch_distance, task_cfg.catch_leave_distance)
        catches = int(caught.sum())
    return {"catches": int(catches), "peak_acc_g": float(acc.max()),
            "torque_limit_fraction": float(at_lim.mean()) if n else 0.0}


def make_tracking(cfg: dict | None) -> FrameSource | None:
    cfg = dict(cfg or {})
    source = cfg.pop("source", None)
    if source in (None, "none"):
        return None
    if source == "natnet":
        from envs.hardware.tracking import NatNetSource
        return NatNetSource(**cfg)
    if source == "replay":
        from envs.hardware.tracking import ReplaySource
        return ReplaySource(cfg.pop("replay_file"), **cfg)
    raise ValueError(f"backend.tracking.source must be natnet, replay or none, got {source!r}")
