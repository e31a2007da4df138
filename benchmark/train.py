"""Train a learner on the juggling benchmark: `python -m benchmark.train algo=ereps seed=0`.

The thesis protocol ([thesis] 6.1/6.2, configs/train.yaml): from `envs.policies.expert_init()`
with a per-parameter initial std, `updates` (20) updates of `rollouts_per_update` (25) rollouts
each, every rollout cut at env.time_limit (10 s); after every update the learner's mean policy is
evaluated `eval_rollouts` (10) times on fresh seeds. Evaluations are measurements, not learning
data: they are not told to the learner and not counted in rollouts_used. `eval_every: k`
evaluates only after update 0, every k-th update and the last (on the robot the evaluations of
every update cost ~40 % more robot time); first_success_update is then the first evaluated update
that succeeded, and summary.json lists `evaluated_updates`.

Run directory (`hydra.run.dir`, see benchmark/runlog.py): rollouts.jsonl (one line per learning
rollout: update, index, theta as executed, duration, catches, seed, clipped, wall_time),
TensorBoard scalars per update, checkpoints/ (one per update: learner state + counters + history),
summary.json (algo, seed, rollouts_used, first_success_update, final_mean_duration,
experience_seconds, ...) and timing.json (wall clock, kept apart so that summary.json is
reproducible).

Seeds are a function of (run seed, update, index) only: learning rollout i of update u
(u = 1..updates) uses `(seed * 10000 + u) * 1000 + i`; evaluation j after update u (u = 0 is the
initial mean) uses the same base + 500 + j. The learner draws from its own generator seeded with
`seed`. So `resume=true` (same hydra.run.dir) continues from the last checkpoint and ends with the
same rollouts.jsonl (up to wall_time) and the same summary.json as an uninterrupted run.

Samples outside envs.policy's parameter box (LOWER, UPPER) are handled by `out_of_bounds`:
"clip" (default) executes the projection onto the box, logs the executed theta with clipped=true
and tells the learner the sample it asked for with the return of its projection (pycma requires
its own samples back; for eREPS this keeps the update a fit to its own search distribution);
"error" stops the run with the env's message naming the batch index and the parameter.

Config errors (a typo'd key, an out-of-range value) fail before any rollout: top-level keys are
checked against `TrainConfig`, the algo group against the learner's config dataclass, the noise
group against envs.config.NoiseConfig, and the env group by the env class's signature.

Step-based learners registered with `algos.register_stepwise` are handed over to their runner
`run(cfg, run_dir, log) -> summary dict`; summary.json is written from what it returns.
"""

from __future__ import annotations

import dataclasses
import importlib
import inspect
import math
import os
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Optional

import hydra
import numpy as np
import torch
from omegaconf import DictConfig, ListConfig, OmegaConf

import algos
from benchmark.runlog import RunLog

CONFIG_DIR = str(Path(__file__).resolve().parents[1] / "configs")
# tests: a simulated kill (os._exit) right after this update's checkpoint, or in the middle of the
# update (its rollouts logged, no checkpoint yet)
CRASH_ENV = "BENCH_CRASH_AFTER_UPDATE"
CRASH_MID_ENV = "BENCH_CRASH_IN_UPDATE"
SUMMARY_KEYS = ("algo", "seed", "rollouts_used", "first_success_update", "final_mean_duration",
                "experience_seconds")
_MAX_UPDATES = 9999
_MAX_BATCH = 500


class TrainConfigError(ValueError):
    """The run config is wrong; the message names the key and what it allows."""


# --- the config -----------------------------------------------------------------------------


@dataclass
class InitConfig:
    policy: str = "expert_init"
    std_rad: float = 0.005
    std_s: float = 0.005
    std: Optional[list] = None


@dataclass
class TrainConfig:
    """Top-level keys of configs/train.yaml (the algo, env and noise groups are checked apart)."""

    seed: int = 0
    rollouts_per_update: int = 25
    updates: int = 20
    eval_rollouts: int = 10
    eval_every: int = 1
    init: InitConfig = dataclasses.field(default_factory=InitConfig)
    out_of_bounds: str = "clip"
    resume: bool = False
    keep_checkpoints: Optional[int] = None
    progress: bool = True


GROUPS = ("algo", "env", "noise")


def _int_in(name: str, value: Any, lo: int, hi: int | None = None, allow_none: bool = False) -> Optional[int]:
    if value is None and allow_none:
        return None
    if isinstance(value, bool) or not isinstance(value, (int, np.integer)):
        raise TrainConfigError(f"{name} must be an int in [{lo}, {hi if hi is not None else 'inf'}] (got {value!r})")
    if value < lo or (hi is not None and value > hi):
        raise TrainConfigError(f"{name} must be an int in [{lo}, {hi if hi is not None else 'inf'}] (got {value})")
    return int(value)


def _positive(name: str, value: Any) -> float:
    if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value) or value <= 0:
        raise TrainConfigError(f"{name} must be a finite float > 0 (got {value!r})")
    return float(value)


def check_train_config(cfg: DictConfig) -> TrainConfig:
    """The top-level keys as a TrainConfig; unknown keys and bad values raise TrainConfigError."""
    top = {k: v for k, v in cfg.items() if k not in GROUPS}
    allowed = [f.name for f in dataclasses.fields(TrainConfig)]
    unknown = sorted(k for k in top if k not in allowed)
    if unknown:
        raise TrainConfigError(f"unknown config key(s) {unknown}; allowed top-level keys: {allowed + list(GROUPS)}")
    for g in GROUPS:
        if g not in cfg:
            raise TrainConfigError(f"config group '{g}' is missing (configs/{g}/*.yaml)")
    init = top.get("init", {})
    init = OmegaConf.to_container(init, resolve=True) if isinstance(init, DictConfig) else dict(init or {})
    init_allowed = [f.name for f in dataclasses.fields(InitConfig)]
    bad = sorted(k for k in init if k not in init_allowed)
    if bad:
        raise TrainConfigError(f"unknown config key(s) {['init.' + k for k in bad]}; allowed: "
                               f"{['init.' + k for k in init_allowed]}")
    tc = TrainConfig(**{k: v for k, v in top.items() if k != "init"}, init=InitConfig(**init))
    tc.seed = _int_in("seed", tc.seed, 0, 10**11)
    tc.rollouts_per_update = _int_in("rollouts_per_update", tc.rollouts_per_update, 2, _MAX_BATCH)
    tc.updates = _int_in("updates", tc.updates, 1, _MAX_UPDATES)
    tc.eval_rollouts = _int_in("eval_rollouts", tc.eval_rollouts, 1, _MAX_BATCH)
    tc.eval_every = _int_in("eval_every", tc.eval_every, 1, _MAX_UPDATES)
    tc.keep_checkpoints = _int_in("keep_checkpoints", tc.keep_checkpoints, 1, allow_none=True)
    if tc.out_of_bounds not in ("clip", "error"):
        raise TrainConfigError(f"out_of_bounds must be one of ['clip', 'error'] (got {tc.out_of_bounds!r})")
    for name in ("resume", "progress"):
        if not isinstance(getattr(tc, name), bool):
            raise TrainConfigError(f"{name} must be true or false (got {getattr(tc, name)!r})")
    from envs.policies import POLICIES

    if tc.init.policy not in POLICIES:
        raise TrainConfigError(f"init.policy must be one of {sorted(POLICIES)} (got {tc.init.policy!r})")
    tc.init.std_rad = _positive("init.std_rad", tc.init.std_rad)
    tc.init.std_s = _positive("init.std_s", tc.init.std_s)
    if tc.init.std is not None:
        from envs.policy import N_PARAMS

        std = list(tc.init.std)
        if len(std) != N_PARAMS:
            raise TrainConfigError(f"init.std must be null or a list of {N_PARAMS} stds (got {len(std)} entries)")
        tc.init.std = [_positive(f"init.std[{i}]", v) for i, v in enumerate(std)]
    return tc


def load_algo_module(algo_cfg: DictConfig | dict) -> None:
    """Import `algo.module` (a plug-in learner's module) so that it registers itself."""
    module = algo_cfg.get("module")
    if module is None:
        return
    if not isinstance(module, str) or not module:
        raise TrainConfigError(f"algo.module must be an importable module name (got {module!r})")
    try:
        importlib.import_module(module)
    except ImportError as exc:
        raise TrainConfigError(f"algo.module {module!r} cannot be imported: {exc}") from exc


def learner_fields(cfg: DictConfig, tc: TrainConfig) -> tuple[str, dict[str, Any]]:
    """(name, validated config kwargs) of the algo group; popsize and seed come from the run."""
    algo_cfg = OmegaConf.to_container(cfg.algo, resolve=True)
    if not isinstance(algo_cfg, dict) or "name" not in algo_cfg:
        raise TrainConfigError("the algo group needs a 'name:' key (configs/algo/<name>.yaml)")
    load_algo_module(algo_cfg)
    name = algo_cfg.pop("name")
    algo_cfg.pop("module", None)
    if name not in algos.registered_names():
        raise TrainConfigError(f"algo.name {name!r} is not a registered learner; registered: "
                               f"{algos.registered_names()} (a plug-in needs algo.module)")
    fields = {f.name for f in dataclasses.fields(algos.config_class(name))}
    for key, value in (("seed", tc.seed), ("popsize", tc.rollouts_per_update)):
        if key in algo_cfg:
            top = "seed" if key == "seed" else "rollouts_per_update"
            raise TrainConfigError(f"algo.{key} is set by the run: use the top-level key '{top}' instead")
        if key in fields:
            algo_cfg[key] = value
    algos.make_config(name, **algo_cfg)  # unknown keys and out-of-range values raise here
    return name, algo_cfg


def noise_fields(cfg: DictConfig) -> dict[str, float]:
    """The noise group as a plain dict of envs.config.NoiseConfig fields, checked."""
    from envs.config import NoiseConfig

    noise = OmegaConf.to_container(cfg.noise, resolve=True)
    allowed = [f.name for f in dataclasses.fields(NoiseConfig)]
    unknown = sorted(k for k in noise if k not in allowed)
    if unknown:
        raise TrainConfigError(f"unknown noise key(s) {unknown}; allowed: {allowed}")
    for k, v in noise.items():
        if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v) or v < 0:
            raise TrainConfigError(f"noise.{k} must be a finite float >= 0 (got {v!r})")
    return {k: float(v) for k, v in noise.items()}


def check_env_config(cfg: DictConfig) -> None:
    """The env group's keys must be arguments of its _target_ class (checked before building it)."""
    target = cfg.env.get("_target_")
    if not isinstance(target, str):
        raise TrainConfigError("the env group needs a '_target_:' class path (configs/env/<name>.yaml)")
    module, _, attr = target.rpartition(".")
    try:
        cls = getattr(importlib.import_module(module), attr)
    except (ImportError, AttributeError) as exc:
        raise TrainConfigError(f"env._target_ {target!r} cannot be imported: {exc}") from exc
    # the __init__ signature: TorchRL's EnvBase metaclass hides the class signature behind **kwargs
    params = {k: v for k, v in inspect.signature(cls.__init__).parameters.items() if k != "self"}
    if not any(p.kind is p.VAR_KEYWORD for p in params.values()):
        unknown = sorted(k for k in cfg.env if not k.startswith("_") and k not in params)
        if unknown:
            raise TrainConfigError(f"unknown env key(s) {unknown} for {target}; allowed: "
                                   f"{[k for k in params if k not in ('population', 'noise', 'seed')]}")
    tl = cfg.env.get("time_limit")
    if tl is not None:
        _positive("env.time_limit", tl)


def rollout_seed(seed: int, update: int, index: int) -> int:
    """Seed of learning rollout `index` of update `update` (1-based) in run `seed`."""
    return (seed * 10_000 + update) * 1_000 + index


def eval_seed(seed: int, update: int) -> int:
    """First seed of the evaluations after update `update` (0: the initial mean)."""
    return (seed * 10_000 + update) * 1_000 + _MAX_BATCH


def initial_distribution(tc: TrainConfig) -> tuple[torch.Tensor, torch.Tensor]:
    """x0 = the named initial policy, sigma0 = per-parameter std (rad for angles, s for times)."""
    from envs.policies import named
    from envs.policy import N_PARAMS, TIME_IDX

    x0 = named(tc.init.policy)
    if tc.init.std is not None:
        sigma0 = torch.tensor(tc.init.std, dtype=torch.float64)
    else:
        sigma0 = torch.full((N_PARAMS,), tc.init.std_rad, dtype=torch.float64)
        sigma0[list(TIME_IDX)] = tc.init.std_s
    return x0, sigma0


def fingerprint(cfg: DictConfig) -> dict[str, Any]:
    """The parts of the config that determine the run's results (for resume checks)."""
    c = OmegaConf.to_container(cfg, resolve=True)
    for k in ("resume", "progress", "keep_checkpoints"):
        c.pop(k, None)
    c.get("env", {}).pop("num_threads", None)  # results do not depend on the thread count
    return c


# --- the training loop -----------------------------------------------------------------------


def run_training(cfg: DictConfig, run_dir: str | os.PathLike) -> dict[str, Any]:
    """Run (or resume) one training run into run_dir; returns the summary dict."""
    t_start = time.time()
    tc = check_train_config(cfg)
    name, algo_kwargs = learner_fields(cfg, tc)
    noise = noise_fields(cfg)
    check_env_config(cfg)

    if algos.is_stepwise(name) and tc.eval_every != 1:
        raise TrainConfigError(f"eval_every={tc.eval_every}: the step-based learner {name!r} evaluates "
                               f"every algo.eval_every updates; set that instead")
    log = RunLog(run_dir, resume=tc.resume, keep_checkpoints=tc.keep_checkpoints)
    try:
        if algos.is_stepwise(name):
            _, runner = algos.REGISTRY_STEPWISE[name]
            module, _, func = runner.partition(":")
            summary = getattr(importlib.import_module(module), func)(cfg, Path(run_dir), log)
            missing = [k for k in SUMMARY_KEYS if k not in summary]
            if missing:
                raise RuntimeError(f"runner {runner} of {name!r} returned a summary without {missing}")
            log.write_summary(summary)
            return summary
        return _episodic(cfg, tc, name, algo_kwargs, noise, log, t_start)
    finally:
        log.close()


def _episodic(cfg: DictConfig, tc: TrainConfig, name: str, algo_kwargs: dict[str, Any],
              noise: dict[str, float], log: RunLog, t_start: float) -> dict[str, Any]:
    from tensordict import TensorDict
    from tqdm import tqdm

    from envs.policy import LOWER, UPPER

    x0, sigma0 = initial_distribution(tc)
    learner = algos.make(name, x0, sigma0, **algo_kwargs)
    n = tc.rollouts_per_update
    if learner.popsize != n:
        raise TrainConfigError(f"learner {name!r} asks {learner.popsize} samples per update, but "
                               f"rollouts_per_update is {n}: give its config a popsize field")
    env = hydra.utils.instantiate(cfg.env, population=n, noise=noise, seed=rollout_seed(tc.seed, 1, 0),
                                  _convert_="all")  # plain dicts, not DictConfig
    try:
        task_cfg = getattr(env, "task_cfg", None)
        time_limit = float(task_cfg.time_limit if task_cfg is not None else cfg.env.time_limit)
        at_cap = time_limit - 1e-9
        lower, upper = torch.as_tensor(LOWER), torch.as_tensor(UPPER)

        state = {"history": [], "experience_seconds": 0.0, "clipped_samples": 0, "wall_seconds": 0.0}
        start = 1
        ckpt = log.load_checkpoint() if tc.resume else None
        if ckpt is not None:
            done, saved = ckpt
            if saved["fingerprint"] != fingerprint(cfg):
                raise TrainConfigError(f"resume=true: the config differs from the checkpointed run's "
                                       f"({saved['fingerprint']}); resume with the same config")
            learner.load_state_dict(saved["learner"])
            state = saved["counters"]
            start = done + 1

        def evaluate(update: int) -> dict[str, Any]:
            theta = learner.mean
            if tc.out_of_bounds == "clip":
                theta = torch.minimum(torch.maximum(theta, lower), upper)
            res = env.evaluate(theta, tc.eval_rollouts, seed=eval_seed(tc.seed, update))
            d = np.asarray(res["duration"], dtype=np.float64).reshape(-1)
            return {"update": update, "mean_duration": float(d.mean()), "min_duration": float(d.min()),
                    "success_fraction": float((d >= at_cap).mean()), "success": bool((d >= at_cap).all())}

        def log_eval(ev: dict[str, Any]) -> None:
            log.scalars(ev["update"], {"eval/mean_policy_duration": ev["mean_duration"],
                                       "eval/mean_policy_min_duration": ev["min_duration"],
                                       "eval/mean_policy_success_fraction": ev["success_fraction"],
                                       "eval/mean_policy_success": float(ev["success"])})

        if start == 1:
            ev0 = evaluate(0)
            state["history"].append(ev0)
            log_eval(ev0)

        bar = tqdm(total=tc.updates, initial=start - 1, desc=f"{name} seed {tc.seed}", unit="update",
                   disable=not tc.progress, dynamic_ncols=True)
        for update in range(start, tc.updates + 1):
            t0 = time.time()
            asked = learner.ask()
            executed = torch.minimum(torch.maximum(asked, lower), upper) if tc.out_of_bounds == "clip" else asked
            clipped = (executed != asked).any(dim=1)
            env.set_seed(rollout_seed(tc.seed, update, 0))
            out = env.step(TensorDict({"action": executed.clone()}, batch_size=[n]))["next"]
            durations = out["duration"].reshape(n).to(torch.float64)
            catches = out["catches"].reshape(n)
            seeds = out["seed"].reshape(n)
            wall = time.time()
            log.rollouts([{"update": update, "index": i, "theta": executed[i].tolist(),
                           "duration": float(durations[i]), "catches": int(catches[i]),
                           "seed": int(seeds[i]), "clipped": bool(clipped[i]),
                           "wall_time": round(wall, 3)} for i in range(n)])
            if os.environ.get(CRASH_MID_ENV) == str(update):
                os._exit(75)
            learner.tell(asked, durations)
            state["experience_seconds"] += float(durations.sum())
            state["clipped_samples"] += int(clipped.sum())

            ev = evaluate(update) if update % tc.eval_every == 0 or update == tc.updates else None
            if ev is not None:
                state["history"].append(ev)
            d = durations.numpy()
            scalars = {"charts/mean_duration": float(d.mean()), "charts/median_duration": float(np.median(d)),
                       "charts/max_duration": float(d.max()), "charts/fraction_at_limit": float((d >= at_cap).mean()),
                       "charts/clipped_fraction": float(clipped.double().mean()),
                       "charts/rollouts_used": update * n, "charts/experience_seconds": state["experience_seconds"]}
            scalars.update({f"learner/{k}": v for k, v in learner.diagnostics().items()})
            log.scalars(update, scalars)
            if ev is not None:
                log_eval(ev)
            state["wall_seconds"] += time.time() - t0
            log.save_checkpoint(update, {"learner": learner.state_dict(), "counters": state,
                                         "fingerprint": fingerprint(cfg)})
            bar.update(1)
            bar.set_postfix(mean=f"{d.mean():.2f}", at_limit=f"{(d >= at_cap).mean():.2f}",
                            policy=f"{state['history'][-1]['mean_duration']:.2f}")
            if os.environ.get(CRASH_ENV) == str(update):
                os._exit(75)  # a simulated kill, right after this update's checkpoint
        bar.close()

        history = state["history"]
        first = next((h["update"] for h in history if h["success"]), None)
        final = history[-1]
        summary = {
            "algo": name, "seed": tc.seed,
            "rollouts_used": tc.updates * n,
            "first_success_update": first,
            "rollouts_to_first_success": None if first is None else first * n,
            "final_mean_duration": final["mean_duration"],
            "final_success": final["success"],
            "final_success_fraction": final["success_fraction"],
            "experience_seconds": state["experience_seconds"],
            "eval_rollouts_used": len(history) * tc.eval_rollouts,
            "clipped_samples": state["clipped_samples"],
            "updates": tc.updates, "rollouts_per_update": n, "eval_rollouts": tc.eval_rollouts,
            "eval_every": tc.eval_every, "evaluated_updates": [h["update"] for h in history],
            "time_limit": time_limit, "init_policy": tc.init.policy, "init": dataclasses.asdict(tc.init),
            "mean_policy_duration_per_update": [h["mean_duration"] for h in history],
            "mean_policy_success_per_update": [h["success_fraction"] for h in history],
            "final_mean": learner.mean.tolist(),
            "algo_config": {k: v for k, v in algo_kwargs.items()},
            "noise": noise,
        }
        log.write_summary(summary)
        log.write_json("timing.json", {"wall_seconds_updates": state["wall_seconds"],
                                       "wall_seconds_this_process": time.time() - t_start,
                                       "resumed_from_update": log.resumed_from,
                                       "num_threads": getattr(env, "num_threads", None)})
        return summary
    finally:
        env.close()


@hydra.main(config_path=CONFIG_DIR, config_name="train", version_base="1.3")
def main(cfg: DictConfig) -> dict[str, Any]:
    from hydra.core.hydra_config import HydraConfig

    run_dir = HydraConfig.get().runtime.output_dir
    return run_training(cfg, run_dir)


if __name__ == "__main__":
    main()
