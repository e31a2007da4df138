"""The real WAM under the episodic interface: the learner's side, the robot's side, what they share.

    from envs.hardware import WamEpisodicEnv          # TorchRL env over the protocol
    python -m envs.hardware.server backend=sim        # the robot side (backend=wam: the seam)

    client/     the learner's side: WamEpisodicEnv, its client, journal and operator prompts
    server/     the robot side: transport, service, executor, the store; it drives a backend
    backends/   what moves the arm: the interface, the sim twin, the WAM seam, watchdog, metrics
    tools/      the twin check, the latency bench, mocap recordings from the twin
    *.py        what both sides import: protocol, keys, safety, tracking, journal_files

The protocol a lab implements against is documented in envs/hardware/PROTOCOL.md. Heavy
modules are imported lazily, so `import envs.hardware.protocol` stays light; the simulated
world (envs/*.py) never imports this package.
"""

from envs.hardware.protocol import PROTOCOL_VERSION

_LAZY = {
    "WamEpisodicEnv": ("envs.hardware.client.env", "WamEpisodicEnv"),
    "WamServer": ("envs.hardware.server.server", "WamServer"),
    "WamClient": ("envs.hardware.client.client", "WamClient"),
    "SafetyChecker": ("envs.hardware.safety", "SafetyChecker"),
    "SimBackend": ("envs.hardware.backends.sim", "SimBackend"),
    "WamBackend": ("envs.hardware.backends.wam", "WamBackend"),
    "WamController": ("envs.hardware.backends.controller", "WamController"),
    "TwinProcess": ("envs.hardware.backends.twin_process", "TwinProcess"),
}


def __getattr__(name):
    if name in _LAZY:
        import importlib

        module, attr = _LAZY[name]
        return getattr(importlib.import_module(module), attr)
    raise AttributeError(f"module 'envs.hardware' has no attribute {name!r}")


__all__ = ["PROTOCOL_VERSION", *sorted(_LAZY)]
