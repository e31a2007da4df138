"""The learning study: several learners x several seeds of benchmark.train, one process, one run at a time.

    python -m benchmark.study --algos ereps cmaes random ppo --seeds 0-9 \
        --out results/train/study.json [-- extra Hydra overrides, e.g. updates=40 env.num_threads=2]
    python -m benchmark.study --table results/train/study.json     # markdown, one line per learner
    python -m benchmark.study --stamp results/train/v1/study.json   # add the physics fingerprint (see below)

Any registered learner, episodic or step-based: the study reads only the one summary schema
(benchmark.contract.TrainSummary). Each run is `benchmark.train` with `algo=<name> seed=<s>` plus
the extra overrides (e.g. `updates=3`), composed from
configs/train.yaml and run in this process (sequentially, so that wall-clock figures are not
shared between runs). Run directories go under --runs-dir (default: outputs/study/<out stem>);
the per-run summaries (plus their wall clock) are copied next to the study JSON, under
<out dir>/<out stem>/<algo>/seed<s>.json, and the study JSON aggregates them per learner:

- final_success_fraction: seeds whose final mean policy juggles the whole time limit in all of
  its eval_rollouts evaluations;
- ever_success_fraction and median_rollouts_to_first_success: seeds with an update whose mean
  policy did, and the median over those of the learning rollouts until the first one
  (`median_rollouts_to_first_success_all` counts the others as not reached: null if half or more
  never did), and of the experience seconds until then;
- final mean-policy durations, the learning rollouts' mean duration in the last update, and the
  wall clock per run.

The JSON records the command, the overrides, and the machine (platform, CPU count, versions).
An existing run with a summary.json is reused, not rerun (so a killed study continues), and so is
a committed per-run file made with the same overrides on the same physics, so a study continues
from a clean checkout too. "The same physics" is its `physics_fingerprint`: a hash of the exact
outcomes of a few reference rollouts (episodic and step-based) on the study's env config, so that
an edit of envs/ that leaves every simulated outcome bit for bit (a new option off by default)
keeps committed runs, and one that changes a single bit reruns them. Those bits differ between
CPUs (another rounding of a floating-point routine grows, in a chaotic task, into another
trajectory), so the fingerprint also holds a machine-independent `definition` (the env config,
envs/'s hash, the MuJoCo version): a run made on another CPU is reused if its definition is
today's, and each learner's `runs_per_outcome_hash` counts its runs per outcome hash (one per CPU
kind). A per-run file from before the fingerprint is reused if its `code.envs_sha256` equals
today's; `--stamp` adds the fingerprint to such files (run it before editing envs/), and the
definition to fingerprinted files from before it (made here, or on another CPU with today's
MuJoCo and envs/ and configs/ unchanged in git since their commit). The study JSON is
rewritten after every run that ran (`complete: false` until the last), so a part of a long study can
be committed and drawn; a study whose every run is reused and whose results equal the existing
study JSON's leaves that file as it is (its machine, commit and wall time stay the ones that made
it). Every file is written atomically (envs.durable.write_durable): a kill leaves the old or the new.
"""

from __future__ import annotations

import argparse
import json
import shlex
import shutil
import statistics
import sys
import time
from pathlib import Path
from typing import Any

from hydra import compose, initialize_config_dir

from benchmark.cli import ConfigError, argparse_command, check_writable, one_line
from benchmark import train
from benchmark.common import code_version, machine, runs_per_outcome_hash
from benchmark.contract import PROTOCOL, TrainSummary  # noqa: F401  (PROTOCOL: the study's protocol keys)
from benchmark.runlog import read_latest_checkpoint, to_jsonable
from envs.durable import write_durable

# the fields of a study JSON that say what it found (the rest says where, when and by which command)
RESULT_FIELDS = ("overrides", "note", "physics_fingerprint", "protocol", "algos", "complete")




def parse_seeds(text: str) -> list[int]:
    """'0-9' or '0,3,5' or '0-4,10' -> a list of ints."""
    seeds: list[int] = []
    for part in text.split(","):
        part = part.strip()
        if "-" in part:
            lo, hi = part.split("-")
            seeds.extend(range(int(lo), int(hi) + 1))
        elif part:
            seeds.append(int(part))
    if not seeds or any(s < 0 for s in seeds):
        raise argparse.ArgumentTypeError(f"--seeds must list ints >= 0 like 0-9 or 0,2,5 (got {text!r})")
    return seeds


def _median(values: list[float]) -> float | None:
    return float(statistics.median(values)) if values else None


def aggregate(runs: list[dict[str, Any]]) -> dict[str, Any]:
    """Per-learner figures over its seeds (see the module docstring)."""
    n = len(runs)
    failed = [r for r in runs if r.get("error")]
    ok = [r for r in runs if not r.get("error")] or [{"rollouts_used": None, "eval_rollouts_used": None}]
    to_first = [r["rollouts_to_first_success"] for r in runs if r["rollouts_to_first_success"] is not None]
    exp_first = [r["experience_seconds_to_first_success"] for r in runs
                 if r.get("experience_seconds_to_first_success") is not None]
    all_first = sorted(r["rollouts_to_first_success"] if r["rollouts_to_first_success"] is not None
                       else float("inf") for r in runs)
    med_all = statistics.median(all_first) if all_first else None
    walls = [r["wall_seconds"] for r in runs if r["wall_seconds"] is not None]
    final = [r["final_mean_duration"] for r in runs if r["final_mean_duration"] is not None]
    last_rollouts = [r["last_update_mean_rollout_duration"] for r in runs
                     if r["last_update_mean_rollout_duration"] is not None]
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
        "last_update_mean_rollout_duration_mean": sum(last_rollouts) / len(last_rollouts) if last_rollouts else None,
        "rollouts_used": ok[0]["rollouts_used"],
        "rollouts_used_per_seed": [r["rollouts_used"] for r in runs],
        "eval_rollouts_used": ok[0]["eval_rollouts_used"],
        "experience_seconds_mean": sum(r["experience_seconds"] for r in runs) / n,
        "wall_seconds_per_run_mean": sum(walls) / len(walls) if walls else None,
        "wall_seconds_per_run_max": max(walls) if walls else None,
        "runs_per_outcome_hash": runs_per_outcome_hash(runs),
        "failed_runs": [{"seed": r["seed"], "error": r["error"], "failed_in_update": r["failed_in_update"]}
                        for r in failed],
    }


def _failed_run(algo: str, seed: int, run_dir: Path, exc: Exception) -> dict[str, Any]:
    """A run that raised: counted as not successful; the error and the update it reached are kept."""
    records = [json.loads(x) for x in (run_dir / "rollouts.jsonl").read_text().splitlines()] \
        if (run_dir / "rollouts.jsonl").exists() else []
    timing = {"wall_seconds": None, "num_threads": None}
    return {"algo": algo, "seed": seed, "error": f"{type(exc).__name__}: {exc}",
            "failed_in_update": max((r["update"] for r in records), default=0),
            "first_success_update": None, "rollouts_to_first_success": None, "final_success": False,
            "experience_seconds_to_first_success": None,
            "final_mean_duration": None, "rollouts_used": len(records), "eval_rollouts_used": None,
            "experience_seconds": sum(r["duration"] for r in records),
            "last_update_mean_rollout_duration": None, "algo_config": None, **timing}


def compose_train(overrides: list[str]):
    """configs/train.yaml with the overrides; a composition error (a typo'd key) is a ConfigError."""
    from hydra.errors import HydraException
    from omegaconf.errors import OmegaConfBaseException

    try:
        with initialize_config_dir(config_dir=train.CONFIG_DIR, version_base="1.3"):
            return compose("train", overrides=overrides)
    except (HydraException, OmegaConfBaseException) as exc:
        raise ConfigError(one_line(exc)) from exc


def _checkpoint(run_dir: Path) -> bool:
    """Does run_dir hold a checkpoint that loads?"""
    try:
        return read_latest_checkpoint(run_dir) is not None
    except Exception:  # noqa: BLE001  (a torn or foreign file: the run starts again)
        return False


def run_one(algo: str, seed: int, overrides: list[str], run_dir: Path) -> dict[str, Any]:
    """One benchmark.train run (or the summary of a finished one in run_dir)."""
    summary_path = run_dir / "summary.json"
    marker = run_dir / "study_overrides.json"
    code = run_dir / "code.json"
    stale = (not marker.exists() or json.loads(marker.read_text()) != overrides or not code.exists()
             or json.loads(code.read_text())["envs_sha256"] != code_version()["envs_sha256"])
    if summary_path.exists() and stale:
        summary_path.unlink()  # made with other overrides or another model: run it again
    if not summary_path.exists():
        fresh = compose_train([f"algo={algo}", f"seed={seed}", "progress=false", *overrides])
        # an unfinished run of this study (killed) on today's envs/ continues from its last
        # checkpoint: train's resume, which gives the rollouts an uninterrupted run gives, and
        # refuses (before it writes anything) a checkpoint made with another config
        resumable = not stale and _checkpoint(run_dir)
        try:  # benchmark.train writes code.json (the commit and envs_sha256) into run_dir
            if resumable:
                try:
                    train.run_training(compose_train([f"algo={algo}", f"seed={seed}", "progress=false",
                                                      "resume=true", *overrides]), run_dir)
                except ConfigError:
                    resumable = False
            if not resumable:
                if run_dir.exists():
                    shutil.rmtree(run_dir)  # an unfinished run that cannot resume: again (its seeds make it identical)
                run_dir.mkdir(parents=True)
                marker.write_text(json.dumps(overrides))  # before the run, so that a killed one can resume
                train.run_training(fresh, run_dir)
        except ConfigError:
            raise  # a config error fails the study at once (one line), not as a failed run
        except Exception as exc:  # e.g. eREPS variant=thesis: CovarianceCollapseError
            return {**_failed_run(algo, seed, run_dir, exc), "code": code_version()}
    summary = TrainSummary.from_dict(json.loads(summary_path.read_text())).to_dict()  # the one schema
    timing = json.loads((run_dir / "timing.json").read_text())
    last = [json.loads(x) for x in (run_dir / "rollouts.jsonl").read_text().splitlines()]
    last = [r["duration"] for r in last if r["update"] == summary["updates"]]
    summary["code"] = json.loads(code.read_text()) if code.exists() else None
    summary["wall_seconds"] = timing["wall_seconds_this_process"]
    if timing.get("resumed_from_update") is not None:  # killed and resumed: the updates' wall time over both processes
        summary["wall_seconds"] = timing["wall_seconds_updates"]
        summary["resumed_from_update"] = timing["resumed_from_update"]
    summary["num_threads"] = timing["num_threads"]
    summary["last_update_mean_rollout_duration"] = sum(last) / len(last)
    rob = run_dir / "robustness.json"  # train's `robustness` (e.g. +experiment=robust): kept with the run
    if rob.exists():
        summary["robustness"] = json.loads(rob.read_text())
    return summary


def physics_fingerprint(cfg) -> dict[str, Any] | None:
    """benchmark.common.physics_fingerprint of a composed train config's env and noise group."""
    from omegaconf import OmegaConf

    from benchmark.common import physics_fingerprint as fingerprint

    return fingerprint(OmegaConf.to_container(cfg.env, resolve=True), train.noise_fields(cfg))


def reusable(path: Path, overrides: list[str], fingerprint: dict[str, Any] | None,
             envs_sha256: str) -> dict[str, Any] | None:
    """A committed per-run file made with these overrides on this physics (else None): the same
    physics_fingerprint (its bit-exact outcomes, `sha256`, or, made on another CPU whose rounding
    differs, its machine-independent `definition`), or (a file from before the fingerprint) the
    same envs/ hash."""
    if not path.exists():
        return None
    s = json.loads(path.read_text())
    if s.get("study_overrides") != overrides:
        return None
    fp = s.get("physics_fingerprint")
    if fp is not None:
        if fingerprint is None:
            return None
        if fp.get("sha256") == fingerprint.get("sha256"):
            return s  # the same outcomes, bit for bit
        return s if fp.get("definition") is not None and fp.get("definition") == fingerprint.get("definition") else None
    return s if (s.get("code") or {}).get("envs_sha256") == envs_sha256 else None


def write_run_file(path: Path, s: dict[str, Any]) -> None:
    """A per-run file, atomically (sorted keys, so that a rewrite changes only what changed)."""
    write_durable(path, (json.dumps(to_jsonable(s), indent=2, sort_keys=True) + "\n").encode())


def unchanged_since(commit: str | None, paths: tuple[str, ...] = ("envs", "configs"),
                    repo: Path | None = None) -> bool:
    """Are `paths` (the simulation's code and the configs a run is composed from) in today's work
    tree, uncommitted changes included, the same as at `commit`? False without git or commit."""
    import subprocess

    if not commit:
        return False
    repo = repo or Path(__file__).resolve().parents[1]
    try:
        r = subprocess.run(["git", "diff", "--quiet", commit, "--", *paths], cwd=repo, capture_output=True, timeout=60)
    except (OSError, subprocess.SubprocessError):
        return False
    return r.returncode == 0


def stamp(study_paths: list[Path]) -> int:
    """Stamp the committed per-run files of these studies (made with their study's overrides) with
    today's physics fingerprint where it is known to hold; returns how many were stamped:

    - a file from before the fingerprint, made on today's envs/ (same envs_sha256): the fingerprint;
    - a file with a fingerprint but no `definition` (from before it): today's definition, if its
      outcome hash is known to be today's physics: this machine's; or that of a file made on
      another CPU with today's MuJoCo and with envs/ and configs/ unchanged in git since its
      commit (only the machine's rounding differs); or that of a file with today's definition
      (the same outcomes bit for bit on one machine: the same physics, at another commit).
      Its own outcome hash (its machine's) stays.
    """
    import mujoco

    envs_sha = code_version()["envs_sha256"]
    n = 0
    for sp in study_paths:
        st = json.loads(sp.read_text())
        overrides = st["overrides"]
        cfg0, _ = train.resolve(compose_train([f"algo={next(iter(st['algos']))}", "seed=0", "progress=false",
                                               *overrides]))
        fp = physics_fingerprint(cfg0)
        if fp is None:
            continue
        same_mujoco = (st.get("machine") or {}).get("mujoco") == mujoco.__version__
        files = [(f, json.loads(f.read_text())) for f in sorted((sp.parent / sp.stem).glob("*/seed*.json"))]
        files = [(f, s) for f, s in files if s.get("study_overrides") == overrides]
        known = {fp["sha256"]}  # outcome hashes of today's physics (one per machine)
        for f, s in files:
            old, code = s.get("physics_fingerprint"), s.get("code") or {}
            if old is None:
                if code.get("envs_sha256") == envs_sha:  # no fingerprint yet, same overrides, today's envs/
                    s["physics_fingerprint"] = fp
                    write_run_file(f, s)
                    n += 1
            elif old.get("version") == fp["version"] and (
                    old.get("definition") == fp["definition"]
                    or (old.get("definition") is None and same_mujoco and code.get("envs_sha256") == envs_sha
                        and unchanged_since(code.get("commit")))):
                known.add(old.get("sha256"))
        for f, s in files:
            old = s.get("physics_fingerprint")
            if old is not None and old.get("definition") is None and old.get("version") == fp["version"] \
                    and old.get("sha256") in known:
                s["physics_fingerprint"] = {**old, "definition": fp["definition"]}
                write_run_file(f, s)
                n += 1
        print(f"{sp}: fingerprint {fp['sha256'][:12]}", flush=True)
    return n


def unchanged(path: Path, study: dict[str, Any]) -> bool:
    """Does the study JSON at `path` hold these results (RESULT_FIELDS, complete), whatever its
    machine, commit, command and wall time?"""
    if not path.exists():
        return False
    try:
        old = json.loads(path.read_text())
    except json.JSONDecodeError:
        return False
    new = json.loads(json.dumps(to_jsonable({**study, "complete": True})))
    return all(old.get(k) == new.get(k) for k in RESULT_FIELDS)


def table(study: dict[str, Any]) -> str:
    """A markdown table, one line per learner (for results/README.md)."""
    p = study["protocol"]
    per = f"x {p['rollouts_per_update']}/update" if p.get("rollouts_per_update") else "learning"
    head = (f"| learner | seeds | rollouts ({per}) | final mean policy 10 s in "
            f"{p['eval_rollouts']}/{p['eval_rollouts']} evals | ever | median rollouts to first success | "
            "final mean-policy duration (median, s) | last-update rollouts (mean, s) | wall per run (mean / max, s) |\n"
            "|---|---|---|---|---|---|---|---|---|\n")
    rows = []
    for name, a in study["algos"].items():
        med = a["median_rollouts_to_first_success"]
        fmt = lambda v, f="{:.2f}": "n/a" if v is None else f.format(v)  # noqa: E731
        rows.append(f"| {name} | {a['n_seeds']} | {a['rollouts_used']} | {a['final_success_fraction']:.0%} | "
                    f"{a['ever_success_fraction']:.0%} | {'not reached' if med is None else int(med)} | "
                    f"{fmt(a['final_mean_duration_median'])} | {fmt(a['last_update_mean_rollout_duration_mean'])} | "
                    f"{fmt(a['wall_seconds_per_run_mean'], '{:.0f}')} / {fmt(a['wall_seconds_per_run_max'], '{:.0f}')} |")
    return head + "\n".join(rows) + "\n"


@argparse_command
def main(argv: list[str] | None = None) -> dict[str, Any]:
    argv = sys.argv[1:] if argv is None else argv
    if argv[:1] == ["--table"]:
        for path in argv[1:]:
            print(table(json.loads(Path(path).read_text())))
        return {}
    if argv[:1] == ["--stamp"]:
        print(f"stamped {stamp([Path(p) for p in argv[1:]])} per-run files")
        return {}
    if "--" in argv:
        i = argv.index("--")
        argv, overrides = argv[:i], argv[i + 1:]
    else:
        overrides = []
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0],
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--algos", nargs="+", default=["ereps", "cmaes", "random"], help="learner names")
    p.add_argument("--seeds", type=parse_seeds, default=parse_seeds("0-9"), help="e.g. 0-9 or 0,2,5")
    p.add_argument("--out", type=Path, default=Path("results/train/study.json"), help="the study JSON")
    p.add_argument("--runs-dir", type=Path, default=None, help="run directories (default outputs/study/<stem>)")
    p.add_argument("--per-run-dir", type=Path, default=None,
                   help="the per-run files <dir>/<algo>/seed<N>.json (default: --out without .json); set it to "
                        "let parallel workers share one study's per-run files, each with its own scratch --out")
    p.add_argument("--note", default="", help="free text stored in the JSON")
    args = p.parse_args(argv)
    for o in overrides:
        if o.split("=")[0].lstrip("+~") in ("algo", "seed"):
            raise SystemExit(f"override {o!r}: set learners with --algos and seeds with --seeds")

    check_writable(args.out, field="--out", suffixes=(".json",))  # before any run
    # the overrides, checked once before any run (a typo fails the study at once, on one line)
    cfg0, _ = train.resolve(compose_train([f"algo={args.algos[0]}", "seed=0", "progress=false", *overrides]))
    train.check_train_config(cfg0)
    runs_dir = args.runs_dir or Path("outputs/study") / (args.per_run_dir or args.out).stem
    per_run_dir = args.per_run_dir or args.out.parent / args.out.stem
    t0 = time.time()
    study: dict[str, Any] = {
        "command": "python -m benchmark.study " + shlex.join([*argv, *(["--", *overrides] if overrides else [])]),
        "overrides": overrides, "note": args.note, "machine": machine(), "code": code_version(),
        "physics_fingerprint": physics_fingerprint(cfg0), "protocol": None, "algos": {},
    }

    def write(complete: bool) -> None:
        study["study_wall_seconds"] = time.time() - t0
        study["complete"] = complete
        args.out.parent.mkdir(parents=True, exist_ok=True)
        write_durable(args.out, (json.dumps(to_jsonable(study), indent=2) + "\n").encode())

    ran = False  # did any run of this call run (not reused)?

    for ai, algo in enumerate(args.algos):
        runs = []
        for si, seed in enumerate(args.seeds):
            dest = per_run_dir / algo / f"seed{seed}.json"
            s = reusable(dest, overrides, study["physics_fingerprint"], study["code"]["envs_sha256"])
            if s is None:
                s = run_one(algo, seed, overrides, runs_dir / algo / f"seed{seed}")
                s["study_overrides"] = overrides
                s["physics_fingerprint"] = study["physics_fingerprint"]
                dest.parent.mkdir(parents=True, exist_ok=True)
                write_run_file(dest, s)
                ran = True
            runs.append(s)
            good = [r for r in runs if not r.get("error")]
            protocol = {k: good[0][k] for k in PROTOCOL} if good else None
            study["algos"][algo] = {"config": good[0]["algo_config"] if good else None,
                                    "kind": good[0]["kind"] if good else None, "protocol": protocol,
                                    **aggregate(runs)}
            if study["protocol"] is None:
                study["protocol"] = protocol  # the first learner's (each learner's: algos.<name>.protocol)
            last = ai == len(args.algos) - 1 and si == len(args.seeds) - 1
            if ran or (last and not unchanged(args.out, study)):  # after every run that ran
                write(complete=last)
            if s.get("error"):
                print(f"{algo} seed {seed}: FAILED in update {s['failed_in_update']}: {s['error']}", flush=True)
                continue
            print(f"{algo} seed {seed}: first_success_update {s['first_success_update']}, final mean "
                  f"{s['final_mean_duration']:.2f} s (success {s['final_success']}), last-update rollouts "
                  f"{s['last_update_mean_rollout_duration']:.2f} s, {s['wall_seconds']:.1f} s wall", flush=True)
    return study


if __name__ == "__main__":
    main()
