"""A study: learners x seeds x overrides of benchmark.train, run as independent, idempotent jobs.

    python -m benchmark.study study=v1_thesis                       # every job, on this machine
    python -m benchmark.study study=v1_thesis seeds=0-4 dry_run=true  # which jobs are done
    python -m benchmark.study study=v2_thesis learners=ereps,cmaes seeds=0-9  # a part of it
    python -m benchmark.study study=v1_thesis launcher=slurm launcher.partition=cpu
    python -m benchmark.study study=v1_thesis launcher=ray launcher.address=auto

A study is a config, configs/study/<name>.yaml (a user's lives in <dir>/study/<name>.yaml, found
with "hydra.searchpath=[file://<dir>]"); StudyConfig lists its keys. Each (learner, seed) is one
job: benchmark.train with `algo=<algo> seed=<seed>`, the study's overrides and the learner's, in
its own run directory <runs>/<learner>/seed<N>/ with its log <runs>/<learner>/seed<N>.log. A job
ends by writing its per-run file <out>/<learner>/seed<N>.json (benchmark.contract.TrainSummary
plus the job's definition, machine and wall time); the study JSON <out>/study.json aggregates
the per-run files per learner.
"""

from __future__ import annotations

import dataclasses
import json
import os
import re
import shlex
import statistics
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Optional

from benchmark.cli import ConfigError, argparse_command, one_line
from benchmark.common import definition_hash
from benchmark.schemas import build, check_int, check_number, check_types
from benchmark.contract import PROTOCOL, TrainSummary
from benchmark.runlog import to_jsonable
from envs.durable import write_durable

CONFIG_DIR = Path(__file__).resolve().parents[1] / "configs"
DEFAULT_OUT = Path("results/studies")
DEFAULT_RUNS = Path("outputs/studies")
NAME_RE = re.compile(r"[A-Za-z0-9][A-Za-z0-9_.-]*")
#: keys a study's overrides may not set: the job sets them
JOB_KEYS = ("algo", "seed", "resume", "hydra.run.dir", "progress", "env.num_threads")


# --- the study config ---------------------------------------------------------------------------


def _check_seeds(obj: Any, name: str) -> None:
    """A seeds field (None allowed): parse_seeds's check, as the ValueError a schema raises."""
    if getattr(obj, name) is not None:
        try:
            parse_seeds(getattr(obj, name), name)
        except ConfigError as exc:
            raise ValueError(str(exc)) from None


def _check_overrides(overrides: list[str], where: str) -> None:
    for o in overrides:
        k = o.split("=", 1)[0].lstrip("+~")
        if k in JOB_KEYS:
            raise ValueError(f"{where}: {o!r} sets {k}, which the study sets per job "
                             "(learners.<name>.algo, seeds, study.threads)")


@dataclass
class LearnerConfig:
    """One learner of a study (a key of `learners:`)."""

    algo: str  # a learner config, configs/algo/<algo>.yaml
    overrides: list[str] = field(default_factory=list)  # benchmark.train overrides of this learner
    label: Optional[str] = None  # its name in the report and figures (null: the learner's key)
    seeds: Optional[str] = None  # its seeds, if not the study's (e.g. 0-5)

    def __post_init__(self) -> None:
        check_types(self)
        _check_seeds(self, "seeds")
        _check_overrides(self.overrides, "overrides")


@dataclass
class StudyConfig:
    """configs/study/<name>.yaml."""

    note: str = ""  # what the study measures (stored in its JSON)
    seeds: str = "0-9"  # e.g. 0-19, 0,3,5 or 0-4,10
    overrides: list[str] = field(default_factory=list)  # benchmark.train overrides of every job
    learners: dict[str, LearnerConfig] = field(default_factory=dict)
    threads: int = 1  # C simulation threads per job (env.num_threads; no result depends on it)

    def __post_init__(self) -> None:
        check_types(self)
        _check_seeds(self, "seeds")
        check_int(self, "threads", 1)
        _check_overrides(self.overrides, "overrides")
        if not self.learners:
            raise ValueError(f"learners must map names to learners, e.g. {{ereps: {{algo: ereps}}}} "
                             f"(got {self.learners!r})")
        for key in self.learners:
            if not NAME_RE.fullmatch(key):
                raise ValueError(f"learners: {key!r} must be letters, digits, '_', '.' and '-' (a folder name)")


@dataclass
class LocalLauncher:
    name: str = "local"
    workers: Optional[int] = None

    def __post_init__(self) -> None:
        check_types(self)
        check_int(self, "workers", 1, allow_none=True)


@dataclass
class SlurmLauncher:
    name: str = "slurm"
    partition: Optional[str] = None
    account: Optional[str] = None
    time_min: int = 240
    cpus_per_task: Optional[int] = None
    mem_gb: float = 4
    array_parallelism: int = 64
    folder: Optional[str] = None
    cluster: Optional[str] = None
    setup: list[str] = field(default_factory=list)

    def __post_init__(self) -> None:
        check_types(self)
        check_int(self, "time_min", 1)
        check_int(self, "cpus_per_task", 1, allow_none=True)
        check_number(self, "mem_gb", gt=0.0)
        check_int(self, "array_parallelism", 1)


@dataclass
class RayLauncher:
    name: str = "ray"
    address: Optional[str] = None
    num_cpus: Optional[int] = None

    def __post_init__(self) -> None:
        check_types(self)
        check_int(self, "num_cpus", 1, allow_none=True)


LAUNCHERS = {"local": LocalLauncher, "slurm": SlurmLauncher, "ray": RayLauncher}
COMMAND_KEYS = ("study", "launcher", "seeds", "learners", "out", "runs", "dry_run", "reuse")


def parse_seeds(text: Any, field_name: str = "seeds") -> list[int]:
    """'0-9', '0,3,5', '0-4,10' or an int -> a sorted list of distinct ints >= 0."""
    if isinstance(text, bool):
        text = None
    if isinstance(text, int):
        text = str(text)
    seeds: list[int] = []
    try:
        for part in str(text).split(","):
            part = part.strip()
            if "-" in part:
                lo, hi = (int(x) for x in part.split("-"))
                if hi < lo:
                    raise ValueError
                seeds.extend(range(lo, hi + 1))
            elif part:
                seeds.append(int(part))
    except ValueError:
        seeds = []
    if text is None or not seeds or any(s < 0 for s in seeds):
        raise ConfigError(f"{field_name} must list ints >= 0 like 0-9, 0,2,5 or 0-4,10 (got {text!r})")
    return sorted(set(seeds))


def study_names(searchpath: Optional[list[str]] = None) -> list[str]:
    """The studies this install knows: configs/study/*.yaml and <dir>/study/*.yaml of the search path."""
    dirs = [CONFIG_DIR / "study"] + [Path(p.removeprefix("file://")) / "study" for p in searchpath or []]
    return sorted({p.stem for d in dirs if d.is_dir() for p in d.glob("*.yaml")})


def parse_learners(value: Any, known: list[str]) -> list[str]:
    """`learners=ereps,cmaes` (or a list): a selection of the study's learner keys."""
    items = value if isinstance(value, (list, tuple)) else str(value).split(",")
    keys = [str(k).strip() for k in items if str(k).strip()]
    bad = [k for k in keys if k not in known]
    if not keys or bad:
        raise ConfigError(f"learners = {value!r} must name learners of the study: a comma list of {known}")
    return keys


def _quoted_list(arg: str) -> str:
    """`seeds=0,3` and `learners=ereps,cmaes` as one string each (Hydra reads a bare comma list
    as a sweep, which a study command does not do)."""
    key, eq, value = arg.partition("=")
    if eq and key in ("seeds", "learners") and "," in value and value[:1] not in "[\"'":
        return f"{key}='{value}'"
    return arg


def _override_value(args: list[str], key: str) -> Optional[str]:
    for a in args:
        if a.startswith(f"{key}="):
            return a.split("=", 1)[1]
    return None


def load(args: list[str]) -> tuple[str, StudyConfig, Any, dict[str, Any]]:
    """(study name, StudyConfig, the launcher dataclass, the command's other keys) from the
    command line's overrides; every mistake is a ConfigError naming the key."""
    from hydra import compose, initialize_config_dir
    from hydra.errors import HydraException
    from omegaconf import OmegaConf
    from omegaconf.errors import OmegaConfBaseException

    sp = _override_value(args, "hydra.searchpath")
    searchpath = [p.strip() for p in sp.strip("[]").split(",") if p.strip()] if sp else []
    name = _override_value(args, "study")
    known = study_names(searchpath)
    if not name:
        raise ConfigError(f"study must name a study config: one of {known} (or yours on hydra.searchpath)")
    if name not in known:
        raise ConfigError(f"study = {name!r} is not a study config; known: {known} (a study of your own: "
                          "<dir>/study/<name>.yaml with \"hydra.searchpath=[file://<dir>]\")")
    for a in args:
        key = a.split("=", 1)[0].lstrip("+~")
        if not a.startswith("hydra.searchpath=") and key.split(".")[0] not in COMMAND_KEYS:
            raise ConfigError(f"unknown key {key!r}; allowed: {list(COMMAND_KEYS)}, launcher.<field>, hydra.searchpath "
                              "(a training override belongs in the study config's overrides)")
    try:
        with initialize_config_dir(config_dir=str(CONFIG_DIR), version_base="1.3"):
            cfg = compose("studies", overrides=[_quoted_list(a) for a in args])
    except (HydraException, OmegaConfBaseException) as exc:
        text = one_line(exc)
        m = re.search(r"Could not override '([\w.]+)'", text)
        if m:
            launcher = _override_value(args, "launcher") or "local"
            allowed = [f"launcher.{f.name}" for f in dataclasses.fields(LAUNCHERS.get(launcher, LocalLauncher))]
            raise ConfigError(f"unknown key {m.group(1)!r}; allowed: {allowed}") from None
        raise ConfigError(text) from None
    data = OmegaConf.to_container(cfg, resolve=True)
    study = build(StudyConfig, data.get("study") or {}, "study.")  # every key, type and range: its __post_init__
    launcher = data.get("launcher") or {}
    lname = launcher.get("name")
    if lname not in LAUNCHERS:
        raise ConfigError(f"launcher must be one of {sorted(LAUNCHERS)} (got {lname!r})")
    launcher = build(LAUNCHERS[lname], launcher, "launcher.")
    rest = {k: data.get(k) for k in ("seeds", "learners", "out", "runs", "dry_run", "reuse")}
    for key in ("dry_run", "reuse"):
        if not isinstance(rest[key], bool):
            raise ConfigError(f"{key} must be true or false (got {rest[key]!r})")
    if rest["seeds"] is not None:
        rest["seeds"] = parse_seeds(rest["seeds"])
    if rest["learners"] is not None:
        rest["learners"] = parse_learners(rest["learners"], list(study.learners))
    return name, study, launcher, rest


# --- jobs -------------------------------------------------------------------------------------


@dataclass
class Job:
    study: str
    learner: str
    seed: int
    overrides: list[str]  # benchmark.train's overrides, the seed and the thread count included
    definition: str
    run_dir: str
    result: str  # the per-run file
    log: str

    @property
    def label(self) -> str:
        return f"{self.learner} seed {self.seed}"

    def spec(self) -> dict[str, Any]:
        return dataclasses.asdict(self)


def compose_train(overrides: list[str]):
    """configs/train.yaml with the overrides; a composition error (a typo'd key) is a ConfigError."""
    from hydra import compose, initialize_config_dir
    from hydra.errors import HydraException
    from omegaconf.errors import OmegaConfBaseException

    from benchmark import train

    try:
        with initialize_config_dir(config_dir=train.CONFIG_DIR, version_base="1.3"):
            return compose("train", overrides=overrides)
    except (HydraException, OmegaConfBaseException) as exc:
        raise ConfigError(one_line(exc)) from exc


def train_definition(cfg) -> dict[str, Any]:
    """What decides a training run's results: benchmark.train's resume fingerprint of the
    resolved config (no thread count, progress bar or checkpoint policy) and the MuJoCo version."""
    import mujoco

    from benchmark import train

    resolved, _ = train.resolve(cfg)
    return {"train": train.fingerprint(resolved), "mujoco": mujoco.__version__}




def learner_overrides(study: StudyConfig, key: str, seed: int) -> list[str]:
    lc = study.learners[key]
    return [f"algo={lc.algo}", f"seed={seed}", "progress=false", f"env.num_threads={study.threads}",
            *study.overrides, *lc.overrides]


def plan(name: str, study: StudyConfig, seeds: Optional[list[int]], out: Path, runs: Path) -> list[Job]:
    """Every job of the study (seed-major: seed 0 of every learner, then seed 1, ...), each
    learner's config checked once; a bad learner config fails here, before any job starts.

    A job's definition is the sha256 of everything that decides its results: the resolved training
    config (physics version, env, noise, learner config, protocol, seed; not the thread count, the
    progress bar or the checkpoint policy) and the MuJoCo version. A job whose per-run file carries
    its definition is done and costs nothing; a run directory with the job's definition resumes from
    its checkpoint (benchmark.train's resume, which gives the rollouts an uninterrupted run gives).
    So the rerun of a killed study is its resume: it runs only what is missing and ends with the
    study JSON of an uninterrupted run; and a job whose definition another study's per-run file
    carries has that file's results, which the command copies (results_elsewhere, copy_result).
    A job that fails does not stop the others; the study names it, its log and its exit status at
    the end, exits with status 1, and a rerun retries it. A learner's
    own declared failure (algos.CovarianceCollapseError) is a result: its per-run file has `error`.

    Launchers (configs/launcher/): local (parallel processes, CPUs // the study's threads at a time),
    slurm (a submitit job array), ray (a Ray cluster, or a local Ray instance). Every job runs in a
    child process of the launcher's worker that dies with it (benchmark.launchers).
    """
    from benchmark import train
    from benchmark.cli import as_config_error

    base: dict[str, dict[str, Any]] = {}
    learner_seeds: dict[str, list[int]] = {}
    for key, lc in study.learners.items():
        try:
            with as_config_error():
                cfg = compose_train(learner_overrides(study, key, 0))
                resolved, _ = train.resolve(cfg)
                tc = train.check_train_config(resolved)
                train.learner_fields(resolved, tc)
                train.noise_fields(resolved)
                base[key] = train_definition(cfg)
        except ConfigError as exc:
            raise ConfigError(f"study.learners.{key}: {exc}") from None
        own = parse_seeds(lc.seeds or study.seeds, f"study.learners.{key}.seeds")
        learner_seeds[key] = [s for s in own if seeds is None or s in seeds]
    jobs = []
    for seed in sorted({s for v in learner_seeds.values() for s in v}):
        for key in study.learners:
            if seed not in learner_seeds[key]:
                continue
            d = json.loads(json.dumps(base[key], default=str))
            d["train"]["seed"] = seed
            jobs.append(Job(study=name, learner=key, seed=seed, overrides=learner_overrides(study, key, seed),
                            definition=definition_hash(d), run_dir=str(runs / key / f"seed{seed}"),
                            result=str(out / key / f"seed{seed}.json"), log=str(runs / key / f"seed{seed}.log")))
    return jobs


def _read_json(path: Path) -> Optional[dict[str, Any]]:
    try:
        return json.loads(path.read_text())
    except (OSError, ValueError):
        return None


def status(job: Job) -> str:
    """done (its per-run file has its definition), reusable (a finished run directory with its
    definition), resumable (a checkpoint with its definition), to run, or stale (a per-run file or
    run directory of another definition: run again)."""
    from benchmark.runlog import checkpoint_paths

    res = _read_json(Path(job.result))
    if res is not None and res.get("definition") == job.definition:
        return "done"
    run_dir = Path(job.run_dir)
    marker = _read_json(run_dir / "definition.json")
    if marker is not None and marker.get("definition") == job.definition:
        if (run_dir / "summary.json").exists():
            return "reusable"
        if checkpoint_paths(run_dir):
            return "resumable"
        return "to run"  # started, killed before its first checkpoint
    return "stale" if res is not None or run_dir.exists() else "to run"


def results_elsewhere(out: Path, jobs: list[Job]) -> dict[str, Path]:
    """definition -> the per-run file of another study (a folder beside `out`) that carries it, for
    the definitions of `jobs`. A job's definition is everything that decides its results, so a job
    that another study ran (the same learner config, protocol, physics and seed under another key)
    has that study's results; the first such file in path order is the one."""
    want = {j.definition for j in jobs}
    names = {Path(j.result).name for j in jobs}
    found: dict[str, Path] = {}
    if not want or not out.parent.is_dir():
        return found
    mine = out.resolve()
    for f in sorted(out.parent.glob("*/*/seed*.json")):
        if f.name not in names or f.parents[1].resolve() == mine:
            continue
        rec = _read_json(f)
        d = rec.get("definition") if isinstance(rec, dict) else None
        if d in want and d not in found:
            found[d] = f
    return found


def copy_result(job: Job, src: Path) -> dict[str, Any]:
    """Write job's per-run file from another study's file of the same definition: its results, with
    this job's study, learner and overrides, and `copied_from` naming the run that made them."""
    rec = json.loads(src.read_text())
    rec["copied_from"] = rec.get("copied_from") or f"{src.parents[1].name}/{src.parent.name}/{src.name}"
    rec.update(study=job.study, learner=job.learner, job_overrides=job.overrides)
    write_run_file(Path(job.result), rec)
    return rec


# --- one job ------------------------------------------------------------------------------------


def _failed_run(job: Job, exc: Exception, run_dir: Path) -> dict[str, Any]:
    """A run whose learner declared a failure: a result, counted as not successful."""
    records = [json.loads(x) for x in (run_dir / "rollouts.jsonl").read_text().splitlines()] \
        if (run_dir / "rollouts.jsonl").exists() else []
    return {"algo": job.overrides[0].split("=", 1)[1], "seed": job.seed, "error": f"{type(exc).__name__}: {exc}",
            "failed_in_update": max((r["update"] for r in records), default=0), "first_success_update": None,
            "rollouts_to_first_success": None, "final_success": False, "experience_seconds_to_first_success": None,
            "final_mean_duration": None, "rollouts_used": len(records), "eval_rollouts_used": None,
            "experience_seconds": sum(r["duration"] for r in records), "last_update_mean_rollout_duration": None,
            "algo_config": None, "wall_seconds": None, "num_threads": None}


def run_job(spec: dict[str, Any]) -> dict[str, Any]:
    """Run (or resume, or collect) one job and write its per-run file; returns it."""
    import logging
    import shutil

    import algos
    from benchmark import train
    from benchmark.common import machine

    job = Job(**spec)
    logging.basicConfig(level=logging.INFO, format="[%(asctime)s][%(name)s] %(message)s", force=True)
    run_dir = Path(job.run_dir)
    state = status(job)
    if state == "done":
        return json.loads(Path(job.result).read_text())
    error = None
    log = logging.getLogger("benchmark.study")
    if state != "reusable":
        resume = state == "resumable"
        try:
            if resume:
                log.info("%s: resuming %s", job.label, shlex.join(job.overrides))
                try:
                    train.run_training(compose_train([*job.overrides, "resume=true"]), run_dir)
                except ConfigError as exc:  # a checkpoint train refuses to resume (one line names why)
                    log.info("%s: cannot resume (%s); running it again", job.label, one_line(exc))
                    resume = False
            if not resume:
                if run_dir.exists():
                    shutil.rmtree(run_dir)  # another definition's run, or one that cannot resume
                run_dir.mkdir(parents=True)
                write_durable(run_dir / "definition.json",
                              json.dumps({"definition": job.definition, "overrides": job.overrides}).encode())
                log.info("%s: running %s", job.label, shlex.join(job.overrides))
                train.run_training(compose_train(job.overrides), run_dir)
        except algos.CovarianceCollapseError as exc:
            error = exc
    if error is not None:
        rec = _failed_run(job, error, run_dir)
    else:
        rec = TrainSummary.from_dict(json.loads((run_dir / "summary.json").read_text())).to_dict()
        timing = json.loads((run_dir / "timing.json").read_text())
        last = [json.loads(x) for x in (run_dir / "rollouts.jsonl").read_text().splitlines()]
        last = [r["duration"] for r in last if r["update"] == rec["updates"]]
        rec["last_update_mean_rollout_duration"] = sum(last) / len(last)
        rec["wall_seconds"] = timing["wall_seconds_this_process"]
        if timing.get("resumed_from_update") is not None:  # the updates' wall time over both processes
            rec["wall_seconds"] = timing["wall_seconds_updates"]
            rec["resumed_from_update"] = timing["resumed_from_update"]
        rec["num_threads"] = timing["num_threads"]
        if (run_dir / "robustness.json").exists():
            rec["robustness"] = json.loads((run_dir / "robustness.json").read_text())
    code = _read_json(run_dir / "code.json")
    rec.update(study=job.study, learner=job.learner, job_overrides=job.overrides, definition=job.definition,
               machine=machine(), code=code)
    write_run_file(Path(job.result), rec)
    return rec


def write_run_file(path: Path, rec: dict[str, Any]) -> None:
    """A per-run file, atomically (sorted keys, so that a rewrite changes only what changed)."""
    path.parent.mkdir(parents=True, exist_ok=True)
    write_durable(path, (json.dumps(to_jsonable(rec), indent=2, sort_keys=True) + "\n").encode())


# --- the study JSON -----------------------------------------------------------------------------


def _median(values: list[float]) -> Optional[float]:
    return float(statistics.median(values)) if values else None


def aggregate(runs: list[dict[str, Any]]) -> dict[str, Any]:
    """One learner's figures over its seeds:
    - final_success_fraction: seeds whose final mean policy juggles the whole time limit in all of
      its eval_rollouts evaluations;
    - ever_success_fraction and median_rollouts_to_first_success: seeds with an update whose mean
      policy did, and the median over those of the learning rollouts until the first one
      (`median_rollouts_to_first_success_all` counts the others as not reached: null if half or
      more never did), and of the experience seconds until then;
    - the final mean-policy durations and the learning rollouts' mean duration in the last update."""
    n = len(runs)
    ok = [r for r in runs if not r.get("error")] or [{"rollouts_used": None, "eval_rollouts_used": None}]
    to_first = [r["rollouts_to_first_success"] for r in runs if r["rollouts_to_first_success"] is not None]
    exp_first = [r["experience_seconds_to_first_success"] for r in runs
                 if r.get("experience_seconds_to_first_success") is not None]
    all_first = sorted(r["rollouts_to_first_success"] if r["rollouts_to_first_success"] is not None
                       else float("inf") for r in runs)
    med_all = statistics.median(all_first) if all_first else None
    final = [r["final_mean_duration"] for r in runs if r["final_mean_duration"] is not None]
    last = [r["last_update_mean_rollout_duration"] for r in runs if r["last_update_mean_rollout_duration"] is not None]
    return {
        "seeds": [r["seed"] for r in runs],
        "n_seeds": n,
        "final_success_fraction": sum(bool(r["final_success"]) for r in runs) / n,
        "ever_success_fraction": len(to_first) / n,
        "median_rollouts_to_first_success": _median(to_first),
        "median_rollouts_to_first_success_all": None if med_all in (None, float("inf")) else float(med_all),
        "median_experience_seconds_to_first_success": _median(exp_first),
        "final_mean_duration_median": _median(final),
        "final_mean_duration_mean": sum(final) / len(final) if final else None,
        "final_mean_duration_per_seed": [r["final_mean_duration"] for r in runs],
        "last_update_mean_rollout_duration_mean": sum(last) / len(last) if last else None,
        "rollouts_used": ok[0]["rollouts_used"],
        "rollouts_used_per_seed": [r["rollouts_used"] for r in runs],
        "eval_rollouts_used": ok[0]["eval_rollouts_used"],
        "experience_seconds_mean": sum(r["experience_seconds"] for r in runs) / n,
        "failed_runs": [{"seed": r["seed"], "error": r["error"], "failed_in_update": r.get("failed_in_update")}
                        for r in runs if r.get("error")],
    }


def _cpu_kinds(runs: list[dict[str, Any]]) -> dict[str, int]:
    counts: dict[str, int] = {}
    for r in runs:
        cpu = (r.get("machine") or {}).get("cpu") or "unknown"
        counts[cpu] = counts.get(cpu, 0) + 1
    return counts


def study_json(name: str, study: StudyConfig, jobs: list[Job], command: str, t0: float) -> dict[str, Any]:
    """The study JSON from the per-run files there are. Everything but `provenance` (command,
    machine, code, wall times, CPU kinds) is a pure function of the per-run files' results."""
    from benchmark.common import code_version, machine

    learners: dict[str, Any] = {}
    walls: dict[str, Any] = {}
    cpus: dict[str, Any] = {}
    n_done = 0
    for key, lc in study.learners.items():
        mine = [j for j in jobs if j.learner == key]
        runs = [r for r in (_read_json(Path(j.result)) for j in mine) if r and r.get("definition")
                in {j.definition for j in mine}]
        # read through the one schema (committed per-run files may lack keys such as `kind`)
        runs = [r if r.get("error") else {**r, **TrainSummary.from_dict(r).to_dict()} for r in runs]
        n_done += len(runs)
        entry: dict[str, Any] = {"label": lc.label or key, "algo": lc.algo, "overrides": lc.overrides,
                                 "jobs": len(mine)}
        if runs:
            good = [r for r in runs if not r.get("error")]
            entry.update(kind=good[0]["kind"] if good else None, config=good[0]["algo_config"] if good else None,
                         protocol={k: good[0][k] for k in PROTOCOL} if good else None,
                         physics=good[0].get("physics") if good else None, **aggregate(runs))
            w = [r["wall_seconds"] for r in runs if r.get("wall_seconds") is not None]
            walls[key] = {"mean": sum(w) / len(w) if w else None, "max": max(w) if w else None}
            cpus[key] = _cpu_kinds(runs)
        learners[key] = entry
    return {"study": name, "note": study.note, "config": dataclasses.asdict(study),
            "complete": n_done == len(jobs), "learners": learners,
            "provenance": {"command": command, "machine": machine(), "code": code_version(),
                           "study_wall_seconds": time.time() - t0, "wall_seconds_per_run": walls,
                           "cpu_kinds": cpus}}


def results_of(d: Optional[dict[str, Any]]) -> Optional[dict[str, Any]]:
    """A study JSON without its provenance: what two runs of one study must agree on."""
    if d is None:
        return None
    return json.loads(json.dumps(to_jsonable({k: v for k, v in d.items() if k != "provenance"})))


def write_study(path: Path, data: dict[str, Any], force: bool) -> bool:
    """Write the study JSON unless nothing ran (`force` false) and its results are the file's."""
    if not force and results_of(_read_json(path)) == results_of(data):
        return False
    path.parent.mkdir(parents=True, exist_ok=True)
    write_durable(path, (json.dumps(to_jsonable(data), indent=2) + "\n").encode())
    return True


def study_path(arg: str | os.PathLike) -> Path:
    """The study JSON of `arg`: a study name (its default folder, results/studies/<name>), a study
    folder, or a study JSON."""
    p = Path(arg)
    if p.suffix == ".json":
        return p
    if p.is_dir() or os.sep in str(arg):
        return p / "study.json"
    return DEFAULT_OUT / str(arg) / "study.json"


def read_study(arg: str | os.PathLike) -> tuple[dict[str, Any], dict[str, list[tuple[Path, dict[str, Any]]]]]:
    """(the study JSON, learner key -> [(per-run file, its content)] in seed order) of a study
    (see study_path); a missing study or per-run file is a ConfigError naming it."""
    path = study_path(arg)
    data = _read_json(path)
    if data is None or not isinstance(data.get("learners"), dict):
        raise ConfigError(f"study {str(arg)!r}: {path} is not a study JSON of benchmark.study "
                          "(run the study, or give study=<name>, a study folder or its study.json)")
    runs: dict[str, list[tuple[Path, dict[str, Any]]]] = {}
    for key, entry in data["learners"].items():
        runs[key] = []
        for seed in entry.get("seeds", []):
            f = path.parent / key / f"seed{seed}.json"
            rec = _read_json(f)
            if rec is None:
                raise ConfigError(f"study {str(arg)!r}: its per-run file {f} is missing or not JSON")
            runs[key].append((f, rec))
    return data, runs


# --- the command --------------------------------------------------------------------------------


def _result_line(job: Job) -> str:
    r = _read_json(Path(job.result)) or {}
    if r.get("error"):
        return f"{job.label}: the learner failed in update {r.get('failed_in_update')}: {r['error']}"
    if r.get("final_mean_duration") is None:
        return f"{job.label}: no per-run file"
    return (f"{job.label}: final mean {r['final_mean_duration']:.2f} s (success {r['final_success']}), "
            f"first success at update {r['first_success_update']}, {r.get('wall_seconds') or 0:.1f} s wall")


def dry_run(jobs: list[Job], elsewhere: dict[str, Path]) -> dict[str, int]:
    counts: dict[str, int] = {}
    for job in jobs:
        s = status(job)
        src = elsewhere.get(job.definition) if s in ("to run", "stale") else None
        if src is not None:
            s = "copy"
        counts[s] = counts.get(s, 0) + 1
        print(f"{s:10s} {job.label}  ({job.result}{f' <- {src}' if src else ''})")
    print("jobs: " + ", ".join(f"{v} {k}" for k, v in counts.items()) + f" of {len(jobs)}")
    return counts


HELP = """usage: python -m benchmark.study study=<name> [seeds=0-4] [learners=a,b] [out=DIR] [runs=DIR] [dry_run=true]
       [reuse=false] [launcher=local|slurm|ray] [launcher.<field>=<value> ...] ["hydra.searchpath=[file://DIR]"]

Runs a study (configs/study/<name>.yaml: learners x seeds x benchmark.train overrides) as
independent jobs, each skipped when its per-run file carries its definition, resumed from its
checkpoint when it was interrupted, and retried when it failed. Results: <out>/<learner>/seed<N>.json
and <out>/study.json (out: results/studies/<name>); run directories and one log per job under
runs (outputs/studies/<name>). A job that another study beside out has run (the same definition:
learner config, protocol, physics, seed) is copied from its per-run file (reuse=false: run it here).

launcher=local  workers=<n> (default: CPUs // study.threads)
launcher=slurm  partition, account, time_min, cpus_per_task, mem_gb, array_parallelism, folder,
                cluster (null: Slurm; local: submitit's LocalExecutor), setup
launcher=ray    address (auto | host:port; null: a Ray instance on this machine), num_cpus

Studies here: {names}
"""


@argparse_command
def main(argv: list[str] | None = None) -> dict[str, Any]:
    from benchmark import launchers

    argv = sys.argv[1:] if argv is None else list(argv)
    if not argv or argv[0] in ("-h", "--help"):
        print(HELP.format(names=", ".join(study_names())))
        return {}
    bad = [a for a in argv if a.startswith("-")]
    if bad:
        raise ConfigError(f"unknown option {bad[0]!r}: the study command takes key=value overrides (see --help)")
    name, study, launcher, opts = load(argv)
    out = Path(opts["out"]) if opts["out"] else DEFAULT_OUT / name
    runs = Path(opts["runs"]) if opts["runs"] else DEFAULT_RUNS / name
    t0 = time.time()
    # the study JSON summarises every job of the study there is a result for; the selection
    # (seeds, learners) says which of them this command runs
    all_jobs = plan(name, study, None, out, runs)
    jobs = [j for j in all_jobs if (opts["seeds"] is None or j.seed in opts["seeds"])
            and (opts["learners"] is None or j.learner in opts["learners"])]
    if not jobs:
        raise ConfigError(f"seeds = {opts['seeds']}, learners = {opts['learners']} select no job of study "
                          f"{name!r} (its seeds: {study.seeds}; its learners: {list(study.learners)})")
    # a job that has not started here and whose definition another study beside out has run is
    # copied from it (reuse=false: run it here)
    fresh = [j for j in jobs if status(j) in ("to run", "stale")]
    elsewhere = results_elsewhere(out, fresh) if opts["reuse"] else {}
    if opts["dry_run"]:
        return {"jobs": len(jobs), "status": dry_run(jobs, elsewhere)}
    from benchmark.cli import check_writable

    check_writable(out / "study.json", field="out")  # before any job: a result needs a place to land
    check_writable(runs / "study.log", field="runs")
    command = "python -m benchmark.study " + shlex.join(argv)
    study_path = out / "study.json"
    for j in fresh:
        if j.definition in elsewhere:
            copy_result(j, elsewhere[j.definition])
            print(f"{j.label}: copied from {elsewhere[j.definition]} (the same definition)")
    todo = [j for j in jobs if status(j) != "done"]
    outcome = launchers.launch(launcher, study.threads, jobs, todo, runs,
                               on_finish=lambda: write_study(study_path, study_json(name, study, all_jobs, command, t0),
                                                             force=True))
    data = study_json(name, study, all_jobs, command, t0)
    write_study(study_path, data, force=bool(outcome.ran))
    for f in outcome.failed:
        print(f"FAILED {f.job.label}: exit status {f.status}; log {f.log}", file=sys.stderr)
    selected = f" ({sum(1 for j in jobs if status(j) == 'done')}/{len(jobs)} selected)" if len(jobs) < len(all_jobs) else ""
    print(f"study JSON: {study_path} ({sum(1 for j in all_jobs if status(j) == 'done')}/{len(all_jobs)} jobs done"
          f"{selected}{', complete' if data['complete'] else ''})")
    if outcome.failed:
        raise SystemExit(1)
    return data


if __name__ == "__main__":
    main()
