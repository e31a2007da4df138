"""Faults, security and bad input against the sim twin over loopback: no rollout lost, none executed
twice; unknown clients refused; malformed and fuzzed messages answered while the server keeps serving."""

from __future__ import annotations

import json
import socket
import threading
import time

import msgpack
import numpy as np
import pytest
import torch
import zmq
from tensordict import TensorDict
from test_hardware_common import (in_thread, address, env_kwargs, expert, free_port, make_server, raw_call, raw_send,
                                  start_server_process, thetas)

from envs.episodic import JugglingEpisodicEnv
from envs.hardware import protocol as P
from envs.hardware.client.client import HeartbeatMonitor, ProtocolMismatch, ServerUnavailable, WamClient
from envs.hardware.client.env import RolloutAborted, WamEpisodicEnv
from envs.hardware.keys import create, is_loopback
from envs.hardware.server.server import CurveConfig, WamServer


def events(tmp_path, name="store"):
    f = tmp_path / name / "events.jsonl"
    return [json.loads(x) for x in f.read_text().splitlines()] if f.exists() else []


def count(evs, kind, rid=None):
    return sum(e["event"] == kind and (rid is None or e["rollout_id"] == rid) for e in evs)


def sim_duration(theta, seed, time_limit):
    env = JugglingEpisodicEnv(1, noise="default", time_limit=time_limit)
    try:
        return float(env.evaluate(theta, 1, seed=seed)["duration"][0])
    finally:
        env.close()


def wait_for_state(addr, state, timeout=20.0):
    t0 = time.monotonic()
    while time.monotonic() - t0 < timeout:
        try:
            if raw_call(addr, "status", timeout=0.5)["result"]["state"] == state:
                return
        except TimeoutError:
            pass
        time.sleep(0.02)
    raise AssertionError(f"server never reached state {state}")


# ----------------------------------------------------------------------------- slow replies, duplicates
def test_reply_slower_than_the_timeout_and_duplicate_requests_execute_once(tmp_path):
    srv = make_server(tmp_path, time_limit=1.0, realtime_factor=1.0)
    hb = HeartbeatMonitor(f"tcp://127.0.0.1:{srv.pub_port}")
    try:
        env = WamEpisodicEnv(1, **env_kwargs(srv, tmp_path, time_limit=1.0, request_timeout=0.3, retries=20))
        beats = []
        stop = threading.Event()

        def listen():
            while not stop.is_set():
                try:
                    beats.append(hb.wait(0.5))
                except ServerUnavailable:
                    pass
        lt = threading.Thread(target=listen, daemon=True)
        lt.start()
        out = env.evaluate(expert(), 1, seed=1)
        stop.set()
        lt.join()
        assert env.client.timeouts >= 2  # the 1 s rollout outlasted several 0.3 s tries
        assert out["duration"][0] == sim_duration(expert(), 1, 1.0)
        assert srv.backend.executions == 1
        evs = events(tmp_path)
        rid = next(e["rollout_id"] for e in evs if e["event"] == "completed")
        assert count(evs, "started", rid) == 1 and count(evs, "completed", rid) == 1
        running = [b for b in beats if b["state"] == "executing"]
        assert running and running[0]["rollout_id"] == rid and len(running[0]["q"]) == 4
        # a duplicate of a completed request (e.g. its reply was lost): the stored result, not a second run
        rep = raw_call(address(srv), "execute", rollout_id=rid, params=expert().tolist(), seed=1, time_limit=1.0)
        assert rep["status"] == "ok" and rep["result"]["replayed"] is True
        assert rep["result"]["duration"] == out["duration"][0]
        # the same id with other params is refused, never executed
        rep = raw_call(address(srv), "execute", rollout_id=rid, params=thetas(1)[0].tolist(), seed=1, time_limit=1.0)
        assert rep["status"] == "error" and rep["error"]["code"] == "id_conflict"
        assert srv.backend.executions == 1
        env.close()
    finally:
        hb.close()
        srv.stop()


class DroppingProxy:
    """A TCP proxy between client and server whose connections can be cut (a dropped link)."""

    def __init__(self, target_port: int):
        self.target = target_port
        self.lsock = socket.socket()
        self.lsock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        self.lsock.bind(("127.0.0.1", 0))
        self.lsock.listen(8)
        self.port = self.lsock.getsockname()[1]
        self.conns: list[socket.socket] = []
        self.drops = 0
        self._lock = threading.Lock()
        threading.Thread(target=self._accept, daemon=True).start()

    def _accept(self):
        while True:
            try:
                c, _ = self.lsock.accept()
            except OSError:
                return
            s = socket.create_connection(("127.0.0.1", self.target))
            with self._lock:
                self.conns += [c, s]
            for a, b in ((c, s), (s, c)):
                threading.Thread(target=self._pump, args=(a, b), daemon=True).start()

    @staticmethod
    def _pump(a, b):
        try:
            while True:
                data = a.recv(65536)
                if not data:
                    break
                b.sendall(data)
        except OSError:
            pass
        for x in (a, b):
            try:
                x.close()
            except OSError:
                pass

    def drop(self):
        with self._lock:
            for c in self.conns:
                try:
                    c.shutdown(socket.SHUT_RDWR)
                    c.close()
                except OSError:
                    pass
            self.conns = []
            self.drops += 1

    def close(self):
        self.lsock.close()
        self.drop()


def test_dropped_connection_mid_rollout_loses_nothing_and_executes_once(tmp_path):
    srv = make_server(tmp_path, time_limit=1.0, realtime_factor=1.0)
    proxy = DroppingProxy(srv.port)
    try:
        # the timeout outlasts the rollout: only the lost reply can make the client retry
        env = WamEpisodicEnv(1, **env_kwargs(f"tcp://127.0.0.1:{proxy.port}", tmp_path, time_limit=1.0,
                                             request_timeout=2.5, retries=3))
        t, out = in_thread(lambda: env.evaluate(expert(), 1, seed=2))
        wait_for_state(address(srv), "executing")
        proxy.drop()  # the link goes down while the arm moves; the reply will have nowhere to go
        t.join(30)
        assert "error" not in out, out.get("error")
        assert out["value"]["duration"][0] == sim_duration(expert(), 2, 1.0)
        assert srv.backend.executions == 1 and env.client.timeouts == 1 and proxy.drops == 1
        evs = events(tmp_path)
        assert count(evs, "completed") == 1 and count(evs, "replayed") == 1  # the retry got the stored result
        env.close()
    finally:
        proxy.close()
        srv.stop()


# ----------------------------------------------------------------------------- crashes
def test_server_killed_mid_rollout_then_restarted_no_rollout_lost_none_executed_twice(tmp_path):
    port, pub = free_port(), free_port()
    over = ["backend.time_limit=1.5", "backend.realtime_factor=1.0"]
    proc = start_server_process(tmp_path, port, pub, *over)
    addr = f"tcp://127.0.0.1:{port}"
    try:
        env = WamEpisodicEnv(3, seed=20, **env_kwargs(addr, tmp_path, request_timeout=0.5, retries=120))
        th = torch.as_tensor(thetas(3, std=0.003, seed=4))
        t, out = in_thread(lambda: env.step(TensorDict({"action": th}, [3]))["next"])
        # kill the server while the second rollout of the batch runs
        deadline = time.monotonic() + 30
        while count(events(tmp_path), "completed") < 1 and time.monotonic() < deadline:
            time.sleep(0.05)
        wait_for_state(addr, "executing")
        proc.kill()
        proc.wait()
        proc = start_server_process(tmp_path, port, pub, *over, log_name="server2.log")
        t.join(60)
        assert "error" not in out, out.get("error")
        got = out["value"]["duration"].flatten().tolist()
        sim = JugglingEpisodicEnv(3, noise="default", seed=20, time_limit=1.5)
        want = sim.step(TensorDict({"action": th}, [3]))["next"]["duration"].flatten().tolist()
        sim.close()
        assert got == want  # nothing lost: every rollout of the batch has its result
        evs = events(tmp_path)
        completed = [e["rollout_id"] for e in evs if e["event"] == "completed"]
        assert len(completed) == len(set(completed)) == 3  # none executed twice to completion
        interrupted = [e["rollout_id"] for e in evs if e["event"] == "interrupted"]
        assert len(interrupted) == 1 and interrupted[0] in completed  # the killed one ran again, once
        env.close()
    finally:
        proc.kill()
        proc.wait()


def test_client_restart_uses_its_journal_and_the_server_store(tmp_path):
    srv = make_server(tmp_path)
    th = torch.as_tensor(thetas(3, std=0.003, seed=7))
    try:
        kw = env_kwargs(srv, tmp_path, run_id="run7")
        a = WamEpisodicEnv(3, seed=100, **kw)
        ra = a.step(TensorDict({"action": th}, [3]))["next"]
        a.close()
        assert srv.backend.executions == 3
        # a restarted client with the same journal: answered from it, not one request executed
        b = WamEpisodicEnv(3, seed=100, **kw)
        rb = b.step(TensorDict({"action": th}, [3]))["next"]
        b.close()
        assert torch.equal(ra["duration"], rb["duration"]) and b.executed == 0
        assert srv.backend.executions == 3 and count(events(tmp_path), "replayed") == 0
        # a client that crashed before journaling (journal lost): the server's stored results
        c = WamEpisodicEnv(3, seed=100, **{**kw, "journal_dir": str(tmp_path / "journal2")})
        rc = c.step(TensorDict({"action": th}, [3]))["next"]
        c.close()
        assert torch.equal(ra["duration"], rc["duration"]) and c.executed == 0
        assert srv.backend.executions == 3 and count(events(tmp_path), "replayed") == 3
    finally:
        srv.stop()


def test_abort_stops_the_rollout_and_it_can_run_again(tmp_path):
    srv = make_server(tmp_path, time_limit=1.5, realtime_factor=1.0)
    try:
        env = WamEpisodicEnv(1, **env_kwargs(srv, tmp_path, request_timeout=5.0))
        t, out = in_thread(lambda: env.evaluate(expert(), 1, seed=3))
        wait_for_state(address(srv), "executing")
        rep = raw_call(address(srv), "abort")
        assert rep["status"] == "ok" and rep["result"]["aborting"]
        t.join(10)
        assert isinstance(out.get("error"), RolloutAborted)
        assert count(events(tmp_path), "aborted") == 1 and count(events(tmp_path), "completed") == 0
        # a retry of the aborted id gets the same answer, it does not run again
        rid = next(e["rollout_id"] for e in events(tmp_path) if e["event"] == "aborted")
        rep = raw_call(address(srv), "execute", rollout_id=rid, params=expert().tolist(), seed=3, time_limit=1.5)
        assert rep["status"] == "aborted" and srv.backend.executions == 1
        # the run goes on (e.g. resumed) with the next attempt of the same params and seed
        srv.backend.realtime_factor = 0.0
        assert env.evaluate(expert(), 1, seed=3)["duration"][0] == sim_duration(expert(), 3, 1.5)
        assert srv.backend.executions == 2
        env.close()
    finally:
        srv.stop()


# ----------------------------------------------------------------------------- security
def test_curve_admits_listed_clients_and_refuses_and_logs_others(tmp_path):
    keys = tmp_path / "keys"
    create(keys / "server", "server")
    create(keys / "allowed", "lab_pc")
    create(keys / "other", "intruder")
    clients = keys / "clients"
    clients.mkdir()
    (clients / "lab_pc.key").write_bytes((keys / "allowed" / "lab_pc.key").read_bytes())
    curve = CurveConfig(server_secret_file=str(keys / "server" / "server.key_secret"), clients_dir=str(clients),
                        required=True)
    srv = make_server(tmp_path, curve=curve)
    server_pub = str(keys / "server" / "server.key")
    try:
        ok = WamClient(address(srv), request_timeout=5, retries=0, server_public_key=server_pub,
                       client_secret_key=str(keys / "allowed" / "lab_pc.key_secret"))
        assert ok.status()["curve"] is True
        env = WamEpisodicEnv(1, **env_kwargs(srv, tmp_path, server_public_key=server_pub,
                                             client_secret_key=str(keys / "allowed" / "lab_pc.key_secret"),
                                             heartbeat_address=f"tcp://127.0.0.1:{srv.pub_port}"))
        assert env.evaluate(expert(), 1, seed=1)["duration"][0] == sim_duration(expert(), 1, 1.5)
        env.close()
        bad = WamClient(address(srv), request_timeout=0.7, retries=1, server_public_key=server_pub,
                        client_secret_key=str(keys / "other" / "intruder.key_secret"))
        with pytest.raises(ServerUnavailable, match="refused this client's CURVE key"):
            bad.status()
        plain = WamClient(address(srv), request_timeout=0.7, retries=0)  # no keys at all
        with pytest.raises(ServerUnavailable):
            plain.status()
        intruder = (keys / "other" / "intruder.key").read_text()
        assert srv.refused_keys and all(k in intruder for k in srv.refused_keys)
        assert any(e["event"] == "refused_client" for e in events(tmp_path))
        with pytest.raises(ServerUnavailable):  # nor can it reach the env
            WamEpisodicEnv(1, **env_kwargs(srv, tmp_path / "x", request_timeout=0.5, retries=0))
        assert srv.backend.executions == 1
        for c in (ok, bad, plain):
            c.close()
    finally:
        srv.stop()


def test_non_loopback_bind_requires_curve_keys(tmp_path):
    assert is_loopback("tcp://127.0.0.1:5555") and is_loopback("tcp://localhost:1") and is_loopback("tcp://[::1]:1")
    assert not is_loopback("tcp://0.0.0.0:5555") and not is_loopback("tcp://*:5555") and not is_loopback("tcp://10.1.2.3:1")
    from envs.hardware.backends.sim import SimBackend
    from envs.hardware.safety import SafetyChecker
    for bind in ("tcp://0.0.0.0:5999", "tcp://*:5999", "tcp://192.168.1.10:5999"):
        with pytest.raises(ValueError, match="requires CURVE keys"):
            WamServer(SimBackend(), SafetyChecker(), tmp_path / "s", bind=bind, pub_bind=None)


# ----------------------------------------------------------------------------- bad input
def test_malformed_and_fuzzed_messages_get_an_error_reply_and_the_server_keeps_serving(tmp_path):
    srv = make_server(tmp_path)
    addr = address(srv)
    try:
        cases = [b"", b"\xc1", b"not msgpack at all", msgpack.packb([1, 2, 3]), msgpack.packb("status"),
                 msgpack.packb({"call": "status"}), msgpack.packb({1: 2}),
                 msgpack.packb({"v": 2, "id": "a", "call": "status", "args": {}}),
                 msgpack.packb({"v": 1, "id": "a", "call": "move_fast", "args": {}}),
                 msgpack.packb({"v": 1, "id": "a", "call": "status", "args": [1]}),
                 msgpack.packb({"v": 1, "id": "a" * 100, "call": "status", "args": {}}),
                 msgpack.packb({"v": 1, "id": "a", "call": "execute", "args": {"params": {"__nd__": 1, "dtype": "<f8",
                                                                                          "shape": [21], "data": b"x"}}}),
                 msgpack.packb({"v": 1, "id": "a", "call": "status", "args": {}, "extra": 1})]
        for payload in cases:
            rep = raw_send(addr, payload)
            assert rep["status"] == "error" and rep["error"]["code"] in ("malformed", "schema", "version"), (payload, rep)
        assert raw_send(addr, cases[7])["error"]["code"] == "version"
        rng = np.random.default_rng(0)
        atoms = [None, True, -1, 2**40, 1.5, float("nan"), "x", b"\x00", [], {}, "execute", "status", 1]
        def rand_obj(depth=0):
            k = rng.integers(0, 4 if depth < 3 else 1)
            if k == 0:
                return atoms[rng.integers(len(atoms))]
            if k == 1:
                return [rand_obj(depth + 1) for _ in range(rng.integers(0, 4))]
            keys = ["v", "id", "call", "args", "params", "rollout_id", "seed", "time_limit", "zz"]
            return {str(keys[rng.integers(len(keys))]): rand_obj(depth + 1) for _ in range(rng.integers(0, 5))}
        for i in range(150):
            if i % 3 == 0:
                payload = rng.bytes(int(rng.integers(1, 200)))
            elif i % 3 == 1:
                payload = msgpack.packb(rand_obj())
            else:  # a valid envelope with random arguments
                payload = msgpack.packb({"v": 1, "id": f"f{i}", "call": ["execute", "validate", "status"][i % 2],
                                         "args": rand_obj() if rng.random() < 0.5 else {
                                             "rollout_id": rand_obj(), "params": rand_obj(), "seed": rand_obj()}})
            rep = raw_send(addr, payload)
            assert rep["status"] in ("error", "rejected", "ok"), rep
        # a DEALER without the empty delimiter gets its replies framed as it sent: [reply]
        d = zmq.Context.instance().socket(zmq.DEALER)
        d.setsockopt(zmq.LINGER, 0)
        d.connect(addr)
        d.send(b"garbage")
        assert d.poll(5000)
        frames = d.recv_multipart()
        rep = P.unpack_reply(frames[0])
        assert len(frames) == 1 and rep["status"] == "error" and rep["error"]["field"] == "message"
        d.send(P.pack(P.request("status")))
        assert d.poll(5000)
        frames = d.recv_multipart()
        assert len(frames) == 1 and P.unpack_reply(frames[0])["status"] == "ok"
        d.send_multipart([b"", P.pack(P.request("status"))])  # a DEALER speaking REQ's framing
        assert d.poll(5000)
        frames = d.recv_multipart()
        assert len(frames) == 2 and frames[0] == b"" and P.unpack_reply(frames[1])["status"] == "ok"
        d.close()
        assert raw_call(addr, "status")["status"] == "ok"  # still serving
        assert srv.backend.executions == 0
    finally:
        srv.stop()


def test_client_fails_closed_without_server_or_on_a_version_mismatch(tmp_path):
    port = free_port()
    with pytest.raises(ServerUnavailable):
        WamEpisodicEnv(1, **env_kwargs(f"tcp://127.0.0.1:{port}", tmp_path, request_timeout=0.3, retries=1))
    # a server that speaks protocol version 2
    ctx = zmq.Context.instance()
    rtr = ctx.socket(zmq.ROUTER)
    rtr.setsockopt(zmq.LINGER, 0)
    rtr.bind(f"tcp://127.0.0.1:{port}")
    stop = threading.Event()

    def fake():
        while not stop.is_set():
            if rtr.poll(50):
                ident, _, body = rtr.recv_multipart()
                req = msgpack.unpackb(body)
                rtr.send_multipart([ident, b"", msgpack.packb({"v": 2, "id": req["id"], "status": "ok", "result": {}})])
    t = threading.Thread(target=fake, daemon=True)
    t.start()
    try:
        with pytest.raises(ProtocolMismatch, match="version 2"):
            WamEpisodicEnv(1, **env_kwargs(f"tcp://127.0.0.1:{port}", tmp_path, request_timeout=2, retries=0))
    finally:
        stop.set()
        t.join()
        rtr.close()


def test_twin_with_other_noise_or_limits_is_refused(tmp_path):
    srv = make_server(tmp_path, noise="none")
    try:
        with pytest.raises(ValueError, match="noise differs"):
            WamEpisodicEnv(1, **env_kwargs(srv, tmp_path, noise="default"))
        with pytest.raises(ValueError, match="more than the server allows"):
            WamEpisodicEnv(1, **env_kwargs(srv, tmp_path, noise="none", time_limit=5.0))
        with pytest.raises(ValueError, match="reward_threshold"):
            WamEpisodicEnv(1, **env_kwargs(srv, tmp_path, noise="none", reward_threshold=0.5))
        env = WamEpisodicEnv(1, **env_kwargs(srv, tmp_path, noise="none"))
        assert env.evaluate(expert(), 1)["seeds"].tolist() == [-1]
        env.close()
    finally:
        srv.stop()
