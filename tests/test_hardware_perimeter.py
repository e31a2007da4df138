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

from envs.hardware.keys import create, is_loopback
from envs.hardware.safety import SafetyChecker
from envs.hardware.server.server import CurveConfig, WamServer
from envs.hardware.server.transport import Transport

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
    # a relative ipc path: ZeroMQ creates the socket file in the working directory
    ("ipc://wam-{p}.sock", False), ("ipc://127.0.0.1:{p}", False), ("ipc://*", False),
]


def test_every_address_form_zeromq_accepts_is_loopback_only_if_it_binds_loopback(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)  # the relative ipc forms that ZeroMQ binds make their files here
    ctx = zmq.Context()
    try:
        for form, want in ADDRESS_FORMS:
            ep = form.format(p=free_port(), d=tmp_path)
            assert is_loopback(ep) is want, ep
            s = ctx.socket(zmq.ROUTER)
            s.setsockopt(zmq.LINGER, 0)
            s.ipv6 = "[" in ep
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


def test_a_relative_ipc_path_is_refused_and_no_socket_file_is_made(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    for ep in ("ipc://wam.sock", "ipc://127.0.0.1:5555", "ipc://[::]#0.0.0.0", "ipc://./w", "ipc://*", "ipc://@w"):
        assert not is_loopback(ep), ep
        with pytest.raises(ValueError, match="not one this server accepts"):
            WamServer(make_backend(), SafetyChecker(), tmp_path / "s", bind=ep, pub_bind=None)
        with pytest.raises(ValueError, match="not one this server accepts"):
            WamServer(make_backend(), SafetyChecker(), tmp_path / "s", bind="tcp://127.0.0.1:*", pub_bind=ep)
    assert not [p for p in tmp_path.rglob("*") if p.is_socket()]


def make_backend():
    from envs.config import task_config
    from envs.hardware.backends.sim import SimBackend
    return SimBackend(task_cfg=task_config(noise="default", time_limit=1.0))


def test_the_bound_endpoint_is_checked_again_after_binding():
    # a check that said loopback, and a ZeroMQ that bound something else: unbound, refused
    t = Transport("tcp://127.0.0.1:*", None)
    t.bind = "tcp://0.0.0.0:*"
    with pytest.raises(ValueError, match="not loopback, with CURVE off"):
        t.open()
    t.close()
    from envs.hardware.keys import parse_endpoint
    with pytest.raises(ValueError):
        parse_endpoint("tcp://127.0.0.1:70000")


hosts = st.sampled_from(["127.0.0.1", "127.9.9.9", "0.0.0.0", "localhost", "[::1]", "[::]", "*", "lo", "eth0",
                         "0x7f000001", "127.1", "2130706433", "0", "[::ffff:127.0.0.1]", "[::ffff:0.0.0.0]", "::1"])
ports = st.one_of(st.integers(20000, 60000).map(str), st.sampled_from(["*", "0", "+40001", "40002x", "-1"]))
suffixes = st.one_of(st.just(""), st.builds(lambda h, p: f";{h}:{p}", hosts, ports), st.builds("@{}".format, hosts),
                     st.sampled_from(["/x", "?a", "#", "x", " ", "\n", "%lo"]))
endpoints = st.one_of(
    st.builds(lambda h, p, x: f"tcp://{h}:{p}{x}", hosts, ports, suffixes),
    st.builds(lambda h1, p1, h, p: f"tcp://{h1}:{p1};{h}:{p}", hosts, ports, hosts, ports),
    st.builds(lambda h, x: f"ipc://{h}{x}", hosts, suffixes),
    st.lists(st.sampled_from(["tcp://", "127.0.0.1", "0.0.0.0", ":", ";", "@", "*", "5", "/"]), min_size=1,
             max_size=8).map("".join))


@settings(**BOUNDED)
@given(s=endpoints)
def test_fuzz_a_string_called_loopback_binds_only_loopback(tmp_path, monkeypatch, s):
    monkeypatch.chdir(tmp_path)  # an ipc form that ZeroMQ binds makes its socket file here
    if not is_loopback(s):
        return
    ctx = zmq.Context.instance()
    sock = ctx.socket(zmq.ROUTER)
    sock.setsockopt(zmq.LINGER, 0)
    sock.ipv6 = "[" in s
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


# ----------------------------------------------------------------------------- 2. the data path
def launch(tmp_path, port, pub, *overrides, log_name="server.log", fsize=None, twin=True, umask=None, check=True):
    """`python -m envs.hardware.server` with the twin's controller in its own process (paced to
    wall-clock time), optionally under a file-size limit (a full disk); returns it once it answers."""
    import resource

    def limit():
        if fsize is not None:
            resource.setrlimit(resource.RLIMIT_FSIZE, (fsize, fsize))
        if umask is not None:
            os.umask(umask)
    base = ["backend.process=true", "backend.realtime_factor=1.0"] if twin else []
    cmd = [PY, "-m", "envs.hardware.server", "backend=sim", f"bind=tcp://127.0.0.1:{port}",
           f"pub_bind=tcp://127.0.0.1:{pub}", f"store_dir={tmp_path / 'store'}", "backend.time_limit=3.0",
           f"fallback_dir={tmp_path / 'fallback'}", *base, *overrides]
    proc = subprocess.Popen(cmd, cwd=ROOT, stdout=open(tmp_path / log_name, "ab"), stderr=subprocess.STDOUT,
                            env=python_env(), preexec_fn=limit)
    if not check:
        return proc
    addr = f"tcp://127.0.0.1:{port}"
    t0 = time.monotonic()
    while True:
        if proc.poll() is not None:
            raise RuntimeError(f"server exited: {(tmp_path / log_name).read_text()[-3000:]}")
        try:
            raw_call(addr, "status", timeout=0.5)
            return proc
        except TimeoutError:
            if time.monotonic() - t0 > 90:
                proc.kill()
                raise


def end(proc):
    if proc.poll() is None:
        os.kill(proc.pid, signal.SIGCONT)
        proc.kill()
    proc.wait(30)


def status(addr, timeout=2.0):
    return raw_call(addr, "status", timeout=timeout)["result"]


def execute(addr, rid, seed=1, tl=1.0, timeout=60, **kw):
    return raw_call(addr, "execute", rollout_id=rid, params=expert().tolist(), seed=seed, time_limit=tl,
                    timeout=timeout, **kw)


def fresh_beat(hb, after=None):
    """The first heartbeat sent after `after` (wall time; default now): older ones queued in the
    SUB socket are skipped."""
    after = time.time() if after is None else after
    while True:
        beat = hb.wait(2)
        if beat["time"] >= after:
            return beat


def start_execute(addr, rid, tl=1.0, seed=1):
    t, out = in_thread(lambda: execute(addr, rid, seed=seed, tl=tl))
    wait_for(lambda: status(addr)["state"] == "executing", 30, "the rollout to start")
    return t, out


def test_a_store_made_unwritable_mid_rollout_keeps_the_rollout_and_never_executes_it_again(tmp_path):
    from envs.hardware.client.client import HeartbeatMonitor
    port, pub = free_port(), free_port()
    proc = launch(tmp_path, port, pub, "bounds.final_reply_ttl=0.5")
    addr = f"tcp://127.0.0.1:{port}"
    store = tmp_path / "store"
    hb = HeartbeatMonitor(f"tcp://127.0.0.1:{pub}")
    try:
        t, out = start_execute(addr, "ro:1")
        (store / "rollouts").rename(store / "rollouts.away")  # rollouts/ can no longer be written
        (store / "rollouts").write_text("not a directory")
        t.join(30)
        rep = out["value"]
        assert rep["status"] == "ok" and rep["result"]["duration"] > 0, rep
        res = rep["result"]
        assert res["stored"] is False and "fallback" in res["storage"]["kept"], res.get("storage")
        assert Path(res["storage"]["fallback_path"]).exists()
        st = status(addr)
        assert st["storage_fault"] and st["executions"] == 1
        assert fresh_beat(hb)["storage_fault"]
        # no motion while the store cannot write; the kept result is served, unexecuted
        rep = execute(addr, "ro:2")
        assert rep["status"] == "error" and rep["error"]["code"] == "storage", rep
        time.sleep(0.6)  # the retry cache's entries have expired; the executed fact has not
        again = execute(addr, "ro:1")
        assert again["status"] == "ok" and again["result"]["replayed"] is True
        assert again["result"]["duration"] == res["duration"] and status(addr)["executions"] == 1
        # the store is writable again: within a second the fault clears and the kept result is stored
        (store / "rollouts").unlink()
        (store / "rollouts.away").rename(store / "rollouts")
        wait_for(lambda: status(addr)["storage_fault"] is None, 1.5, "the fault to clear")
        assert (store / "rollouts" / "ro~1.msgpack").exists()
        assert not list((store / "rollouts").glob("*.tmp"))
        assert execute(addr, "ro:2")["status"] == "ok"
        end(proc)
        proc = launch(tmp_path, port, pub, log_name="server2.log")  # a new server and twin: still not re-run
        rep = execute(addr, "ro:1")
        assert rep["status"] == "ok" and rep["result"]["replayed"] and rep["result"]["stored"] is True
        assert status(addr)["executions"] == 0
        ev = events(store)
        assert sum(e["event"] == "completed" and e["rollout_id"] == "ro:1" for e in ev) == 1
    finally:
        hb.close()
        end(proc)


def test_a_full_disk_mid_rollout_keeps_the_result_in_memory_and_a_restart_never_reexecutes_it(tmp_path):
    port, pub = free_port(), free_port()
    # 24 KiB per file: events.jsonl fits, a 1 s rollout's result does not (its size follows the
    # physics step: about 170 KB on v2's 0.5 ms step, under 96 KiB on v3's 2 ms step)
    proc = launch(tmp_path, port, pub, fsize=24 << 10)
    addr = f"tcp://127.0.0.1:{port}"
    store = tmp_path / "store"
    try:
        rep = execute(addr, "full:1")
        assert rep["status"] == "ok" and rep["result"]["stored"] is False, rep
        assert rep["result"]["storage"]["kept"] == "memory" and "fallback_error" in rep["result"]["storage"]
        assert not list((store / "rollouts").glob("*.tmp")) and not list((tmp_path / "fallback").rglob("*.tmp"))
        assert execute(addr, "full:1")["result"]["duration"] == rep["result"]["duration"]
        assert status(addr)["executions"] == 1 and status(addr)["storage_fault"]
        assert execute(addr, "full:2")["error"]["code"] == "storage"
        proc.kill()  # its memory is gone; the journal knows the id was executed
        proc.wait()
        proc = launch(tmp_path, port, pub, log_name="server2.log")
        rep = execute(addr, "full:1")
        assert rep["status"] == "error" and rep["error"]["code"] == "unstored", rep
        assert status(addr)["executions"] == 0
        other = raw_call(addr, "execute", rollout_id="full:1", params=expert().tolist(), seed=2, time_limit=1.0)
        assert other["error"]["code"] == "id_conflict"
    finally:
        end(proc)


def test_a_torn_journal_tail_is_cut_on_open_and_before_every_append(tmp_path):
    store = tmp_path / "store"
    store.mkdir(mode=0o700)
    good = json.dumps({"event": "refused_client", "rollout_id": None, "wall_time": 1.0})
    (store / "events.jsonl").write_text(good + "\n" + '{"event": "compl')  # power lost mid-line
    port, pub = free_port(), free_port()
    proc = launch(tmp_path, port, pub, twin=False)
    addr = f"tcp://127.0.0.1:{port}"
    try:
        assert (store / "events.jsonl").read_text() == good + "\n"
        assert "compl" in (store / "events.torn").read_text()
        with open(store / "events.jsonl", "a") as f:  # torn again while serving (a failed write)
            f.write('{"event": "sta')
        assert execute(addr, "torn:1")["status"] == "ok"
        lines = (store / "events.jsonl").read_text().splitlines()
        assert [json.loads(x)["event"] for x in lines] == ["refused_client", "started", "completed"]
    finally:
        end(proc)


def test_an_unwritable_journal_mid_rollout_answers_everything_refuses_motions_and_recovers(tmp_path):
    port, pub = free_port(), free_port()
    proc = launch(tmp_path, port, pub)
    addr = f"tcp://127.0.0.1:{port}"
    store = tmp_path / "store"
    try:
        assert execute(addr, "j:0", tl=0.5)["status"] == "ok"
        t, out = start_execute(addr, "j:1", tl=3.0)
        (store / "events.jsonl").rename(store / "events.away")
        (store / "events.jsonl").mkdir()  # events.jsonl cannot be opened for writing
        time.sleep(0.3)
        rep = raw_call(addr, "abort", timeout=2)
        assert rep["status"] == "ok" and rep["result"]["aborting"] == "j:1"
        t.join(10)
        assert out["value"]["status"] == "aborted", out
        st = status(addr)
        assert st["state"] == "idle" and st["storage_fault"]
        assert execute(addr, "j:2")["error"]["code"] == "storage"
        assert raw_call(addr, "go_home")["error"]["code"] == "storage"
        rep = execute(addr, "j:0", tl=0.5)  # a stored reply is still served
        assert rep["status"] == "ok" and rep["result"]["replayed"]
        (store / "events.jsonl").rmdir()
        (store / "events.away").rename(store / "events.jsonl")
        wait_for(lambda: status(addr)["storage_fault"] is None, 1.5, "the fault to clear")
        assert execute(addr, "j:2", tl=0.5)["status"] == "ok"
        kinds = [(e["event"], e["rollout_id"]) for e in events(store)]
        i = kinds.index(("aborted", "j:1"))  # the lines that waited went in, in order, before the new ones
        assert ("abort_requested", "j:1") in kinds[:i] and kinds.index(("started", "j:2")) > i
    finally:
        end(proc)


# ----------------------------------------------------------------------------- 3. the controller
def trips(path: Path) -> list[dict]:
    return [json.loads(x) for x in path.read_text().splitlines()] if path.exists() else []


def test_a_frozen_twin_controller_is_reported_at_once_its_rollout_ends_aborted_and_motions_wait_for_it(tmp_path):
    from envs.hardware.client.client import HeartbeatMonitor
    port, pub = free_port(), free_port()
    log = tmp_path / "trips.jsonl"
    proc = launch(tmp_path, port, pub, "watchdog.timeout=0.3", "backend.call_timeout=0.5", f"backend.trip_log={log}")
    addr = f"tcp://127.0.0.1:{port}"
    hb = HeartbeatMonitor(f"tcp://127.0.0.1:{pub}")
    try:
        twin = status(addr)["twin_pid"]
        t, out = start_execute(addr, "frz:1", tl=3.0)
        time.sleep(0.3)
        t_stop = time.monotonic()
        os.kill(twin, signal.SIGSTOP)
        try:
            wait_for(lambda: status(addr)["controller_fault"], 0.5 + 0.4, "the fault in status")
            t.join(0.5 + 1.0)
            latency = time.monotonic() - t_stop
            rep = out["value"]
            assert rep["status"] == "aborted" and rep["result"]["by"] == "controller", rep
            assert "frozen" in rep["result"]["reason"] and latency < 1.5, (latency, rep)
            st = status(addr)
            assert st["state"] == "idle" and "frozen" in st["controller_fault"]
            assert "frozen" in fresh_beat(hb)["controller_fault"]
            rep = execute(addr, "frz:2")
            assert rep["status"] == "error" and rep["error"]["code"] == "backend", rep
            assert raw_call(addr, "go_home")["error"]["code"] == "backend"
        finally:
            os.kill(twin, signal.SIGCONT)
        # back: it stops the abandoned rollout where it was (it never runs on), then motions resume
        wait_for(lambda: status(addr)["controller_fault"] is None, 3, "the controller to be back")
        stop = wait_for(lambda: [r for r in trips(log) if r["event"] in ("stop", "watchdog_stop")], 3, "its stop")[0]
        assert stop["sim_time"] < 1.5, stop
        assert execute(addr, "frz:2", tl=0.5)["status"] == "ok"
        ev = [e for e in events(tmp_path / "store") if e["rollout_id"] == "frz:1"]
        assert ev[-1]["event"] == "aborted" and ev[-1]["by"] == "controller"
    finally:
        hb.close()
        end(proc)


def test_a_killed_twin_controller_is_reported_at_once_and_no_motion_is_accepted(tmp_path):
    from envs.hardware.client.client import HeartbeatMonitor
    port, pub = free_port(), free_port()
    proc = launch(tmp_path, port, pub, "backend.call_timeout=0.5")
    addr = f"tcp://127.0.0.1:{port}"
    hb = HeartbeatMonitor(f"tcp://127.0.0.1:{pub}")
    try:
        t, out = start_execute(addr, "kill:1", tl=3.0)
        t_kill = time.monotonic()
        os.kill(status(addr)["twin_pid"], signal.SIGKILL)
        t.join(2)
        rep = out["value"]
        assert rep["status"] == "aborted" and rep["result"]["by"] == "controller", rep
        assert time.monotonic() - t_kill < 1.0 and "controller" in rep["result"]["reason"]
        st = status(addr)
        assert st["state"] == "idle" and "ended" in st["controller_fault"]
        assert "ended" in fresh_beat(hb)["controller_fault"]
        for call in ("execute", "go_home"):
            rep = execute(addr, "kill:2") if call == "execute" else raw_call(addr, "go_home")
            assert rep["status"] == "error" and rep["error"]["code"] == "backend", rep
        assert raw_call(addr, "validate", params=expert().tolist(), time_limit=0.5)["status"] == "ok"
    finally:
        hb.close()
        end(proc)


def test_every_call_to_a_wam_controller_has_a_deadline(tmp_path):
    import threading

    from envs.config import task_config
    from envs.hardware.backends.wam import WamBackend
    from envs.hardware.tracking import ReplaySource
    from test_hardware import PerfectTracker
    from test_hardware_common import DATA

    class Hanging(PerfectTracker):
        """run() that ignores the abort and never returns until released; a query that hangs too."""

        def __init__(self):
            super().__init__()
            self.release, self.hang_query = threading.Event(), False

        def run(self, ctrl, dt, abort, on_start):
            on_start()
            self.release.wait(20)
            return super().run(ctrl, dt, abort, lambda: None)

        def joint_positions(self):
            if self.hang_query:
                self.release.wait(20)
            return super().joint_positions()

    ctrl = Hanging()
    replay = ReplaySource(DATA / "ok.jsonl")
    replay._clock = 12.5
    be = WamBackend(ctrl, replay, task_cfg=task_config(time_limit=2.0), release_timeout=None, call_timeout=0.3)
    srv = WamServer(be, SafetyChecker(), tmp_path / "store", bind="tcp://127.0.0.1:*", pub_bind=None,
                    max_time_limit=2.0).start()
    addr = address(srv)
    try:
        t0 = time.monotonic()
        rep = raw_call(addr, "execute", rollout_id="w:1", params=expert().tolist(), seed=1, time_limit=1.0, timeout=10)
        took = time.monotonic() - t0
        assert rep["status"] == "aborted" and rep["result"]["by"] == "controller", rep
        assert 1.0 < took < 1.0 + 0.3 + 1.0, took  # the trajectory's 1 s, then call_timeout
        assert "run()" in status(addr)["controller_fault"]
        assert raw_call(addr, "execute", rollout_id="w:2", params=expert().tolist(), seed=1)["error"]["code"] == "backend"
        ctrl.release.set()  # the late call returns: the controller is back
        wait_for(lambda: status(addr)["controller_fault"] is None, 2, "the controller to be back")
        ctrl.release.clear()
        ctrl.hang_query = True
        t0 = time.monotonic()
        rep = raw_call(addr, "execute", rollout_id="w:3", params=expert().tolist(), seed=1, time_limit=1.0, timeout=10)
        assert rep["status"] == "error" and rep["error"]["code"] == "backend", rep
        assert time.monotonic() - t0 < 0.3 + 1.0 and "joint_positions" in status(addr)["controller_fault"]
    finally:
        ctrl.release.set()
        srv.stop()


# ----------------------------------------------------------------------------- 5. keys and files
def curve_setup(tmp_path, *names):
    keys = tmp_path / "keys"
    create(keys / "server", "server")
    clients = keys / "clients"
    clients.mkdir(mode=0o700)
    for n in names:
        create(keys / n, n)
        (clients / f"{n}.key").write_bytes((keys / n / f"{n}.key").read_bytes())
    over = [f"curve.server_secret_file={keys / 'server' / 'server.key_secret'}", f"curve.clients_dir={clients}",
            "curve.required=true"]
    return keys, clients, over


def client_for(keys, addr, name, timeout=0.5):
    from envs.hardware.client.client import WamClient
    return WamClient(addr, request_timeout=timeout, retries=0, server_public_key=str(keys / "server" / "server.key"),
                     client_secret_key=str(keys / name / f"{name}.key_secret"))


def test_a_key_removed_from_clients_dir_is_revoked_within_a_second(tmp_path):
    from envs.hardware.client.client import ServerError, ServerUnavailable
    keys, clients, over = curve_setup(tmp_path, "alice", "bob")
    port, pub = free_port(), free_port()
    proc = launch(tmp_path, port, pub, *over, check=False)
    addr = f"tcp://127.0.0.1:{port}"
    conns = []
    try:
        alice, bob = conns = [client_for(keys, addr, "alice"), client_for(keys, addr, "bob")]
        wait_for(lambda: _answers(alice), 90, "the server")
        (clients / "alice.key").unlink()
        t0 = time.monotonic()

        def refused():
            try:
                alice.status()
            except ServerError as e:
                return e.code == "refused"
            return False
        wait_for(refused, 1.0, "alice's open connection to be refused")
        assert time.monotonic() - t0 < 1.0
        with pytest.raises(ServerUnavailable):  # nor does a new connection get through the handshake
            client_for(keys, addr, "alice").status()
        assert bob.status()["curve"] is True
        (clients / "alice.key").write_bytes((keys / "alice" / "alice.key").read_bytes())
        wait_for(lambda: _answers(client_for(keys, addr, "alice")), 1.5, "alice to be admitted again")
        # a rollout of a key that is removed while it runs is aborted
        slow = client_for(keys, addr, "alice", timeout=20)
        conns.append(slow)
        t, out = in_thread(lambda: slow.call("execute", rollout_id="rev:1", params=expert().tolist(), seed=1,
                                             time_limit=3.0))
        wait_for(lambda: bob.status()["state"] == "executing", 20, "alice's rollout")
        (clients / "alice.key").unlink()
        t_rm = time.monotonic()
        t.join(5)
        assert out["value"]["status"] == "aborted" and time.monotonic() - t_rm < 1.5, out
        # clients_dir made writable by others while serving: nobody is admitted
        clients.chmod(0o777)
        wait_for(lambda: not _answers(bob), 1.5, "bob to be refused")
        clients.chmod(0o700)
        wait_for(lambda: _answers(bob), 1.5, "bob to be admitted again")
    finally:
        for c in conns:
            c.close()
        end(proc)


def _answers(client) -> bool:
    try:
        client.status()
        return True
    except Exception:  # noqa: BLE001 - refused, timed out
        return False


def test_writable_key_dirs_and_store_dirs_are_refused_at_start(tmp_path):
    keys, clients, over = curve_setup(tmp_path, "alice")
    for bad, what in ((clients, "clients_dir"), (keys / "server", "secret key file"), (tmp_path / "store", "store_dir")):
        bad.mkdir(exist_ok=True)
        bad.chmod(0o777)
        port = free_port()
        proc = launch(tmp_path, port, free_port(), *over, twin=False, check=False)
        try:
            assert proc.wait(90) != 0
        finally:
            end(proc)
        text = (tmp_path / "server.log").read_text()
        assert "group or others can write it" in text and what in text, text[-2000:]
        bad.chmod(0o700)
        (tmp_path / "server.log").unlink()


def test_under_umask_000_the_store_and_keys_are_private_and_an_edited_result_is_not_replayed(tmp_path):
    import stat as st_
    r = subprocess.run([PY, "-c", "import os, sys; os.umask(0); from envs.hardware.keys import main; "
                        f"main(['{tmp_path / 'newkeys'}', 'lab'])"], cwd=ROOT, env=python_env(), capture_output=True,
                       text=True, timeout=120)
    assert r.returncode == 0, r.stderr
    port, pub = free_port(), free_port()
    proc = launch(tmp_path, port, pub, umask=0)
    addr = f"tcp://127.0.0.1:{port}"
    try:
        assert execute(addr, "u:1", tl=0.5)["status"] == "ok"
        assert execute(addr, "u:2", tl=0.5, seed=2)["status"] == "ok"
        modes = {}
        for root in (tmp_path / "store", tmp_path / "fallback", tmp_path / "newkeys"):
            for p in [root, *root.rglob("*")]:
                modes[p] = st_.S_IMODE(p.lstat().st_mode)
        loose = {str(p): oct(m) for p, m in modes.items()
                 if m & (0o077 if p.suffix != ".key" else 0o022) or (p.is_dir() and m != 0o700)}
        assert not loose, loose
        assert (tmp_path / "store" / "rollouts" / "u~1.msgpack") in modes and len(modes) > 10
        f = tmp_path / "store" / "rollouts" / "u~1.msgpack"
        blob = bytearray(f.read_bytes())
        blob[-20] ^= 0x01  # one bit of the stored logs changed
        f.write_bytes(bytes(blob))
        rep = execute(addr, "u:1", tl=0.5)
        assert rep["status"] == "error" and rep["error"]["code"] == "integrity", rep
        assert status(addr)["executions"] == 2
    finally:
        end(proc)


# ----------------------------------------------------------------------------- 6. replies
def test_documented_ranges_reserved_ids_and_escaped_log_records_through_the_server_command(tmp_path):
    import msgpack
    port, pub = free_port(), free_port()
    proc = launch(tmp_path, port, pub)
    addr = f"tcp://127.0.0.1:{port}"
    try:
        rep = execute(addr, "tl:1", tl=0.001)
        assert rep["status"] == "error" and rep["error"]["code"] == "schema" and rep["error"]["field"] == "args.time_limit"
        for tl in (0.002, 0.0021, 0.003):
            rep = execute(addr, f"tl:{tl}", tl=tl, seed=2**63 - 1)
            assert rep["status"] in ("ok", "corrupted"), rep
        # go_home's own id: refused for an execute, also while a go_home runs
        t, out = in_thread(lambda: raw_call(addr, "go_home", timeout=30))
        rep = raw_call(addr, "execute", rollout_id="go_home", params=["junk"], seed=None)
        assert rep["status"] == "error" and rep["error"]["field"] == "args.rollout_id" and "reserved" in \
            rep["error"]["message"], rep
        t.join(30)
        assert out["value"]["status"] in ("ok", "busy")
        forged = "2026-01-01 00:00:00,000 envs.hardware.server ERROR FORGED"
        body = msgpack.packb({"v": 1, "id": "f1", "call": "status", "args": {"x\n" + forged: 1}})
        from test_hardware_common import raw_send
        assert raw_send(addr, body)["error"]["code"] == "schema"
        rep = raw_call(addr, "mark_corrupted", rollout_id="tl:0.002", reason="ok\r\n" + forged + "\u2028" + forged)
        assert rep["status"] == "ok", rep
        time.sleep(0.3)
        text = (tmp_path / "server.log").read_text()
        assert "FORGED" in text  # it was logged, escaped, inside the record that logged it
        assert not [x for x in text.splitlines() if x.startswith("2026-01-01") or "\u2028" in x], text[-2000:]
    finally:
        end(proc)


@settings(**{**BOUNDED, "max_examples": 60})
@given(tl=st.one_of(st.sampled_from([0.0, 1e-4, 1e-3, 0.0015, 0.002, 0.00200001, 0.0025, 0.3, 0.30000001, 1e4, 1e5,
                                     float("inf"), float("nan"), -0.002]), st.floats(0.002, 0.3)),
       seed=st.one_of(st.sampled_from([0, 1, 2**31, 2**32, 2**63 - 1, 2**63, -1, None]), st.integers(0, 2**63 - 1)),
       call=st.sampled_from(["execute", "validate"]))
def test_fuzz_every_value_of_a_documented_field_gets_a_named_answer(server_03, tl, seed, call):
    args = {"params": expert().tolist(), "time_limit": tl}
    if call == "execute":
        args.update(rollout_id=f"fz:{next(_ids)}", seed=seed)
    rep = raw_call(address(server_03), call, timeout=30, **args)
    assert rep["status"] in ("ok", "rejected", "corrupted", "error"), rep
    if rep["status"] == "error":
        assert rep["error"]["code"] == "schema" and rep["error"]["field"] in ("args.time_limit", "args.seed"), rep
    assert server_03.service.internal_errors == 0 and server_03.transport.internal_errors == 0


_ids = iter(range(10**9))


@pytest.fixture(scope="module")
def server_03(tmp_path_factory):
    srv = make_server(tmp_path_factory.mktemp("fz"), time_limit=0.3)
    yield srv
    srv.stop()


# ----------------------------------------------------------------------------- 4. fair and bounded
def rss_kb(pid) -> int:
    for line in Path(f"/proc/{pid}/status").read_text().splitlines():
        if line.startswith("VmRSS:"):
            return int(line.split()[1])
    raise AssertionError("no VmRSS")


class Beats:
    """Heartbeat arrival times on a thread, for the largest gap over a window."""

    def __init__(self, pub_port):
        import threading

        from envs.hardware.client.client import HeartbeatMonitor
        self.hb = HeartbeatMonitor(f"tcp://127.0.0.1:{pub_port}")
        self.times, self._stop = [], threading.Event()
        self._t = threading.Thread(target=self._run, daemon=True)
        self._t.start()

    def _run(self):
        from envs.hardware.client.client import ServerUnavailable
        while not self._stop.is_set():
            try:
                self.times.append(self.hb.wait(0.2)["time"])  # when the server sent it (its wall clock)
            except ServerUnavailable:
                pass

    def gap(self, t0, t1) -> float:
        """The largest gap between heartbeats the server sent from wall time t0 to t1."""
        inside = [t for t in self.times if t0 <= t <= t1]
        return max(b - a for a, b in zip([t0, *inside], [*inside, t1]))

    def close(self):
        self._stop.set()
        self._t.join(2)
        self.hb.close()


def slow_body(n_lists=3) -> bytes:
    """The most parse work that fits in one request: nested empty lists up to the size limit."""
    import msgpack
    from envs.hardware import protocol as P
    body = msgpack.packb({"v": 1, "id": "slow", "call": "status", "args": {"a": [[[] for _ in range(1000)]
                                                                               for _ in range(n_lists)]}})
    assert len(body) <= P.MAX_MESSAGE_BYTES, len(body)
    return body


def test_slow_to_parse_and_huge_multipart_messages_during_a_rollout_leave_heartbeat_and_abort_on_time(tmp_path):
    import msgpack
    port, pub = free_port(), free_port()
    # a watchdog and controller deadline with room for the scheduling of a test process;
    # what the test measures (heartbeat gap, abort latency) is asserted at 0.6 and 0.5 s
    proc = launch(tmp_path, port, pub, "watchdog.timeout=1.0", "backend.call_timeout=2.0")
    addr = f"tcp://127.0.0.1:{port}"
    beats = Beats(pub)
    ctx = zmq.Context()
    try:
        rss0 = rss_kb(proc.pid)
        million = msgpack.packb({"v": 1, "id": "m", "call": "status", "args": {"a": [[]] * 1_000_000}})
        slow, x15, y512 = slow_body(), b"x" * (15 << 20), b"y" * (512 << 10)
        socks = []
        for _ in range(3):
            s = ctx.socket(zmq.DEALER)
            s.setsockopt(zmq.LINGER, 0)
            s.connect(addr)
            socks.append(s)
        attacker, huge, many = socks
        time.sleep(0.2)
        t, out = start_execute(addr, "fair:1", tl=3.0)
        t0, w0 = time.monotonic(), time.time()
        attacker.send(million)  # 1 MiB of a million empty lists: refused unparsed
        for _ in range(60):  # and a flood of the slowest messages that are small enough to parse
            attacker.send(slow)
        huge.send_multipart([x15] * 8, copy=False)  # 8 x 15 MiB: dropped at the first frame
        many.send_multipart([y512] * 12)  # 12 x 512 KiB: read, refused as a whole
        time.sleep(max(0.0, 0.6 - (time.monotonic() - t0)))
        a0 = time.monotonic()
        rep = raw_call(addr, "abort", timeout=2)
        abort_latency = time.monotonic() - a0
        t.join(5)
        w1 = time.time()
        time.sleep(0.3)  # the heartbeats sent up to w1 have arrived
        assert rep["status"] == "ok" and abort_latency < 0.5, abort_latency
        assert out["value"]["status"] == "aborted" and out["value"]["result"]["by"] == "abort", out["value"]
        assert beats.gap(w0, w1) < 0.6, beats.gap(w0, w1)
        assert many.poll(5000)
        err = P_unpack(many.recv_multipart()[-1])["error"]
        assert err["field"] == "message" and "12 frames" in err["message"], err
        assert attacker.poll(5000) and P_unpack(attacker.recv_multipart()[-1])["error"]["field"] == "message"
        assert rss_kb(proc.pid) - rss0 < 40_000  # the 120 MB message was never read into memory
    finally:
        beats.close()
        ctx.destroy(linger=0)
        end(proc)


def P_unpack(b):
    from envs.hardware import protocol as P
    return P.unpack_reply(b)


def test_validates_are_bounded_per_client_and_never_delay_an_execute(tmp_path):
    srv = make_server(tmp_path, time_limit=60.0, validate_per_client=4, validate_queue_max=6)
    addr = address(srv)
    ctx = zmq.Context()
    try:
        from envs.hardware import protocol as P
        d = ctx.socket(zmq.DEALER)
        d.setsockopt(zmq.LINGER, 0)
        d.connect(addr)
        for i in range(20):  # 60 s trajectories: seconds of checking each
            d.send(P.pack({**P.request("validate", params=expert().tolist(), time_limit=60.0), "id": f"v{i}"}))
        busy = []
        while len(busy) < 16 and d.poll(5000):
            rep = P.unpack_reply(d.recv())
            assert rep["status"] == "busy", rep
            busy.append(rep)
        assert len(busy) == 16 and "this client's" in busy[0]["error"]["message"]
        other = [in_thread(lambda: raw_call(addr, "validate", params=expert().tolist(), time_limit=60.0,
                                            timeout=60)) for _ in range(3)]
        time.sleep(0.3)  # two of them fill the queue of 6, the third is busy
        t0 = time.monotonic()
        srv.backend.set_measured(SafetyChecker().check_rollout(expert(), 0.5).q[0])
        rep = raw_call(addr, "execute", rollout_id="v:exec", params=expert().tolist(), seed=1, time_limit=0.5,
                       timeout=30)
        assert rep["status"] == "ok" and time.monotonic() - t0 < 2.0, (time.monotonic() - t0, rep["status"])
        for t, _ in other:
            t.join(120)
        statuses = sorted(o["value"]["status"] for _, o in other)
        assert statuses == ["busy", "ok", "ok"], statuses
    finally:
        ctx.destroy(linger=0)
        srv.stop()


def test_no_reply_is_dropped_silently_and_cheap_requests_add_few_journal_lines(tmp_path):
    from envs.hardware import protocol as P
    port, pub = free_port(), free_port()
    proc = launch(tmp_path, port, pub, twin=False)
    addr = f"tcp://127.0.0.1:{port}"
    ctx = zmq.Context()
    try:
        d = ctx.socket(zmq.DEALER)
        d.setsockopt(zmq.LINGER, 0)
        d.setsockopt(zmq.SNDHWM, 0)
        d.connect(addr)
        for i in range(2000):  # pipelined, read within the ZMTP heartbeat timeout: every reply arrives
            d.send(P.pack({**P.request("status"), "id": f"s{i}"}))
        time.sleep(0.5)
        got = 0
        while d.poll(2000):
            d.recv()
            got += 1
        assert got == 2000, got
        st = status(addr)
        assert st["replies_dropped"] == 0 and st["replies_maybe_lost"] == 0
        # read later than the ZMTP heartbeat timeout: the server closes the connection (a frozen
        # client), ZeroMQ drops what it held; every reply not received is counted and logged
        for i in range(2000):
            d.send(P.pack({**P.request("status"), "id": f"r{i}"}))
        time.sleep(2.5)
        got = 0
        while d.poll(2000):
            d.recv()
            got += 1
        st = status(addr)
        assert got + st["replies_maybe_lost"] + st["replies_dropped"] >= 2000, (got, st)
        if got < 2000:
            assert "maybe lost" in (tmp_path / "server.log").read_text()
        for i in range(6000):  # beyond the backlog: dropped, but counted and logged
            d.send(P.pack({**P.request("status"), "id": f"t{i}"}))
        time.sleep(3.0)
        d.close(linger=0)
        st = wait_for(lambda: (lambda x: x if x["replies_dropped"] + x["replies_maybe_lost"] > st["replies_dropped"]
                                                   + st["replies_maybe_lost"] else None)(status(addr)), 10,
                      "undelivered replies to be counted")
        text = (tmp_path / "server.log").read_text()
        assert "reply dropped" in text or "maybe lost" in text
        t0 = time.monotonic()
        for _ in range(500):
            raw_call(addr, "abort", timeout=2)  # nothing running: rate-limited journal lines
        took = time.monotonic() - t0
        n = sum(e["event"] == "abort_requested" for e in events(tmp_path / "store"))
        assert n <= 10 + took + 2, (n, took)
    finally:
        ctx.destroy(linger=0)
        end(proc)


def test_pre_auth_keys_are_rate_limited_and_only_the_owner_or_an_operator_marks_a_rollout(tmp_path):
    keys, clients, over = curve_setup(tmp_path, "alice", "bob")
    create(keys / "op", "op")
    (keys / "operators").mkdir(mode=0o700)
    (keys / "operators" / "op.key").write_bytes((keys / "op" / "op.key").read_bytes())
    port, pub = free_port(), free_port()
    proc = launch(tmp_path, port, pub, *over, f"curve.operators_dir={keys / 'operators'}",
                  "bounds.operator_reasons_max=3",
                  twin=False, check=False)
    addr = f"tcp://127.0.0.1:{port}"
    ctx = zmq.Context()
    conns = []
    try:
        alice, bob, op = conns = [client_for(keys, addr, n, timeout=5) for n in ("alice", "bob", "op")]
        wait_for(lambda: _answers(alice), 90, "the server")
        server_pub = zmq.auth.load_certificate(str(keys / "server" / "server.key"))[0]
        socks = []
        t0 = time.monotonic()
        for _ in range(300):  # 300 random keys, each refused at the handshake
            s = ctx.socket(zmq.REQ)
            s.setsockopt(zmq.LINGER, 0)
            s.curve_serverkey = server_pub
            s.curve_publickey, s.curve_secretkey = zmq.curve_keypair()
            s.connect(addr)
            socks.append(s)
        time.sleep(2.0)
        took = time.monotonic() - t0
        n = sum(e["event"] == "refused_client" for e in events(tmp_path / "store"))
        assert 1 <= n <= 10 + took + 2, (n, took)
        rep = alice.call("execute", rollout_id="own:1", params=expert().tolist(), seed=1, time_limit=0.5)
        assert rep["status"] == "ok" and rep["result"]["client_key"]
        from envs.hardware.client.client import ServerError
        with pytest.raises(ServerError, match="another client"):
            bob.call("mark_corrupted", rollout_id="own:1", reason="not mine")
        for i in range(2):
            assert alice.call("mark_corrupted", rollout_id="own:1", reason=f"mine {i}")["status"] == "ok"
        assert op.call("mark_corrupted", rollout_id="own:1", reason="operator")["status"] == "ok"
        with pytest.raises(ServerError, match="3 operator reasons"):
            alice.call("mark_corrupted", rollout_id="own:1", reason="one too many")
    finally:
        for c in conns:
            c.close()
        ctx.destroy(linger=0)
        end(proc)


def test_a_client_over_its_budget_is_answered_busy_unparsed_and_the_client_retries(tmp_path, monkeypatch):
    import envs.hardware.server.transport as T
    from envs.hardware.client.client import WamClient
    monkeypatch.setattr(T, "BUDGET_BURST", 1e-5)
    monkeypatch.setattr(T, "BUDGET_RATE", 1e-3)
    srv = make_server(tmp_path)
    try:
        c = WamClient(address(srv), request_timeout=5, retries=0, busy_wait=0.05)
        for _ in range(5):
            assert c.status()["state"] == "idle"
        assert srv.transport.over_budget > 0  # some of them were answered busy first, then retried
        c.close()
    finally:
        srv.stop()


def test_the_client_journal_cuts_a_torn_tail_before_it_appends(tmp_path):
    from envs.hardware.client.env import WamEpisodicEnv
    from test_hardware_common import env_kwargs
    srv = make_server(tmp_path)
    try:
        journal = tmp_path / "journal"
        journal.mkdir()
        (journal / "rollouts.jsonl").write_text('{"rollout_id": "torn')  # the client died mid-line
        env = WamEpisodicEnv(1, **env_kwargs(srv, tmp_path))
        env.evaluate(expert(), 1, seed=1)
        env.close()
        lines = (journal / "rollouts.jsonl").read_text().splitlines()
        assert lines and all(json.loads(x)["rollout_id"] for x in lines)
        assert "torn" in (journal / "rollouts.torn").read_text()
    finally:
        srv.stop()


def test_a_result_stored_without_an_integrity_check_is_refused_until_an_operator_seals_it(tmp_path):
    from envs.hardware import protocol as P
    srv = make_server(tmp_path)
    addr = address(srv)
    try:
        rep = raw_call(addr, "execute", rollout_id="old:1", params=expert().tolist(), seed=1, time_limit=0.5)
        assert rep["status"] == "ok"
        f = tmp_path / "store" / "rollouts" / "old~1.msgpack"
        f.write_bytes(P.pack({"status": rep["status"], "result": rep["result"]}))  # the format before the HMAC
        again = raw_call(addr, "execute", rollout_id="old:1", params=expert().tolist(), seed=1, time_limit=0.5)
        assert again["error"]["code"] == "integrity" and srv.backend.executions == 1
    finally:
        srv.stop()
    r = subprocess.run([PY, "-m", "envs.hardware.server.journal", "seal", str(tmp_path / "store")], cwd=ROOT,
                       env=python_env(), capture_output=True, text=True, timeout=120)
    assert r.returncode == 0 and "sealed 1 " in r.stdout, r.stderr[-2000:]
    srv = make_server(tmp_path)
    try:
        rep = raw_call(address(srv), "execute", rollout_id="old:1", params=expert().tolist(), seed=1, time_limit=0.5)
        assert rep["status"] == "ok" and rep["result"]["replayed"] and srv.backend.executions == 0
    finally:
        srv.stop()
