"""The client side of the WAM protocol: a REQ socket with timeouts and retries.

A REQ socket whose reply does not come within `request_timeout` is closed (linger 0) and a new
one is made before the request is sent again: a REQ socket cannot send twice. Retrying an
execute is safe because the rollout id makes it idempotent on the server (a retry of a running
rollout joins it, a retry of a finished one gets the stored result).
"""

from __future__ import annotations

import logging
import time

import zmq

from envs.hardware import protocol as P
from envs.hardware.keys import load_public, load_secret

log = logging.getLogger("envs.hardware.client")


class ServerUnavailable(RuntimeError):
    """No reply after every retry: the server is down, unreachable, or refused this client's key."""


class ProtocolMismatch(RuntimeError):
    """The server speaks another protocol version, or replied with something unreadable."""


class ServerError(RuntimeError):
    """The server answered with status 'error' (malformed request, id conflict, backend failure)."""

    def __init__(self, reply: dict):
        err = reply.get("error") or {}
        super().__init__(f"server error {err.get('code')!r}: {err.get('message')}")
        self.reply, self.code = reply, err.get("code")


class WamClient:
    def __init__(self, address: str = "tcp://127.0.0.1:5555", request_timeout: float = 30.0,
                 retries: int = 5, busy_wait: float = 0.2, server_public_key: str | None = None,
                 client_secret_key: str | None = None, context: zmq.Context | None = None):
        if not request_timeout > 0:
            raise ValueError(f"request_timeout must be > 0 s, got {request_timeout}")
        if not isinstance(retries, int) or retries < 0:
            raise ValueError(f"retries must be an integer >= 0, got {retries!r}")
        self.address = address
        self.request_timeout = float(request_timeout)
        self.retries = retries
        self.busy_wait = busy_wait
        self._ctx = context or zmq.Context.instance()
        self._curve = None
        if server_public_key or client_secret_key:
            if not (server_public_key and client_secret_key):
                raise ValueError("CURVE needs both server_public_key (the server's .key file) and "
                                 "client_secret_key (this client's .key_secret file)")
            self._curve = (load_public(server_public_key), *load_secret(client_secret_key))
        self._sock = None
        self.timeouts = 0  # how many replies did not come in time (for tests and logs)

    def _socket(self):
        if self._sock is None:
            s = self._ctx.socket(zmq.REQ)
            s.setsockopt(zmq.LINGER, 0)
            if self._curve is not None:
                server_pub, pub, sec = self._curve
                s.curve_serverkey = server_pub
                s.curve_publickey = pub
                s.curve_secretkey = sec
            s.connect(self.address)
            self._sock = s
        return self._sock

    def _reset(self) -> None:
        if self._sock is not None:
            self._sock.close(linger=0)
            self._sock = None

    def close(self) -> None:
        self._reset()

    def call(self, call: str, timeout: float | None = None, retries: int | None = None,
             busy_deadline: float | None = None, **args) -> dict:
        """Send one request; returns the reply (any status but 'busy' and protocol errors)."""
        req = P.request(call, **args)
        payload = P.pack(req)
        timeout = self.request_timeout if timeout is None else timeout
        retries = self.retries if retries is None else retries
        tries = 0
        t_busy = time.monotonic()
        while True:
            sock = self._socket()
            sock.send(payload)
            if sock.poll(int(timeout * 1000), zmq.POLLIN):
                data = sock.recv()
                try:
                    rep = P.unpack_reply(data)
                except P.ProtocolError as e:
                    self._reset()
                    raise ProtocolMismatch(f"unreadable reply from {self.address}: {e}") from None
                if rep.get("v") != P.PROTOCOL_VERSION:
                    raise ProtocolMismatch(f"server at {self.address} speaks protocol version {rep.get('v')!r}, "
                                           f"this client {P.PROTOCOL_VERSION}")
                if rep.get("id") is None and rep.get("status") == "busy":
                    # busy before the server read the request (this client used its share of the
                    # server's time): retried like any busy, below
                    rep = {**rep, "id": req["id"]}
                if rep.get("id") is None and rep.get("status") == "error":
                    raise ServerError(rep)  # the server could not read the request's id
                if rep.get("id") != req["id"]:
                    self._reset()
                    raise ProtocolMismatch(f"reply id {rep.get('id')!r} does not match request {req['id']}: {rep}")
                status = rep.get("status")
                if status == "busy":
                    if busy_deadline is not None and time.monotonic() - t_busy > busy_deadline:
                        raise ServerError(rep)
                    time.sleep(self.busy_wait)
                    continue
                if status == "error":
                    err = rep.get("error") or {}
                    if err.get("code") == "version":
                        raise ProtocolMismatch(err.get("message"))
                    raise ServerError(rep)
                if status not in P.STATUSES:
                    raise ProtocolMismatch(f"unknown status {status!r}")
                return rep
            # no reply in time: a REQ socket cannot send again, make a new one
            self.timeouts += 1
            self._reset()
            tries += 1
            log.warning("%s: no reply from %s within %.1f s (try %d of %d)", call, self.address, timeout,
                        tries, retries + 1)
            if tries > retries:
                raise ServerUnavailable(
                    f"no reply to '{call}' from {self.address} after {tries} tries of {timeout} s: the server "
                    "is down or unreachable, or it refused this client's CURVE key")

    def status(self, **kw) -> dict:
        return self.call("status", **kw)["result"]


class HeartbeatMonitor:
    """Subscribes to the server's heartbeat (PUB socket, topic b"heartbeat")."""

    def __init__(self, address: str, server_public_key: str | None = None, client_secret_key: str | None = None,
                 context: zmq.Context | None = None):
        self._sock = (context or zmq.Context.instance()).socket(zmq.SUB)
        self._sock.setsockopt(zmq.LINGER, 0)
        if server_public_key and client_secret_key:
            self._sock.curve_serverkey = load_public(server_public_key)
            self._sock.curve_publickey, self._sock.curve_secretkey = load_secret(client_secret_key)
        self._sock.setsockopt(zmq.SUBSCRIBE, b"heartbeat")
        self._sock.connect(address)

    def wait(self, timeout: float = 2.0) -> dict:
        """The next heartbeat; raises ServerUnavailable if none comes within `timeout` s."""
        if not self._sock.poll(int(timeout * 1000), zmq.POLLIN):
            raise ServerUnavailable(f"no heartbeat within {timeout} s")
        _topic, data = self._sock.recv_multipart()
        beat = P.unpack_reply(data)
        if beat.get("v") != P.PROTOCOL_VERSION:
            raise ProtocolMismatch(f"heartbeat of protocol version {beat.get('v')!r}")
        return beat

    def close(self) -> None:
        self._sock.close(linger=0)
