"""Robot-side backends behind the server: what moves the arm, the twin's and the real WAM's.

    base.py          the interface the server calls (`Backend`), the watchdog hooks, the errors
    watchdog.py      a watchdog and stop signal held in memory, the hooks of a backend built on them
    sim.py           `SimBackend` (backend=sim): the MuJoCo twin, with test fault injection
    twin_process.py  `TwinProcess`: the twin's controller in its own process (backend.process)
    controller.py    `WamController`: the seam a lab implements for its real-time loop
    wam.py           `WamBackend` (backend=wam): a WamController and ball tracking
    metrics.py       the env's metrics from the measured joints, torques and ball tracks

A backend executes only `CheckedTrajectory` objects (envs.hardware.safety) and verifies their
digest first, so what moves is exactly what was checked.
"""
