"""Abort latency and heartbeat gap while the server validates a 130 s trajectory.

    python -m envs.hardware.tools.bench_latency --out results/hardware/latency.json
    python -m envs.hardware.tools.bench_latency --before-ref 760adb5 --repeats 5 --out ...

For each code tree ("before": the commit `--before-ref`, exported with `git archive` into a
temporary directory; "after": this checkout) it starts the real command line,
`python -m envs.hardware.server backend=sim backend.time_limit=130` on loopback, subscribes to its
heartbeat, and `--repeats` times: sends `validate` of the expert initialisation for 130 s from
one client, 0.3 s later `abort` and `status` from another, and records the round trip of each,
the validate's own time, and the largest gap between heartbeats (interval 0.25 s) from the
validate's request to its reply. Both trees run in one invocation, one after the other, on the
same machine, with the same interpreter; the JSON names the machine, the commits and the load.
"""

from __future__ import annotations

import argparse
import os
import platform
import socket
import subprocess
import sys
import tarfile
import tempfile
import threading
import time
from pathlib import Path

import numpy as np
import zmq

from envs.hardware.tools import write_result

ROOT = Path(__file__).resolve().parents[3]


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _req(ctx, addr, payload: bytes, timeout: float) -> tuple[float, bytes | None]:
    s = ctx.socket(zmq.REQ)
    s.setsockopt(zmq.LINGER, 0)
    s.connect(addr)
    try:
        t0 = time.monotonic()
        s.send(payload)
        if not s.poll(int(timeout * 1000)):
            return time.monotonic() - t0, None
        data = s.recv()
        return time.monotonic() - t0, data
    finally:
        s.close(linger=0)


def _request(call: str, **args) -> bytes:
    import msgpack
    import uuid

    return msgpack.packb({"v": 1, "id": uuid.uuid4().hex, "call": call, "args": args}, use_bin_type=True)


def measure_tree(tree: Path, repeats: int, log_dir: Path) -> dict:
    """Start the server of `tree` and measure; the tree's own `envs` package is imported."""
    import msgpack

    from envs.policies import expert_init

    port, pub = _free_port(), _free_port()
    store = Path(tempfile.mkdtemp(prefix="bench_latency_store_"))
    log = open(log_dir / f"server_{tree.name}.log", "wb")
    env = {**os.environ, "PYTHONUNBUFFERED": "1", "PYTHONPATH": str(tree)}
    cmd = [sys.executable, "-m", "envs.hardware.server", "backend=sim", "backend.time_limit=130",
           f"bind=tcp://127.0.0.1:{port}", f"pub_bind=tcp://127.0.0.1:{pub}", f"store_dir={store}",
           "log_level=WARNING"]
    proc = subprocess.Popen(cmd, cwd=tree, env=env, stdout=log, stderr=subprocess.STDOUT)
    ctx = zmq.Context.instance()
    addr = f"tcp://127.0.0.1:{port}"
    params = [float(x) for x in expert_init().numpy()]
    runs = []
    try:
        deadline = time.monotonic() + 120
        while True:
            if proc.poll() is not None:
                raise RuntimeError(f"the server of {tree} exited: {(log_dir / f'server_{tree.name}.log').read_text()[-2000:]}")
            _, rep = _req(ctx, addr, _request("status"), 0.5)
            if rep is not None:
                status = msgpack.unpackb(rep)
                break
            if time.monotonic() > deadline:
                raise RuntimeError("the server did not answer within 120 s")
        sub = ctx.socket(zmq.SUB)
        sub.setsockopt(zmq.LINGER, 0)
        sub.setsockopt(zmq.SUBSCRIBE, b"heartbeat")
        sub.connect(f"tcp://127.0.0.1:{pub}")
        beats, stop = [], threading.Event()

        def listen():
            while not stop.is_set():
                if sub.poll(50):
                    sub.recv_multipart()
                    beats.append(time.monotonic())
        lt = threading.Thread(target=listen, daemon=True)
        lt.start()
        time.sleep(1.0)  # the subscription is up
        for _ in range(repeats):
            out = {}

            def validate():
                t0 = time.monotonic()
                out["t0"] = t0
                dt, rep = _req(ctx, addr, _request("validate", params=params, time_limit=130.0), 120)
                out["t1"] = time.monotonic()
                out["validate_s"] = dt
                out["validate_status"] = None if rep is None else msgpack.unpackb(rep)["status"]
            vt = threading.Thread(target=validate)
            vt.start()
            time.sleep(0.3)
            abort_s, rep = _req(ctx, addr, _request("abort"), 30)
            abort_ok = rep is not None and msgpack.unpackb(rep)["status"] == "ok"
            status_s, rep = _req(ctx, addr, _request("status"), 30)
            vt.join(180)
            t0, t1 = out["t0"], out["t1"]
            during = [b for b in beats if t0 <= b <= t1]
            gap = float(np.max(np.diff([t0, *during, t1])))
            runs.append({"validate_s": round(out["validate_s"], 4), "validate_status": out["validate_status"],
                         "abort_latency_s": round(abort_s, 4), "abort_ok": abort_ok,
                         "status_latency_s": round(status_s, 4), "max_heartbeat_gap_s": round(gap, 4)})
            time.sleep(0.5)
        stop.set()
        lt.join(5)
        sub.close(linger=0)
    finally:
        proc.terminate()
        try:
            proc.wait(30)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait()
        log.close()
    keys = ("abort_latency_s", "status_latency_s", "max_heartbeat_gap_s", "validate_s")
    return {"runs": runs, "server_id": status.get("result", {}).get("server_id"),
            **{f"max_{k}": max(r[k] for r in runs) for k in keys},
            **{f"median_{k}": float(np.median([r[k] for r in runs])) for k in keys}}


def _git(*args) -> str:
    return subprocess.run(["git", "-C", str(ROOT), *args], capture_output=True, text=True, check=True).stdout.strip()


def export_tree(ref: str, dest: Path) -> str:
    commit = _git("rev-parse", ref)
    data = subprocess.run(["git", "-C", str(ROOT), "archive", "--format=tar", commit], capture_output=True,
                          check=True).stdout
    tar = dest / "tree.tar"
    tar.write_bytes(data)
    with tarfile.open(tar) as t:
        t.extractall(dest / "before", filter="data")
    tar.unlink()
    return commit


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(prog="python -m envs.hardware.tools.bench_latency", description=__doc__.splitlines()[0])
    ap.add_argument("--before-ref", default=None,
                    help="the commit to measure as 'before' (default: the merge base of HEAD and main)")
    ap.add_argument("--no-before", action="store_true", help="measure this checkout only")
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--out", default=None)
    a = ap.parse_args(argv)
    if a.repeats < 1:
        raise SystemExit("--repeats must be >= 1")
    import mujoco

    res = {"command": "python -m envs.hardware.tools.bench_latency " + " ".join(argv if argv is not None else sys.argv[1:]),
           "machine": {"platform": platform.platform(), "processor": platform.processor() or platform.machine(),
                       "cpu_count": os.cpu_count(), "python": platform.python_version(), "pyzmq": zmq.pyzmq_version(),
                       "libzmq": zmq.zmq_version(), "mujoco": mujoco.__version__,
                       "load_average_at_start": [round(x, 2) for x in os.getloadavg()]},
           "setup": "server: python -m envs.hardware.server backend=sim backend.time_limit=130 (loopback, "
                    "heartbeat_interval 0.25 s); validate of expert_init for 130 s (65000 samples); abort and "
                    "status sent 0.3 s after the validate; heartbeat gap = the largest interval between the "
                    "validate's request, the heartbeats received, and its reply",
           "after": {"commit": _git("rev-parse", "HEAD"), "dirty": bool(_git("status", "--porcelain"))}}
    with tempfile.TemporaryDirectory(prefix="bench_latency_") as d:
        d = Path(d)
        if not a.no_before:
            ref = a.before_ref or _git("merge-base", "HEAD", "main")
            res["before"] = {"commit": export_tree(ref, d)}
            res["before"].update(measure_tree(d / "before", a.repeats, d))
        res["after"].update(measure_tree(ROOT, a.repeats, d))
    res["machine"]["load_average_at_end"] = [round(x, 2) for x in os.getloadavg()]
    write_result(res, a.out)


if __name__ == "__main__":
    main()
