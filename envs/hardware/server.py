"""The robot-side server of the WAM protocol (spec: envs/hardware/PROTOCOL.md).

    python -m envs.hardware.server backend=sim            # the MuJoCo twin, loopback
    python -m envs.hardware.server backend=wam backend.controller=mylab.wam:Controller \\
        bind=tcp://10.0.0.5:5555 pub_bind=tcp://10.0.0.5:5556 \\
        curve.server_secret_file=keys/server.key_secret curve.clients_dir=keys/clients

One ROUTER socket answers requests (status, validate, execute, go_home, abort); a worker
thread runs the long calls (execute, go_home) so that status and abort are answered while the
arm moves; a PUB socket sends a heartbeat with the server state. Every execute is checked by
envs.hardware.safety before anything moves, its result is on disk (journal.RolloutStore)
before the reply is sent, and a repeated rollout id returns the stored result unexecuted.
"""

from __future__ import annotations

import logging
import queue
import threading
import time
import traceback
import uuid
from dataclasses import dataclass

import numpy as np
import zmq

from envs.hardware import protocol as P
from envs.hardware.backends import Aborted, Backend, OperatorStopped, ReleaseNotDetected
from envs.hardware.journal import RolloutStore
from envs.hardware.keys import is_loopback, load_allow_list, load_secret
from envs.hardware.safety import Rejection, SafetyChecker
from envs.hardware.tracking import Track, TrackingConfig, corruption_reasons, juggling_duration

log = logging.getLogger("envs.hardware.server")


@dataclass
class CurveConfig:
    server_secret_file: str | None = None
    clients_dir: str | None = None
    required: bool = False  # also on loopback (tests; paranoid labs)


class _AllowList:
    """zmq.auth credentials provider: admits the listed client keys, logs every refusal."""

    def __init__(self, keys: set[bytes], on_refused):
        self.keys, self.on_refused = keys, on_refused

    def callback(self, domain, key: bytes) -> bool:
        if key in self.keys:
            return True
        self.on_refused(key)
        return False


class WamServer:
    """Serves one backend. `start()` runs it in background threads, `serve_forever()` in this one."""

    def __init__(self, backend: Backend, checker: SafetyChecker, store_dir, bind: str = "tcp://127.0.0.1:5555",
                 pub_bind: str | None = "tcp://127.0.0.1:5556", curve: CurveConfig | None = None,
                 home_q=None, max_time_limit: float | None = None, reward_threshold: float = 0.6,
                 tracking_cfg: TrackingConfig | None = None, heartbeat_interval: float = 0.25):
        self.backend, self.checker = backend, checker
        self.store = RolloutStore(store_dir)
        self.bind, self.pub_bind = bind, pub_bind
        self.curve = curve or CurveConfig()
        self.server_id = uuid.uuid4().hex[:12]
        self.home_q = np.asarray(home_q if home_q is not None else checker.policy_cfg.stroke_q0, dtype=np.float64)
        self.max_time_limit = float(max_time_limit or checker.cfg.max_duration)
        self.reward_threshold = float(reward_threshold)
        self.tracking_cfg = tracking_cfg or TrackingConfig()
        self.heartbeat_interval = heartbeat_interval
        self._use_curve = self._check_security()
        self._jobs: queue.Queue = queue.Queue()
        self._done: queue.Queue = queue.Queue()
        self._abort = threading.Event()
        self._stop = threading.Event()
        self._state = {"state": "idle", "rollout_id": None}
        self._state_lock = threading.Lock()
        self._current: dict | None = None  # the running job: {"key", "digest", "waiters"}
        self._threads: list[threading.Thread] = []
        self._ready = threading.Event()
        self.port = None
        self.pub_port = None
        self.refused_keys: list[str] = []
        # outcomes that are not stored (aborted, rejected at the start, backend failure): a retry of
        # the same id within `final_reply_ttl` s gets the same reply instead of running again
        self._final: dict[str, tuple[float, str | None, dict]] = {}
        self.final_reply_ttl = 300.0

    # ------------------------------------------------------------------ security
    def _check_security(self) -> bool:
        endpoints = [self.bind] + ([self.pub_bind] if self.pub_bind else [])
        open_bind = [e for e in endpoints if not is_loopback(e)]
        have = bool(self.curve.server_secret_file and self.curve.clients_dir)
        if (open_bind or self.curve.required) and not have:
            what = f"binding to {open_bind}" if open_bind else "curve.required=true"
            raise ValueError(f"{what} requires CURVE keys: set curve.server_secret_file (the server's "
                             ".key_secret) and curve.clients_dir (the allow-list of client public keys); "
                             "make them with python -m envs.hardware.keys")
        if have:
            self._server_keys = load_secret(self.curve.server_secret_file)
            self._allowed = load_allow_list(self.curve.clients_dir)
        return have

    def _refused(self, key: bytes) -> None:
        k = key.decode() if isinstance(key, bytes) else str(key)
        self.refused_keys.append(k)
        log.warning("refused client with unknown CURVE key %s", k)
        self.store.event("refused_client", None, client_key=k)

    def _secure(self, sock) -> None:
        if self._use_curve:
            sock.curve_server = True
            sock.curve_publickey, sock.curve_secretkey = self._server_keys

    # ------------------------------------------------------------------ running
    def start(self) -> "WamServer":
        t = threading.Thread(target=self.serve_forever, name="wam-router", daemon=True)
        t.start()
        self._threads.append(t)
        if not self._ready.wait(10):
            raise RuntimeError("server did not start")
        return self

    def stop(self) -> None:
        self._stop.set()
        self._abort.set()
        for t in self._threads:
            t.join(timeout=10)

    def serve_forever(self) -> None:
        ctx = zmq.Context()
        auth = None
        if self._use_curve:
            from zmq.auth.thread import ThreadAuthenticator
            auth = ThreadAuthenticator(ctx, log=logging.getLogger("envs.hardware.server.auth"))
            auth.start()
            auth.configure_curve_callback("*", credentials_provider=_AllowList(self._allowed, self._refused))
        router = ctx.socket(zmq.ROUTER)
        router.setsockopt(zmq.LINGER, 0)
        router.setsockopt(zmq.MAXMSGSIZE, P.MAX_MESSAGE_BYTES + 1024)
        self._secure(router)
        router.bind(self.bind)
        self.port = _port(router)
        pub = None
        if self.pub_bind:
            pub = ctx.socket(zmq.PUB)
            pub.setsockopt(zmq.LINGER, 0)
            self._secure(pub)
            pub.bind(self.pub_bind)
            self.pub_port = _port(pub)
        self.backend.measured_joints()  # a first measurement for status and heartbeat, before the worker runs
        worker = threading.Thread(target=self._worker, name="wam-worker", daemon=True)
        worker.start()
        log.info("WAM server %s (backend %s, protocol v%d) on %s, heartbeat on %s, CURVE %s",
                 self.server_id, self.backend.name, P.PROTOCOL_VERSION, self.bind, self.pub_bind,
                 "on" if self._use_curve else "off (loopback)")
        self._ready.set()
        poller = zmq.Poller()
        poller.register(router, zmq.POLLIN)
        last_beat, seq = 0.0, 0
        try:
            while not self._stop.is_set():
                events = dict(poller.poll(20))
                if router in events:
                    try:
                        frames = router.recv_multipart(zmq.NOBLOCK)
                    except zmq.Again:
                        frames = None
                    if frames:
                        self._handle(router, frames)
                while True:
                    try:
                        waiters, rep = self._done.get_nowait()
                    except queue.Empty:
                        break
                    for identity, req_id in waiters:
                        self._send(router, identity, {**rep, "id": req_id})
                if pub is not None and time.monotonic() - last_beat >= self.heartbeat_interval:
                    seq += 1
                    last_beat = time.monotonic()
                    pub.send_multipart([b"heartbeat", P.pack(self._heartbeat(seq))])
        finally:
            self._jobs.put(None)
            worker.join(timeout=30)
            router.close()
            if pub is not None:
                pub.close()
            if auth is not None:
                auth.stop()
            ctx.term()

    def _heartbeat(self, seq: int) -> dict:
        with self._state_lock:
            st = dict(self._state)
        try:
            q = self.backend.last_joints().tolist()
        except Exception:
            q = None
        return {"v": P.PROTOCOL_VERSION, "seq": seq, "time": time.time(), "server_id": self.server_id,
                "q": q, **st, **self.backend.info()}

    def _send(self, router, identity: bytes, msg: dict) -> None:
        try:
            router.send_multipart([identity, b"", P.pack(msg)], zmq.NOBLOCK)
        except zmq.ZMQError as e:  # the peer went away: its retry will get the stored result
            log.info("reply to a gone client dropped (%s)", e)

    # ------------------------------------------------------------------ requests
    def _handle(self, router, frames: list[bytes]) -> None:
        identity = frames[0]
        if len(frames) < 3 or frames[-2] != b"":
            # not a REQ envelope: answer in the same shape so a DEALER sees the error too
            self._send_raw(router, identity, P.reply(None, "error", error={
                "code": "malformed", "field": "envelope", "message": "expected [empty delimiter, message]"}))
            return
        req_id = None
        try:
            msg = P.unpack(frames[-1])
            req_id = msg.get("id") if isinstance(msg.get("id"), str) else None
            call, args = P.check_request(msg)
        except P.ProtocolError as e:
            code = "version" if e.field == "v" else ("malformed" if e.field in ("message", "array") else "schema")
            log.info("bad request: %s", e)
            self._send(router, identity, P.reply(req_id, "error", error={"code": code, "field": e.field,
                                                                          "message": str(e)}))
            return
        try:
            out = getattr(self, f"_call_{call}")(identity, req_id, args)
        except Exception as e:  # never let one request stop the server
            log.error("internal error on %s: %s", call, traceback.format_exc())
            out = P.reply(req_id, "error", error={"code": "internal", "message": f"{type(e).__name__}: {e}"})
        if out is not None:
            self._send(router, identity, out)

    def _send_raw(self, router, identity, msg) -> None:
        try:
            router.send_multipart([identity, P.pack(msg)], zmq.NOBLOCK)
        except zmq.ZMQError:
            pass

    def _call_status(self, identity, req_id, args) -> dict:
        with self._state_lock:
            st = dict(self._state)
        return P.reply(req_id, "ok", {"protocol_version": P.PROTOCOL_VERSION, "server_id": self.server_id,
                                      "q": self.backend.last_joints().tolist(), **st, **self.backend.info(),
                                      "max_time_limit": self.max_time_limit,
                                      "reward_threshold": self.reward_threshold,
                                      "completed": len(self.store.completed_ids()),
                                      "curve": self._use_curve})

    def _call_abort(self, identity, req_id, args) -> dict:
        with self._state_lock:
            running = self._state.get("rollout_id")
        if running is not None or self._current is not None:
            self._abort.set()
        self.store.event("abort_requested", running)
        return P.reply(req_id, "ok", {"aborting": running})

    def _time_limit(self, args) -> float:
        tl = args.get("time_limit")
        return self.max_time_limit if tl is None else float(tl)

    def _call_validate(self, identity, req_id, args) -> dict:
        tl = self._time_limit(args)
        try:
            if tl > self.max_time_limit:
                raise Rejection("schema", f"time_limit {tl} s is more than this server's {self.max_time_limit} s")
            traj = self.checker.check_rollout(args["params"], tl)
        except Rejection as r:
            return P.reply(req_id, "rejected", error=r.to_dict())
        q = self.backend.last_joints()
        move = self.checker.start_mismatch(q, traj) is not None
        return P.reply(req_id, "ok", {"report": traj.report, "n_steps": traj.n_steps, "move_to_start": move})

    def _call_execute(self, identity, req_id, args) -> dict | None:
        rid, seed, tl = args["rollout_id"], args["seed"], self._time_limit(args)
        params = args["params"]
        try:
            digest = P.params_digest(np.asarray(params, dtype=np.float64).reshape(-1), seed, tl)
        except (TypeError, ValueError):
            digest = None
        stored = self.store.get(rid)
        if stored is not None:
            if stored["result"].get("digest") != digest:
                return P.reply(req_id, "error", error={"code": "id_conflict", "field": "args.rollout_id",
                               "message": f"rollout id {rid} was executed with other params, seed or time_limit"})
            log.info("execute %s: stored result returned, not executed again", rid)
            self.store.event("replayed", rid)
            return P.reply(req_id, stored["status"], {**stored["result"], "replayed": True})
        fin = self._final.get(rid)
        if fin is not None and time.monotonic() - fin[0] < self.final_reply_ttl and fin[1] == digest:
            log.info("execute %s: a retry after its %s outcome, not executed again", rid, fin[2]["status"])
            return {**fin[2], "id": req_id}
        cur = self._current
        if cur is not None:
            if cur["key"] == rid and cur["digest"] == digest:
                cur["waiters"].append((identity, req_id))  # a retry of the running rollout: answered when done
                log.info("execute %s: already running, the retry will get its result", rid)
                return None
            return P.reply(req_id, "busy", error={"code": "busy", "message": f"executing {cur['key']}"})
        try:
            if tl > self.max_time_limit:
                raise Rejection("schema", f"time_limit {tl} s is more than this server's {self.max_time_limit} s")
            traj = self.checker.check_rollout(params, tl)
        except Rejection as r:
            self.store.event("rejected", rid, **r.to_dict())
            log.info("execute %s rejected: %s", rid, r)
            return P.reply(req_id, "rejected", error=r.to_dict())
        self._abort.clear()
        self._current = {"key": rid, "digest": digest, "waiters": [(identity, req_id)]}
        self._jobs.put(("execute", self._current, traj, seed, tl))
        return None

    def _call_mark_corrupted(self, identity, req_id, args) -> dict:
        rid = args["rollout_id"]
        stored = self.store.mark_corrupted(rid, args["reason"])
        if stored is None:
            return P.reply(req_id, "error", error={"code": "unknown_rollout", "field": "args.rollout_id",
                                                   "message": f"no stored result for rollout id {rid}: only an "
                                                              "executed rollout can be marked corrupted"})
        log.info("rollout %s marked corrupted by the operator: %s", rid, args["reason"])
        return P.reply(req_id, "ok", {"rollout_id": rid, "status": stored["status"],
                                      "reasons": stored["result"]["reasons"]})

    def _call_go_home(self, identity, req_id, args) -> dict | None:
        if self._current is not None:
            return P.reply(req_id, "busy", error={"code": "busy", "message": f"executing {self._current['key']}"})
        self._abort.clear()
        self._current = {"key": "go_home", "digest": None, "waiters": [(identity, req_id)]}
        self._jobs.put(("go_home", self._current, None, None, None))  # planned and checked by the worker
        return None

    # ------------------------------------------------------------------ the worker
    def _set_state(self, state: str, rid: str | None) -> None:
        with self._state_lock:
            self._state = {"state": state, "rollout_id": rid}

    def _worker(self) -> None:
        while True:
            job = self._jobs.get()
            if job is None:
                return
            kind, cur, traj, seed, tl = job
            try:
                rep = self._run_go_home(traj) if kind == "go_home" else self._run_execute(cur["key"], cur["digest"], traj, seed, tl)
            except Exception as e:
                log.error("backend failure: %s", traceback.format_exc())
                if kind == "execute":
                    self.store.event("failed", cur["key"], message=f"{type(e).__name__}: {e}")
                rep = P.reply(None, "error", error={"code": "backend", "message": f"{type(e).__name__}: {e}"})
            finally:
                self._set_state("idle", None)
            if kind == "execute" and rep["status"] not in ("ok", "corrupted"):
                self._final[cur["key"]] = (time.monotonic(), cur["digest"], rep)
            self._current = None
            self._done.put((cur["waiters"], rep))

    def _run_go_home(self, _unused) -> dict:
        # only the worker talks to the robot: measure, plan, check, move
        try:
            move = self.checker.check_move(self.backend.measured_joints(), self.home_q)
        except Rejection as r:
            return P.reply(None, "rejected", error=r.to_dict())
        self._set_state("moving", "go_home")
        try:
            self.backend.move(move, self._abort)
        except Aborted:
            return P.reply(None, "aborted", {"q": self.backend.measured_joints().tolist()})
        return P.reply(None, "ok", {"q": self.backend.measured_joints().tolist()})

    def _run_execute(self, rid: str, digest: str, traj, seed, tl) -> dict:
        store = self.store
        store.event("started", rid, digest=digest, seed=seed)
        moved = False
        q = self.backend.measured_joints()
        if self.checker.start_mismatch(q, traj) is not None:
            j = self.checker.start_mismatch(q, traj)
            try:
                if not self.checker.cfg.auto_move_to_start:
                    raise Rejection("start_state", f"measured joint {j} = {q[j]:.4f} rad, the trajectory starts at "
                                    f"{traj.q[0, j]:.4f} rad (tolerance {self.checker.cfg.start_tolerance} rad) and "
                                    "auto_move_to_start is off", joint=j, time=0.0)
                move = self.checker.check_move(q, traj.q[0])
            except Rejection as r:
                store.event("rejected", rid, **r.to_dict())
                return P.reply(None, "rejected", error=r.to_dict())
            self._set_state("moving", rid)
            try:
                self.backend.move(move, self._abort)
            except Aborted:
                store.event("aborted", rid, during="move_to_start")
                return P.reply(None, "aborted", {"rollout_id": rid, "during": "move_to_start"})
            moved = True
            q = self.backend.measured_joints()
            j = self.checker.start_mismatch(q, traj)
            if j is not None:
                r = Rejection("start_state", f"after the move to the start joint {j} is at {q[j]:.4f} rad, not "
                              f"{traj.q[0, j]:.4f} rad", joint=j, time=0.0)
                store.event("rejected", rid, **r.to_dict())
                return P.reply(None, "rejected", error=r.to_dict())
        self._set_state("executing", rid)
        t_wall = time.time()
        try:
            meas = self.backend.execute(traj, seed, tl, self._abort)
        except ReleaseNotDetected as e:
            # nothing moved: a corrupted attempt with no measurement, repeated by the client
            empty = {"t": np.zeros(0), "pos": np.zeros((0, 2, 3)), "valid": np.zeros((0, 2), bool),
                     "frame": np.zeros(0, np.int64)}
            meas = {"logs": {k: np.zeros((0, 4)) if k != "t" else np.zeros(0) for k in ("t", "q", "qd", "tau")},
                    "mocap": empty, "metrics": {"catches": 0, "peak_acc_g": 0.0, "torque_limit_fraction": 0.0},
                    "reasons": [f"release_not_detected: {e}"]}
        except OperatorStopped:
            store.event("aborted", rid, during="rollout", by="operator")
            return P.reply(None, "operator_abort", {"rollout_id": rid, "during": "rollout"})
        except Aborted:
            store.event("aborted", rid, during="rollout")
            return P.reply(None, "aborted", {"rollout_id": rid, "during": "rollout"})
        track = Track.from_dict(meas["mocap"])
        duration = juggling_duration(track, self.reward_threshold, tl)
        reasons = meas.get("reasons") or corruption_reasons(track, duration, tl, self.tracking_cfg)
        status = "corrupted" if reasons else "ok"
        metrics = {**meas["metrics"], "duration": duration, "clips": 0}
        if "mocap_subsampled" in meas:
            metrics["duration_mocap"] = juggling_duration(Track.from_dict(meas["mocap_subsampled"]),
                                                          self.reward_threshold, tl)
        result = {"rollout_id": rid, "digest": digest, "seed": seed, "time_limit": tl, "duration": duration,
                  "metrics": metrics, "reasons": reasons, "logs": meas["logs"], "mocap": meas["mocap"],
                  "safety": traj.report, "moved_to_start": moved, "wall_time": t_wall,
                  "server_id": self.server_id, "backend": self.backend.name, "replayed": False}
        store.put(rid, {"status": status, "result": result})  # on disk before the reply
        store.event("completed", rid, status=status, duration=duration, reasons=reasons)
        log.info("execute %s: %s, %.3f s of juggling%s", rid, status, duration,
                 f" ({'; '.join(reasons)})" if reasons else "")
        return P.reply(None, status, result)


def _port(sock) -> int | None:
    ep = sock.getsockopt(zmq.LAST_ENDPOINT).decode()
    try:
        return int(ep.rsplit(":", 1)[1])
    except (IndexError, ValueError):
        return None


# ----------------------------------------------------------------------------- building from config
def build_server(cfg) -> WamServer:
    """A WamServer from the Hydra config (configs/server.yaml + configs/backend/*.yaml)."""
    from omegaconf import OmegaConf

    from envs.config import model_config, task_config
    from envs.hardware.backends import SimBackend, WamBackend, load_controller, make_tracking
    from envs.hardware.safety import safety_config
    from envs.policy import PolicyConfig

    c = OmegaConf.to_container(cfg, resolve=True) if not isinstance(cfg, dict) else cfg
    b = dict(c["backend"])
    name = b.pop("name")
    model_cfg = model_config(**(c.get("model") or {}))
    safety = safety_config(**(c.get("safety") or {}))
    checker = SafetyChecker(safety, model_cfg, PolicyConfig())
    noise = b.pop("noise", "none")
    time_limit = float(b.pop("time_limit", 10.0))
    task_cfg = task_config(noise=noise, time_limit=time_limit)
    if name == "sim":
        backend = SimBackend(model_cfg, task_cfg, realtime_factor=float(b.pop("realtime_factor", 0.0)),
                             mocap_rate=b.pop("mocap_rate", None), initial_q=b.pop("initial_q", None),
                             inject=b.pop("inject", None))
    elif name == "wam":
        controller = load_controller(b.pop("controller", None), **(b.pop("controller_args", None) or {}))
        backend = WamBackend(controller, make_tracking(b.pop("tracking", None)), model_cfg, task_cfg,
                             release_timeout=b.pop("release_timeout", 30.0), release_drop=b.pop("release_drop", 0.02))
    else:
        raise ValueError(f"backend.name must be sim or wam, got {name!r}")
    b.pop("tracking", None)
    if b:
        raise ValueError(f"unknown backend fields {sorted(b)} for backend={name}")
    curve = CurveConfig(**(c.get("curve") or {}))
    tracking = TrackingConfig(**(c.get("tracking_checks") or {}))
    return WamServer(backend, checker, c["store_dir"], bind=c["bind"], pub_bind=c.get("pub_bind"), curve=curve,
                     home_q=c.get("home_q"), max_time_limit=time_limit,
                     reward_threshold=float(c.get("reward_threshold", 0.6)), tracking_cfg=tracking,
                     heartbeat_interval=float(c.get("heartbeat_interval", 0.25)))


def main() -> None:
    import hydra

    @hydra.main(version_base="1.3", config_path="../../configs", config_name="server")
    def _run(cfg) -> None:
        logging.basicConfig(level=getattr(logging, str(cfg.get("log_level", "INFO")).upper()),
                            format="%(asctime)s %(name)s %(levelname)s %(message)s")
        server = build_server(cfg)
        print(f"serving on port {server.bind} (store {cfg.store_dir})", flush=True)
        try:
            server.serve_forever()
        except KeyboardInterrupt:
            pass

    _run()


if __name__ == "__main__":
    main()
