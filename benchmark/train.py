"""Train a learner on the juggling benchmark: `python -m benchmark.train algo=ereps seed=0`.

Every learner, episodic (ask/tell: ereps, cmaes, sepcmaes, random, plug-ins) or step-based (ppo),
runs through the one loop of `run_training` (benchmark/contract.py: the Trainer interface and
the TrainSummary every run writes). The thesis protocol ([thesis] 6.1/6.2, configs/train.yaml):
from `envs.policies.expert_init()` with a per-parameter initial std, `updates` (20) updates of
`rollouts_per_update` (25) rollouts each, every rollout cut at env.time_limit (10 s); after
update 0 (the initial policy), every `eval_every`-th update and the last, the learner's current
policy is evaluated `eval_rollouts` (10) times on fresh seeds. Evaluations are measurements, not
learning data: they are not told to the learner and not counted in rollouts_used. The run
directory, resume and the config's checks: run_training.
"""

from __future__ import annotations

import dataclasses
import importlib
import inspect
import os
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Optional, get_type_hints

import logging
import sys

import numpy as np
from hydra.core.config_store import ConfigStore
from omegaconf import DictConfig, OmegaConf, open_dict

import algos
from benchmark.cli import hydra_command
from benchmark.contract import RunSpec, TrainConfigError, Trainer, TrainSummary
from benchmark.schemas import NoiseNode, build, check_bool, check_choice, check_int, check_number
from benchmark.runlog import RunLog
from benchmark.seeds import MAX_BATCH, eval_seed, rollout_seed  # noqa: F401  (re-exported)

CONFIG_DIR = str(Path(__file__).resolve().parents[1] / "configs")  # the package `configs` (pkg://configs)
logger = logging.getLogger("benchmark.train")
_MAX_UPDATES = 9999
GROUPS = ("algo", "env", "noise")
RUN_SET = ("seed", "popsize")  # learner config fields the run sets (seed, rollouts_per_update)


# --- the config -----------------------------------------------------------------------------


@dataclass
class InitConfig:
    """The episodic learners' initial search distribution (null: the learner kind's default)."""

    policy: Optional[str] = None  # expert_init | hand_tuned (envs.policies); null: expert_init
    std_rad: Optional[float] = None  # initial std of the joint angles (rad); null: 0.005
    std_s: Optional[float] = None  # initial std of the via-point times (s); null: 0.005
    std: Optional[list[float]] = None  # or 21 stds (overrides std_rad / std_s)

    def __post_init__(self) -> None:
        if self.policy is not None:
            from envs.policies import POLICIES

            check_choice(self, "policy", sorted(POLICIES), allow_none=True)
        check_number(self, "std_rad", gt=0.0, allow_none=True)
        check_number(self, "std_s", gt=0.0, allow_none=True)
        if self.std is not None:
            from envs.policy import N_PARAMS

            std = list(self.std) if isinstance(self.std, (list, tuple)) else None
            if std is None or len(std) != N_PARAMS:
                raise ValueError(f"std must be null or a list of {N_PARAMS} stds (got {self.std!r})")
            for i, v in enumerate(std):
                if isinstance(v, bool) or not isinstance(v, (int, float)) or not 0 < v < float("inf"):
                    raise ValueError(f"std[{i}] must be a finite float > 0 (got {v!r})")
            self.std = [float(v) for v in std]


@dataclass
class RobustnessEvalConfig:
    """`robustness`: at the end of the run, the final mean policy on the nominal model and on
    envs.model_shift's shifted models (one parameter scaled by 1 + shift), written to
    <run dir>/robustness.json. Episodic learners on the simulation only."""

    rollouts: int = 30  # rollouts per model, seeds benchmark.seeds.robustness_seed(seed, 0..rollouts-1)
    duration: Optional[float] = None  # s per rollout (null: env.time_limit)
    shifts: list[float] = field(default_factory=lambda: [-0.05, 0.05])  # +-5 %
    parameters: Optional[list[str]] = None  # null: every envs.model_shift.PARAMETERS

    def __post_init__(self) -> None:
        from envs.model_shift import check_shifts_and_parameters

        check_int(self, "rollouts", 1, MAX_BATCH)
        check_number(self, "duration", gt=0.0, allow_none=True)
        self.shifts, self.parameters = check_shifts_and_parameters(self.shifts, self.parameters)


@dataclass
class TrainConfig:
    """Top-level keys of configs/train.yaml (the algo, env and noise groups are checked apart)."""

    seed: int = 0  # run seed: learner seed, and rollout seeds = f(seed, update, index)
    rollouts_per_update: Optional[int] = None  # N per update; null: 25 ([thesis]) for episodic learners
    updates: int = 20  # [thesis] 20 episodes
    eval_rollouts: int = 10  # evaluations of the current policy per evaluated update
    eval_every: int = 1  # k: evaluate after update 0, every k-th update and the last only
    init: InitConfig = field(default_factory=InitConfig)
    out_of_bounds: Optional[str] = None  # clip | error (samples outside the box); null: clip
    resume: bool = False  # continue the run in hydra.run.dir from its last checkpoint
    keep_checkpoints: Optional[int] = None  # null: keep one checkpoint per update; k: only the last k
    progress: bool = True  # tqdm progress bar
    robustness: Optional[RobustnessEvalConfig] = None  # null: none (+experiment=robust sets it)

    def __post_init__(self) -> None:
        check_int(self, "seed", 0, 10**11)
        check_int(self, "rollouts_per_update", 2, MAX_BATCH, allow_none=True)
        check_int(self, "updates", 1, _MAX_UPDATES)
        check_int(self, "eval_rollouts", 1, MAX_BATCH)
        check_int(self, "eval_every", 1, _MAX_UPDATES)
        check_int(self, "keep_checkpoints", 1, allow_none=True)
        check_choice(self, "out_of_bounds", ["clip", "error"], allow_none=True)
        check_bool(self, "resume")
        check_bool(self, "progress")


@dataclass
class TrainNode(TrainConfig):
    """The ConfigStore schema of configs/train.yaml: TrainConfig plus its groups."""

    algo: Any = None
    env: Any = None
    noise: Any = None


def algo_node(name: str) -> type:
    """A learner's ConfigStore schema: its config dataclass's fields minus those the run sets,
    plus `name` (and `module`, a plug-in's module)."""
    cls = algos.config_class(name)
    hints = get_type_hints(cls)
    fields = [("name", str, field(default=name)), ("module", Optional[str], field(default=None))]
    for f in dataclasses.fields(cls):
        if f.name in RUN_SET or not f.init:
            continue
        default = field(default_factory=f.default_factory) if f.default_factory is not dataclasses.MISSING \
            else field(default=f.default)
        fields.append((f.name, hints[f.name], default))
    return dataclasses.make_dataclass(f"{cls.__name__}Node", fields)


def register_configs() -> None:
    """Hydra's ConfigStore: `train_schema` (configs/train.yaml's defaults list names it) and
    `algo_<name>_schema` for every registered learner (configs/algo/<name>.yaml extends it with
    `/algo_<name>_schema@_here_`). The schemas are top-level entries, not options of the algo
    group, so that `--help` lists only the learners a user can choose."""
    cs = ConfigStore.instance()
    cs.store(name="train_schema", node=TrainNode)
    for name in algos.registered_names():
        cs.store(name=f"algo_{name}_schema", node=algo_node(name))


register_configs()


def _top(cfg: DictConfig) -> dict[str, Any]:
    """The top-level keys (the groups apart) as a plain dict."""
    for g in GROUPS:
        if g not in cfg:
            raise TrainConfigError(f"config group '{g}' is missing (configs/{g}/*.yaml)")
    return OmegaConf.to_container(OmegaConf.masked_copy(cfg, [k for k in cfg if k not in GROUPS]), resolve=True)


def check_train_config(cfg: DictConfig) -> TrainConfig:
    """The top-level keys as a TrainConfig (its __post_init__ checks them)."""
    return build(TrainNode, _top(cfg), error=TrainConfigError)  # TrainNode: the groups are allowed keys too


def check_robustness_config(rc: dict[str, Any]) -> RobustnessEvalConfig:
    """`robustness` as a RobustnessEvalConfig (its __post_init__ checks it)."""
    return build(RobustnessEvalConfig, rc, "robustness.", TrainConfigError)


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


def learner_name(cfg: DictConfig) -> str:
    """The registered learner the algo group names (a plug-in's module imported first)."""
    algo_cfg = cfg.get("algo")
    if not isinstance(algo_cfg, (DictConfig, dict)) or "name" not in algo_cfg:
        raise TrainConfigError("the algo group needs a 'name:' key (configs/algo/<name>.yaml)")
    load_algo_module(algo_cfg)
    name = algo_cfg["name"]
    if name not in algos.registered_names():
        raise TrainConfigError(f"algo.name {name!r} is not a registered learner; registered: "
                               f"{algos.registered_names()} (a plug-in needs algo.module)")
    return name


def learner_fields(cfg: DictConfig, tc: TrainConfig) -> tuple[str, dict[str, Any]]:
    """(name, validated config kwargs) of the algo group; popsize and seed come from the run."""
    name = learner_name(cfg)
    algo_cfg = OmegaConf.to_container(cfg.algo, resolve=True)
    algo_cfg.pop("name")
    algo_cfg.pop("module", None)
    cls = algos.config_class(name)
    fields = {f.name for f in dataclasses.fields(cls)}
    for key in RUN_SET:
        if key in algo_cfg:
            top = "seed" if key == "seed" else "rollouts_per_update"
            raise TrainConfigError(f"algo.{key} is set by the run: use the top-level key '{top}' instead")
    # the learner's ConfigStore schema: for a plug-in (whose yaml cannot name a schema registered
    # only when its module is imported) the key and type checks Hydra gives the built-in learners
    from omegaconf.errors import OmegaConfBaseException

    from benchmark.cli import unknown_key_message

    node = algo_node(name)
    allowed = [f.name for f in dataclasses.fields(node)]
    for key, value in algo_cfg.items():
        if key not in allowed:
            raise TrainConfigError(unknown_key_message(f"algo.{key}", value, [f"algo.{k}" for k in allowed]))
    try:
        typed = OmegaConf.merge(OmegaConf.structured(node), {"name": name, **algo_cfg})
    except OmegaConfBaseException as exc:
        raise TrainConfigError(_algo_line(exc)) from None
    typed = OmegaConf.to_container(typed, resolve=True)
    algo_cfg = {k: typed[k] for k in algo_cfg}  # the yaml's order, the schema's types
    for key, value in (("seed", tc.seed), ("popsize", tc.rollouts_per_update)):
        if key in fields:
            algo_cfg[key] = value
    build(cls, algo_cfg, "algo.", TrainConfigError)  # the ranges: the config dataclass's __post_init__
    return name, algo_cfg


def _algo_line(exc: Exception) -> str:
    """An OmegaConf error of the algo group alone as the one line, its keys under `algo.`."""
    from benchmark.cli import one_line

    key = getattr(exc, "full_key", None)
    if key:
        exc.full_key = f"algo.{key}"
    return one_line(exc)


def noise_fields(cfg: DictConfig) -> dict[str, float]:
    """The noise group as a plain dict of envs.config.NoiseConfig fields, checked."""
    noise = OmegaConf.to_container(cfg.noise, resolve=True)
    checked = build(NoiseNode, noise, "noise.", TrainConfigError)
    return {k: getattr(checked, k) for k in noise}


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
    schema = OmegaConf.get_type(cfg.env)
    if dataclasses.is_dataclass(schema):  # env=sim: benchmark.schemas.SimEnvConfig's checks
        build(schema, cfg.env, "env.", TrainConfigError)
    elif cfg.env.get("time_limit") is not None:
        build(_TimeLimit, {"time_limit": cfg.env.time_limit}, "env.", TrainConfigError)


@dataclass
class _TimeLimit:
    """The one key the runner reads from an env group without a schema."""

    time_limit: float

    def __post_init__(self) -> None:
        check_number(self, "time_limit", gt=0.0)


def trainer_class(name: str) -> type[Trainer]:
    """The Trainer of a registered learner: EpisodicTrainer for ask/tell learners, else the
    step-based learner's own (`algos.register_stepwise(..., trainer="module:Class")`)."""
    if not algos.is_stepwise(name):
        from benchmark.trainers import EpisodicTrainer

        return EpisodicTrainer
    path = algos.REGISTRY_STEPWISE[name][1]
    module, _, attr = path.partition(":")
    cls = getattr(importlib.import_module(module), attr)
    if not (isinstance(cls, type) and issubclass(cls, Trainer)):
        raise TypeError(f"the trainer {path} of learner {name!r} is not a benchmark.contract.Trainer")
    return cls


def resolve(cfg: DictConfig) -> tuple[DictConfig, type[Trainer]]:
    """cfg with the learner kind's defaults filled into the keys left null, and its Trainer;
    a key the kind cannot honour (Trainer.unsupported) raises TrainConfigError naming it."""
    name = learner_name(cfg)
    cls = trainer_class(name)
    _top(cfg)
    for key, why in cls.unsupported.items():
        value = OmegaConf.select(cfg, key)
        if value is not None:
            raise TrainConfigError(f"{key} = {value!r} cannot be honoured by algo={name} ({why}); "
                                   f"leave {key} unset (null)")
    cfg = cfg.copy()
    with open_dict(cfg):
        for key, value in cls.defaults.items():
            if OmegaConf.select(cfg, key) is None:
                OmegaConf.update(cfg, key, value, merge=False)
    return cfg, cls


#: the keys under which a fingerprint holds env.model_noise's fields (benchmark.study hashes the
#: fingerprint into a job's definition, and the committed studies' definitions are these keys'
#: hashes); a field without one is held under its dotted name, and only when it is set
MODEL_NOISE_KEYS = {"controller.kp": "kp", "controller.kd": "kd", "funnel.friction": "funnel_friction",
                    "ball.friction": "rolling_friction", "ball.mass": "ball_mass", "ball.radius": "ball_radius",
                    "contact.timeconst": "contact_timeconst", "task.release.height": "release_height",
                    "controller.latency_ms": "latency_ms"}


def canonical_model_noise(spec: dict[str, Any]) -> dict[str, Any]:
    """env.model_noise as the fingerprint holds it: the preset and, under MODEL_NOISE_KEYS, every
    field's {kind, std, low, high} (None where unset), whichever way the spec spells the fields
    (nested or flat dotted names, or the fingerprint's own keys)."""
    from envs.model_noise import FIELDS, flat_spec

    dotted = {key: name for name, key in MODEL_NOISE_KEYS.items()}
    flat = flat_spec({k: v for k, v in spec.items() if k != "preset"})
    flat = {dotted.get(k, k): v for k, v in flat.items()}
    out: dict[str, Any] = {"preset": spec.get("preset")}
    for name in [*FIELDS, *sorted(set(flat) - set(FIELDS))]:
        dist = flat.get(name) or {}
        entry = {k: dist.get(k) for k in ("kind", "std", "low", "high")} if isinstance(dist, dict) else dist
        if name in MODEL_NOISE_KEYS:
            out[MODEL_NOISE_KEYS[name]] = entry
        elif entry and (not isinstance(entry, dict) or any(v is not None for v in entry.values())):
            out[name] = entry
    return out


def fingerprint(cfg: DictConfig) -> dict[str, Any]:
    """The parts of the (resolved) config that determine the run's results (for resume checks)."""
    c = OmegaConf.to_container(cfg, resolve=True)
    for k in ("resume", "progress", "keep_checkpoints"):
        c.pop(k, None)
    c.get("env", {}).pop("num_threads", None)  # results do not depend on the thread count
    from benchmark.schemas import model_noise_is_none

    # model noise left at its default (none) is not in the fingerprint: a run on the nominal model
    # has the fingerprint, and so the job definition, of one whose config has no model_noise key
    if "model_noise" in c.get("env", {}) and model_noise_is_none(c["env"]["model_noise"]):
        c["env"].pop("model_noise")
    elif isinstance(c.get("env", {}).get("model_noise"), dict):
        c["env"]["model_noise"] = canonical_model_noise(c["env"]["model_noise"])
    if c.get("robustness", 0) is None:
        c.pop("robustness")
    if c.get("algo", {}).get("module", "") is None:
        c["algo"].pop("module")  # the schema's empty plug-in slot
    algo = c.get("algo")
    if isinstance(algo, dict):  # a learner config's fields at their declared neutral value
        for k, v in neutral_fields(algo.get("name")).items():
            if k in algo and algo[k] == v:
                algo.pop(k)
    return c


def neutral_fields(name: Any) -> dict[str, Any]:
    """The learner config's `fingerprint_neutral` (fields whose value there runs the code that ran
    before the field existed; e.g. algos.creps.CrepsConfig); {} for a learner without them or a
    name not registered (a plug-in before its import)."""
    from algos.registry import config_class

    try:
        return dict(getattr(config_class(name), "fingerprint_neutral", {}) or {})
    except (ValueError, TypeError):
        return {}


# --- the training loop: one for every learner ----------------------------------------------


def _eval_record(update: int, d: np.ndarray, time_limit: float, state: dict[str, Any]) -> dict[str, Any]:
    at_cap = time_limit - 1e-9
    return {"update": update, "rollouts_used": state["rollouts_used"],
            "experience_seconds": state["experience_seconds"], "mean_duration": float(d.mean()),
            "min_duration": float(d.min()), "success_fraction": float((d >= at_cap).mean()),
            "success": bool((d >= at_cap).all())}


def _flat(d: Any, prefix: str = "") -> dict[str, Any]:
    if isinstance(d, dict):
        out: dict[str, Any] = {}
        for k, v in d.items():
            out.update(_flat(v, f"{prefix}{k}."))
        return out if out or not prefix else {prefix[:-1]: {}}
    return {prefix[:-1]: d}


#: fingerprint keys a resume may change: raising `updates` extends a finished (or killed) run
RESUME_MAY_CHANGE = ("updates",)


def changed_keys(old: dict[str, Any], new: dict[str, Any]) -> dict[str, tuple[Any, Any]]:
    """Dotted key -> (checkpointed value, new value) of every key that differs."""
    a, b = _flat(old or {}), _flat(new or {})
    missing = object()
    return {k: (a.get(k, "<unset>"), b.get(k, "<unset>")) for k in sorted(set(a) | set(b))
            if a.get(k, missing) != b.get(k, missing)}


def preflight(run_dir: Path, tc: TrainConfig, fp: dict[str, Any]) -> Optional[tuple[int, dict[str, Any]]]:
    """The run directory's checks, before anything is built or written: resume=true needs a
    checkpoint whose config is this one (only `updates` may grow); resume=false needs a
    directory that holds no run. Returns the checkpoint to resume from (or None)."""
    from benchmark.runlog import holds_run, read_latest_checkpoint

    if not tc.resume:
        found = holds_run(run_dir)
        if found:
            raise TrainConfigError(f"hydra.run.dir = {str(run_dir)!r} already holds a run ({', '.join(found)}); "
                                   "continue it with resume=true, or give another hydra.run.dir")
        return None
    ckpt = read_latest_checkpoint(run_dir)
    if ckpt is None:
        raise TrainConfigError(
            f"resume=true: no checkpoint in {str(run_dir / 'checkpoints')!r} (hydra.run.dir = {str(run_dir)!r}); "
            "give the run's directory as hydra.run.dir=<run dir>, or start fresh without resume=true"
            + (" in another hydra.run.dir (this one holds a run without checkpoints)" if holds_run(run_dir) else ""))
    done, saved = ckpt
    if "trainer" not in saved:
        raise TrainConfigError(f"resume=true: the checkpoints in {str(run_dir)!r} hold no trainer state (they "
                               "predate the one training contract) and cannot be resumed; start the run again")
    changed = changed_keys(saved.get("fingerprint"), fp)
    refused = {k: v for k, v in changed.items() if k not in RESUME_MAY_CHANGE}
    if refused:
        listed = ", ".join(f"{k}: {old!r} -> {new!r}" for k, (old, new) in refused.items())
        raise TrainConfigError(f"resume=true: the config differs from the checkpointed run's in {listed}; "
                               f"resume with the run's values (only {list(RESUME_MAY_CHANGE)} may change)")
    if tc.updates < done:
        raise TrainConfigError(f"resume=true: updates = {tc.updates} is below the {done} updates the run in "
                               f"{str(run_dir)!r} has done; updates must be >= {done}")
    return ckpt


def run_training(cfg: DictConfig, run_dir: str | os.PathLike) -> dict[str, Any]:
    """Run (or resume) one training run of any registered learner into run_dir; returns the
    summary (benchmark.contract.TrainSummary as a dict, also written to summary.json).

    Everything that can be checked is checked before run_dir is written: the config (one
    TrainConfigError naming the key), the run directory (preflight) and the env's build.

    Run directory (`hydra.run.dir`, see benchmark/runlog.py): rollouts.jsonl (one line per learning
    rollout), TensorBoard scalars per update, checkpoints/ (one per update: trainer state + counters +
    evaluation history + config fingerprint), summary.json (benchmark.contract.TrainSummary),
    timing.json (wall clock, kept apart so that summary.json is reproducible) and code.json (the
    commit and the hash of the simulation's files, benchmark.common.code_version()).

    Seeds are a function of (run seed, update, index) only (benchmark/seeds.py), and the learner
    draws from its own generator seeded with `seed`. So `resume=true` (same hydra.run.dir) continues
    from the last checkpoint, after checking that the config is the checkpointed run's, and ends with
    the same rollouts.jsonl (up to wall_time) and the same summary.json as an uninterrupted run.
    Before anything is written (`preflight`): resume=true without a checkpoint in hydra.run.dir
    fails, saying where it looked; a refused resume lists the changed keys, old -> new; only
    `updates` may change, upwards, which extends a finished run (RESUME_MAY_CHANGE); a new run in a
    directory that holds one is refused. The command logs each update to the console and to
    <run dir>/train.log and ends with the run directory and `result_line(summary)`.

    Keys left null take the learner kind's defaults (the episodic learners: the thesis protocol,
    benchmark.trainers.EpisodicTrainer.defaults); a key a learner kind cannot honour
    (Trainer.unsupported: for ppo rollouts_per_update, init.*, out_of_bounds) is refused, naming it.
    Config errors (a typo'd key, a value of the wrong type or out of range) fail before any
    rollout, as one line naming the dotted key: Hydra checks keys and types against the dataclasses
    registered in its ConfigStore (`register_configs`: TrainConfig, every registered learner's
    config), and `benchmark.schemas.build` makes those dataclasses from the composed config, so that
    their `__post_init__` checks the ranges. A plug-in learner, registered only once its module is
    imported, gets the same two checks from `learner_fields`; an env group without a schema is
    checked by the env class's signature.
    """
    from tqdm import tqdm

    from benchmark.cli import as_config_error
    from benchmark.common import code_version

    t_start = time.time()
    run_dir = Path(run_dir)
    with as_config_error():  # a learner config's __post_init__ and envs.config raise ValueError
        cfg, trainer_cls = resolve(cfg)
        tc = check_train_config(cfg)
        name, algo_kwargs = learner_fields(cfg, tc)
        noise = noise_fields(cfg)
        check_env_config(cfg)
    fp = fingerprint(cfg)
    run = RunSpec(algo=name, algo_config=algo_kwargs, seed=tc.seed, updates=tc.updates,
                  eval_rollouts=tc.eval_rollouts, rollouts_per_update=tc.rollouts_per_update,
                  init=dataclasses.asdict(tc.init), out_of_bounds=tc.out_of_bounds, noise=noise,
                  env=OmegaConf.to_container(cfg.env, resolve=True))
    ckpt = preflight(run_dir, tc, fp)
    if tc.robustness is not None and not hasattr(trainer_cls, "robustness"):
        raise TrainConfigError(f"robustness is set, but algo={name}'s trainer has no robustness evaluation "
                               f"(episodic learners only); leave robustness unset (null)")
    with as_config_error(ValueError):  # env.physics, env.model.*, env.task.*, env.model_noise: as the env is built
        trainer = trainer_cls(run)
    logger.info("%s seed %d: %d updates into %s%s", name, tc.seed, tc.updates, run_dir,
                f" (resumed after update {ckpt[0]})" if ckpt else "")
    try:
        log = RunLog(run_dir, resume=tc.resume, keep_checkpoints=tc.keep_checkpoints)
    except BaseException:
        trainer.close()
        raise
    with log:
        try:
            state = {"history": [], "rollouts_used": 0, "experience_seconds": 0.0, "wall_seconds": 0.0}
            start = 1
            if ckpt is not None:
                done, saved = ckpt
                trainer.load_state_dict(saved["trainer"])
                state = saved["counters"]
                start = done + 1
            else:
                log.write_json("code.json", code_version())

            def evaluate(update: int) -> None:
                ev = _eval_record(update, trainer.evaluate(update), trainer.time_limit, state)
                state["history"].append(ev)
                log.scalars(update, {"eval/mean_policy_duration": ev["mean_duration"],
                                     "eval/mean_policy_min_duration": ev["min_duration"],
                                     "eval/mean_policy_success_fraction": ev["success_fraction"],
                                     "eval/mean_policy_success": float(ev["success"])})
                logger.info("update %d: mean policy %.2f s over %d evaluations (%d/%d at the %.0f s limit), "
                            "%d learning rollouts so far", update, ev["mean_duration"], tc.eval_rollouts,
                            round(ev["success_fraction"] * tc.eval_rollouts), tc.eval_rollouts,
                            trainer.time_limit, state["rollouts_used"])

            if start == 1:
                evaluate(0)
            bar = tqdm(total=tc.updates, initial=start - 1, desc=f"{name} seed {tc.seed}", unit="update",
                       disable=not tc.progress, dynamic_ncols=True)
            for update in range(start, tc.updates + 1):
                t0 = time.time()
                res = trainer.learn(update, log)
                state["rollouts_used"] += res.rollouts
                state["experience_seconds"] += res.experience_seconds
                log.scalars(update, {**res.scalars, "charts/rollouts_used": state["rollouts_used"],
                                     "charts/experience_seconds": state["experience_seconds"]})
                logger.info("update %d: %d learning rollouts, %s", update, res.rollouts,
                            ", ".join(f"{k} {v}" for k, v in res.progress.items()))
                if update % tc.eval_every == 0 or update == tc.updates:
                    evaluate(update)
                state["wall_seconds"] += time.time() - t0
                log.save_checkpoint(update, {"trainer": trainer.state_dict(), "counters": state, "fingerprint": fp})
                bar.update(1)
                bar.set_postfix(**res.progress, eval_policy_s=f"{state['history'][-1]['mean_duration']:.2f}")
            bar.close()
            summary = _summary(run, tc, trainer, state)
            robust = None
            if tc.robustness is not None:
                logger.info("robustness: the final mean policy on the nominal and %d shifted models, %d rollouts each",
                            len(tc.robustness.parameters) * len(tc.robustness.shifts), tc.robustness.rollouts)
                robust = trainer.robustness(tc.robustness)
        finally:
            trainer.close()
        log.write_summary(summary)
        if robust is not None:
            from benchmark.runlog import to_jsonable

            log.write_json("robustness.json", to_jsonable(robust))
            logger.info("robustness: nominal %.2f s, worst kept %.2f (%s)", robust["nominal_mean_duration"],
                        robust["worst_kept"], run_dir / "robustness.json")
        log.write_json("timing.json", {"wall_seconds_updates": state["wall_seconds"],
                                       "wall_seconds_this_process": time.time() - t_start,
                                       "resumed_from_update": log.resumed_from,
                                       "num_threads": getattr(trainer, "num_threads", None)})
    logger.info("run directory: %s", run_dir)
    logger.info("result: %s", result_line(summary))
    return summary


def result_line(s: dict[str, Any]) -> str:
    """The one-line result of a run (benchmark.train prints it at the end)."""
    n = s["eval_rollouts"]
    ok = round((s["final_success_fraction"] or 0.0) * n)
    return (f"final mean-policy duration {s['final_mean_duration']:.2f} s (update {s['updates']}, {n} evaluations), "
            f"success {'yes' if s['final_success'] else 'no'} ({ok}/{n} at the {s['time_limit']:g} s limit), "
            f"{s['rollouts_used']} learning rollouts ({s['experience_seconds']:.0f} s of experience)")


def _summary(run: RunSpec, tc: TrainConfig, trainer: Trainer, state: dict[str, Any]) -> dict[str, Any]:
    from benchmark.runlog import to_jsonable

    history = state["history"]
    first = next((h for h in history if h["success"]), None)
    final = history[-1]
    summary = TrainSummary(
        algo=run.algo, kind="stepwise" if algos.is_stepwise(run.algo) else "episodic", seed=run.seed,
        updates=run.updates, rollouts_per_update=run.rollouts_per_update, rollouts_used=state["rollouts_used"],
        experience_seconds=state["experience_seconds"], eval_rollouts=run.eval_rollouts, eval_every=tc.eval_every,
        eval_rollouts_used=len(history) * run.eval_rollouts, evaluated_updates=[h["update"] for h in history],
        mean_policy_duration_per_update=[h["mean_duration"] for h in history],
        mean_policy_success_per_update=[h["success_fraction"] for h in history],
        rollouts_used_per_evaluated_update=[h["rollouts_used"] for h in history],
        experience_seconds_per_evaluated_update=[h["experience_seconds"] for h in history],
        first_success_update=None if first is None else first["update"],
        rollouts_to_first_success=None if first is None else first["rollouts_used"],
        experience_seconds_to_first_success=None if first is None else first["experience_seconds"],
        final_mean_duration=final["mean_duration"], final_success=final["success"],
        final_success_fraction=final["success_fraction"], time_limit=trainer.time_limit, noise=run.noise,
        algo_config=dict(run.algo_config), **trainer.summary_fields())
    return to_jsonable(summary.to_dict())  # nan (e.g. no complete episode in an update) -> None


@hydra_command("train")
def main(cfg: DictConfig) -> dict[str, Any]:
    """The command: the run's log goes to the console and to <run dir>/train.log (Hydra's job
    log); it ends with the run directory and the one-line result."""
    from hydra.core.hydra_config import HydraConfig

    run_dir = HydraConfig.get().runtime.output_dir
    if cfg.get("progress", True) is True and sys.stderr.isatty():
        from tqdm.contrib.logging import logging_redirect_tqdm

        with logging_redirect_tqdm():  # log lines above the progress bar, not through it
            return run_training(cfg, run_dir)
    return run_training(cfg, run_dir)


if __name__ == "__main__":
    main()
