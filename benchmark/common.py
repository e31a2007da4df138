"""Helpers shared by the benchmark commands: loading a parameter vector or a contextual policy, the machine record."""

from __future__ import annotations

import math

import json
import os
import platform
from pathlib import Path
from typing import Any

import numpy as np
import torch

from envs.durable import write_durable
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


REPO = Path(__file__).resolve().parents[1]  # the repository (envs/, results/, ...)


def envs_sha256() -> str:
    """sha256 of the simulation's code and data: envs/*.py and envs/*.json (envs/hardware, the
    real-robot adapter, does not enter a simulated run)."""
    import hashlib

    root = REPO / "envs"
    digest = hashlib.sha256()
    for path in sorted(root.glob("*.py")) + sorted(root.glob("*.json")):
        digest.update(path.read_bytes())
    return digest.hexdigest()


def repo_relative(path: str | os.PathLike) -> str:
    """`path` relative to the repository when it lies inside it (results/studies/...), else as
    given: a path that results JSONs record is the same on every checkout."""
    p = Path(path)
    try:
        return p.resolve().relative_to(REPO).as_posix()
    except ValueError:
        return str(path)


def repo_file(path: str | os.PathLike) -> Path:
    """The file a recorded path names: as given when it exists from here, else inside the repository."""
    p = Path(path)
    return p if p.is_absolute() or p.exists() else REPO / p


def code_version() -> dict:
    """The commit, uncommitted changes in envs/ algos/ benchmark/, and envs_sha256()."""
    import subprocess

    repo = REPO

    def git(*args: str) -> str:
        try:
            return subprocess.run(["git", *args], cwd=repo, capture_output=True, text=True, timeout=30).stdout.strip()
        except (OSError, subprocess.SubprocessError):
            return ""

    return {"commit": git("rev-parse", "HEAD"),
            "uncommitted_changes": git("status", "--porcelain", "--", "envs", "algos", "benchmark").splitlines(),
            "envs_sha256": envs_sha256()}


def definition_hash(definition: dict) -> str:
    """sha256 of a JSON-able record (sorted keys): a study job's definition (benchmark.study)."""
    import hashlib

    return hashlib.sha256(json.dumps(definition, sort_keys=True, default=str).encode()).hexdigest()


def _jsonable(x):
    return x.tolist() if hasattr(x, "tolist") else str(x)


FINGERPRINT_VERSION = 1  # bump when physics_fingerprint's reference rollouts change


def physics_fingerprint(env: dict, noise: dict) -> dict | None:
    """{"version", "sha256"}: a hash of the bit-exact outcomes of reference rollouts on a run's
    simulated env (`env`: the env group as a dict; `noise`: the noise group's fields), None for
    an env that is not the simulation (e.g. the robot). The same config gives one hash per CPU
    kind (their floating-point routines round differently in the last bits, and the chaotic task
    grows that into other trajectories): the tests that pin committed results tell the machine
    that made them by it (tests/machine_rounding.py).

    Episodic: expert_init and the physics' hand_tuned, 3 noise seeds each, through the training
    path (envs.JugglingEpisodicEnv with cfg's physics, model, task, time limit and noise group):
    every metric's float64 bytes. Step-based: 2 sub-envs of the step env for up to 1 s of fixed
    pseudo-random residual actions: rewards, terminations and observations. The task is chaotic,
    so any change of the simulated dynamics, set-up noise, seeds or drop test changes the hash."""
    import hashlib
    import inspect

    if env.get("_target_") not in ("envs.JugglingEpisodicEnv", "envs.episodic.JugglingEpisodicEnv"):
        return None
    from envs import JugglingEpisodicEnv
    from envs.stepwise import StepCore

    # every key of the env group (physics, model, task, time limit, ...) but its thread count
    kwargs = {k: v for k, v in env.items() if not k.startswith("_") and k not in ("num_threads", "population", "seed")}
    kwargs.update(noise=noise, num_threads=1)
    for k in ("model", "task"):
        kwargs[k] = kwargs.get(k) or None
    h = hashlib.sha256(f"physics_fingerprint v{FINGERPRINT_VERSION}".encode())
    ep = JugglingEpisodicEnv(3, **kwargs)
    try:
        for policy in ("expert_init", "hand_tuned"):
            theta, _ = resolve_theta(policy, None, env.get("physics"))  # the base version's hand_tuned
            res = ep.evaluate(theta, rollouts=3, seed=0)
            for k in sorted(res):  # the metrics, and (under env.model_noise) the drawn models
                v = res[k]
                h.update(k.encode() + (json.dumps(v, sort_keys=True, default=_jsonable).encode() if isinstance(v, dict)
                                       else np.ascontiguousarray(v, dtype=np.float64).tobytes()))
    finally:
        ep.close()
    step_args = inspect.signature(StepCore.__init__).parameters
    core = StepCore(2, **{k: v for k, v in kwargs.items() if k in step_args})
    try:
        core.reset()
        rng = np.random.default_rng(0)
        for _ in range(50):  # up to 1 s at the default 50 Hz, until an episode ends
            out = core.step(rng.uniform(-1.0, 1.0, size=(2, 4)))
            for a in (*out, core.observation()):
                h.update(np.ascontiguousarray(a, dtype=np.float64).tobytes())
            if np.any(out[1]) or np.any(out[2]):
                break
    finally:
        core.close()
    return {"version": FINGERPRINT_VERSION, "sha256": h.hexdigest()}


PARAMS_FORMATS = ("a vector file (.json list, .npy, .pt tensor)", "a .json with 'theta', 'mean' or 'final_mean' "
                  "(summary.json, evaluate.json, a study's per-run file)", "a training checkpoint "
                  "(checkpoints/update_NNNNNN.pt: its learner's mean)", "a run directory (its summary.json, "
                  "else its last checkpoint)")


def _params_error(p: Path, why: str) -> "Exception":
    from benchmark.cli import ConfigError

    return ConfigError(f"params = {str(p)!r}: {why}; params takes {'; '.join(PARAMS_FORMATS)}")


def checkpoint_mean(state: dict, p: Path) -> np.ndarray:
    """The mean of the learner in a benchmark.train checkpoint, whatever the (episodic) learner."""
    import importlib

    import algos

    inner = state.get("state", state)
    trainer = inner.get("trainer") if isinstance(inner, dict) else None
    fp = inner.get("fingerprint") or {} if isinstance(inner, dict) else {}
    if not isinstance(trainer, dict):
        raise _params_error(p, "a checkpoint without a learner state (it predates the one training contract)")
    learner = trainer.get("learner")
    if not isinstance(learner, dict) or "dim" not in learner:
        name = (fp.get("algo") or {}).get("name", "?")
        raise _params_error(p, f"a checkpoint of the step-based learner {name!r}, whose policy is a network, "
                               "not a 21-vector (evaluate it with its run's summary or its own trainer)")
    module = (fp.get("algo") or {}).get("module")
    if module:
        importlib.import_module(module)
    name = learner["learner"]
    if name not in algos.registered_names():
        raise _params_error(p, f"its learner {name!r} is not registered (a plug-in: is its module importable?)")
    config = dict(learner.get("config") or {})
    dim = int(learner["dim"])
    obj = algos.make(name, torch.zeros(dim, dtype=torch.float64), torch.ones(dim, dtype=torch.float64), **config)
    obj.load_state_dict(learner)
    return obj.mean.detach().cpu().numpy()


def load_params(path: str | os.PathLike) -> np.ndarray:
    """A 21-vector from any file a user holds (PARAMS_FORMATS): a list / tensor (.json, .npy,
    .pt), a JSON dict with 'theta', 'mean' or 'final_mean' (summary.json, evaluate.json), a
    benchmark.train checkpoint (its learner's mean), or a run directory. Errors: ConfigError,
    also for a contextual run's record (its mu alone is not its policy)."""
    p = Path(path)
    if p.is_dir():
        if (p / "summary.json").is_file():
            return load_params(p / "summary.json")
        ckpts = sorted((p / "checkpoints").glob("update_*.pt"))
        if ckpts:
            return load_params(ckpts[-1])
        raise _params_error(p, "a directory without summary.json or checkpoints/")
    if not p.is_file():
        raise _params_error(p, "no such file")
    if p.suffix == ".json":
        try:
            data = json.loads(p.read_text())
        except ValueError as exc:
            raise _params_error(p, f"not valid JSON ({exc})") from exc
        if isinstance(data, dict):
            if ContextualPolicy.from_record(data, f"params = {str(p)!r}") is not None:
                from benchmark.cli import ConfigError

                raise ConfigError(f"params = {str(p)!r} holds a contextual policy (mu + K phi of each rollout's "
                                  "measured release); this command runs one theta for every rollout and would drop "
                                  "K: run it with benchmark.evaluate or benchmark.analysis.reliability")
            for key in ("theta", "mean", "final_mean"):
                if key in data and data[key] is not None:
                    data = data[key]
                    break
            else:
                raise _params_error(p, "a JSON dict without a 'theta', 'mean' or 'final_mean' vector "
                                       "(a step-based learner's summary has final_mean null)")
        try:
            arr = np.asarray(data, dtype=np.float64)
        except (TypeError, ValueError) as exc:
            raise _params_error(p, f"not a vector of numbers ({exc})") from exc
    elif p.suffix == ".npy":
        arr = np.load(p)
    elif p.suffix in (".pt", ".pth"):
        # a checkpoint holds pickled learner and RNG states (benchmark.runlog): load only your own
        obj = torch.load(p, map_location="cpu", weights_only=False)
        if isinstance(obj, dict):
            arr = checkpoint_mean(obj, p)
        else:
            arr = obj.numpy() if torch.is_tensor(obj) else np.asarray(obj)
    else:
        raise _params_error(p, f"unknown file type {p.suffix!r} (allowed: .json, .npy, .pt, a run directory)")
    return np.asarray(arr, dtype=np.float64).reshape(-1)


#: learner_metrics keys of a contextual run's summary (benchmark.trainers.EpisodicTrainer.summary_fields)
CONTEXTUAL_KEYS = ("context_gain", "context_nominal", "context_scale", "context_noise", "out_of_bounds")


class ContextualPolicy:
    """A contextual learner's final policy (algos.creps on env=contextual): for a rollout whose
    measured release is `context` [7], theta = mean + gain @ phi with phi = (context - nominal) /
    scale, projected onto the env's parameter box when out_of_bounds is clip (as
    benchmark.trainers.EpisodicTrainer runs it: the same tensor operations, so the same bits as the
    learner's own `policy`). The contexts are those an envs.contextual.JugglingContextualEpisodicEnv
    with the run's `context_noise` reports (`env`). A run's summary.json and a study's per-run file
    hold it in learner_metrics (CONTEXTUAL_KEYS); a benchmark.evaluate JSON in contextual_policy."""

    def __init__(self, mean, gain, nominal, scale, context_noise: dict, out_of_bounds: str):
        self.mean = np.asarray(mean, dtype=np.float64)
        self.gain = np.asarray(gain, dtype=np.float64)
        self.nominal = np.asarray(nominal, dtype=np.float64)
        self.scale = np.asarray(scale, dtype=np.float64)
        self.context_noise = {k: float(v) for k, v in dict(context_noise).items()}
        self.out_of_bounds = out_of_bounds

    @classmethod
    def from_record(cls, data: dict, where: str) -> "ContextualPolicy | None":
        """The policy of a summary / per-run file (its learner_metrics) or an evaluate JSON (its
        contextual_policy); None for a record without a context gain (a plain run's). A contextual
        record that lacks a key the policy needs raises ConfigError naming `where` and the key."""
        from benchmark.cli import ConfigError

        if not isinstance(data, dict):
            return None
        block = data.get("contextual_policy") or data.get("learner_metrics") or {}
        if not isinstance(block, dict) or block.get("context_gain") is None:
            return None
        mean = data.get("final_mean", data.get("theta"))
        missing = [k for k in CONTEXTUAL_KEYS if block.get(k) is None] + ([] if mean is not None else ["final_mean"])
        if missing:
            raise ConfigError(f"{where}: a contextual run's record without {', '.join(missing)}: its policy "
                              f"mu + K phi cannot be rebuilt (summary.json's learner_metrics hold "
                              f"{', '.join(CONTEXTUAL_KEYS)} for contextual runs)")
        policy = cls(mean, block["context_gain"], block["context_nominal"], block["context_scale"],
                     block["context_noise"], block["out_of_bounds"])
        d, c = policy.mean.shape[0], policy.nominal.shape[0]
        if policy.gain.shape != (d, c) or policy.scale.shape != (c,) or policy.mean.shape != (d,):
            raise ConfigError(f"{where}: context_gain must be [{d}, {c}] and context_scale [{c}] for a mean of "
                              f"{d} and a nominal context of {c} (got {list(policy.gain.shape)}, "
                              f"{list(policy.scale.shape)})")
        return policy

    @classmethod
    def of(cls, summary: Any, where: str) -> "ContextualPolicy | None":
        """from_record for a benchmark.contract.TrainSummary (or anything with final_mean and
        learner_metrics; None without them)."""
        metrics = getattr(summary, "learner_metrics", None)
        if not metrics:
            return None
        return cls.from_record({"final_mean": getattr(summary, "final_mean", None), "learner_metrics": metrics}, where)

    def as_dict(self) -> dict:
        """The policy's record (CONTEXTUAL_KEYS), as learner_metrics holds it."""
        return {"context_gain": self.gain.tolist(), "context_nominal": self.nominal.tolist(),
                "context_scale": self.scale.tolist(), "context_noise": dict(self.context_noise),
                "out_of_bounds": self.out_of_bounds}

    def env(self, **kwargs):
        """The contextual env with this policy's context noise (kwargs: JugglingEpisodicEnv's)."""
        from envs.contextual import JugglingContextualEpisodicEnv

        return JugglingContextualEpisodicEnv(context_noise=dict(self.context_noise), **kwargs)

    def thetas(self, contexts, box) -> torch.Tensor:
        """[n, d] float64: the policy's theta for each measured context [n, c]; `box`: the env's
        action_spec_unbatched (its parameter box)."""
        phi = torch.as_tensor((np.asarray(contexts, dtype=np.float64) - self.nominal) / self.scale, dtype=torch.float64)
        theta = torch.as_tensor(self.mean)[None] + phi @ torch.as_tensor(self.gain).T
        return box.project(theta) if self.out_of_bounds == "clip" else theta


def load_contextual(path: str | os.PathLike) -> "ContextualPolicy | None":
    """The contextual policy a params= file holds (a contextual run's summary.json, its run
    directory, a study's per-run file, a benchmark.evaluate JSON of one), else None (a vector,
    a plain run, a checkpoint)."""
    p = Path(path)
    if p.is_dir():
        p = p / "summary.json"
    if p.suffix != ".json" or not p.is_file():
        return None
    try:
        data = json.loads(p.read_text())
    except ValueError:
        return None  # load_params reports it
    return ContextualPolicy.from_record(data, f"params = {str(path)!r}")


def resolve_theta(policy: str | None, params: str | None, physics: str | None = None) -> tuple[np.ndarray, str]:
    """The vector to run and its name: a saved vector if `params` is set, else a named policy;
    `hand_tuned` is the one of `physics` (default the newest), `hand_tuned@v0` names a version's.

    A contextual policy (mu + K phi of the measured release) is refused by load_params: the
    commands that take one theta would run its mu and drop K. benchmark.evaluate and
    benchmark.analysis.reliability run it per rollout (and read it with load_contextual)."""
    if params:
        return load_params(params), str(params)
    name, _, version = (policy or "").partition("@")
    if name not in POLICIES:
        from benchmark.cli import ConfigError

        raise ConfigError(f"policy must be one of {sorted(POLICIES)} or name@version (or set params=path), "
                          f"got {policy!r}")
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
    """Write `data` to `path` atomically (envs.durable.write_durable): a kill leaves the old file or the new."""
    path.parent.mkdir(parents=True, exist_ok=True)
    write_durable(path, json.dumps(data, indent=1).encode())
    return path


def wilson_interval(k: int, n: int, z: float = 1.959963984540054) -> tuple[float, float]:
    """The Wilson score interval (95 % by default) of a proportion k/n; (0, 1) when n is 0."""
    if n == 0:
        return (0.0, 1.0)
    p = k / n
    denom = 1 + z * z / n
    centre = (p + z * z / (2 * n)) / denom
    half = z * math.sqrt(p * (1 - p) / n + z * z / (4 * n * n)) / denom
    return (0.0 if k == 0 else max(0.0, centre - half), 1.0 if k == n else min(1.0, centre + half))
