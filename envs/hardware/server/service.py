"""The server's rollout service: requests, the store, retries, de-duplication, state.

It runs on the request loop's thread and never blocks it on a long computation: safety checks
go to the executor's checker thread, motions to its worker. Everything that the request loop
and those threads share (the running job, the state, the retry cache, the link) is behind one
lock.

Bounds (PROTOCOL.md section 4):
    final replies   aborted / rejected-at-start / failed outcomes kept for retries: at most
                    `final_reply_max` entries (the oldest dropped) and `final_reply_ttl` s each
    status          from the store's counters, kept by each event (never a re-read of the file)
    validates       at most `validate_queue_max` queued or running, `validate_per_client` of one
                    client (its CURVE key, or its connection): more are answered busy
    journal lines   that any client can cause cheaply (refused keys, idle aborts, replays):
                    rate-limited per kind (EventLimiter)
    operator marks  at most `operator_reasons_max` reasons per rollout; with CURVE only from the
                    client that ran it or an operator key
"""

from __future__ import annotations

import logging
import threading
import time
from collections import OrderedDict
from dataclasses import dataclass, field

import numpy as np

from envs.hardware import protocol as P
from envs.hardware.safety import Rejection
from envs.hardware.server.journal import IntegrityError

log = logging.getLogger("envs.hardware.server")


class FinalReplies:
    """The retry cache of outcomes that are not stored: bounded by count and by age."""

    def __init__(self, max_entries: int = 1000, ttl: float = 300.0, clock=time.monotonic):
        if not (isinstance(max_entries, int) and max_entries >= 1):
            raise ValueError(f"final_reply_max must be an integer >= 1, got {max_entries!r}")
        if not ttl > 0:
            raise ValueError(f"final_reply_ttl must be > 0 s, got {ttl!r}")
        self.max_entries, self.ttl, self.clock = max_entries, float(ttl), clock
        self._d: OrderedDict[str, tuple[float, str | None, dict]] = OrderedDict()

    def _expire(self) -> None:
        now = self.clock()
        while self._d:
            k, (t, _, _) = next(iter(self._d.items()))
            if now - t < self.ttl:
                break
            self._d.popitem(last=False)

    def put(self, key: str, digest: str | None, reply: dict) -> None:
        self._d.pop(key, None)
        self._d[key] = (self.clock(), digest, reply)
        self._expire()
        while len(self._d) > self.max_entries:
            self._d.popitem(last=False)

    def get(self, key: str, digest: str | None) -> dict | None:
        self._expire()
        hit = self._d.get(key)
        return hit[2] if hit is not None and hit[1] == digest else None

    def __len__(self) -> int:
        return len(self._d)


@dataclass
class Job:
    kind: str  # "execute" | "go_home"
    key: str
    digest: str | None
    waiters: list = field(default_factory=list)  # (envelope, request id)
    seed: int | None = None
    time_limit: float | None = None
    traj: object = None
    aborted: bool = False
    peers: set = field(default_factory=set)  # open connections of its waiters (transport fds)
    tracked: bool = False  # some waiter's connection is known: the link is watched
    link_lost_since: float | None = None
    client: str | None = None  # the CURVE key of the client that sent it (None without CURVE)
    abort_logged: bool = False

    def join(self, envelope, req_id, peer) -> None:
        self.waiters.append((envelope, req_id))
        if peer is not None:
            self.peers.add(peer)
            self.tracked = True
            self.link_lost_since = None


def _error(req_id, code, message, field=None) -> dict:
    return P.reply(req_id, "error", error={"code": code, "field": field, "message": message})


class EventLimiter:
    """Journal lines that any client can cause cheaply (refused keys, aborts with nothing
    running, replays) pass a token bucket per kind: `burst` lines at once, then `rate` a
    second; the line that passes after a pause carries how many were left out (`suppressed`)."""

    def __init__(self, store, burst: int = 10, rate: float = 1.0, clock=time.monotonic):
        self.store, self.burst, self.rate, self.clock = store, burst, rate, clock
        self._b: dict[str, list] = {}  # kind: [tokens, last, suppressed]
        self._lock = threading.Lock()

    def event(self, kind: str, rid, **info) -> bool:
        with self._lock:
            now = self.clock()
            b = self._b.setdefault(kind, [float(self.burst), now, 0])
            b[0] = min(float(self.burst), b[0] + (now - b[1]) * self.rate)
            b[1] = now
            if b[0] < 1.0:
                b[2] += 1
                return False
            b[0] -= 1.0
            suppressed, b[2] = b[2], 0
        if suppressed:
            info["suppressed"] = suppressed
        self.store.event(kind, rid, **info)
        return True


class RolloutService:
    def __init__(self, store, executor, transport, backend, task, server_id: str,
                 final_reply_max: int = 1000, final_reply_ttl: float = 300.0, validate_queue_max: int = 16,
                 validate_per_client: int = 4, operator_reasons_max: int = 16):
        self.store, self.executor, self.transport, self.backend = store, executor, transport, backend
        self.task, self.server_id = task, server_id
        self.final = FinalReplies(final_reply_max, final_reply_ttl)
        for name, v in (("validate_queue_max", validate_queue_max), ("validate_per_client", validate_per_client),
                        ("operator_reasons_max", operator_reasons_max)):
            if not (isinstance(v, int) and not isinstance(v, bool) and v >= 1):
                raise ValueError(f"bounds.{name} must be an integer >= 1, got {v!r}")
        self.validate_queue_max, self.validate_per_client = validate_queue_max, validate_per_client
        self.operator_reasons_max = operator_reasons_max
        self._validating: dict = {}  # client (CURVE key or connection): validates queued or running
        self.limited = EventLimiter(store)
        self._lock = threading.Lock()
        self._state = {"state": "idle", "rollout_id": None}
        self.current: Job | None = None
        self.internal_errors = 0  # requests answered by a catch-all (a bug: the fuzz test wants 0)
        self._peer = None  # the connection of the request being handled (request thread only)
        self._client = None  # the CURVE key of that request (request thread only)
        executor.on_done = self._job_done
        executor.set_state = self.set_state
        if getattr(transport, "allow", None) is not None:
            transport.allow.on_revoked = self.on_allow_list

    # ------------------------------------------------------------------ shared state
    def set_state(self, state: str, rid: str | None) -> None:
        with self._lock:
            self._state = {"state": state, "rollout_id": rid}

    def state(self) -> dict:
        with self._lock:
            return dict(self._state)

    def on_disconnect(self, peer: int) -> None:
        """A connection closed: if it was the last one waiting for the running job, the link is lost."""
        with self._lock:
            cur = self.current
            if cur is None or peer not in cur.peers:
                return
            cur.peers.discard(peer)
            if not cur.peers and cur.link_lost_since is None:
                cur.link_lost_since = time.monotonic()
                log.warning("the link to the client of %s is down", cur.key)

    def on_allow_list(self, admitted: set[bytes]) -> None:
        """The allow-list changed: a motion run for a key that is no longer on it is aborted."""
        with self._lock:
            cur = self.current
            if cur is None or cur.client is None or cur.client.encode() in admitted:
                return
            cur.aborted = True
            self.executor.abort.set()
            key = cur.key
        log.warning("the key of the client running %s was removed from the allow-list: aborting it", key)
        self.store.event("abort_requested", key, by="revoked_key")

    def link_lost_for(self) -> float:
        with self._lock:
            cur = self.current
            since = None if cur is None else cur.link_lost_since
        return 0.0 if since is None else time.monotonic() - since

    def _job_done(self, job: Job, rep: dict) -> None:
        with self._lock:
            # outcomes that did not move for a reason of the server (its store, its controller)
            # are not cached: once the fault is gone the same id may run
            unmoved = rep["status"] == "error" and (rep.get("error") or {}).get("code") == "storage"
            if job.kind == "execute" and rep["status"] not in ("ok", "corrupted") and not unmoved:
                self.final.put(job.key, job.digest, rep)
            if self.current is job:
                self.current = None
            waiters = list(job.waiters)
        for envelope, req_id in waiters:
            self.transport.reply(envelope, {**rep, "id": req_id})

    # ------------------------------------------------------------------ requests
    def handle(self, body: bytes, envelope: list[bytes], peer: int | None = None,
               client: str | None = None) -> dict | None:
        """One request. peer: its connection (an fd) or None; client: the CURVE key that sent it
        (z85), or None without CURVE."""
        req_id = None
        self._client = client
        try:
            msg = P.unpack(body)
            req_id = msg.get("id") if type(msg.get("id")) is str and len(msg["id"]) <= 64 else None
            call, args = P.check_request(msg)
        except P.ProtocolError as e:
            code = "version" if e.field == "v" else ("malformed" if e.field in ("message", "array") else "schema")
            log.info("bad request: %s", str(e)[:300])
            return _error(req_id, code, str(e)[:1000], e.field)
        except Exception as e:  # noqa: BLE001 - a check that raised: answered, logged, serving on
            self.internal_errors += 1
            log.exception("internal error in the request checks")
            return _error(req_id, "internal", f"{type(e).__name__} in the request checks")
        try:
            self._peer = peer
            return getattr(self, f"_call_{call}")(envelope, req_id, args)
        except Exception as e:  # noqa: BLE001 - answered; the transport logs nothing more
            self.internal_errors += 1
            log.exception("internal error on %s", call)
            return _error(req_id, "internal", f"{type(e).__name__}: {e}"[:1000])

    def status(self) -> dict:
        return {"protocol_version": P.PROTOCOL_VERSION, "server_id": self.server_id,
                "q": self.backend.last_joints().tolist(), **self.state(), **self.backend.info(),
                "max_time_limit": self.task.max_time_limit, "reward_threshold": self.task.reward_threshold,
                "completed": self.store.completed_count(), "curve": self.transport.use_curve,
                "storage_fault": self.store.healthy(), "controller_fault": self.backend.health(),
                "replies_dropped": self.transport.replies_dropped,
                "replies_maybe_lost": self.transport.replies_maybe_lost, "over_budget": self.transport.over_budget,
                "watchdog_timeout": self.executor.wd.timeout, "link_timeout": self.executor.wd.link_timeout}

    def _call_status(self, envelope, req_id, args) -> dict:
        return P.reply(req_id, "ok", self.status())

    def _call_abort(self, envelope, req_id, args) -> dict:
        with self._lock:
            running = self._state.get("rollout_id")
            cur = self.current
            first = False
            if cur is not None:
                cur.aborted = True
                running = running or cur.key
                self.executor.abort.set()
                first, cur.abort_logged = not cur.abort_logged, True
        if first:  # one line per aborted job; aborts of nothing (or repeated) are rate-limited
            self.store.event("abort_requested", running)
        else:
            self.limited.event("abort_requested", running)
        return P.reply(req_id, "ok", {"aborting": running})

    def _time_limit(self, args) -> float:
        tl = args.get("time_limit")
        return self.task.max_time_limit if tl is None else float(tl)

    def _too_long(self, tl: float) -> Rejection | None:
        if tl > self.task.max_time_limit:
            return Rejection("schema", f"time_limit {tl} s is more than this server's {self.task.max_time_limit} s")
        return None

    def _call_validate(self, envelope, req_id, args) -> dict | None:
        tl = self._time_limit(args)
        r = self._too_long(tl)
        if r is not None:
            return P.reply(req_id, "rejected", error=r.to_dict())

        who = self._client or self._peer or bytes(envelope[0])
        with self._lock:
            mine, total = self._validating.get(who, 0), sum(self._validating.values())
            if mine >= self.validate_per_client or total >= self.validate_queue_max:
                limit = (f"{mine} of this client's validates are queued (at most {self.validate_per_client})"
                         if mine >= self.validate_per_client else
                         f"{total} validates are queued (at most {self.validate_queue_max})")
                return P.reply(req_id, "busy", error={"code": "busy", "field": None,
                                                      "message": f"{limit}: retry later"})
            self._validating[who] = mine + 1

        def done(traj, err):
            with self._lock:
                left = self._validating.get(who, 1) - 1
                if left > 0:
                    self._validating[who] = left
                else:
                    self._validating.pop(who, None)
            if isinstance(err, Rejection):
                rep = P.reply(req_id, "rejected", error=err.to_dict())
            elif err is not None:
                rep = _error(req_id, "internal", f"{type(err).__name__}: {err}"[:1000])
            else:
                move = self.executor.move_checker.start_mismatch(self.backend.last_joints(), traj) is not None
                rep = P.reply(req_id, "ok", {"report": traj.report, "n_steps": traj.n_steps, "move_to_start": move})
            self.transport.reply(envelope, rep)

        self.executor.check_async(args["params"], tl, done, validate=True)
        return None

    def _call_execute(self, envelope, req_id, args) -> dict | None:
        rid, seed, tl = args["rollout_id"], args["seed"], self._time_limit(args)
        params = args["params"]
        try:
            digest = P.params_digest(np.asarray(params, dtype=np.float64).reshape(-1), seed, tl)
        except (TypeError, ValueError, OverflowError):
            digest = None
        try:
            stored = self.store.get(rid)
        except IntegrityError as e:
            log.error("execute %s: %s; not executed again", rid, e)
            self.store.event("integrity_failed", rid, message=str(e)[:300])
            return _error(req_id, "integrity", f"{e}: the stored result of rollout id {rid} is not served, and the "
                          "id is never executed again", "args.rollout_id")
        except OSError as e:
            return _error(req_id, "storage", f"{e}; no motion is accepted until the store can be read")
        if stored is None and self.store.is_executed(rid):
            known = self.store.executed.get(rid)
            if known is not None and known != digest:
                return _error(req_id, "id_conflict", f"rollout id {rid} was executed with other params, seed or "
                              "time_limit", "args.rollout_id")
            return _error(req_id, "unstored", f"rollout id {rid} was executed here but its result is not available "
                          "(the store could not keep it); it is never executed again", "args.rollout_id")
        if stored is not None:
            if stored["result"].get("digest") != digest:
                return _error(req_id, "id_conflict", f"rollout id {rid} was executed with other params, seed or "
                              "time_limit", "args.rollout_id")
            log.info("execute %s: stored result returned, not executed again", rid)
            self.limited.event("replayed", rid)
            return P.reply(req_id, stored["status"], {**stored["result"], "replayed": True})
        with self._lock:
            fin = self.final.get(rid, digest)
            if fin is not None:
                log.info("execute %s: a retry after its %s outcome, not executed again", rid, fin["status"])
                return {**fin, "id": req_id}
            cur = self.current
            if cur is not None:
                if cur.kind == "execute" and cur.key == rid and cur.digest == digest:
                    cur.join(envelope, req_id, self._peer)  # a retry of the running rollout: answered when done
                    log.info("execute %s: already running, the retry will get its result", rid)
                    return None
                return P.reply(req_id, "busy", error={"code": "busy", "field": None,
                                                      "message": f"executing {cur.key}"})
            refused = self._motion_refused(req_id)
            if refused is not None:
                return refused
            r = self._too_long(tl)
            if r is not None:
                rej = r
            else:
                rej = None
                job = Job("execute", rid, digest, seed=seed, time_limit=tl, client=self._client)
                job.join(envelope, req_id, self._peer)
                self.current = job
                self.executor.abort.clear()
        if rej is not None:
            self.store.event("rejected", rid, **rej.to_dict())
            return P.reply(req_id, "rejected", error=rej.to_dict())
        self.executor.check_async(params, tl, lambda traj, err: self._checked(job, traj, err))
        return None

    def _checked(self, job: Job, traj, err) -> None:
        """On the checker thread: queue the checked trajectory, or answer the rejection."""
        if err is None:
            job.traj = traj
            self.executor.submit(job)
            return
        if isinstance(err, Rejection):
            self.store.event("rejected", job.key, **err.to_dict())
            log.info("execute %s rejected: %s", job.key, err)
            rep = P.reply(None, "rejected", error=err.to_dict())
        else:
            rep = _error(None, "internal", f"{type(err).__name__}: {err}"[:1000])
        with self._lock:
            if self.current is job:
                self.current = None
            waiters = list(job.waiters)
        for envelope, req_id in waiters:
            self.transport.reply(envelope, {**rep, "id": req_id})

    def _call_mark_corrupted(self, envelope, req_id, args) -> dict:
        rid = args["rollout_id"]
        if self.transport.use_curve:  # only the client that ran it, or an operator's key
            try:
                stored = self.store.get(rid)
            except (IntegrityError, OSError):
                stored = None  # answered below by mark_corrupted itself
            owner = None if stored is None else stored["result"].get("client_key")
            me = self._client
            operator = me is not None and self.transport.allow.is_operator(me.encode())
            if stored is not None and not operator and (me is None or me != owner):
                return _error(req_id, "refused", f"rollout {rid} was run by another client: only it, or an operator "
                              "key (curve.operators_dir), may mark it corrupted", "args.rollout_id")
        try:
            stored = self.store.mark_corrupted(rid, args["reason"], self.operator_reasons_max)
        except IntegrityError as e:
            return _error(req_id, "integrity", str(e), "args.rollout_id")
        except OSError as e:
            return _error(req_id, "storage", f"the mark could not be stored: {type(e).__name__}: {e}"[:1000])
        except ValueError as e:  # the bound on reasons
            return _error(req_id, "refused", str(e), "args.reason")
        if stored is None:
            return _error(req_id, "unknown_rollout", f"no stored result for rollout id {rid}: only an executed "
                          "rollout can be marked corrupted", "args.rollout_id")
        log.info("rollout %s marked corrupted by the operator: %s", rid, args["reason"])
        return P.reply(req_id, "ok", {"rollout_id": rid, "status": stored["status"],
                                      "reasons": stored["result"]["reasons"]})

    def _motion_refused(self, req_id) -> dict | None:
        """An error reply if the server may not start a motion now (its store or its controller
        is at fault), else None."""
        fault = self.store.healthy()
        if fault is not None:
            return _error(req_id, "storage", f"{fault}; no motion is accepted until the store can write again")
        fault = self.backend.health()
        if fault is not None:
            return _error(req_id, "backend", f"the controller is not available: {fault}; no motion is accepted "
                          "until it is back")
        return None

    def _call_go_home(self, envelope, req_id, args) -> dict | None:
        refused = self._motion_refused(req_id)
        if refused is not None:
            return refused
        with self._lock:
            if self.current is not None:
                return P.reply(req_id, "busy", error={"code": "busy", "field": None,
                                                      "message": f"executing {self.current.key}"})
            job = Job("go_home", "go_home", None)
            job.join(envelope, req_id, self._peer)
            self.current = job
            self.executor.abort.clear()
        self.executor.submit(job)
        return None
