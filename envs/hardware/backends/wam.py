"""`WamBackend` (backend=wam): the real robot, through a lab's `WamController` and a ball tracker.

It hands the whole checked trajectory to the controller, every call with a deadline, and
refuses to run until a controller and a tracking source are configured.
"""

from __future__ import annotations

import concurrent.futures
import threading
import time

import mujoco
import numpy as np

from envs.config import ModelConfig, TaskConfig
from envs.hardware.backends.base import Aborted, Backend, ControllerLost, NotConfigured, ReleaseNotDetected
from envs.hardware.backends.controller import WamController, check_controller, load_controller
from envs.hardware.backends.metrics import metrics_from_logs
from envs.hardware.safety import CheckedTrajectory
from envs.hardware.tracking import FrameSource
from envs.model import Indices, build_model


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
