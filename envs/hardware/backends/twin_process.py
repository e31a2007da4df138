"""The sim twin's controller in its own process, as a robot's real-time controller is.

`TwinProcess` is the server-side handle (a Backend); the physics runs in a child process
(multiprocessing, spawn) in an unchanged `SimBackend`. The watchdog state (the last kick, the
armed timeout, the server's stop) is shared memory, so the child enforces the watchdog itself:
if the server process is killed (kill -9) or frozen (SIGSTOP), its kicks stop, and the child
stops the twin's arm within the watchdog timeout and holds it, as the lab's controller must do
for the real WAM (PROTOCOL.md section 7). Every stop is appended to `trip_log` (JSON lines:
event, reason, wall_time, monotonic, q, sim_time, pid), and when the server process is gone the
child writes a `twin_exit` line with the joints it held and exits.

backend=sim runs the twin this way unless `backend.process: false` (the in-process SimBackend,
used by most tests, cannot outlive its server).
"""

from __future__ import annotations

import multiprocessing as mp
import os
import signal
import threading
import time

import numpy as np

from envs.hardware.backends.base import Aborted, ControllerLost
from envs.hardware.backends.watchdog import LocalWatchdogBackend, StopSignal, Watchdog

ALIVE_PERIOD = 0.01  # s between the child's signs of life


class _StrBox:
    """A short string in shared memory, with the `.value` interface of a Box."""

    def __init__(self, arr):
        self._arr = arr

    @property
    def value(self) -> str:
        return self._arr.value.decode(errors="replace")

    @value.setter
    def value(self, v: str) -> None:
        self._arr.value = str(v).encode()[:250]


class _Flag:
    """An abort flag in shared memory with the is_set() of an Event."""

    def __init__(self, v):
        self._v = v

    def is_set(self) -> bool:
        return bool(self._v.value)


def _child(conn, sim_kwargs, shared, parent_pid, trip_log):
    from envs.hardware.backends.sim import SimBackend

    signal.signal(signal.SIGINT, signal.SIG_IGN)  # a Ctrl-C goes to the whole group: the server decides
    kick, timeout, stop, abort, q, counts, arm_gen, alive = shared
    backend = None

    def beat():  # a sign of life: it stops when the process is frozen (SIGSTOP) or dead
        while True:
            alive.value = time.monotonic()
            time.sleep(ALIVE_PERIOD)
    threading.Thread(target=beat, name="twin-alive", daemon=True).start()

    def publish():
        if backend is not None:
            q[:] = backend.q.tolist()  # the loop updates backend.q after every chunk
            counts[0], counts[1] = backend.executions, backend.moves

    backend = SimBackend(**sim_kwargs, trip_log=trip_log, watchdog=Watchdog(kick, timeout),
                         stop_reason=_StrBox(stop), on_check=publish)
    publish()
    conn.send(("ready", os.getpid()))
    gen = arm_gen.value
    while True:
        if not conn.poll(0.02):
            if os.getppid() != parent_pid:
                backend.record("twin_exit", "the server process is gone: the arm holds where it stopped")
                return
            continue
        try:
            msg = conn.recv()
        except (EOFError, OSError):
            backend.record("twin_exit", "the server closed the link to the twin")
            return
        seq, op = msg[0], msg[1]
        msg = msg[1:]
        if op == "close":
            return
        if arm_gen.value != gen:  # the server armed the watchdog again: a trip no longer holds the arm
            gen = arm_gen.value
            backend._tripped = None
        def send(*reply) -> bool:
            try:
                conn.send((seq, *reply))
                return True
            except (OSError, EOFError):  # the server is gone: hold, say so, end
                backend.record("twin_exit", "the server process is gone: the arm holds where it stopped")
                return False

        try:
            if op == "execute":
                out = backend.execute(msg[1], msg[2], msg[3], _Flag(abort))
            elif op == "move":
                out = backend.move(msg[1], _Flag(abort))
            elif op == "set_measured":
                out = backend.set_measured(msg[1])
            else:
                raise ValueError(f"unknown twin operation {op!r}")
            publish()
            ok = send("ok", out)
        except Aborted as e:
            publish()
            ok = send("aborted", str(e), backend.watchdog_tripped())
        except Exception as e:  # noqa: BLE001 - reported to the server as a backend failure
            publish()
            ok = send("error", f"{type(e).__name__}: {e}")
        if not ok:
            return


class TwinProcess(LocalWatchdogBackend):
    """A SimBackend in a child process (same arguments), with the robot-side watchdog there."""

    name = "sim"

    def __init__(self, model_cfg=None, task_cfg=None, policy_cfg=None, realtime_factor: float = 0.0,
                 mocap_rate=None, initial_q=None, inject=None, trip_log: str | None = None,
                 start_timeout: float = 120.0, call_timeout: float = 1.0):
        from envs.config import ModelConfig, TaskConfig
        from envs.policy import PolicyConfig

        if not realtime_factor >= 0:
            raise ValueError(f"backend.realtime_factor must be >= 0, got {realtime_factor}")
        self.model_cfg = model_cfg or ModelConfig()
        self.task_cfg = task_cfg or TaskConfig()
        self.policy_cfg = policy_cfg or PolicyConfig()
        self.realtime_factor = float(realtime_factor)
        self.trip_log = trip_log
        ctx = mp.get_context("spawn")
        self._kick = ctx.Value("d", 0.0, lock=False)
        self._timeout = ctx.Value("d", 0.0, lock=False)
        self._stop = ctx.Array("c", 256, lock=False)
        self._abort = ctx.Value("b", 0, lock=False)
        self._q = ctx.Array("d", 4, lock=False)
        self._counts = ctx.Array("q", 2, lock=False)
        self._arm_gen = ctx.Value("q", 0, lock=False)
        self._alive = ctx.Value("d", time.monotonic(), lock=False)
        if not 0 < call_timeout <= 60:
            raise ValueError(f"backend.call_timeout must be in (0, 60] s, got {call_timeout!r}")
        self.call_timeout = float(call_timeout)
        self._seq = 0
        self._abandoned: int | None = None  # the sequence number of an operation the server gave up on
        self._pipe = threading.RLock()  # one operation on the pipe at a time
        self.watchdog = Watchdog(self._kick, self._timeout)
        self._stop_reason = _StrBox(self._stop)
        self._tripped: str | None = None
        self._conn, child_conn = ctx.Pipe()
        sim_kwargs = dict(model_cfg=self.model_cfg, task_cfg=self.task_cfg, policy_cfg=self.policy_cfg,
                          realtime_factor=realtime_factor, mocap_rate=mocap_rate, initial_q=initial_q, inject=inject)
        shared = (self._kick, self._timeout, self._stop, self._abort, self._q, self._counts, self._arm_gen,
                  self._alive)
        self.proc = ctx.Process(target=_child, args=(child_conn, sim_kwargs, shared, os.getpid(), trip_log),
                                name="wam-twin", daemon=True)
        self.proc.start()
        child_conn.close()
        if not self._conn.poll(start_timeout):
            self.proc.kill()
            raise RuntimeError(f"the twin process did not start within {start_timeout} s")
        tag, self.pid = self._conn.recv()
        self.mocap_rate = mocap_rate

    @property
    def pace(self) -> float:
        return self.realtime_factor

    @property
    def executions(self) -> int:
        return int(self._counts[0])

    @property
    def moves(self) -> int:
        return int(self._counts[1])

    def info(self) -> dict:
        return {"backend": self.name, "executions": self.executions, "moves": self.moves, "twin_pid": self.pid,
                "noise": {k: float(v) for k, v in vars(self.task_cfg.noise).items()},
                "time_limit": self.task_cfg.time_limit, "reward_threshold": self.task_cfg.reward_threshold}

    def measured_joints(self) -> np.ndarray:
        return np.array(self._q[:], dtype=np.float64)

    # ------------------------------------------------------------------ watchdog hooks
    def _on_arm(self) -> None:  # the child clears its own hold when it sees a new arm generation
        self._arm_gen.value += 1

    # ------------------------------------------------------------------ motion
    def health(self) -> str | None:
        """The twin's controller is lost when its process ended, when it showed no sign of life
        (a thread in it beats every 10 ms) for call_timeout s (frozen or starved), or while it
        has not yet ended an operation the server gave up on (it holds the arm stopped)."""
        if not self.proc.is_alive():
            return f"the twin's controller process ended (exit code {self.proc.exitcode})"
        quiet = time.monotonic() - self._alive.value
        if quiet > self.call_timeout:
            return f"the twin's controller is frozen: no sign of life for {quiet:.2f} s"
        if self._abandoned is not None and self._pipe.acquire(blocking=False):
            try:
                while self._abandoned is not None and self._conn.poll(0):
                    if self._conn.recv()[0] == self._abandoned:
                        self._abandoned = None
            except (EOFError, OSError):
                pass
            finally:
                self._pipe.release()
        if self._abandoned is not None:
            return "the twin's controller has not yet ended the operation the server gave up on"
        return None

    def _call(self, op, *args, abort=None):
        """One operation in the child, supervised: a lost controller (health()) or no answer
        within call_timeout of an abort ends it with ControllerLost, after setting the shared
        stop, so the child stops and holds the arm as soon as it runs again. Each request has a
        sequence number: a late answer to an abandoned one is never taken for a new one, and no
        new operation starts before the child has answered the abandoned one."""
        with self._pipe:
            fault = self.health()
            if fault is not None:
                raise ControllerLost(f"controller unavailable: {fault}")
            self._seq += 1
            seq = self._seq
            self._abort.value = 0
            self._conn.send((seq, op, *args))
            t_abort = None
            while True:
                lost = None
                try:
                    while self._conn.poll(0.02):
                        rep = self._conn.recv()
                        if rep[0] == seq:
                            return self._answer(rep[1:])
                except (EOFError, OSError):
                    lost = f"the link to the twin's controller closed during {op}"
                if lost is None and abort is not None and abort.is_set():
                    self._abort.value = 1
                    t_abort = t_abort or time.monotonic()
                    if time.monotonic() - t_abort > self.call_timeout:
                        lost = f"the twin's controller did not answer within {self.call_timeout} s of the stop ({op})"
                if lost is None:
                    fault = self.health()
                    lost = None if fault is None else f"{fault} (during {op})"
                if lost is not None:
                    self._abandoned = seq
                    self._stop_reason.value = f"controller lost: {lost}"
                    self._abort.value = 1
                    raise ControllerLost(lost)

    def _answer(self, rep):
        if rep[0] == "aborted":
            if rep[2]:
                self._tripped = rep[2]
            raise Aborted(rep[1])
        if rep[0] == "error":
            raise RuntimeError(f"twin: {rep[1]}")
        return rep[1]

    def move(self, traj, abort=None) -> None:
        self._call("move", traj, abort=abort)

    def execute(self, traj, seed, time_limit: float, abort=None, early_stop: bool = True) -> dict:
        if not early_stop:
            raise ValueError("the twin process always stops early, as the server's rollouts do")
        return self._call("execute", traj, seed, time_limit, abort=abort)

    def set_measured(self, q) -> None:
        self._call("set_measured", np.asarray(q, dtype=np.float64))

    def close(self) -> None:
        if self.proc.is_alive():
            try:
                self._conn.send((0, "close"))
            except OSError:
                pass
            self.proc.join(5)
            if self.proc.is_alive():
                self.proc.kill()
                self.proc.join(5)


__all__ = ["TwinProcess", "StopSignal"]
