"""`WamController`: the seam a lab implements for the real WAM, and the check that refuses one
without the stop and watchdog hooks (PROTOCOL.md section 7)."""

from __future__ import annotations

import importlib
import threading

import numpy as np

from envs.hardware.backends.base import NotConfigured, WatchdogHooks


class WamController(WatchdogHooks):
    """The seam a lab implements: its real-time controller for the 4-DoF WAM.

    The server calls these from one thread, one at a time. Implement them on top of libbarrett
    (systems::Ramp + a trajectory input at 500 Hz), a ROS controller (a JointTrajectory with a
    point per 2 ms) or robcom; then set `backend.controller=your_module:YourController`.
    """

    def joint_positions(self) -> np.ndarray:
        """The measured joint positions [4] (rad), now."""
        raise NotImplementedError

    def run(self, ctrl: np.ndarray, dt: float, abort: threading.Event, on_start) -> dict:
        """Execute the whole sampled trajectory: ctrl [n, 8] = (q_ref, qd_ref) per 2 ms tick,
        with the lab's PD + gravity compensation (envs.config.ControllerConfig). Call
        `on_start()` at the first tick (the server reads the mocap clock there). Stop at once
        (hold position) when `abort` is set and return what was measured. Returns
        {"t": [m] s since the first tick, "q": [m, 4], "qd": [m, 4], "tau": [m, 4]}."""
        raise NotImplementedError

    def stop(self) -> None:
        """Hold the current position (called on abort, on errors, by the watchdog and before the
        server exits). Must be safe to call from any thread, also while run() is running."""
        raise NotImplementedError


WATCHDOG_HOOKS = ("stop", "watchdog_arm", "watchdog_kick", "watchdog_disarm", "watchdog_tripped")


def load_controller(spec: str | None, **kwargs) -> WamController:
    if not spec:
        raise NotConfigured(
            "backend=wam has no real-time controller: implement envs.hardware.backends.controller.WamController "
            "for your robot and set backend.controller=<module>:<Class> (see envs/hardware/PROTOCOL.md). "
            "Refusing to run.")
    if ":" not in spec:
        raise NotConfigured(f"backend.controller must be '<module>:<Class>', got '{spec}'")
    mod, cls = spec.split(":", 1)
    ctrl = getattr(importlib.import_module(mod), cls)(**kwargs)
    if not isinstance(ctrl, WamController):
        raise NotConfigured(f"{spec} is not a subclass of envs.hardware.backends.controller.WamController")
    check_controller(ctrl)
    return ctrl


def check_controller(ctrl: WamController) -> None:
    """Fail closed: a controller without the stop and watchdog hooks may not drive the arm."""
    missing = [h for h in WATCHDOG_HOOKS if getattr(type(ctrl), h) is getattr(WamController, h)]
    if missing:
        raise NotConfigured(f"{type(ctrl).__name__} does not implement {missing} of WamController: the server "
                            "cannot stop the arm on a lost server or link without them (PROTOCOL.md section 7). "
                            "Refusing to run.")
