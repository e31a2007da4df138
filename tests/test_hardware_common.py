"""Helpers of the hardware tests (no tests here): servers on free loopback ports, raw requests."""

from __future__ import annotations

import os
import socket
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np
import zmq

from envs.config import task_config
from envs.hardware import protocol as P
from envs.hardware.backends.sim import SimBackend
from envs.hardware.client.client import WamClient
from envs.hardware.safety import SafetyChecker, safety_config
from envs.hardware.server.server import CurveConfig, WamServer
from envs.policies import expert_init, hand_tuned

ROOT = Path(__file__).resolve().parents[1]
PY = sys.executable  # the interpreter running the tests, whatever environment holds the project
DATA = ROOT / "tests" / "data" / "hardware"


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def make_server(tmp_path, time_limit=1.5, noise="default", safety=None, realtime_factor=0.0,
                initial_q=None, inject=None, curve=None, **kw) -> WamServer:
    backend = SimBackend(task_cfg=task_config(noise=noise, time_limit=time_limit), realtime_factor=realtime_factor,
                         initial_q=initial_q, inject=inject)
    checker = SafetyChecker(safety_config(**(safety or {})))
    return WamServer(backend, checker, Path(tmp_path) / "store", bind="tcp://127.0.0.1:*",
                     pub_bind="tcp://127.0.0.1:*", max_time_limit=time_limit, curve=curve or CurveConfig(),
                     **kw).start()


def address(server: WamServer) -> str:
    return f"tcp://127.0.0.1:{server.port}"


def env_kwargs(server_or_addr, tmp_path, **kw) -> dict:
    addr = server_or_addr if isinstance(server_or_addr, str) else address(server_or_addr)
    out = dict(address=addr, time_limit=1.5, noise="default", operator="auto",
               journal_dir=str(Path(tmp_path) / "journal"), request_timeout=20.0, retries=2)
    out.update(kw)
    return out


def raw_call(addr: str, call: str, timeout=10.0, **args) -> dict:
    """One request without the client's checks or retries (a fresh REQ socket)."""
    return raw_send(addr, P.pack(P.request(call, **args)), timeout)


def raw_send(addr: str, payload: bytes, timeout=10.0) -> dict:
    ctx = zmq.Context.instance()
    s = ctx.socket(zmq.REQ)
    s.setsockopt(zmq.LINGER, 0)
    s.connect(addr)
    try:
        s.send(payload)
        if not s.poll(int(timeout * 1000)):
            raise TimeoutError("no reply")
        return P.unpack_reply(s.recv())
    finally:
        s.close(linger=0)


def twin_state(server: WamServer) -> tuple:
    be = server.backend
    return be.executions, be.moves, tuple(be.measured_joints().round(12))


def thetas(n: int, std=0.003, seed=0) -> np.ndarray:
    """Exploration around expert_init, where a learner on the robot starts (hand_tuned is tuned in
    simulation only: its shorter first stroke segment asks the reference for more torque)."""
    rng = np.random.default_rng(seed)
    return expert_init().numpy()[None] + std * rng.standard_normal((n, 21))


def expert() -> np.ndarray:
    return expert_init().numpy().copy()


def start_server_process(tmp_path, port: int, pub_port: int, *overrides, log_name="server.log"):
    """`python -m envs.hardware.server backend=sim ...` in a subprocess; returns it once it answers."""
    log = open(Path(tmp_path) / log_name, "ab")
    cmd = [PY, "-m", "envs.hardware.server", "backend=sim", f"bind=tcp://127.0.0.1:{port}",
           f"pub_bind=tcp://127.0.0.1:{pub_port}", f"store_dir={Path(tmp_path) / 'store'}", *overrides]
    proc = subprocess.Popen(cmd, cwd=ROOT, stdout=log, stderr=subprocess.STDOUT,
                            env={**os.environ, "PYTHONUNBUFFERED": "1"})
    client = WamClient(f"tcp://127.0.0.1:{port}", request_timeout=0.5, retries=0)
    deadline = time.monotonic() + 60
    try:
        while True:
            if proc.poll() is not None:
                raise RuntimeError(f"server exited: {(Path(tmp_path) / log_name).read_text()[-2000:]}")
            try:
                client.status()
                return proc
            except Exception:
                if time.monotonic() > deadline:
                    proc.kill()
                    raise
    finally:
        client.close()


def python_env() -> dict:
    return {**os.environ, "PYTHONUNBUFFERED": "1"}


__all__ = ["DATA", "PY", "ROOT", "address", "env_kwargs", "expert", "free_port", "make_server", "python_env",
           "raw_call", "raw_send", "start_server_process", "thetas", "twin_state", "sys"]


def in_thread(fn):
    """Run fn() on a daemon thread: (thread, {"value": ... | "error": ...}) once it ends."""
    out = {}

    def run():
        try:
            out["value"] = fn()
        except BaseException as e:  # noqa: BLE001 - reported by the test
            out["error"] = e

    t = threading.Thread(target=run, daemon=True)
    t.start()
    return t, out
