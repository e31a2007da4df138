"""The interface between the server and what moves the arm, and the errors a motion ends with.

What the server calls on a backend:

    measured_joints() -> [4]                    current joint positions (rad)
    move(traj, abort)                           a checked slow move (e.g. to the start)
    execute(traj, seed, time_limit, abort)      one rollout -> dict(logs, mocap, metrics)
    info() -> dict                              for the status reply and the heartbeat
    stop(reason)                                stop the arm now and hold it (any thread may call it)
    watchdog_arm(timeout) / watchdog_kick() / watchdog_disarm() / watchdog_tripped()
                                                the robot-side watchdog (PROTOCOL.md section 7)
    close()
"""

from __future__ import annotations

import threading

import numpy as np

from envs.hardware.safety import CheckedTrajectory


class Aborted(Exception):
    """The rollout was stopped by an abort request, the server's stop or the robot-side watchdog
    (the message says which: "abort", "watchdog: ...", "stop: ...")."""


class OperatorStopped(Aborted):
    """The operator at the robot stopped the rollout (a lab's controller raises it on its stop button)."""


class ControllerLost(Aborted):
    """The controller is frozen, dead or missed a call's deadline: the motion ends here (the
    server stops the arm, the robot side's watchdog holds it) and no motion starts until
    Backend.health() is None again."""


class ReleaseNotDetected(RuntimeError):
    """The launcher ball was not seen falling in time: the rollout did not start, nothing moved."""


class NotConfigured(RuntimeError):
    """The backend cannot run (fails closed): the message says what to configure."""


class WatchdogHooks:
    """The robot-side watchdog (PROTOCOL.md section 7): the same four calls on a `Backend` (the
    server's executor calls them) and on a lab's `WamController` (WamBackend forwards them).
    The robot side enforces it, not the server's Python process: if no kick arrives within the
    armed timeout (the server was killed, frozen, or stopped kicking because its worker or the
    client's link failed), the arm stops and holds until the next watchdog_arm(). ur_rtde's
    setWatchdog/kickWatchdog and Polymetis's fall-back controller work so."""

    def watchdog_arm(self, timeout: float) -> None:
        """Start enforcing: stop and hold if no kick within `timeout` s. Also releases a hold
        left by an earlier stop or trip."""
        raise NotImplementedError

    def watchdog_kick(self) -> None:
        """The server is alive and every check holds (called every timeout / 4 while armed)."""
        raise NotImplementedError

    def watchdog_disarm(self) -> None:
        """The motion ended normally; stop enforcing (the arm holds at rest)."""
        raise NotImplementedError

    def watchdog_tripped(self) -> str | None:
        """Why the watchdog stopped the arm since the last arm, or None."""
        raise NotImplementedError


class Backend(WatchdogHooks):
    name = "base"
    pace = 1.0  # wall seconds per trajectory second (the executor's deadline); the sim twin: its realtime_factor
    start_wait = 0.0  # s a rollout may wait before the arm moves (the WAM: the release), also in the deadline

    def stop(self, reason: str) -> None:
        """Stop the arm now and hold it; the running move or rollout raises Aborted. Held until
        the next watchdog_arm(). Called by the executor on any exit and by its watchdog."""
        raise NotImplementedError

    def watchdog_tripped(self) -> str | None:
        """Why the robot side stopped the arm since the last arm (None: it did not)."""
        return None

    def health(self) -> str | None:
        """None while the controller is alive and answers in time; else why not (frozen, dead,
        a call past its deadline). Cheap and non-blocking: status and the heartbeat read it."""
        return None

    def measured_joints(self) -> np.ndarray:
        raise NotImplementedError

    def move(self, traj: CheckedTrajectory, abort: threading.Event) -> None:
        raise NotImplementedError

    def execute(self, traj: CheckedTrajectory, seed: int | None, time_limit: float,
                abort: threading.Event) -> dict:
        raise NotImplementedError

    def last_joints(self) -> np.ndarray:
        """The joints as last measured, for status and heartbeat (must not call the robot while it moves)."""
        return self.measured_joints()

    def info(self) -> dict:
        return {"backend": self.name}

    def close(self) -> None:
        pass
