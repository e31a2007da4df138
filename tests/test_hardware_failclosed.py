"""Over loopback: the server fails closed on any input, a watchdog on the robot side stops
the twin's arm when the server is killed (-9), frozen (SIGSTOP), stuck or cut off from its client,
one task config, bounded state, private keys, framing, validation off the request thread."""

from __future__ import annotations

import json
import os
import signal
import stat
import subprocess
import threading
import time
from pathlib import Path

import msgpack
import numpy as np
import pytest
import torch
import zmq
from tensordict import TensorDict
from test_hardware_common import (in_thread, PY, ROOT, address, expert, free_port, make_server, python_env, raw_call, raw_send,
                                  start_server_process, thetas)

from envs.config import task_config
from envs.episodic import JugglingEpisodicEnv
from envs.hardware import protocol as P
from envs.hardware.backends.base import Aborted
from envs.hardware.backends.sim import SimBackend
from envs.hardware.client.client import HeartbeatMonitor, ProtocolMismatch, ServerUnavailable
from envs.hardware.client.env import WamEpisodicEnv
from envs.hardware.keys import create
from envs.hardware.safety import SafetyChecker
from envs.hardware.server.executor import WatchdogConfig
from envs.hardware.server.server import CurveConfig, WamServer, build_server
from envs.hardware.server.service import FinalReplies


def events(store: Path):
    f = store / "events.jsonl"
    return [json.loads(x) for x in f.read_text().splitlines()] if f.exists() else []


def wait_for(pred, timeout, what, step=0.01):
    t0 = time.monotonic()
    while time.monotonic() - t0 < timeout:
        v = pred()
        if v:
            return v
        time.sleep(step)
    raise AssertionError(f"timed out after {timeout} s waiting for {what}")


def state(addr):
    try:
        return raw_call(addr, "status", timeout=0.5)["result"]["state"]
    except TimeoutError:
        return None


def trips(path: Path) -> list[dict]:
    return [json.loads(x) for x in path.read_text().splitlines()] if path.exists() else []


def _deep_call(n):  # `call` as a list nested n deep (msgpack's own packer stops at 512)
    return msgpack.packb({"v": 1, "id": "t5", "call": "PLACEHOLDER", "args": {}}).replace(
        msgpack.packb("PLACEHOLDER"), b"\x91" * (n - 1) + b"\x90")


def _enc(v):  # an encoded array where a scalar belongs
    return {"__nd__": 1, "dtype": "<i8", "shape": [], "data": np.int64(v).tobytes()}


# every malformed-input trigger, and the field its error must name
TRIGGERS = [
    (msgpack.packb({"v": 1, "id": "t1", "call": "status", "args": {}, b"zz": 1, "yy": 2}), "message"),
    (msgpack.packb({"v": 1, "id": "t2", "call": "status", "args": {}, "zz": 1, "yy": 2}), None),
    (msgpack.packb({"v": _enc(1), "id": "t3", "call": "status", "args": {}}), "v"),
    (msgpack.packb({"v": 1, "id": "t4", "call": _enc(1), "args": {}}), "call"),
    (_deep_call(1000), "call"),
    (msgpack.packb({"v": True, "id": "t6", "call": "status", "args": {}}), "v"),
    (msgpack.packb({"v": 1.0, "id": "t7", "call": "status", "args": {}}), "v"),
    (msgpack.packb({"v": 1, "id": "t8", "call": "execute", "args": {"rollout_id": "r:1\n", "params": [0.0] * 21,
                                                                    "seed": 1}}), "args.rollout_id"),
    (msgpack.packb({"v": 1, "id": "t9", "call": "execute", "args": {"rollout_id": "r:1", "params": [0.0] * 21,
                                                                    "seed": True}}), "args.seed"),
    (msgpack.packb({"v": 1, "id": "t10", "call": "status", "args": {"x" * 5000: 1}}), None),
    (b"\x00" * (P.MAX_MESSAGE_BYTES + 10), "message"),  # over the size limit: an error reply, not silence
]


def send_triggers(addr):
    for payload, field in TRIGGERS:
        rep = raw_send(addr, payload, timeout=10)
        assert rep["status"] == "error" and rep["error"]["code"] in ("malformed", "schema", "version"), rep
        if field is not None:
            assert rep["error"]["field"] == field, (field, rep["error"])
        assert len(rep["error"]["message"]) <= 1000
    assert raw_send(addr, TRIGGERS[5][0])["error"]["code"] == "version"


# ----------------------------------------------------------------------------- 1. fail closed on input
def test_triggers_and_a_check_that_raises_during_a_rollout_get_error_replies_while_it_completes(tmp_path, monkeypatch):
    srv = make_server(tmp_path, time_limit=2.0, realtime_factor=1.0)
    addr = address(srv)
    try:
        t, out = in_thread(lambda: raw_call(addr, "execute", rollout_id="run:1", params=expert().tolist(), seed=1,
                                            timeout=30))
        wait_for(lambda: state(addr) == "executing", 20, "the rollout")
        send_triggers(addr)
        real = P.check_request

        def raising(msg):  # a check that raises something no one expected
            if str(msg.get("id", "")).startswith("boom"):
                raise RuntimeError("a bug inside a check")
            return real(msg)
        monkeypatch.setattr(P, "check_request", raising)
        rep = raw_send(addr, P.pack({"v": 1, "id": "boom1", "call": "status", "args": {}}))
        assert rep["status"] == "error" and rep["error"]["code"] == "internal" and rep["id"] == "boom1"
        assert state(addr) == "executing"  # all of that happened during the rollout
        t.join(30)
        assert out["value"]["status"] == "ok", out
        assert out["value"]["result"]["duration"] > 0 and srv.backend.executions == 1
        assert raw_call(addr, "status")["status"] == "ok"
    finally:
        srv.stop()


def test_framing_for_req_and_dealer_and_oversize(tmp_path):
    srv = make_server(tmp_path)
    addr = address(srv)
    ctx = zmq.Context.instance()
    try:
        s = ctx.socket(zmq.REQ)
        s.setsockopt(zmq.LINGER, 0)
        s.connect(addr)
        s.send_multipart([P.pack(P.request("status")), b"second part"])  # REQ may send multipart
        assert s.poll(5000), "the REQ client got no (correctly framed) reply"
        rep = P.unpack_reply(s.recv())
        assert rep["status"] == "error" and rep["error"]["field"] == "envelope"
        s.send(b"\x01" * (2 * P.MAX_MESSAGE_BYTES))
        assert s.poll(5000)
        rep = P.unpack_reply(s.recv())
        assert rep["error"]["field"] == "message" and "more than" in rep["error"]["message"]
        s.close()
        d = ctx.socket(zmq.DEALER)
        d.setsockopt(zmq.LINGER, 0)
        d.connect(addr)
        d.send_multipart([b"", P.pack(P.request("status"))])
        assert d.poll(5000)
        frames = d.recv_multipart()
        assert frames[0] == b"" and P.unpack_reply(frames[1])["status"] == "ok"
        d.close()
        assert srv.transport.internal_errors == 0
    finally:
        srv.stop()


def test_strict_types_and_anchored_ids():
    assert P.ROLLOUT_ID_RE.fullmatch("a:b.c-1") and not P.ROLLOUT_ID_RE.fullmatch("a\n")
    ok = P.request("execute", rollout_id="a:1", params=[0.0] * 21, seed=0)
    assert P.check_request(ok)[0] == "execute"
    for change, field in (({"v": True}, "v"), ({"v": 1.0}, "v"), ({"v": 2}, "v"), ({"call": ["status"]}, "call"),
                          ({"id": 5}, "id"), ({"args": []}, "args")):
        with pytest.raises(P.ProtocolError) as e:
            P.check_request({**ok, **change})
        assert e.value.field == field
    for arg, value in (("seed", 1.0), ("seed", True), ("seed", -1), ("time_limit", True), ("time_limit", float("nan")),
                       ("rollout_id", "x\n"), ("rollout_id", "a" * 129), ("params", "x"), ("params", [0.0] * 65)):
        with pytest.raises(P.ProtocolError, match=f"args.{arg}"):
            P.check_request({**ok, "args": {**ok["args"], arg: value}})
    from envs.hardware.journal_files import rollout_file_name
    with pytest.raises(ValueError):
        rollout_file_name("r:1\n")


# ----------------------------------------------------------------------------- 2. the watchdog
def _twin_server(tmp_path, port, pub, *extra, log_name="server.log"):
    return start_server_process(tmp_path, port, pub, "backend.process=true", "backend.realtime_factor=1.0",
                                "backend.time_limit=6.0", f"backend.trip_log={tmp_path / 'trips.jsonl'}",
                                "watchdog.timeout=0.3", *extra, log_name=log_name)


def _start_rollout(addr, rid, tl=6.0):
    t, out = in_thread(lambda: raw_call(addr, "execute", rollout_id=rid, params=expert().tolist(), seed=1,
                                        time_limit=tl, timeout=60))
    wait_for(lambda: state(addr) == "executing", 30, "the rollout to start")
    time.sleep(0.3)
    return t, out


def test_kill_9_mid_rollout_the_twins_watchdog_stops_the_arm_and_a_restart_reports_it_interrupted(tmp_path):
    port, pub = free_port(), free_port()
    proc = _twin_server(tmp_path, port, pub)
    addr = f"tcp://127.0.0.1:{port}"
    log = tmp_path / "trips.jsonl"
    try:
        _start_rollout(addr, "kill:1")
        t_kill = time.monotonic()
        proc.kill()
        proc.wait()
        stop = wait_for(lambda: [r for r in trips(log) if r["event"] == "watchdog_stop"], 5, "the twin's stop")[0]
        assert stop["monotonic"] - t_kill <= 0.3 + 0.2, stop  # within the watchdog timeout (and a check's slack)
        # the child checks every chunk (0.05 s of motion) and every 5 ms while it paces, from the
        # rollout's first chunk on: it trips within a check's slack of the expiry
        assert float(stop["reason"].split("no kick for ")[1].split(" s")[0]) <= 0.3 + 0.15, stop
        assert 0 < stop["sim_time"] < 6.0 and stop["reason"].startswith("watchdog: no kick")
        held = wait_for(lambda: [r for r in trips(log) if r["event"] == "twin_exit"], 5, "the twin to exit")[0]
        assert held["q"] == stop["q"] and held["sim_time"] == stop["sim_time"]  # it did not move after the stop
        proc = _twin_server(tmp_path, port, pub, log_name="server2.log")
        interrupted = [e["rollout_id"] for e in events(tmp_path / "store") if e["event"] == "interrupted"]
        assert interrupted == ["kill:1"]
        rep = raw_call(addr, "execute", rollout_id="kill:1", params=expert().tolist(), seed=1, time_limit=0.5,
                       timeout=30)
        assert rep["status"] == "ok"  # the interrupted id runs again (with its own digest: a new time limit)
    finally:
        proc.kill()
        proc.wait()


def test_sigstop_mid_rollout_stops_the_arm_the_server_survives_the_triggers_and_sigterm_stops_the_arm_first(tmp_path):
    port, pub = free_port(), free_port()
    proc = _twin_server(tmp_path, port, pub)
    addr = f"tcp://127.0.0.1:{port}"
    log = tmp_path / "trips.jsonl"
    try:
        send_triggers(addr)  # the real command line survives every trigger
        t, out = _start_rollout(addr, "stop:1")
        t_stop = time.monotonic()
        os.kill(proc.pid, signal.SIGSTOP)
        try:
            rec = wait_for(lambda: [r for r in trips(log) if r["event"] == "watchdog_stop"], 5, "the twin's stop")[0]
            assert rec["monotonic"] - t_stop <= 0.3 + 0.2, rec
            time.sleep(0.3)
            assert len(trips(log)) == 1  # held: nothing more happened while the server was frozen
        finally:
            os.kill(proc.pid, signal.SIGCONT)
        t.join(30)
        rep = out["value"]
        assert rep["status"] == "aborted" and rep["result"]["by"] == "watchdog", rep
        st = raw_call(addr, "status")["result"]
        assert st["state"] == "idle" and st["executions"] == 1
        # the next rollout arms the watchdog again and runs
        rep = raw_call(addr, "execute", rollout_id="stop:2", params=expert().tolist(), seed=1, time_limit=0.5,
                       timeout=30)
        assert rep["status"] == "ok", rep
        # SIGTERM during a rollout: the arm stops before the process ends
        _start_rollout(addr, "stop:3")
        proc.send_signal(signal.SIGTERM)
        assert proc.wait(30) == 0
        stops = [r for r in trips(log) if r["event"] == "stop"]
        assert stops and "server exit" in stops[-1]["reason"]
        ev = [e for e in events(tmp_path / "store") if e["rollout_id"] == "stop:3"]
        assert ev[-1]["event"] == "aborted" and ev[-1]["by"] == "server_exit"
    finally:
        if proc.poll() is None:
            os.kill(proc.pid, signal.SIGCONT)
            proc.kill()
            proc.wait()


class HangingBackend(SimBackend):
    """A backend whose execute hangs (a stuck controller call), ignoring the abort flag."""

    def __init__(self, *a, **kw):
        super().__init__(*a, **kw)
        self.release = threading.Event()
        self.stop_calls = []

    def stop(self, reason):
        self.stop_calls.append((time.monotonic(), reason))
        super().stop(reason)

    def execute(self, traj, seed, time_limit, abort=None, early_stop=True):
        self.release.wait(20)
        raise Aborted(self._stop_reason.value or "abort")


def test_a_worker_that_misses_its_deadline_has_the_arm_stopped(tmp_path):
    be = HangingBackend(task_cfg=task_config(noise="default", time_limit=0.5))
    srv = WamServer(be, SafetyChecker(), tmp_path / "store", bind="tcp://127.0.0.1:*", pub_bind=None,
                    watchdog=WatchdogConfig(timeout=0.2, worker_grace=0.3)).start()
    try:
        t0 = time.monotonic()
        t, out = in_thread(lambda: raw_call(address(srv), "execute", rollout_id="hang:1", params=expert().tolist(),
                                            seed=1, timeout=20))
        wait_for(lambda: be.stop_calls, 5, "the watchdog's stop")
        t_stop, reason = be.stop_calls[0]
        assert "deadline" in reason and t_stop - t0 <= 0.5 + 0.3 + 0.5, (t_stop - t0, reason)
        be.release.set()
        t.join(10)
        assert out["value"]["status"] == "aborted" and out["value"]["result"]["by"] == "watchdog"
        assert any(e["event"] == "watchdog_stop" for e in events(tmp_path / "store"))
    finally:
        be.release.set()
        srv.stop()


def test_the_worker_deadline_covers_the_motion_and_the_wait_for_the_release(tmp_path):
    from envs.hardware.backends.wam import WamBackend
    from envs.hardware.tracking import ReplaySource
    from test_hardware import PerfectTracker
    from test_hardware_common import DATA

    wam = WamBackend(PerfectTracker(), ReplaySource(DATA / "ok.jsonl"), task_cfg=task_config(time_limit=10.0),
                     release_timeout=30.0)
    srv = WamServer(wam, SafetyChecker(), tmp_path / "a", bind="tcp://127.0.0.1:*", pub_bind=None)
    assert srv.executor.budget(10.0, rollout=True) == 10.0 + 30.0 + 5.0  # the release may take 30 s
    assert srv.executor.budget(2.0, rollout=False) == 2.0 + 5.0  # a move waits for nothing
    fast = WamServer(SimBackend(task_cfg=task_config(time_limit=10.0)), SafetyChecker(), tmp_path / "b",
                     bind="tcp://127.0.0.1:*", pub_bind=None, watchdog=WatchdogConfig(worker_grace=1.0))
    assert fast.executor.budget(10.0, rollout=True) == 11.0  # the fast twin: at least real time


def test_a_lost_link_to_the_executing_client_stops_the_arm(tmp_path):
    be = SimBackend(task_cfg=task_config(noise="default", time_limit=4.0), realtime_factor=1.0)
    srv = WamServer(be, SafetyChecker(), tmp_path / "store", bind="tcp://127.0.0.1:*", pub_bind=None,
                    watchdog=WatchdogConfig(timeout=0.3, link_timeout=0.5)).start()
    addr = address(srv)
    try:
        s = zmq.Context.instance().socket(zmq.REQ)
        s.connect(addr)
        s.send(P.pack(P.request("execute", rollout_id="link:1", params=expert().tolist(), seed=1)))
        wait_for(lambda: state(addr) == "executing", 20, "the rollout")
        time.sleep(0.2)
        t_cut = time.monotonic()
        s.close(linger=0)  # the client's connection goes away mid-rollout
        wait_for(lambda: be.stops, 5, "the arm to stop")
        stop = be.stops[0]
        assert "link" in stop["reason"] and stop["monotonic"] - t_cut <= 0.5 + 0.3 + 0.5, stop
        assert stop["sim_time"] < 4.0
        wait_for(lambda: state(addr) == "idle", 5, "idle")
        ev = [e for e in events(tmp_path / "store") if e["rollout_id"] == "link:1"]
        assert ev[-1]["event"] == "aborted" and ev[-1]["by"] == "watchdog"
        rep = raw_call(addr, "execute", rollout_id="link:1", params=expert().tolist(), seed=1)
        assert rep["status"] == "aborted" and be.executions == 1  # the retry gets the outcome, no second run
    finally:
        srv.stop()


def test_any_exit_of_the_server_stops_the_arm_first(tmp_path):
    be = SimBackend(task_cfg=task_config(noise="default", time_limit=4.0), realtime_factor=1.0)
    srv = WamServer(be, SafetyChecker(), tmp_path / "store", bind="tcp://127.0.0.1:*", pub_bind=None).start()
    t, out = in_thread(lambda: raw_call(address(srv), "execute", rollout_id="exit:1", params=expert().tolist(),
                                        seed=1, timeout=20))
    wait_for(lambda: state(address(srv)) == "executing", 20, "the rollout")
    srv.stop()
    assert be.stops and be.stops[0]["reason"] == "stop: server exit" and be.stops[0]["sim_time"] < 4.0
    ev = [e for e in events(tmp_path / "store") if e["rollout_id"] == "exit:1"]
    assert ev[-1]["event"] == "aborted" and ev[-1]["by"] == "server_exit"
    t.join(10)


# ----------------------------------------------------------------------------- 3. one task config
def test_reward_threshold_0_5_every_duration_equals_the_simulators(tmp_path):
    from hydra import compose, initialize_config_dir

    with initialize_config_dir(str(ROOT / "configs"), version_base="1.3"):
        cfg = compose("server", overrides=["backend=sim", f"store_dir={tmp_path / 'store'}", "bind=tcp://127.0.0.1:*",
                                           "pub_bind=tcp://127.0.0.1:*", "backend.time_limit=2.0",
                                           "reward_threshold=0.5"])
    srv = build_server(cfg).start()
    n = 40
    th = torch.as_tensor(thetas(n, std=0.004, seed=11))
    kw = dict(address=address(srv), time_limit=2.0, noise="default", operator="auto", request_timeout=20.0,
              retries=1, heartbeat_address=f"tcp://127.0.0.1:{srv.pub_port}")
    try:
        st = raw_call(address(srv), "status")["result"]
        hb = HeartbeatMonitor(f"tcp://127.0.0.1:{srv.pub_port}")
        beat = hb.wait(5)
        hb.close()
        assert st["reward_threshold"] == beat["reward_threshold"] == 0.5
        assert st["max_time_limit"] == beat["max_time_limit"] == st["time_limit"] == 2.0
        with pytest.raises(ValueError, match="reward_threshold"):
            WamEpisodicEnv(n, seed=5, journal_dir=str(tmp_path / "j0"), **kw)  # the client's 0.6 is refused
        env = WamEpisodicEnv(n, seed=5, reward_threshold=0.5, journal_dir=str(tmp_path / "j"), **kw)
        got = env.step(TensorDict({"action": th}, [n]))["next"]["duration"].flatten()
        env.close()
    finally:
        srv.stop()
    sims = {}
    for thr in (0.5, 0.6):
        sim = JugglingEpisodicEnv(n, noise="default", seed=5, time_limit=2.0, reward_threshold=thr)
        sims[thr] = sim.step(TensorDict({"action": th}, [n]))["next"]["duration"].flatten()
        sim.close()
    assert torch.equal(got, sims[0.5])
    assert not torch.equal(sims[0.5], sims[0.6])  # the threshold matters for this batch: the test can fail
    # the twin's own numbers are at 0.5 too: sim_duration equals the reward of every stored rollout
    from envs.hardware.server.journal import RolloutStore
    store = RolloutStore(tmp_path / "store")
    ids = store.completed_ids()
    assert len(ids) == n
    for rid in ids:
        res = store.get(rid)["result"]
        assert res["metrics"]["sim_duration"] == res["duration"] and res["reward_threshold"] == 0.5


def test_client_refuses_a_reply_scored_with_another_threshold_or_time_limit(tmp_path, monkeypatch):
    srv = make_server(tmp_path, time_limit=1.0)
    try:
        env = WamEpisodicEnv(1, address=address(srv), time_limit=1.0, noise="default", operator="auto",
                             journal_dir=str(tmp_path / "j"), request_timeout=20.0, retries=0)
        real = srv.executor._run_execute

        def forged(job):
            rep = real(job)
            rep["result"] = {**rep["result"], "reward_threshold": 0.5}
            return rep
        monkeypatch.setattr(srv.executor, "_run_execute", forged)
        with pytest.raises(ProtocolMismatch, match="reward_threshold"):
            env.evaluate(expert(), 1, seed=1)
        env.close()
        with pytest.raises(ValueError, match="differs from the backend's task config"):
            WamServer(SimBackend(task_cfg=task_config(time_limit=1.0)), SafetyChecker(), tmp_path / "s2",
                      bind="tcp://127.0.0.1:*", pub_bind=None, reward_threshold=0.5)
    finally:
        srv.stop()


# ----------------------------------------------------------------------------- 4. bounded state
def test_retry_cache_is_bounded_by_count_and_age():
    now = [0.0]
    cache = FinalReplies(max_entries=10, ttl=5.0, clock=lambda: now[0])
    for i in range(20):  # twice its size
        cache.put(f"r{i}", "d", {"status": "aborted", "i": i})
    assert len(cache) == 10 and cache.get("r0", "d") is None and cache.get("r19", "d")["i"] == 19
    assert cache.get("r19", "other digest") is None
    now[0] = 5.0
    assert cache.get("r19", "d") is None and len(cache) == 0  # aged out


def test_server_bounds_hold_over_twice_their_size(tmp_path, monkeypatch):
    start = np.array([-0.10, 1.20, 0.0, 1.25])
    srv = make_server(tmp_path, final_reply_max=3, refused_keys_max=4, initial_q=start + [0.0, 0.1, 0.0, 0.0],
                      safety={"auto_move_to_start": False})
    addr = address(srv)

    def rejected_events(rid):
        return sum(e["event"] == "rejected" and e["rollout_id"] == rid for e in events(tmp_path / "store"))
    try:
        # 6 outcomes rejected at the start (by the worker: cached for retries), 3 kept, the oldest dropped
        for i in range(6):
            assert raw_call(addr, "execute", rollout_id=f"b:{i}", params=expert().tolist(), seed=1)["status"] == "rejected"
        assert len(srv.service.final) == 3
        raw_call(addr, "execute", rollout_id="b:5", params=expert().tolist(), seed=1)  # cached: not run again
        raw_call(addr, "execute", rollout_id="b:0", params=expert().tolist(), seed=1)  # dropped: runs again
        assert rejected_events("b:5") == 1 and rejected_events("b:0") == 2 and len(srv.service.final) == 3
        # refused keys: 8 distinct keys refused twice each, 4 remembered
        for _ in range(2):
            for i in range(8):
                srv.transport.refused(f"key{i}".encode())
        assert srv.refused_keys == [f"key{i}" for i in range(4, 8)]
        # status from the counters: never re-reads events.jsonl, and stays right
        import envs.hardware.server.journal as J

        def no_reads(*a, **k):
            raise AssertionError("status re-read events.jsonl")
        monkeypatch.setattr(J, "_read_events", no_reads)
        before = raw_call(addr, "status")["result"]["completed"]
        for i in range(2):
            srv.backend.set_measured(SafetyChecker().check_rollout(expert(), 0.5).q[0])  # at the start pose
            assert raw_call(addr, "execute", rollout_id=f"c:{i}", params=expert().tolist(), seed=i,
                            time_limit=0.5)["status"] == "ok"
        assert raw_call(addr, "status")["result"]["completed"] == before + 2
    finally:
        srv.stop()


def _imports(path: Path) -> list[str]:
    import ast

    tree = ast.parse(path.read_text())
    return [n.module for n in ast.walk(tree) if isinstance(n, ast.ImportFrom) and n.module] + \
           [a.name for n in ast.walk(tree) if isinstance(n, ast.Import) for a in n.names]


def test_the_layout_is_the_architecture_and_the_simulated_world_imports_no_hardware():
    hw = ROOT / "envs" / "hardware"
    parts = ("client", "server", "backends", "tools")

    def part(name):  # the subpackage an import names, or None (a shared module, or not envs.hardware)
        bits = name.split(".")
        return bits[2] if bits[:2] == ["envs", "hardware"] and len(bits) > 2 and bits[2] in parts else None

    # the shared modules import neither side; each side imports the shared ones, the server the backends
    may_import = {"shared": set(), "client": {"client"}, "backends": {"backends"},
                  "server": {"server", "backends"}, "tools": set(parts)}
    for where, allowed in may_import.items():
        files = sorted(hw.glob("*.py")) if where == "shared" else sorted((hw / where).glob("*.py"))
        assert files, where
        for f in files:
            bad = [n for n in _imports(f) if part(n) is not None and part(n) not in allowed]
            assert not bad, (f, bad)
    for mod, other in (("server/transport", "envs.hardware.server.service"),
                       ("server/service", "envs.hardware.server.executor")):
        assert other not in _imports(hw / f"{mod}.py"), (mod, other)
    # the simulated world (its Gymnasium registrations included) never imports the robot adapter
    for f in sorted((ROOT / "envs").glob("*.py")):
        assert not [n for n in _imports(f) if n == "envs.hardware" or n.startswith("envs.hardware.")], f


# ----------------------------------------------------------------------------- 5. keys, validation latency
def test_keys_are_written_0600_and_a_readable_secret_is_refused(tmp_path):
    r = subprocess.run([PY, "-m", "envs.hardware.keys", str(tmp_path / "k"), "server"], cwd=ROOT, env=python_env(),
                       capture_output=True, text=True, timeout=60)
    assert r.returncode == 0, r.stderr
    sec = tmp_path / "k" / "server.key_secret"
    assert stat.S_IMODE(sec.stat().st_mode) == 0o600
    create(tmp_path / "c", "client")
    assert stat.S_IMODE((tmp_path / "c" / "client.key_secret").stat().st_mode) == 0o600
    with pytest.raises(FileExistsError):
        create(tmp_path / "c", "client")
    sec.chmod(0o644)
    curve = CurveConfig(server_secret_file=str(sec), clients_dir=str(tmp_path / "c"), required=True)
    with pytest.raises(PermissionError, match="0644"):
        WamServer(SimBackend(), SafetyChecker(), tmp_path / "s", bind="tcp://127.0.0.1:*", pub_bind=None, curve=curve)


def test_validate_of_a_130_s_trajectory_leaves_abort_and_heartbeat_on_time(tmp_path):
    srv = make_server(tmp_path, time_limit=130.0)
    addr = address(srv)
    hb = HeartbeatMonitor(f"tcp://127.0.0.1:{srv.pub_port}")
    try:
        hb.wait(5)
        beats, stop = [], threading.Event()

        def listen():
            while not stop.is_set():
                try:
                    hb.wait(0.5)
                    beats.append(time.monotonic())
                except ServerUnavailable:
                    pass
        lt = threading.Thread(target=listen, daemon=True)
        lt.start()
        t0 = time.monotonic()
        t, out = in_thread(lambda: raw_call(addr, "validate", params=expert().tolist(), time_limit=130.0, timeout=60))
        time.sleep(0.3)
        a0 = time.monotonic()
        assert raw_call(addr, "abort", timeout=5)["status"] == "ok"
        abort_latency = time.monotonic() - a0
        t.join(60)
        t1 = time.monotonic()
        stop.set()
        lt.join(5)
        assert out["value"]["status"] == "ok" and out["value"]["result"]["n_steps"] == 65000
        assert t1 - t0 > 0.5  # the validate took long enough for the figures to mean something
        during = [b for b in beats if t0 <= b <= t1]
        gap = max(np.diff([t0, *during, t1]))
        assert abort_latency < 0.5 and gap < 0.6, (abort_latency, gap)
    finally:
        hb.close()
        srv.stop()


# ----------------------------------------------------------------------------- the commands
def test_bench_latency_and_record_commands(tmp_path):
    out = tmp_path / "latency.json"
    r = subprocess.run([PY, "-m", "envs.hardware.tools.bench_latency", "--no-before", "--repeats", "1", "--out", str(out)],
                       cwd=ROOT, env=python_env(), capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stderr[-3000:]
    res = json.loads(out.read_text())
    run = res["after"]["runs"][0]
    assert run["validate_status"] == "ok" and run["abort_ok"] and "before" not in res
    assert run["abort_latency_s"] < 0.5 and run["max_heartbeat_gap_s"] < 0.6 and res["machine"]["cpu_count"] >= 1
    rec = tmp_path / "rec.jsonl"
    r = subprocess.run([PY, "-m", "envs.hardware.tools.record", str(rec), "--seed", "11", "--duration", "0.5"],
                       cwd=ROOT, env=python_env(), capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stderr[-3000:]
    assert len(rec.read_text().splitlines()) == 60  # 0.5 s at 120 Hz
