"""`WamServer`, the robot-side server of the WAM protocol (spec: envs/hardware/PROTOCOL.md).

    python -m envs.hardware.server backend=sim            # the MuJoCo twin, loopback
    python -m envs.hardware.server backend=wam backend.controller=mylab.wam:Controller \\
        bind=tcp://10.0.0.5:5555 pub_bind=tcp://10.0.0.5:5556 \\
        curve.server_secret_file=keys/server.key_secret curve.clients_dir=keys/clients

It joins three parts: transport.py (sockets, CURVE, framing, heartbeat, link probes; a
catch-all around every message), service.py (requests, the store, retries, de-duplication,
the shared state) and executor.py (safety checks on their own threads, the backend on the
worker, the watchdog's supervisor). Every execute is checked by envs.hardware.safety before
anything moves, its result is on disk (journal.RolloutStore) before the reply is sent, and a
repeated rollout id returns the stored result unexecuted. Any exit of the server stops the arm
first (Executor.shutdown); a kill -9 or SIGSTOP is caught by the robot side's watchdog.
"""

from __future__ import annotations

import logging
import signal
import threading
import time
import uuid

import numpy as np

from envs.hardware import protocol as P
from envs.hardware.backends.base import Backend
from envs.hardware.safety import SafetyChecker
from envs.hardware.server.executor import Executor, Task, WatchdogConfig
from envs.hardware.server.journal import RolloutStore
from envs.hardware.server.service import RolloutService
from envs.hardware.server.transport import CurveConfig, Transport
from envs.hardware.tracking import TrackingConfig

log = logging.getLogger("envs.hardware.server")

__all__ = ["CurveConfig", "WamServer", "WatchdogConfig", "build_server", "main"]


def _task(backend: Backend, max_time_limit, reward_threshold) -> Task:
    """The one task config: the backend's. A caller's values must agree with it."""
    tc = backend.task_cfg
    task = Task(reward_threshold=float(tc.reward_threshold), max_time_limit=float(tc.time_limit))
    for name, given, have in (("reward_threshold", reward_threshold, task.reward_threshold),
                              ("max_time_limit", max_time_limit, task.max_time_limit)):
        if given is not None and abs(float(given) - have) > 1e-12:
            raise ValueError(f"{name} {given} differs from the backend's task config ({have}): the backend and "
                             "the server's scoring must use one task config")
    return task


class WamServer:
    """Serves one backend. `start()` runs it in background threads, `serve_forever()` in this one."""

    def __init__(self, backend: Backend, checker: SafetyChecker, store_dir, bind: str = "tcp://127.0.0.1:5555",
                 pub_bind: str | None = "tcp://127.0.0.1:5556", curve: CurveConfig | None = None,
                 home_q=None, max_time_limit: float | None = None, reward_threshold: float | None = None,
                 tracking_cfg: TrackingConfig | None = None, heartbeat_interval: float = 0.25,
                 watchdog: WatchdogConfig | None = None, final_reply_max: int = 1000,
                 final_reply_ttl: float = 300.0, refused_keys_max: int = 256, fallback_dir=None,
                 validate_queue_max: int = 16, validate_per_client: int = 4, operator_reasons_max: int = 16):
        self.backend, self.checker = backend, checker
        self.task = _task(backend, max_time_limit, reward_threshold)
        self.server_id = uuid.uuid4().hex[:12]
        self.transport = Transport(bind, pub_bind, curve, heartbeat_interval=heartbeat_interval,
                                   refused_keys_max=refused_keys_max, on_refused_event=self._refused_event)
        self.store = RolloutStore(store_dir, fallback_dir)
        home = np.asarray(home_q if home_q is not None else checker.policy_cfg.stroke_q0, dtype=np.float64)
        self.executor = Executor(backend, checker, self.task, self.store, self.server_id, home, tracking_cfg,
                                 watchdog)
        self.service = RolloutService(self.store, self.executor, self.transport, backend, self.task,
                                      self.server_id, final_reply_max, final_reply_ttl, validate_queue_max,
                                      validate_per_client, operator_reasons_max)
        self.executor.liveness = self._liveness
        self._stop = threading.Event()
        self._ready = threading.Event()
        self._done = threading.Event()
        self._thread: threading.Thread | None = None
        self.error: BaseException | None = None

    # the figures tests and tools read
    max_time_limit = property(lambda self: self.task.max_time_limit)
    reward_threshold = property(lambda self: self.task.reward_threshold)
    port = property(lambda self: self.transport.port)
    pub_port = property(lambda self: self.transport.pub_port)
    refused_keys = property(lambda self: self.transport.refused_keys)

    def _refused_event(self, key: str) -> None:
        self.service.limited.event("refused_client", None, client_key=key[:100])

    def _liveness(self) -> list[str]:
        out = []
        stalled = time.monotonic() - self.transport.last_loop
        if stalled > self.executor.wd.timeout:
            out.append(f"the request loop has not turned for {stalled:.3f} s")
        lost = self.service.link_lost_for()
        if lost > self.executor.wd.link_timeout:
            out.append(f"the link to the executing client is lost for {lost:.3f} s")
        return out

    def _heartbeat(self, seq: int) -> dict:
        try:
            q = self.backend.last_joints().tolist()
        except Exception:  # noqa: BLE001
            q = None
        return {"v": P.PROTOCOL_VERSION, "seq": seq, "time": time.time(), "server_id": self.server_id,
                "q": q, **self.service.state(), **self.backend.info(), "storage_fault": self.store.healthy(),
                "controller_fault": self.backend.health(),
                "max_time_limit": self.task.max_time_limit, "reward_threshold": self.task.reward_threshold,
                "watchdog_timeout": self.executor.wd.timeout}

    # ------------------------------------------------------------------ running
    def start(self) -> "WamServer":
        self._thread = threading.Thread(target=self._serve_quietly, name="wam-router", daemon=True)
        self._thread.start()
        if not self._ready.wait(30) or self.error is not None:
            raise RuntimeError(f"server did not start: {self.error!r}") from self.error
        return self

    def _serve_quietly(self) -> None:
        try:
            self.serve_forever()
        except BaseException as e:  # noqa: BLE001 - kept for start() and the tests
            self.error = e
            self._ready.set()

    def stop(self) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=60)

    def serve_forever(self) -> None:
        """Serve until stop(); on ANY exit (an error, KeyboardInterrupt, SIGTERM) the arm stops first."""
        try:
            self.transport.open()
            self.backend.measured_joints()  # a first measurement for status and heartbeat
            self.executor.start()
            log.info("WAM server %s (backend %s, protocol v%d) on %s, heartbeat on %s, CURVE %s, watchdog %s s",
                     self.server_id, self.backend.name, P.PROTOCOL_VERSION, self.transport.bind,
                     self.transport.pub_bind, "on" if self.transport.use_curve else "off (loopback)",
                     self.executor.wd.timeout)
            self._ready.set()
            self.transport.run(self.service.handle, self._heartbeat, self._stop, self.service.on_disconnect)
        finally:
            self.executor.shutdown("server exit")  # the arm stops before anything else ends
            for envelope, req_id in self._pending_waiters():
                self.transport.reply(envelope, P.reply(req_id, "error", error={
                    "code": "internal", "field": None, "message": "the server is shutting down"}))
            try:
                self.transport._flush()
            except Exception:  # noqa: BLE001
                pass
            try:
                self.transport.close()
            except Exception:  # noqa: BLE001
                pass
            self._done.set()

    def _pending_waiters(self) -> list:
        try:
            cur = self.service.current
            return [] if cur is None else list(cur.waiters)
        except Exception:  # noqa: BLE001
            return []


# ----------------------------------------------------------------------------- building from config
def build_server(cfg) -> WamServer:
    """A WamServer from the Hydra config (configs/server.yaml + configs/backend/*.yaml)."""
    from omegaconf import OmegaConf

    from envs.config import physics_configs, resolve_task_config
    from envs.hardware.backends.controller import load_controller
    from envs.hardware.backends.sim import SimBackend
    from envs.hardware.backends.wam import WamBackend, make_tracking
    from envs.hardware.safety import safety_config
    from envs.policy import PolicyConfig

    c = OmegaConf.to_container(cfg, resolve=True) if not isinstance(cfg, dict) else cfg
    b = dict(c["backend"])
    name = b.pop("name")
    # the physics version the twin simulates and the checker's model (the robot's own controller
    # has the same gains, limits and tick); `model` overrides its fields
    physics = c.get("physics", "v3")
    model_cfg, version_task = physics_configs(physics, model=c.get("model") or None)
    safety = safety_config(**(c.get("safety") or {}))
    checker = SafetyChecker(safety, model_cfg, PolicyConfig())
    curve = CurveConfig(**(c.get("curve") or {}))
    tracking = TrackingConfig(**(c.get("tracking_checks") or {}))
    wd = WatchdogConfig(**(c.get("watchdog") or {}))
    bounds = dict(c.get("bounds") or {})
    allowed = ("final_reply_max", "final_reply_ttl", "refused_keys_max", "validate_queue_max", "validate_per_client",
               "operator_reasons_max")
    kw = {k: bounds.pop(k) for k in allowed if k in bounds}
    if bounds:
        raise ValueError(f"unknown bounds fields {sorted(bounds)}; allowed: {', '.join(allowed)}")
    noise = b.pop("noise", "none")
    time_limit = float(b.pop("time_limit", 10.0))
    # the one task config: the backend stops and scores at this threshold, the server too
    task_cfg = resolve_task_config(version_task, noise, time_limit=time_limit,
                                   reward_threshold=c.get("reward_threshold", 0.6))
    if name == "sim":
        sim = dict(realtime_factor=float(b.pop("realtime_factor", 0.0)), mocap_rate=b.pop("mocap_rate", None),
                   initial_q=b.pop("initial_q", None), inject=b.pop("inject", None))
        process, trip_log = b.pop("process", False), b.pop("trip_log", None)
        call_timeout = float(b.pop("call_timeout", 1.0))
        if process:  # the twin's controller in its own process: its watchdog survives the server
            from envs.hardware.backends.twin_process import TwinProcess
            backend = TwinProcess(model_cfg, task_cfg, trip_log=trip_log, call_timeout=call_timeout, **sim)
        else:
            backend = SimBackend(model_cfg, task_cfg, trip_log=trip_log, **sim)
    elif name == "wam":
        controller = load_controller(b.pop("controller", None), **(b.pop("controller_args", None) or {}))
        backend = WamBackend(controller, make_tracking(b.pop("tracking", None)), model_cfg, task_cfg,
                             release_timeout=b.pop("release_timeout", 30.0), release_drop=b.pop("release_drop", 0.02),
                             call_timeout=float(b.pop("call_timeout", 1.0)))
    else:
        raise ValueError(f"backend.name must be sim or wam, got {name!r}")
    b.pop("tracking", None)
    if b:
        backend.close()
        raise ValueError(f"unknown backend fields {sorted(b)} for backend={name}")
    try:
        return WamServer(backend, checker, c["store_dir"], bind=c["bind"], pub_bind=c.get("pub_bind"), curve=curve,
                         fallback_dir=c.get("fallback_dir"),
                         home_q=c.get("home_q"), tracking_cfg=tracking, watchdog=wd,
                         heartbeat_interval=float(c.get("heartbeat_interval", 0.25)), **kw)
    except BaseException:
        backend.close()
        raise


def main() -> None:
    import os

    import hydra

    # everything the server creates (store, fallback, keys, logs, Hydra's run directory) is
    # private to its user, whatever umask it was started with; the store also sets its modes
    os.umask(0o077)

    @hydra.main(version_base="1.3", config_path="../../../configs", config_name="server")
    def _run(cfg) -> None:
        logging.basicConfig(level=getattr(logging, str(cfg.get("log_level", "INFO")).upper()),
                            format="%(asctime)s %(name)s %(levelname)s %(message)s")
        server = build_server(cfg)
        print(f"serving on {server.transport.bind} (store {cfg.store_dir})", flush=True)
        try:
            server.serve_forever()
        except KeyboardInterrupt:
            pass

    def _terminate(signum, frame):  # SIGTERM: the same orderly exit as Ctrl-C (the arm stops first)
        raise KeyboardInterrupt(f"signal {signum}")

    signal.signal(signal.SIGTERM, _terminate)
    _run()


if __name__ == "__main__":
    main()
