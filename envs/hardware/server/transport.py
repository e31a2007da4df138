"""The server's transport: ZeroMQ sockets, CURVE, framing, the heartbeat, link probes.

One thread (the request loop) owns the sockets. It hands each request body to a handler and
sends what comes back; replies made on other threads go through `reply()` (a queue the loop
drains). Every message is handled inside a catch-all: whatever a handler raises becomes an
`error` / `internal` reply and a log line, never the end of the loop.

Framing: a request is `[identity, <envelope frames>, b"", body]` (REQ) or `[identity, body]`
(a DEALER without a delimiter); the reply repeats the request's envelope exactly, so both get
it. More than one body frame gets an `error` with `field: "envelope"`. The bounds on messages,
replies and refused keys: Transport.
"""

from __future__ import annotations

import logging
import queue
import threading
import time
import traceback
from collections import OrderedDict, deque
from dataclasses import dataclass

import zmq
from zmq.utils.monitor import parse_monitor_message

from envs.hardware import protocol as P
from envs.hardware.keys import allow_list_signature, is_loopback, load_allow_list, load_secret, parse_endpoint

log = logging.getLogger("envs.hardware.server")


class EscapeControls(logging.Filter):
    """Every record of the server's loggers on one line: control characters in the message
    escaped (protocol.escape_controls), each traceback line indented with '  | ' and escaped,
    so no client input can start a line that reads as a record of its own."""

    def filter(self, record: logging.LogRecord) -> bool:
        try:
            msg = record.getMessage()
        except Exception:  # noqa: BLE001 - a bad format string is logged as it is
            msg = str(record.msg)
        record.msg, record.args = P.escape_controls(msg), None
        if record.exc_info and not record.exc_text:
            record.exc_text = "".join(traceback.format_exception(*record.exc_info))
        if record.exc_text:
            record.exc_text = "\n".join("  | " + P.escape_controls(x) for x in record.exc_text.splitlines())
        return True


for _name in ("envs.hardware.server", "envs.hardware.server.auth"):
    logging.getLogger(_name).addFilter(EscapeControls())

HARD_LIMIT_BYTES = 1 << 20  # per frame: ZeroMQ drops a connection that sends a larger one, unread
TURN_BUDGET = 0.05  # s of request handling per loop turn, then replies, the heartbeat and the liveness mark
REPLY_BACKLOG_MAX = 1000  # replies per client kept while its pipe is full (it reads late), then dropped
# Each client (its CURVE key, or its connection without CURVE) is charged the CPU time its
# requests take on the request loop: a token bucket of CPU seconds, BUDGET_RATE per second up to
# BUDGET_BURST. A client with an empty bucket gets `busy` replies, unparsed, until it refills,
# so one client's floods cost the others (and the watchdog's kicks) at most that share.
BUDGET_RATE = 0.1
BUDGET_BURST = 0.1


@dataclass
class CurveConfig:
    server_secret_file: str | None = None
    clients_dir: str | None = None
    required: bool = False  # also on loopback (tests; paranoid labs)
    operators_dir: str | None = None  # public keys that may also mark any rollout corrupted (admitted too)


class _AllowList:
    """zmq.auth credentials provider: admits the listed client keys, reports every refusal.

    refresh() re-reads clients_dir (and operators_dir) when a cheap signature of it changes
    (names, inodes, sizes, mtimes, the directory's mode): a removed key is refused from then
    on, for new connections (here) and for every message of an open one (Transport._handle).
    A directory that cannot be read or that group or others can write admits nobody."""

    def __init__(self, dirs: list[str], on_refused):
        self.dirs, self.on_refused = [d for d in dirs if d], on_refused
        self.on_revoked = None  # (admitted keys) -> None after every change: the service stops a revoked client's motion
        self._lock = threading.Lock()
        self.error: str | None = None
        self.keys: set[bytes] = set()
        self.operators: set[bytes] = set()
        self._sig = None
        self.refresh(initial=True)

    def refresh(self, initial: bool = False) -> None:
        try:
            sig = tuple(allow_list_signature(d) for d in self.dirs)
        except OSError:
            sig = None
        if sig is not None and sig == self._sig and self.error is None:
            return
        try:
            sets = [load_allow_list(d, allow_empty=i > 0 or not initial) for i, d in enumerate(self.dirs)]
            err = None
        except (OSError, ValueError) as e:
            if initial:
                raise
            sets, err = [set() for _ in self.dirs], f"{type(e).__name__}: {e}"
        keys = set().union(*sets)
        with self._lock:
            changed = keys != self.keys
            self.keys, self.operators = keys, (sets[1] if len(sets) > 1 else set())
            self._sig = sig
        if err != self.error:
            if err:
                log.error("CURVE allow-list unusable, admitting nobody: %s", err)
            self.error = err
        if changed and not initial:
            log.warning("CURVE allow-list re-read: %d keys admitted", len(keys))
            if self.on_revoked is not None:
                try:
                    self.on_revoked(keys)
                except Exception:  # noqa: BLE001 - a revocation stays a revocation
                    log.error("acting on a revoked key failed: %s", traceback.format_exc())

    def admits(self, key: bytes) -> bool:
        with self._lock:
            return key in self.keys

    def is_operator(self, key: bytes) -> bool:
        with self._lock:
            return key in self.operators

    def callback(self, domain, key: bytes) -> bool:
        if self.admits(key):
            return True
        try:
            self.on_refused(key)
        except Exception:  # noqa: BLE001 - a refusal must stay a refusal
            log.error("recording a refused key failed: %s", traceback.format_exc())
        return False


class Transport:
    """The request loop's sockets.

    Bounds (PROTOCOL.md section 1, 9): a message (all its frames) over MAX_MESSAGE_BYTES gets an
    `error` reply, unparsed; a frame beyond HARD_LIMIT_BYTES makes ZeroMQ drop the connection
    (never read into memory). One loop turn handles requests for at most TURN_BUDGET s, so one
    client's messages cannot hold back the heartbeat, the replies or the watchdog's liveness
    mark; ZeroMQ's ROUTER queues fairly between clients, so another client's abort waits for at
    most one message. A reply that cannot be sent now (the client's pipe is full) waits in a
    backlog of at most REPLY_BACKLOG_MAX per client; a reply to a gone client, or beyond the
    backlog, is dropped, counted (`replies_dropped`) and logged. Refused CURVE keys are kept in
    a map bounded by `refused_keys_max` (oldest dropped), each logged once while in the map.
    """

    def __init__(self, bind: str, pub_bind: str | None, curve: CurveConfig | None = None,
                 heartbeat_interval: float = 0.25, refused_keys_max: int = 256, on_refused_event=None,
                 zmtp_heartbeat: float = 0.2, zmtp_timeout: float = 1.0):
        if not (isinstance(refused_keys_max, int) and refused_keys_max >= 1):
            raise ValueError(f"refused_keys_max must be an integer >= 1, got {refused_keys_max!r}")
        if not heartbeat_interval > 0:
            raise ValueError(f"heartbeat_interval must be > 0 s, got {heartbeat_interval!r}")
        self.bind, self.pub_bind = bind, pub_bind
        self.curve = curve or CurveConfig()
        self.heartbeat_interval = float(heartbeat_interval)
        self.refused_keys_max = refused_keys_max
        self.on_refused_event = on_refused_event
        self.zmtp_heartbeat, self.zmtp_timeout = zmtp_heartbeat, zmtp_timeout
        self.use_curve = self._check_security()
        self._refused: OrderedDict[str, int] = OrderedDict()
        self._refused_lock = threading.Lock()
        self._outbox: queue.Queue = queue.Queue()
        self.port = None
        self.pub_port = None
        self.last_loop = time.monotonic()  # the request loop's liveness, read by the executor's watchdog
        self.keys_refresh = 0.2  # s between looks at the allow-list's directories
        self.handled = 0
        self.internal_errors = 0
        self.replies_dropped = 0
        self.replies_maybe_lost = 0  # sent shortly before their connection closed (ZeroMQ drops its queue)
        self._fd_of: OrderedDict[bytes, int] = OrderedDict()  # client identity: its connection
        self._sent_to: dict[int, list] = {}  # connection: [replies sent in the recent burst, last send]
        self.over_budget = 0  # requests answered busy, unparsed, because their client spent its budget
        self._budget: OrderedDict = OrderedDict()  # client: [seconds left, last refill]
        self._backlog: OrderedDict[bytes, deque] = OrderedDict()
        self._drop_logged = 0.0

    # ------------------------------------------------------------------ security
    def _check_security(self) -> bool:
        endpoints = [self.bind] + ([self.pub_bind] if self.pub_bind else [])
        for e in endpoints:
            parse_endpoint(e)  # a form this server does not accept is refused, with or without keys
        open_bind = [e for e in endpoints if not is_loopback(e)]
        have = bool(self.curve.server_secret_file and self.curve.clients_dir)
        if (open_bind or self.curve.required) and not have:
            what = f"binding to {open_bind}" if open_bind else "curve.required=true"
            raise ValueError(f"{what} requires CURVE keys: set curve.server_secret_file (the server's "
                             ".key_secret) and curve.clients_dir (the allow-list of client public keys); "
                             "make them with python -m envs.hardware.keys")
        self.allow = None
        if have:
            self._server_keys = load_secret(self.curve.server_secret_file)
            self.allow = _AllowList([self.curve.clients_dir, self.curve.operators_dir], self.refused)
        return have

    def refused(self, key: bytes) -> None:
        k = key.decode(errors="replace") if isinstance(key, bytes) else str(key)
        with self._refused_lock:
            new = k not in self._refused
            self._refused[k] = self._refused.pop(k, 0) + 1
            while len(self._refused) > self.refused_keys_max:
                self._refused.popitem(last=False)
        if new:
            log.warning("refused client with unknown CURVE key %s", k)
            if self.on_refused_event is not None:
                self.on_refused_event(k)

    @property
    def refused_keys(self) -> list[str]:
        with self._refused_lock:
            return list(self._refused)

    def _secure(self, sock) -> None:
        if self.use_curve:
            sock.curve_server = True
            sock.curve_publickey, sock.curve_secretkey = self._server_keys

    # ------------------------------------------------------------------ replies from any thread
    def reply(self, envelope: list[bytes], msg: dict) -> None:
        self._outbox.put((envelope, msg))

    # ------------------------------------------------------------------ the loop
    def open(self) -> None:
        self.ctx = zmq.Context()
        self.auth = None
        if self.use_curve:
            from zmq.auth.thread import ThreadAuthenticator
            self.auth = ThreadAuthenticator(self.ctx, log=logging.getLogger("envs.hardware.server.auth"))
            self.auth.start()
            self.auth.configure_curve_callback("*", credentials_provider=self.allow)
        r = self.ctx.socket(zmq.ROUTER)
        r.setsockopt(zmq.LINGER, 0)
        r.setsockopt(zmq.MAXMSGSIZE, HARD_LIMIT_BYTES)
        r.setsockopt(zmq.ROUTER_MANDATORY, 1)  # a reply that cannot go raises instead of vanishing
        r.setsockopt(zmq.HEARTBEAT_IVL, int(self.zmtp_heartbeat * 1000))  # a frozen or vanished peer
        r.setsockopt(zmq.HEARTBEAT_TIMEOUT, int(self.zmtp_timeout * 1000))  # is disconnected
        self._secure(r)
        self.router = r
        self._bind_checked(r, self.bind)
        # the link: each request's connection (its file descriptor, SRCFD) and every disconnection
        self.monitor = r.get_monitor_socket(zmq.EVENT_DISCONNECTED)
        self.port = _port(r)
        self.pub = None
        if self.pub_bind:
            self.pub = self.ctx.socket(zmq.PUB)
            self.pub.setsockopt(zmq.LINGER, 0)
            self._secure(self.pub)
            self._bind_checked(self.pub, self.pub_bind)
            self.pub_port = _port(self.pub)

    def _bind_checked(self, sock, endpoint: str) -> None:
        """Bind, then read back what ZeroMQ bound: without CURVE it must be loopback, whatever
        the address said; otherwise the endpoint is unbound and the server refuses to start."""
        if parse_endpoint(endpoint)["kind"] == "v6":
            sock.ipv6 = True
        sock.bind(endpoint)
        bound = sock.getsockopt(zmq.LAST_ENDPOINT).decode(errors="replace")
        if not self.use_curve and not is_loopback(bound):
            try:
                sock.unbind(bound)
            except zmq.ZMQError:
                pass
            raise ValueError(f"bind address {endpoint!r} bound {bound!r}, which is not loopback, with CURVE off: "
                             "unbound and refusing to serve; set curve.server_secret_file and curve.clients_dir")

    def run(self, handler, beat, stop: threading.Event, on_disconnect=None) -> None:
        """Serve until `stop` is set. handler(body: bytes, envelope, peer, client) -> reply dict or
        None (answered later through reply()); peer: the request's connection (an fd, or None);
        client: the CURVE key (z85) that sent it, or None without CURVE;
        beat(seq) -> heartbeat dict; on_disconnect(peer) when a connection closes (also a peer
        that stopped answering ZMTP heartbeats for zmtp_timeout s)."""
        self._on_disconnect = on_disconnect
        poller = zmq.Poller()
        poller.register(self.router, zmq.POLLIN)
        poller.register(self.monitor, zmq.POLLIN)
        last_beat, seq, last_keys = 0.0, 0, 0.0
        while not stop.is_set():
            self.last_loop = time.monotonic()
            try:
                if self.allow is not None and self.last_loop - last_keys >= self.keys_refresh:
                    last_keys = self.last_loop
                    self.allow.refresh()
                events = dict(poller.poll(10))
                self._drain_monitor()
                t_turn = time.monotonic()
                for _ in range(100):  # bounded per turn: replies and the heartbeat still go out
                    if self.router not in events or time.monotonic() - t_turn > TURN_BUDGET:
                        break
                    # disconnections first: an fd reused by a new connection is then never taken
                    # for the old one (its accept and first message come after the old one closed)
                    self._drain_monitor()
                    try:
                        frames = self.router.recv_multipart(zmq.NOBLOCK, copy=False)
                    except zmq.Again:
                        break
                    self._handle(frames, handler)
                self._flush()
                self._send_backlog()
                now = time.monotonic()
                if self.pub is not None and now - last_beat >= self.heartbeat_interval:
                    seq += 1
                    last_beat = now
                    self.pub.send_multipart([b"heartbeat", P.pack(beat(seq))], zmq.NOBLOCK)
            except zmq.ContextTerminated:
                raise
            except Exception:  # noqa: BLE001 - the loop never ends on an error; it is logged
                self.internal_errors += 1
                log.error("request loop error (serving on): %s", traceback.format_exc())
                time.sleep(0.01)

    def _drain_monitor(self) -> None:
        while True:
            try:
                ev = parse_monitor_message(self.monitor.recv_multipart(zmq.NOBLOCK))
            except zmq.Again:
                return
            if ev["event"] == zmq.EVENT_DISCONNECTED:
                self._peer_gone(int(ev["value"]))
                if self._on_disconnect is not None:
                    self._on_disconnect(int(ev["value"]))

    def _peer_gone(self, fd: int) -> None:
        """A connection closed (the client left, or stopped answering ZMTP heartbeats because it
        did not read): ZeroMQ drops what it still held for it. Replies held here are counted as
        dropped; replies sent to it in the last zmtp_timeout + 1 s are counted as maybe lost."""
        for ident in [i for i, f in self._fd_of.items() if f == fd]:
            del self._fd_of[ident]
            for _ in self._backlog.pop(ident, ()):
                self._dropped("the client's connection closed")
        n, last = self._sent_to.pop(fd, (0, 0.0))
        # a REQ client closes after its last reply: that one counts as delivered; the others of a
        # burst sent just before the close may have been dropped by ZeroMQ (an upper bound)
        if n > 1 and time.monotonic() - last <= self.zmtp_timeout + 1.0:
            self.replies_maybe_lost += n - 1
            log.warning("a client's connection closed %.1f s after the last of %d replies sent to it: ZeroMQ "
                        "drops the replies it had not delivered (%d replies maybe lost so far)",
                        time.monotonic() - last, n, self.replies_maybe_lost)

    def _handle(self, zframes, handler) -> None:
        self.handled += 1
        try:
            peer = int(zframes[-1].get(zmq.SRCFD))
        except Exception:  # noqa: BLE001 - no fd (inproc): the link is not tracked
            peer = None
        peer = peer if peer is not None and peer >= 0 else None
        client = None
        if self.use_curve:  # the key the handshake admitted, checked again against today's allow-list
            try:
                client = zframes[-1].get("User-Id")
            except Exception:  # noqa: BLE001
                client = None
        total = sum(len(f) for f in zframes[1:])
        if total > P.MAX_MESSAGE_BYTES:  # the whole message, whatever its frames: answered unparsed
            identity = zframes[0].bytes
            envelope = [identity, b""] if len(zframes) > 2 and len(zframes[1]) == 0 else [identity]
            self._send(envelope, P.reply(None, "error", error={
                "code": "malformed", "field": "message",
                "message": f"the message is {total} bytes in {len(zframes) - 1} frames, more than the "
                           f"{P.MAX_MESSAGE_BYTES} allowed for a whole request"}))
            return
        frames = [f.bytes for f in zframes]
        identity, rest = frames[0], frames[1:]
        if b"" in rest:
            i = rest.index(b"")
            envelope, body = [identity, *rest[:i + 1]], rest[i + 1:]
        else:
            envelope, body = [identity], rest
        if len(body) != 1:
            self._send(envelope, P.reply(None, "error", error={
                "code": "malformed", "field": "envelope",
                "message": f"a request is one frame after the envelope, got {len(body)}"}))
            return
        if peer is not None:
            self._fd_of.pop(identity, None)
            self._fd_of[identity] = peer
            while len(self._fd_of) > 4096:
                self._fd_of.popitem(last=False)
        who = client or identity
        now, cpu = time.monotonic(), time.thread_time()
        b = self._budget.pop(who, None) or [BUDGET_BURST, now]
        b[0] = min(BUDGET_BURST, b[0] + (now - b[1]) * BUDGET_RATE)
        b[1] = now
        self._budget[who] = b
        while len(self._budget) > 4096:
            self._budget.popitem(last=False)
        if b[0] <= 0:
            self.over_budget += 1
            self._send(envelope, P.reply(None, "busy", error={
                "code": "busy", "field": None,
                "message": "this client's requests used their share of the server's time: retry later"}))
            return
        try:
            self._handle_body(body[0], envelope, peer, client, handler)
        finally:
            b[0] -= time.thread_time() - cpu  # CPU time: a loaded machine does not make a client pay more

    def _handle_body(self, body: bytes, envelope, peer, client, handler) -> None:
        if self.use_curve and not (client and self.allow.admits(client.encode())):
            self.refused((client or "?").encode())
            self._send(envelope, P.reply(None, "error", error={
                "code": "refused", "field": None,
                "message": "this client's CURVE key is not (or no longer) on the server's allow-list"}))
            return
        try:
            out = handler(body, envelope, peer, client)
        except Exception as e:  # noqa: BLE001 - the catch-all: any input gets an answer
            self.internal_errors += 1
            log.error("internal error on a request (answered, serving on): %s", traceback.format_exc())
            out = P.reply(None, "error", error={"code": "internal", "field": None,
                                                "message": f"{type(e).__name__} while handling the request"})
        if out is not None:
            self._send(envelope, out)

    def _flush(self) -> None:
        while True:
            try:
                envelope, msg = self._outbox.get_nowait()
            except queue.Empty:
                return
            self._send(envelope, msg)

    def _send(self, envelope: list[bytes], msg: dict) -> None:
        try:
            data = P.pack(msg)
        except Exception:  # noqa: BLE001 - a reply that cannot be encoded becomes an internal error
            log.error("reply not encodable: %s", traceback.format_exc())
            data = P.pack(P.reply(msg.get("id") if isinstance(msg.get("id"), str) else None, "error",
                                  error={"code": "internal", "field": None, "message": "reply not encodable"}))
        ident = envelope[0]
        if ident in self._backlog:  # keep the order of one client's replies
            self._queue_reply(ident, envelope, data)
            return
        self._try_send(ident, envelope, data)

    def _sent(self, ident: bytes) -> None:
        fd = self._fd_of.get(ident)
        if fd is None:
            return
        now = time.monotonic()
        rec = self._sent_to.setdefault(fd, [0, now])
        if now - rec[1] > self.zmtp_timeout + 1.0:
            rec[0] = 0
        rec[0], rec[1] = rec[0] + 1, now

    def _try_send(self, ident: bytes, envelope: list[bytes], data: bytes) -> bool:
        try:
            self.router.send_multipart([*envelope, data], zmq.NOBLOCK)
            self._sent(ident)
            return True
        except zmq.Again:  # the client's pipe is full (it reads late): the reply waits
            self._queue_reply(ident, envelope, data)
        except zmq.ZMQError as e:  # the client is gone (EHOSTUNREACH): its retry gets the stored result
            self._dropped(f"the client is gone ({e})")
        return False

    def _queue_reply(self, ident: bytes, envelope, data) -> None:
        q = self._backlog.setdefault(ident, deque())
        if len(q) >= REPLY_BACKLOG_MAX:
            self._dropped(f"the client's reply backlog is full ({REPLY_BACKLOG_MAX} replies)")
            return
        q.append((envelope, data))
        while len(self._backlog) > 256:  # clients with a backlog: the oldest one loses it
            _, old = self._backlog.popitem(last=False)
            for _ in old:
                self._dropped("too many clients with a reply backlog")

    def _send_backlog(self) -> None:
        for ident in list(self._backlog):
            q = self._backlog[ident]
            while q:
                envelope, data = q[0]
                try:
                    self.router.send_multipart([*envelope, data], zmq.NOBLOCK)
                    self._sent(ident)
                except zmq.Again:
                    break
                except zmq.ZMQError as e:
                    self._dropped(f"the client is gone ({e})")
                q.popleft()
            if not q:
                del self._backlog[ident]

    def _dropped(self, why: str) -> None:
        self.replies_dropped += 1
        now = time.monotonic()
        if now - self._drop_logged >= 1.0:  # at most one line a second, with the running count
            self._drop_logged = now
            log.warning("reply dropped: %s (%d replies dropped so far)", why, self.replies_dropped)

    def close(self) -> None:
        """Close whatever open() made, each step on its own (open() may have failed half way)."""
        steps = [lambda: self.router.disable_monitor(), lambda: self.monitor.close(), lambda: self.router.close(),
                 lambda: self.pub is not None and self.pub.close(),
                 lambda: self.auth is not None and self.auth.stop(), lambda: self.ctx.term()]
        for step in steps:
            try:
                step()
            except AttributeError:  # not made: open() failed before it
                pass
            except Exception:  # noqa: BLE001
                log.error("closing the transport: %s", traceback.format_exc())


def _port(sock) -> int | None:
    ep = sock.getsockopt(zmq.LAST_ENDPOINT).decode()
    try:
        return int(ep.rsplit(":", 1)[1])
    except (IndexError, ValueError):
        return None
