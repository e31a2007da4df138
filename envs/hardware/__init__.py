"""The real WAM under the episodic interface: protocol, safety, server, backends, client env.

    from envs.hardware import WamEpisodicEnv          # TorchRL env over the protocol
    python -m envs.hardware.server backend=sim        # the robot side (backend=wam: the seam)

The protocol a lab implements against is documented in envs/hardware/PROTOCOL.md. Heavy
modules are imported lazily, so `import envs.hardware.protocol` stays light.
"""

from envs.hardware.protocol import PROTOCOL_VERSION

_LAZY = {
    "WamEpisodicEnv": ("envs.hardware.env", "WamEpisodicEnv"),
    "WamServer": ("envs.hardware.server", "WamServer"),
    "WamClient": ("envs.hardware.client", "WamClient"),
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
