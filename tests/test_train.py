"""End-to-end checks of benchmark.train on tiny budgets: every learner, resume, sweeps, config errors."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest
from hydra import compose, initialize_config_dir
from omegaconf import open_dict
from omegaconf.errors import ConfigAttributeError

import algos
from benchmark import train
from benchmark.runlog import RunLog

REPO = Path(__file__).resolve().parents[1]
PY = sys.executable
BUILTIN = ["cmaes", "ereps", "random", "sepcmaes"]
# a tiny budget: short rollouts (the expert initialisation drops a ball within 1 to 3 s, so
# 2 s gives returns that differ), one C thread
TINY = ["rollouts_per_update=6", "updates=2", "eval_rollouts=2", "env.time_limit=2.0",
        "env.num_threads=1", "progress=false"]


def config(*overrides: str):
    with initialize_config_dir(config_dir=train.CONFIG_DIR, version_base="1.3"):
        return compose("train", overrides=list(overrides))


def lines(path: Path) -> list[dict]:
    return [json.loads(x) for x in path.read_text().splitlines()]


def cli(*args: str, env: dict | None = None, check: bool = True) -> subprocess.CompletedProcess:
    proc = subprocess.run([PY, "-m", "benchmark.train", *args], cwd=REPO, capture_output=True, text=True,
                          env={**os.environ, **(env or {})}, timeout=300)
    if check and proc.returncode != 0:
        raise AssertionError(f"exit {proc.returncode}\n{proc.stdout}\n{proc.stderr}")
    return proc


def test_every_builtin_learner_has_a_config_group():
    have = {p.stem for p in (REPO / "configs" / "algo").glob("*.yaml")}
    assert set(BUILTIN) <= set(algos.REGISTRY) and set(BUILTIN) <= have


@pytest.mark.parametrize("name", BUILTIN)
def test_every_learner_runs_two_updates(name, tmp_path):
    summary = train.run_training(config(f"algo={name}", "seed=3", *TINY), tmp_path)
    assert summary["algo"] == name and summary["seed"] == 3
    assert summary["rollouts_used"] == 12 and summary["eval_rollouts_used"] == 6  # updates 0, 1, 2
    assert 0 < summary["experience_seconds"] <= 12 * 2.0
    assert 0 < summary["final_mean_duration"] <= 2.0
    records = lines(tmp_path / "rollouts.jsonl")
    assert [(r["update"], r["index"]) for r in records] == [(u, i) for u in (1, 2) for i in range(6)]
    assert [r["seed"] for r in records] == [train.rollout_seed(3, r["update"], r["index"]) for r in records]
    assert all(len(r["theta"]) == 21 and 0 < r["duration"] <= 2.0 for r in records)
    assert sum(r["duration"] for r in records) == pytest.approx(summary["experience_seconds"])
    assert json.loads((tmp_path / "summary.json").read_text()) == summary
    assert sorted(p.name for p in (tmp_path / "checkpoints").iterdir()) == ["update_000001.pt", "update_000002.pt"]
    assert any((tmp_path / "tensorboard").iterdir())
    # the learner's state in the checkpoint restores it
    update, state = RunLog(tmp_path, resume=True).load_checkpoint()
    assert update == 2 and state["trainer"]["learner"]["num_updates"] == 2


def _strip_wall(records: list[dict]) -> list[dict]:
    return [{k: v for k, v in r.items() if k != "wall_time"} for r in records]


@pytest.mark.parametrize("name,crash", [("ereps", "BENCH_CRASH_IN_UPDATE"), ("cmaes", "BENCH_CRASH_AFTER_UPDATE")])
def test_kill_and_resume_gives_identical_logs(name, crash, tmp_path):
    args = [f"algo={name}", "seed=1", "rollouts_per_update=8", "updates=4", "eval_rollouts=2",
            "env.time_limit=2.0", "progress=false"]
    full, cut = tmp_path / "full", tmp_path / "cut"
    cli(*args, f"hydra.run.dir={full}")
    killed = cli(*args, f"hydra.run.dir={cut}", env={crash: "2"}, check=False)
    assert killed.returncode == 75, killed.stderr
    assert not (cut / "summary.json").exists()
    # killed in update 2 (its rollouts logged, no checkpoint) or right after its checkpoint
    assert len(lines(cut / "rollouts.jsonl")) == 16
    cli(*args, f"hydra.run.dir={cut}", "resume=true")
    assert _strip_wall(lines(cut / "rollouts.jsonl")) == _strip_wall(lines(full / "rollouts.jsonl"))
    assert (cut / "summary.json").read_bytes() == (full / "summary.json").read_bytes()
    resumed_from = json.loads((cut / "timing.json").read_text())["resumed_from_update"]
    assert resumed_from == (1 if crash == "BENCH_CRASH_IN_UPDATE" else 2)


def test_resume_with_a_different_config_fails(tmp_path):
    train.run_training(config("algo=random", *TINY), tmp_path)
    with pytest.raises(train.TrainConfigError, match="resume=true: the config differs"):
        train.run_training(config("algo=random", "resume=true", "seed=5", *TINY), tmp_path)


@pytest.mark.parametrize("override,message", [
    ("algo.epsilon=-1", r"ErepsConfig.epsilon must be > 0.0 \(got -1.0\)"),
    ("algo.variant=fancy", r"ErepsConfig.variant must be one of \['robust', 'thesis', 'lab'\]"),
    ("rollouts_per_update=1", r"rollouts_per_update must be an int in \[2, 500\] \(got 1\)"),
    ("updates=0", r"updates must be an int in \[1, 9999\]"),
    ("init.std_rad=0", r"init.std_rad must be a finite float > 0"),
    ("init.policy=nope", r"init.policy must be one of \['expert_init', 'hand_tuned'\]"),
    ("out_of_bounds=wrap", r"out_of_bounds must be one of \['clip', 'error'\]"),
    ("noise.release_pos_std=-0.1", r"noise.release_pos_std must be a finite float >= 0"),
    ("env.time_limit=0", r"env.time_limit must be a finite float > 0"),
])
def test_out_of_range_values_fail_before_any_rollout(override, message, tmp_path):
    with pytest.raises((train.TrainConfigError, algos.ConfigError), match=message):
        train.run_training(config(*TINY, override), tmp_path)
    assert not (tmp_path / "rollouts.jsonl").exists()


def test_typos_fail_at_once_with_a_clear_message(tmp_path):
    # in a yaml file (keys Hydra does not know to reject): the runner's checks
    cfg = config(*TINY)
    with open_dict(cfg):
        cfg.updatess = 3
    with pytest.raises(train.TrainConfigError, match=r"unknown config key\(s\) \['updatess'\]; allowed"):
        train.run_training(cfg, tmp_path)
    cfg = config(*TINY)
    with pytest.raises(ConfigAttributeError, match="Key 'epsilom' not in 'ErepsConfigNode'"):
        with open_dict(cfg):  # the algo group is typed by its ConfigStore schema
            cfg.algo.epsilom = 1.0
    cfg = config(*TINY)
    with pytest.raises(ConfigAttributeError, match="Key 'time_limt' not in 'SimEnvConfig'"):
        with open_dict(cfg):  # env=sim is typed by benchmark.schemas.SimEnvConfig
            cfg.env.time_limt = 1.0
    cfg = config("env=wam", "env.journal_dir=j")  # an env group without a schema: the class's signature
    with open_dict(cfg):
        cfg.env.time_limt = 1.0
    with pytest.raises(train.TrainConfigError, match=r"unknown env key\(s\) \['time_limt'\]"):
        train.run_training(cfg, tmp_path)
    with pytest.raises(ConfigAttributeError, match="Key 'seed' not in 'ErepsConfigNode'"):
        with open_dict(cfg):
            cfg.algo.seed = 4
    cfg = config("algo=my_cem", *TINY)  # a plug-in's yaml has no schema: the runner's check
    with open_dict(cfg):
        cfg.algo.seed = 4
    with pytest.raises(train.TrainConfigError, match="algo.seed is set by the run: use the top-level key 'seed'"):
        train.run_training(cfg, tmp_path)
    assert not (tmp_path / "rollouts.jsonl").exists()
    # on the command line: Hydra's struct check, and the range checks, exit non-zero at once
    proc = cli("updatess=3", check=False)
    assert proc.returncode != 0 and "Could not override 'updatess'" in proc.stderr
    proc = cli("algo=cmaes", "algo.popsize=3", check=False)
    assert proc.returncode != 0 and "Could not override 'algo.popsize'" in proc.stderr
    proc = cli("algo.shrinkage=1.5", f"hydra.run.dir={tmp_path / 'cli'}", check=False)
    assert proc.returncode != 0 and "ErepsConfig.shrinkage must be >= 0.0 and < 1.0 (got 1.5)" in proc.stderr


def test_out_of_bounds_samples_are_clipped_and_logged(tmp_path):
    # a huge initial std puts samples outside the box; clip executes the projection and logs it
    summary = train.run_training(config("algo=random", "init.std_rad=5.0", *TINY), tmp_path)
    records = lines(tmp_path / "rollouts.jsonl")
    assert summary["clipped_samples"] == sum(r["clipped"] for r in records) > 0
    from envs.policy import LOWER, UPPER

    assert all(lo <= x <= hi for r in records for x, lo, hi in zip(r["theta"], LOWER, UPPER))
    from envs.policy import PolicyParameterError

    with pytest.raises(PolicyParameterError):
        train.run_training(config("algo=random", "init.std_rad=5.0", "out_of_bounds=error", *TINY), tmp_path / "e")


def test_joblib_multirun_runs_every_job(tmp_path):
    sweep = tmp_path / "sweep"
    cli("-m", "algo=ereps,random", "seed=0,1", "rollouts_per_update=4", "updates=1", "eval_rollouts=1",
        "env.time_limit=1.0", "env.num_threads=1", "progress=false", f"hydra.sweep.dir={sweep}")
    found = sorted((p.parent.parent.name, p.parent.name, json.loads(p.read_text())["seed"])
                   for p in sweep.glob("*/*/summary.json"))
    assert found == [("ereps", "seed0", 0), ("ereps", "seed1", 1), ("random", "seed0", 0), ("random", "seed1", 1)]
    assert "joblib" in (sweep / "multirun.yaml").read_text()


def test_slurm_launcher_config_composes():
    with initialize_config_dir(config_dir=train.CONFIG_DIR, version_base="1.3"):
        cfg = compose("train", overrides=["hydra/launcher=slurm"], return_hydra_config=True)
        local = compose("train", return_hydra_config=True)
    assert cfg.hydra.launcher._target_.endswith("submitit_launcher.SlurmLauncher")
    assert cfg.hydra.launcher.timeout_min == 30 and cfg.hydra.launcher.cpus_per_task == 4
    assert local.hydra.launcher._target_.endswith("joblib_launcher.JoblibLauncher") and local.hydra.launcher.n_jobs == 2


def test_study_aggregates_runs(tmp_path):
    from benchmark import study

    out = tmp_path / "study.json"
    result = study.main(["--algos", "random", "--seeds", "0-1", "--out", str(out), "--runs-dir", str(tmp_path / "runs"),
                         "--", "rollouts_per_update=4", "updates=2", "eval_rollouts=2", "env.time_limit=1.5",
                         "env.num_threads=1"])
    assert json.loads(out.read_text()) == json.loads(json.dumps(result))
    agg = result["algos"]["random"]
    assert agg["n_seeds"] == 2 and agg["seeds"] == [0, 1] and agg["rollouts_used"] == 8
    per_run = [json.loads((tmp_path / "study" / "random" / f"seed{s}.json").read_text()) for s in (0, 1)]
    assert agg["final_mean_duration_per_seed"] == [r["final_mean_duration"] for r in per_run]
    assert agg["final_success_fraction"] == sum(r["final_success"] for r in per_run) / 2
    assert result["machine"]["cpu_count"] >= 1 and "benchmark.study" in result["command"]
    assert result["protocol"]["updates"] == 2 and result["protocol"]["time_limit"] == 1.5
    assert result["complete"] is True
    # the same study again: every run reused, results equal, so the JSON (its machine, commit and
    # wall time) is left as it was, byte for byte
    before = out.read_bytes()
    same = study.main(["--algos", "random", "--seeds", "0-1", "--out", str(out), "--runs-dir", str(tmp_path / "runs"),
                       "--", "rollouts_per_update=4", "updates=2", "eval_rollouts=2", "env.time_limit=1.5",
                       "env.num_threads=1"])
    assert out.read_bytes() == before and same["algos"] == result["algos"]
    assert not list(out.parent.glob("*.tmp"))

    # a clean checkout has the committed per-run files but no run directories: they are reused
    import shutil
    shutil.rmtree(tmp_path / "runs")
    again = study.main(["--algos", "random", "--seeds", "0-2", "--out", str(out), "--runs-dir", str(tmp_path / "runs"),
                        "--", "rollouts_per_update=4", "updates=2", "eval_rollouts=2", "env.time_limit=1.5",
                        "env.num_threads=1"])
    assert sorted(p.name for p in (tmp_path / "runs" / "random").iterdir()) == ["seed2"]  # only the new seed ran
    assert again["algos"]["random"]["final_mean_duration_per_seed"][:2] == agg["final_mean_duration_per_seed"]
    # other overrides: the committed files are not reused
    study.main(["--algos", "random", "--seeds", "0", "--out", str(out), "--runs-dir", str(tmp_path / "runs"),
                "--", "rollouts_per_update=4", "updates=1", "eval_rollouts=2", "env.time_limit=1.5",
                "env.num_threads=1"])
    assert (tmp_path / "runs" / "random" / "seed0").is_dir()


def test_study_reuses_by_physics_fingerprint_not_by_file_hash(tmp_path):
    """A committed run is reused on the same physics (fingerprint) whatever envs/'s file hash, and
    rerun when one simulated bit differs; a file from before the fingerprint goes by the hash."""
    from benchmark import common, study

    base = ["algo=random", "seed=0", "progress=false", "env.time_limit=1.0"]
    fp = study.physics_fingerprint(train.resolve(study.compose_train(base))[0])
    assert fp == study.physics_fingerprint(train.resolve(study.compose_train(base))[0])  # deterministic
    assert fp["version"] == common.FINGERPRINT_VERSION and len(fp["sha256"]) == 64
    heavier = study.physics_fingerprint(train.resolve(study.compose_train([*base, "env.model.ball.mass=0.0571"]))[0])
    v0 = study.physics_fingerprint(train.resolve(study.compose_train([*base, "env.physics=v0"]))[0])
    assert len({fp["sha256"], heavier["sha256"], v0["sha256"]}) == 3
    assert study.physics_fingerprint(train.resolve(study.compose_train([*base, "env.num_threads=2"]))[0]) == fp

    ov = ["updates=1"]
    f = tmp_path / "seed0.json"
    f.write_text(json.dumps({"study_overrides": ov, "physics_fingerprint": fp, "code": {"envs_sha256": "old"}}))
    assert study.reusable(f, ov, fp, "new") is not None            # same physics, other files: reused
    assert study.reusable(f, ov, heavier, "old") is None           # other physics: rerun
    assert study.reusable(f, ["updates=2"], fp, "old") is None     # other overrides: rerun
    f.write_text(json.dumps({"study_overrides": ov, "code": {"envs_sha256": "old"}}))  # before the fingerprint
    assert study.reusable(f, ov, fp, "old") is not None and study.reusable(f, ov, fp, "new") is None


def test_a_run_from_another_cpu_is_reused_by_its_physics_definition(tmp_path):
    """Bit-exact outcomes differ between CPUs: a per-run file whose outcome hash is another's is
    reused when its machine-independent definition is today's, rerun when the definition differs
    (other physics, other MuJoCo, other envs/); the study counts its runs per outcome hash."""
    from benchmark import study

    base = ["algo=random", "seed=0", "progress=false", "env.time_limit=1.0"]
    fp = study.physics_fingerprint(train.resolve(study.compose_train(base))[0])
    heavier = study.physics_fingerprint(train.resolve(study.compose_train([*base, "env.model.ball.mass=0.0571"]))[0])
    assert len(fp["definition"]) == 64 and fp["definition"] != heavier["definition"]
    ov = ["updates=1"]
    f = tmp_path / "seed0.json"
    other_cpu = {**fp, "sha256": "0" * 64}  # the same definition, other rounding
    f.write_text(json.dumps({"study_overrides": ov, "physics_fingerprint": other_cpu, "code": {"envs_sha256": "x"}}))
    assert study.reusable(f, ov, fp, "new") is not None
    assert study.reusable(f, ov, heavier, "new") is None                       # other physics
    assert study.reusable(f, ov, {**fp, "definition": "1" * 64}, "new") is None  # e.g. other MuJoCo
    f.write_text(json.dumps({"study_overrides": ov, "physics_fingerprint": {"version": 1, "sha256": "0" * 64}}))
    assert study.reusable(f, ov, fp, "new") is None  # no definition, other outcomes: rerun (until --stamp vouches)
    runs = [{"seed": s, "final_success": False, "rollouts_to_first_success": None, "wall_seconds": 1.0,
             "final_mean_duration": 1.0, "last_update_mean_rollout_duration": 1.0, "rollouts_used": 4,
             "eval_rollouts_used": 2, "experience_seconds": 4.0, "physics_fingerprint": p}
            for s, p in enumerate([fp, fp, other_cpu])]
    assert study.aggregate(runs)["runs_per_outcome_hash"] == {fp["sha256"][:12]: 2, "0" * 12: 1}


def test_stamp_vouches_for_a_run_from_another_cpu_only_if_envs_and_configs_are_unchanged(tmp_path, monkeypatch):
    """--stamp adds today's definition to a fingerprinted file from before it: made here (same
    outcome hash), or on another CPU with today's MuJoCo and envs/, configs/ unchanged in git since
    its commit; its own outcome hash stays. Anything else is left as it is."""
    import mujoco

    from benchmark import common, study

    git = lambda *a: subprocess.run(["git", *a], cwd=tmp_path / "repo", check=True, capture_output=True,  # noqa: E731
                                    text=True).stdout.strip()
    (tmp_path / "repo" / "configs").mkdir(parents=True)
    (tmp_path / "repo" / "configs" / "a.yaml").write_text("x: 1\n")
    git("init", "-q")
    git("-c", "user.name=t", "-c", "user.email=t@t", "commit", "-q", "--allow-empty", "-m", "0")
    git("add", "."), git("-c", "user.name=t", "-c", "user.email=t@t", "commit", "-q", "-m", "a")
    c1 = git("rev-parse", "HEAD")
    assert study.unchanged_since(c1, repo=tmp_path / "repo")
    assert not study.unchanged_since(c1 + "~1", repo=tmp_path / "repo")  # configs/ differ since then
    assert not study.unchanged_since("f" * 40, repo=tmp_path / "repo") and not study.unchanged_since(None)
    (tmp_path / "repo" / "configs" / "a.yaml").write_text("x: 2\n")     # an uncommitted change counts
    assert not study.unchanged_since(c1, repo=tmp_path / "repo")

    ov = ["env.time_limit=1.0"]
    fp = study.physics_fingerprint(train.resolve(study.compose_train(["algo=random", "seed=0", "progress=false", *ov]))[0])
    sp = tmp_path / "st.json"
    sp.write_text(json.dumps({"overrides": ov, "algos": {"random": {}}, "machine": {"mujoco": mujoco.__version__}}))
    old = {"version": fp["version"], "sha256": "0" * 64}
    envs = common.envs_sha256()
    other = {"version": fp["version"], "sha256": "1" * 64}
    # name: (outcome hash, commit, envs/ hash); "earlier" has the vouched run's outcomes at a commit
    # whose envs/ differ (an edit that left every bit), "moved" and "other_envs" are not vouched for
    files = {"vouched": (old, "good", envs), "earlier": (old, "bad", "z"), "here": ({**old, "sha256": fp["sha256"]}, "bad", envs),
             "moved": (other, "bad", envs), "other_envs": (other, "good", "y")}
    for name, (fpo, commit, e) in files.items():
        (tmp_path / "st" / name).mkdir(parents=True)
        (tmp_path / "st" / name / "seed0.json").write_text(json.dumps({
            "study_overrides": ov, "physics_fingerprint": fpo, "code": {"commit": commit, "envs_sha256": e}}))
    monkeypatch.setattr(study, "unchanged_since", lambda commit, *a, **k: commit == "good")
    assert study.stamp([sp]) == 3
    got = {n: json.loads((tmp_path / "st" / n / "seed0.json").read_text())["physics_fingerprint"] for n in files}
    assert got["vouched"] == got["earlier"] == {**old, "definition": fp["definition"]}  # their own outcome hash stays
    assert got["here"] == fp
    assert got["moved"] == other and got["other_envs"] == other
    assert study.stamp([sp]) == 0  # idempotent
    assert study.reusable(tmp_path / "st" / "vouched" / "seed0.json", ov, fp, envs) is not None


def test_eval_every_evaluates_update_0_every_kth_and_the_last(tmp_path):
    summary = train.run_training(config("algo=random", "seed=2", "rollouts_per_update=4", "updates=5",
                                        "eval_rollouts=2", "eval_every=2", "env.time_limit=1.0",
                                        "env.num_threads=1", "progress=false"), tmp_path)
    assert summary["evaluated_updates"] == [0, 2, 4, 5] and summary["eval_every"] == 2
    assert summary["eval_rollouts_used"] == 8 and len(summary["mean_policy_duration_per_update"]) == 4
    assert summary["rollouts_used"] == 20
    with pytest.raises(train.TrainConfigError, match=r"eval_every must be an int in \[1, "):
        train.run_training(config("eval_every=0", *TINY), tmp_path / "bad")


def test_study_resumes_a_killed_run_from_its_checkpoint(tmp_path):
    """A study killed inside a run continues that run from its checkpoint (not from update 1) on
    the next start, and its per-run file equals the one of a study that was never killed."""
    args = ["--algos", "cmaes", "--seeds", "1", "--", "rollouts_per_update=6", "updates=3", "eval_rollouts=2",
            "env.time_limit=1.5", "env.num_threads=1"]

    def study_cli(out: Path, env: dict | None = None) -> subprocess.CompletedProcess:
        return subprocess.run([PY, "-m", "benchmark.study", "--out", str(out), "--runs-dir",
                               str(out.parent / "runs"), *args], cwd=REPO, capture_output=True, text=True,
                              env={**os.environ, **(env or {})}, timeout=600)

    full, cut = tmp_path / "full" / "s.json", tmp_path / "cut" / "s.json"
    assert study_cli(full).returncode == 0
    killed = study_cli(cut, {train.CRASH_ENV: "2"})
    assert killed.returncode == 75, killed.stderr
    assert not (cut.parent / "s" / "cmaes" / "seed1.json").exists()
    again = study_cli(cut)
    assert again.returncode == 0, again.stderr
    run = cut.parent / "runs" / "cmaes" / "seed1"
    assert json.loads((run / "timing.json").read_text())["resumed_from_update"] == 2
    assert _strip_wall(lines(run / "rollouts.jsonl")) == _strip_wall(lines(full.parent / "runs" / "cmaes" / "seed1"
                                                                         / "rollouts.jsonl"))
    a, b = (json.loads((f.parent / "s" / "cmaes" / "seed1.json").read_text()) for f in (full, cut))
    assert b.pop("resumed_from_update") == 2
    for s in (a, b):
        s.pop("wall_seconds"), s.pop("code")
    assert a == b
