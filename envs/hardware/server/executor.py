"""The server's executor: safety checks, the backend, and the server side of the watchdog.

Three threads, none of them the request loop:

    checker     samples and checks trajectories (validate, and execute before it is queued):
                a 130 s trajectory takes seconds, so abort and the heartbeat never wait for it
    worker      runs the jobs (execute, go_home) one at a time; only it moves the arm
    supervisor  while the arm moves, kicks the robot-side watchdog every timeout / 4 if the
                request loop turned within the timeout, the worker is inside its deadline
                (trajectory duration x pace + worker_grace) and the executing client's link
                was not lost for longer than link_timeout; otherwise it stops the arm
                (backend.stop) and kicks no more, so the robot side holds it stopped too

`shutdown()` stops the arm first, then ends the threads: whatever ends the server, the arm
stops before it. A kill -9 or SIGSTOP ends the kicks, and the robot side's own watchdog
stops the arm (the WamController's hooks; for the twin envs.hardware.backends.twin_process).
"""

from __future__ import annotations

import logging
import queue
import threading
import time
import traceback
from dataclasses import dataclass

import numpy as np

from envs.hardware import protocol as P
from envs.hardware.backends.base import Aborted, Backend, ControllerLost, OperatorStopped, ReleaseNotDetected
from envs.hardware.safety import Rejection, SafetyChecker
from envs.hardware.server.journal import StorageError
from envs.hardware.tracking import Track, TrackingConfig, corruption_reasons, juggling_duration

log = logging.getLogger("envs.hardware.server")


@dataclass(frozen=True)
class WatchdogConfig:
    """configs/server.yaml `watchdog`: times in seconds."""

    timeout: float = 0.5  # the robot side stops the arm when no kick came for this long
    link_timeout: float = 2.0  # the executing client's connection may be gone this long
    worker_grace: float = 5.0  # a motion may overrun its duration x pace by this much

    def __post_init__(self):
        for name in ("timeout", "link_timeout", "worker_grace"):
            v = getattr(self, name)
            if not (isinstance(v, (int, float)) and not isinstance(v, bool) and 0.01 <= v <= 3600):
                raise ValueError(f"watchdog.{name} must be a number of seconds in [0.01, 3600], got {v!r}")


@dataclass(frozen=True)
class Task:
    """The one task config of a server: its backend's reward threshold and time limit."""

    reward_threshold: float
    max_time_limit: float


class Executor:
    def __init__(self, backend: Backend, checker: SafetyChecker, task: Task, store, server_id: str,
                 home_q, tracking_cfg: TrackingConfig | None = None, watchdog: WatchdogConfig | None = None):
        self.backend, self.checker, self.task, self.store = backend, checker, task, store
        # the worker's own checker: SafetyChecker holds MjData scratch, one per thread
        self.move_checker = SafetyChecker(checker.cfg, checker.model_cfg, checker.policy_cfg)
        self.server_id, self.home_q = server_id, home_q
        self.tracking_cfg = tracking_cfg or TrackingConfig()
        self.wd = watchdog or WatchdogConfig()
        self.abort = threading.Event()
        self._jobs: queue.Queue = queue.Queue()
        self._checks: queue.Queue = queue.Queue()  # execute checks: never behind a validate
        self._validates: queue.Queue = queue.Queue()  # bounded by the service (per client and in all)
        self.validate_checker = SafetyChecker(checker.cfg, checker.model_cfg, checker.policy_cfg)
        self._stopping = threading.Event()
        self._armed = False
        self._deadline = float("inf")
        self._trip: str | None = None  # why the supervisor stopped the arm during this motion
        self.trips: list[str] = []
        self._threads: list[threading.Thread] = []
        self.liveness = lambda: []  # set by the server: a list of problems (request loop, link)
        self.on_done = None  # (job, reply) -> None, set by the service
        self.set_state = lambda state, rid: None

    def start(self) -> None:
        for name, fn in (("wam-checker", lambda: self._check_loop(self._checks, self.checker)),
                         ("wam-validator", lambda: self._check_loop(self._validates, self.validate_checker)),
                         ("wam-worker", self._work_loop),
                         ("wam-watchdog", self._supervise)):
            t = threading.Thread(target=fn, name=name, daemon=True)
            t.start()
            self._threads.append(t)

    # ------------------------------------------------------------------ the checker thread
    def check_async(self, params, time_limit: float, callback, validate: bool = False) -> None:
        """callback(traj, None) or callback(None, Rejection | Exception), on a checker thread:
        executes and validates each have their own, so an execute never waits for a validate."""
        (self._validates if validate else self._checks).put((params, time_limit, callback))

    def _check_loop(self, jobs: queue.Queue, checker: SafetyChecker) -> None:
        while True:
            item = jobs.get()
            if item is None:
                return
            params, tl, callback = item
            try:
                result = (checker.check_rollout(params, tl), None)
            except Rejection as r:
                result = (None, r)
            except Exception as e:  # noqa: BLE001 - reported as an internal error
                log.error("safety check failed: %s", traceback.format_exc())
                result = (None, e)
            try:
                callback(*result)
            except Exception:  # noqa: BLE001
                log.error("check callback failed: %s", traceback.format_exc())

    # ------------------------------------------------------------------ the worker
    def submit(self, job) -> None:
        self._jobs.put(job)

    def _work_loop(self) -> None:
        while True:
            job = self._jobs.get()
            if job is None:
                return
            try:
                rep = self._run_job(job)
            except BaseException:  # noqa: BLE001 - the worker never dies: the job is answered
                log.error("worker error (serving on): %s", traceback.format_exc())
                rep = P.reply(None, "error", error={"code": "internal", "field": None,
                                                    "message": "the worker failed on this job; the arm is stopped"})
                self._safe_stop("worker error")
            try:
                self.set_state("idle", None)
            except Exception:  # noqa: BLE001
                log.error("set_state failed: %s", traceback.format_exc())
            try:
                self.on_done(job, rep)
            except Exception:  # noqa: BLE001
                log.error("job completion failed: %s", traceback.format_exc())

    def _run_job(self, job) -> dict:
        try:
            if job.aborted or self._stopping.is_set():
                if job.kind == "execute":
                    self.store.event("aborted", job.key, during="queue")
                return P.reply(None, "aborted", {"rollout_id": job.key, "during": "queue", "by": "abort"})
            if job.kind == "go_home":
                return self._run_go_home()
            return self._run_execute(job)
        except StorageError as e:  # the started line could not be written: nothing moved
            log.error("execute %s refused, nothing moved: %s", job.key, e)
            return P.reply(None, "error", error={"code": "storage", "field": None,
                                                 "message": f"{e}; nothing moved, and no motion is accepted until "
                                                            "the store can write again"})
        except Exception as e:  # noqa: BLE001 - a backend failure is an error reply, the arm stopped
            log.error("backend failure: %s", traceback.format_exc())
            self._safe_stop(f"backend failure: {type(e).__name__}")
            if job.kind == "execute":
                self.store.event("failed", job.key, message=f"{type(e).__name__}: {e}"[:500])
            return P.reply(None, "error", error={"code": "backend", "field": None,
                                                 "message": f"{type(e).__name__}: {e}"[:1000]})

    def _safe_stop(self, reason: str) -> None:
        try:
            self.backend.stop(reason)
        except Exception:  # noqa: BLE001 - stopping must never raise past here
            log.error("backend.stop(%r) failed: %s", reason, traceback.format_exc())

    def budget(self, seconds: float, rollout: bool) -> float:
        """Wall seconds a motion of `seconds` trajectory time may take before the worker counts as stuck:
        duration x pace (at least 1) + worker_grace, + the wait for the release before a rollout."""
        wait = float(getattr(self.backend, "start_wait", 0.0) or 0.0) if rollout else 0.0
        return seconds * max(1.0, float(self.backend.pace)) + wait + self.wd.worker_grace

    def _motion(self, fn, seconds: float, rollout: bool = False):
        """Run one motion of `seconds` trajectory time with the watchdog armed."""
        self._trip = None
        self._deadline = time.monotonic() + self.budget(seconds, rollout)
        self.backend.watchdog_arm(self.wd.timeout)
        self._armed = True
        try:
            return fn()
        finally:
            self._armed = False
            self._deadline = float("inf")
            try:
                self.backend.watchdog_disarm()
            except Exception:  # noqa: BLE001
                log.error("watchdog_disarm failed: %s", traceback.format_exc())

    def _aborted_by(self, e: Exception) -> tuple[str, str]:
        msg = str(e)
        if isinstance(e, ControllerLost):
            self._safe_stop(f"controller lost: {msg}")  # the robot side's hold, whatever stopped kicking
            return "controller", msg
        if self._trip or "watchdog" in msg:
            return "watchdog", self._trip or msg
        if self._stopping.is_set():
            return "server_exit", msg
        return "abort", msg

    def _run_go_home(self) -> dict:
        try:
            move = self.move_checker.check_move(self.backend.measured_joints(), self.home_q)
        except Rejection as r:
            return P.reply(None, "rejected", error=r.to_dict())
        self.set_state("moving", "go_home")
        try:
            self._motion(lambda: self.backend.move(move, self.abort), move.n_steps * move.dt)
        except Aborted as e:
            by, why = self._aborted_by(e)
            return P.reply(None, "aborted", {"q": self.backend.measured_joints().tolist(), "by": by, "reason": why})
        return P.reply(None, "ok", {"q": self.backend.measured_joints().tolist()})

    def _run_execute(self, job) -> dict:
        rid, digest, traj, seed, tl = job.key, job.digest, job.traj, job.seed, job.time_limit
        store, checker = self.store, self.move_checker
        store.event("started", rid, required=True, digest=digest, seed=seed)  # on disk before anything moves
        moved = False
        q = self.backend.measured_joints()
        j = checker.start_mismatch(q, traj)
        if j is not None:
            try:
                if not checker.cfg.auto_move_to_start:
                    raise Rejection("start_state", f"measured joint {j} = {q[j]:.4f} rad, the trajectory starts at "
                                    f"{traj.q[0, j]:.4f} rad (tolerance {checker.cfg.start_tolerance} rad) and "
                                    "auto_move_to_start is off", joint=j, time=0.0)
                move = checker.check_move(q, traj.q[0])
            except Rejection as r:
                store.event("rejected", rid, **r.to_dict())
                return P.reply(None, "rejected", error=r.to_dict())
            self.set_state("moving", rid)
            try:
                self._motion(lambda: self.backend.move(move, self.abort), move.n_steps * move.dt)
            except Aborted as e:
                by, why = self._aborted_by(e)
                store.event("aborted", rid, during="move_to_start", by=by, reason=why)
                return P.reply(None, "aborted", {"rollout_id": rid, "during": "move_to_start", "by": by, "reason": why})
            moved = True
            q = self.backend.measured_joints()
            j = checker.start_mismatch(q, traj)
            if j is not None:
                r = Rejection("start_state", f"after the move to the start joint {j} is at {q[j]:.4f} rad, not "
                              f"{traj.q[0, j]:.4f} rad", joint=j, time=0.0)
                store.event("rejected", rid, **r.to_dict())
                return P.reply(None, "rejected", error=r.to_dict())
        self.set_state("executing", rid)
        t_wall = time.time()
        try:
            meas = self._motion(lambda: self.backend.execute(traj, seed, tl, self.abort), traj.n_steps * traj.dt,
                                rollout=True)
        except ReleaseNotDetected as e:
            # nothing moved: a corrupted attempt with no measurement, repeated by the client
            empty = {"t": np.zeros(0), "pos": np.zeros((0, 2, 3)), "valid": np.zeros((0, 2), bool),
                     "frame": np.zeros(0, np.int64)}
            meas = {"logs": {k: np.zeros((0, 4)) if k != "t" else np.zeros(0) for k in ("t", "q", "qd", "tau")},
                    "mocap": empty, "metrics": {"catches": 0, "peak_acc_g": 0.0, "torque_limit_fraction": 0.0},
                    "reasons": [f"release_not_detected: {e}"]}
        except OperatorStopped:
            store.event("aborted", rid, during="rollout", by="operator")
            return P.reply(None, "operator_abort", {"rollout_id": rid, "during": "rollout", "by": "operator"})
        except Aborted as e:
            by, why = self._aborted_by(e)
            store.event("aborted", rid, during="rollout", by=by, reason=why)
            return P.reply(None, "aborted", {"rollout_id": rid, "during": "rollout", "by": by, "reason": why})
        thr = self.task.reward_threshold
        track = Track.from_dict(meas["mocap"])
        duration = juggling_duration(track, thr, tl)
        reasons = meas.get("reasons") or corruption_reasons(track, duration, tl, self.tracking_cfg)
        status = "corrupted" if reasons else "ok"
        metrics = {**meas["metrics"], "duration": duration, "clips": 0}
        if "mocap_subsampled" in meas:
            metrics["duration_mocap"] = juggling_duration(Track.from_dict(meas["mocap_subsampled"]), thr, tl)
        result = {"rollout_id": rid, "digest": digest, "seed": seed, "time_limit": tl, "reward_threshold": thr,
                  "duration": duration, "metrics": metrics, "reasons": reasons, "logs": meas["logs"],
                  "mocap": meas["mocap"], "safety": traj.report, "moved_to_start": moved, "wall_time": t_wall,
                  "server_id": self.server_id, "backend": self.backend.name, "replayed": False, "stored": True,
                  "client_key": getattr(job, "client", None)}
        # on disk before the reply; if rollouts/ cannot take it, kept in memory and in the fallback
        # directory, the reply says so (stored: false, storage), and the id is executed for good
        rec = store.save_result(rid, {"status": status, "result": result})
        store.event("completed", rid, status=status, duration=duration, reasons=reasons, digest=digest,
                    stored=rec["stored"])
        log.info("execute %s: %s, %.3f s of juggling%s", rid, status, duration,
                 f" ({'; '.join(reasons)})" if reasons else "")
        return P.reply(None, status, result)

    # ------------------------------------------------------------------ the supervisor
    def problems(self) -> list[str]:
        out = []
        try:
            fault = self.backend.health()
        except Exception as e:  # noqa: BLE001 - an unknown state is a problem
            fault = f"controller health check failed: {type(e).__name__}"
        if fault:
            out.append(fault)
        if time.monotonic() > self._deadline:
            out.append(f"the worker missed its deadline (motion overran by more than {self.wd.worker_grace} s)")
        try:
            out += self.liveness()
        except Exception as e:  # noqa: BLE001 - an unknown state is a problem
            out.append(f"liveness check failed: {type(e).__name__}")
        return out

    def _supervise(self) -> None:
        period = self.wd.timeout / 4
        while not self._stopping.wait(period):
            if not self._armed:
                continue
            try:
                if self._trip is not None:
                    continue  # stopped: no more kicks, the robot side holds the arm
                problems = self.problems()
                if problems:
                    self._trip = "; ".join(problems)
                    self.trips.append(self._trip)
                    log.error("watchdog: stopping the arm: %s", self._trip)
                    self.abort.set()
                    self._safe_stop(f"watchdog: {self._trip}")
                    try:
                        self.store.event("watchdog_stop", None, reason=self._trip)
                    except Exception:  # noqa: BLE001
                        log.error("watchdog event not stored: %s", traceback.format_exc())
                else:
                    self.backend.watchdog_kick()
            except Exception:  # noqa: BLE001 - then no kick: the robot side stops the arm
                log.error("watchdog supervisor error: %s", traceback.format_exc())

    # ------------------------------------------------------------------ the end
    def shutdown(self, reason: str = "server exit", join_timeout: float = 30.0) -> None:
        """Stop the arm FIRST, then end the threads and close the backend."""
        self._stopping.set()
        self.abort.set()
        self._safe_stop(reason)
        self._jobs.put(None)
        self._checks.put(None)
        self._validates.put(None)
        for t in self._threads:
            t.join(timeout=join_timeout)
        try:
            self.backend.watchdog_disarm()
        except Exception:  # noqa: BLE001
            pass
        try:
            self.backend.close()
        except Exception:  # noqa: BLE001
            log.error("backend.close failed: %s", traceback.format_exc())
