"""The robot-side watchdog held in memory, and the hooks of a backend built on it.

`Watchdog` keeps the last kick and the armed timeout in boxes with a `.value` (plain objects in
this process, shared memory across processes: envs.hardware.backends.twin_process); a control
loop checks a `StopSignal` between chunks and while it paces; `LocalWatchdogBackend` is the
stop and watchdog hooks of the twin, in this process and in a child process.
"""

from __future__ import annotations

import time

from envs.hardware.backends.base import Backend


class _Box:
    """A value holder with the interface of multiprocessing.Value (`.value`), for in-process use."""

    def __init__(self, value):
        self.value = value


class Watchdog:
    """The robot-side watchdog's state: armed with a timeout, kicked by the server, expired when
    no kick came within the timeout. The clock is time.monotonic (CLOCK_MONOTONIC, one clock for
    every process of the machine), so the boxes may be shared memory read by another process."""

    def __init__(self, last_kick=None, timeout=None):
        self.last_kick = last_kick if last_kick is not None else _Box(0.0)
        self.timeout = timeout if timeout is not None else _Box(0.0)  # 0: disarmed

    def arm(self, timeout: float) -> None:
        if not (isinstance(timeout, (int, float)) and 0 < timeout < 3600):
            raise ValueError(f"watchdog timeout must be in (0, 3600) s, got {timeout!r}")
        self.last_kick.value = time.monotonic()
        self.timeout.value = float(timeout)

    def kick(self) -> None:
        self.last_kick.value = time.monotonic()

    def disarm(self) -> None:
        self.timeout.value = 0.0

    def expired(self) -> str | None:
        timeout = self.timeout.value
        if timeout <= 0:
            return None
        age = time.monotonic() - self.last_kick.value
        return f"no kick for {age:.3f} s (timeout {timeout} s)" if age > timeout else None


class StopSignal:
    """What a control loop checks between chunks and while it paces (the `abort` it is given):
    an abort request, a stop by the server, or an expired watchdog. `reason` says which."""

    def __init__(self, abort=None, watchdog: Watchdog | None = None, stop_reason=None, on_check=None):
        self.abort, self.watchdog, self.stop_reason, self.on_check = abort, watchdog, stop_reason, on_check
        self.reason: str | None = None

    def is_set(self) -> bool:
        if self.on_check is not None:
            self.on_check()
        if self.reason is None:
            expired = self.watchdog.expired() if self.watchdog is not None else None
            stop = self.stop_reason.value if self.stop_reason is not None else None
            if expired:
                self.reason = f"watchdog: {expired}"
            elif stop:
                self.reason = f"stop: {stop}"
            elif self.abort is not None and self.abort.is_set():
                self.reason = "abort"
        return self.reason is not None

    def wait(self, seconds: float, slice_s: float = 0.005) -> bool:
        """Sleep up to `seconds`, checking every `slice_s` s; True as soon as it is set."""
        end = time.monotonic() + seconds
        while not self.is_set():
            left = end - time.monotonic()
            if left <= 0:
                return False
            time.sleep(min(slice_s, left))
        return True


class LocalWatchdogBackend(Backend):
    """The stop and watchdog hooks of a backend whose robot side is a `Watchdog` held here
    (`self.watchdog`), with the stop request in a text box (`self._stop_reason`, `.value`) and the
    watchdog's trip in `self._tripped`: the sim twin, in this process and in a child process."""

    def watchdog_arm(self, timeout: float) -> None:
        self._stop_reason.value = ""
        self._tripped = None
        self._on_arm()
        self.watchdog.arm(timeout)

    def _on_arm(self) -> None:
        """What a subclass does beside clearing the stop and the trip when armed."""

    def watchdog_kick(self) -> None:
        self.watchdog.kick()

    def watchdog_disarm(self) -> None:
        self.watchdog.disarm()

    def watchdog_tripped(self) -> str | None:
        return self._tripped

    def stop(self, reason: str) -> None:
        self._stop_reason.value = str(reason)[:200] or "stop"
