"""Helpers shared by the benchmark commands: loading a parameter vector, describing the machine."""

from __future__ import annotations

import json
import os
import platform
from pathlib import Path

import numpy as np
import torch

from envs.policies import POLICIES, named


def machine() -> dict:
    """What a result was measured on (every command's JSON has this one record)."""
    import mujoco

    cpu = platform.processor() or platform.machine()
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                cpu = line.split(":", 1)[1].strip()
                break
    except OSError:
        pass
    return {"platform": platform.platform(), "cpu": cpu, "cpu_count": os.cpu_count(),
            "cpus_usable": len(os.sched_getaffinity(0)),
            "load_average_at_start": list(os.getloadavg()),  # other processes share the CPUs
            "python": platform.python_version(), "mujoco": mujoco.__version__, "torch": torch.__version__}


def envs_sha256() -> str:
    """sha256 of the simulation's code and data: envs/*.py and envs/*.json (envs/hardware, the
    real-robot adapter, does not enter a simulated run)."""
    import hashlib

    root = Path(__file__).resolve().parents[1] / "envs"
    digest = hashlib.sha256()
    for path in sorted(root.glob("*.py")) + sorted(root.glob("*.json")):
        digest.update(path.read_bytes())
    return digest.hexdigest()


def code_version() -> dict:
    """The commit, uncommitted changes in envs/ algos/ benchmark/, and envs_sha256()."""
    import subprocess

    repo = Path(__file__).resolve().parents[1]

    def git(*args: str) -> str:
        try:
            return subprocess.run(["git", *args], cwd=repo, capture_output=True, text=True, timeout=30).stdout.strip()
        except (OSError, subprocess.SubprocessError):
            return ""

    return {"commit": git("rev-parse", "HEAD"),
            "uncommitted_changes": git("status", "--porcelain", "--", "envs", "algos", "benchmark").splitlines(),
            "envs_sha256": envs_sha256()}


def load_params(path: str | os.PathLike) -> np.ndarray:
    """A saved 21-vector: .json (a list, or a dict with 'theta', 'mean' or 'final_mean'), .npy, .pt."""
    p = Path(path)
    if not p.is_file():
        raise FileNotFoundError(f"params: no such file '{p}'")
    if p.suffix == ".json":
        data = json.loads(p.read_text())
        if isinstance(data, dict):
            for key in ("theta", "mean", "final_mean"):
                if key in data:
                    data = data[key]
                    break
            else:
                raise ValueError(f"params: {p} holds a dict without a 'theta', 'mean' or 'final_mean' key")
        arr = np.asarray(data, dtype=np.float64)
    elif p.suffix == ".npy":
        arr = np.load(p)
    elif p.suffix in (".pt", ".pth"):
        arr = torch.load(p, map_location="cpu", weights_only=True)
        arr = arr.numpy() if torch.is_tensor(arr) else np.asarray(arr)
    else:
        raise ValueError(f"params: unknown file type '{p.suffix}' (allowed: .json, .npy, .pt)")
    return np.asarray(arr, dtype=np.float64).reshape(-1)


def resolve_theta(policy: str | None, params: str | None, physics: str | None = None) -> tuple[np.ndarray, str]:
    """The vector to run and its name: a saved vector if `params` is set, else a named policy;
    `hand_tuned` is the one of `physics` (default the newest), `hand_tuned@v0` names a version's."""
    if params:
        return load_params(params), str(params)
    name, _, version = (policy or "").partition("@")
    if name not in POLICIES:
        raise ValueError(f"policy must be one of {sorted(POLICIES)} (or set params=path), got '{policy}'")
    return named(name, version or physics).numpy(), policy


def noise_choice(cfg) -> tuple[dict, str]:
    """The noise group of a Hydra config: (NoiseConfig fields as a plain dict, the group's name)."""
    from hydra.core.hydra_config import HydraConfig
    from omegaconf import OmegaConf

    fields = OmegaConf.to_container(cfg.noise, resolve=True)
    try:
        name = HydraConfig.get().runtime.choices.get("noise", "custom")
    except ValueError:
        name = "custom"
    return fields, name


def output_path(out: str | None, default_name: str) -> Path:
    """Where a command writes: `out` (relative to where it was started), else `default_name`
    in the Hydra run directory."""
    import hydra
    from hydra.core.hydra_config import HydraConfig

    if out:
        return Path(hydra.utils.to_absolute_path(out))
    return Path(HydraConfig.get().runtime.output_dir) / default_name


def write_json(path: Path, data: dict) -> Path:
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(data, indent=1))
    return path
