"""The server fails closed around the motion too: who may bind and connect, the disk, the
controller, the files' modes, the replies' ranges, and what one client may cost the others.
Every test drives a real server (in this process or `python -m envs.hardware.server`), most
with the twin's controller in its own process."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import time
from datetime import timedelta
from pathlib import Path

import pytest
import zmq
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from test_hardware_common import (PY, ROOT, address, expert, free_port, in_thread, make_server, python_env,
                                  raw_call)

from envs.hardware.keys import create, is_loopback, parse_endpoint
from envs.hardware.safety import SafetyChecker
from envs.hardware.server import CurveConfig, WamServer
from envs.hardware.transport import Transport

BOUNDED = dict(max_examples=150, deadline=timedelta(seconds=5), derandomize=True, database=None,
               suppress_health_check=[HealthCheck.too_slow, HealthCheck.function_scoped_fixture])


def events(store: Path) -> list[dict]:
    f = Path(store) / "events.jsonl"
    return [json.loads(x) for x in f.read_text().splitlines() if x.strip()] if f.exists() else []


def wait_for(pred, timeout, what, step=0.01):
    t0 = time.monotonic()
    while time.monotonic() - t0 < timeout:
        v = pred()
        if v:
            return v
        time.sleep(step)
    raise AssertionError(f"timed out after {timeout} s waiting for {what}")


# ----------------------------------------------------------------------------- 1. binding
# (address, loopback by the server's check, what ZeroMQ binds it to when it binds it at all)
ADDRESS_FORMS = [
    ("tcp://127.0.0.1:{p}", True), ("tcp://127.5.6.7:{p}", True), ("tcp://localhost:{p}", True),
    ("tcp://[::1]:{p}", True), ("tcp://[0:0:0:0:0:0:0:1]:{p}", True), ("ipc://{d}/s.sock", True),
    ("inproc://wam-{p}", True), ("tcp://[::ffff:127.0.0.1]:{p}", True),
    # ZeroMQ binds these beyond loopback, or reads them differently from a URL parser
    ("tcp://0.0.0.0:{p}@127.0.0.1", False), ("tcp://127.0.0.1:{p};0.0.0.0:{p}", False),
    ("tcp://127.0.0.1:{p};127.0.0.1:{p}", False), ("tcp://*:{p}", False), ("tcp://0.0.0.0:{p}", False),
    ("tcp://0:{p}", False), ("tcp://[::]:{p}", False), ("tcp://::1:{p}", False), ("tcp://eth0:{p}", False),
    ("tcp://lo:{p}", False), ("tcp://127.1:{p}", False), ("tcp://0x7f000001:{p}", False),
    ("tcp://2130706433:{p}", False), ("tcp://127.000.000.001:{p}", False),
    ("tcp://[::1%lo]:{p}", False), ("tcp://127.0.0.1:{p}x", False), ("tcp://127.0.0.1:{p}/x", False),
    ("tcp://127.0.0.1:{p}?a", False), ("tcp://127.0.0.1:+{p}", False), ("tcp://127.0.0.1:-1", False),
    ("tcp://192.0.2.10:{p}", False), ("TCP://127.0.0.1:{p}", False), ("tcp:// 127.0.0.1:{p}", False),
    ("ws://127.0.0.1:{p}", False), ("tcp://127.0.0.1:{p}\n", False), ("udp://127.0.0.1:{p}", False),
]


def test_every_address_form_zeromq_accepts_is_loopback_only_if_it_binds_loopback(tmp_path):
    ctx = zmq.Context()
    try:
        for form, want in ADDRESS_FORMS:
            ep = form.format(p=free_port(), d=tmp_path)
            assert is_loopback(ep) is want, ep
            s = ctx.socket(zmq.ROUTER)
            s.setsockopt(zmq.LINGER, 0)
            s.ipv6 = True
            try:
                s.bind(ep)
                bound = s.getsockopt(zmq.LAST_ENDPOINT).decode()
            except zmq.ZMQError:
                bound = None
            finally:
                s.close()
            if want:  # what the check calls loopback ZeroMQ binds to loopback
                assert bound is not None and is_loopback(bound), (ep, bound)
            # and the server without keys serves exactly the loopback ones
            if want and not ep.startswith("inproc"):
                srv = WamServer(make_backend(), SafetyChecker(), tmp_path / "s", bind=ep, pub_bind=None).start()
                assert is_loopback(srv.transport.router.getsockopt(zmq.LAST_ENDPOINT).decode())
                srv.stop()
            elif not want:
                with pytest.raises(ValueError, match="requires CURVE keys|not one this server accepts|not an IP"):
                    WamServer(make_backend(), SafetyChecker(), tmp_path / "s", bind=ep, pub_bind=None)
                with pytest.raises(ValueError):
                    WamServer(make_backend(), SafetyChecker(), tmp_path / "s", bind="tcp://127.0.0.1:*", pub_bind=ep)
    finally:
        ctx.term()


def make_backend():
    from envs.config import task_config
    from envs.hardware.backends import SimBackend
    return SimBackend(task_cfg=task_config(noise="default", time_limit=1.0))


def test_the_bound_endpoint_is_checked_again_after_binding():
    # a check that said loopback, and a ZeroMQ that bound something else: unbound, refused
    t = Transport("tcp://127.0.0.1:*", None)
    t.bind = "tcp://0.0.0.0:*"
    with pytest.raises(ValueError, match="not loopback, with CURVE off"):
        t.open()
    t.close()
    with pytest.raises(ValueError):
        parse_endpoint("tcp://127.0.0.1:70000")


pieces = st.sampled_from(["tcp://", "127.0.0.1", "0.0.0.0", "localhost", "[::1]", "[::]", "*", ":", ";", "@",
                          "lo", "eth0", "0x7f000001", "127.1", "/", "?", "%", " ", "5", "0", "#", "ipc://", "::1"])


@settings(**BOUNDED)
@given(st.lists(pieces, min_size=1, max_size=8).map("".join))
def test_fuzz_a_string_called_loopback_binds_only_loopback(s):
    if not is_loopback(s):
        return
    ctx = zmq.Context.instance()
    sock = ctx.socket(zmq.ROUTER)
    sock.setsockopt(zmq.LINGER, 0)
    sock.ipv6 = True
    try:
        sock.bind(s)
    except zmq.ZMQError:
        return
    try:
        assert is_loopback(sock.getsockopt(zmq.LAST_ENDPOINT).decode()), s
    finally:
        sock.close()


@pytest.mark.parametrize("bind", ["tcp://0.0.0.0:{p}@127.0.0.1", "tcp://127.0.0.1:{p};0.0.0.0:{p}"])
def test_the_server_command_refuses_the_bypass_forms_and_binds_nothing(tmp_path, bind):
    port = free_port()
    r = subprocess.run([PY, "-m", "envs.hardware.server", "backend=sim", f"bind='{bind.format(p=port)}'",
                        "pub_bind=null", f"store_dir={tmp_path / 'store'}"], cwd=ROOT, env=python_env(),
                       capture_output=True, text=True, timeout=120)
    assert r.returncode != 0 and "not one this server accepts" in r.stderr, r.stderr[-2000:]
    import socket
    with socket.socket() as s:  # the port is still free on every interface
        s.bind(("0.0.0.0", port))
