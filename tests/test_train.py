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
import crash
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


@pytest.mark.parametrize("name,where", [("ereps", crash.IN_UPDATE), ("cmaes", crash.AFTER_UPDATE)])
def test_kill_and_resume_gives_identical_logs(name, where, tmp_path):
    args = [f"algo={name}", "seed=1", "rollouts_per_update=8", "updates=4", "eval_rollouts=2",
            "env.time_limit=2.0", "progress=false"]
    full, cut = tmp_path / "full", tmp_path / "cut"
    cli(*args, f"hydra.run.dir={full}")
    killed = cli(*args, f"hydra.run.dir={cut}", env=crash.killed(where, 2), check=False)
    assert killed.returncode == 75, killed.stderr
    assert not (cut / "summary.json").exists()
    # killed in update 2 (its rollouts logged, no checkpoint) or right after its checkpoint
    assert len(lines(cut / "rollouts.jsonl")) == 16
    cli(*args, f"hydra.run.dir={cut}", "resume=true")
    assert _strip_wall(lines(cut / "rollouts.jsonl")) == _strip_wall(lines(full / "rollouts.jsonl"))
    assert (cut / "summary.json").read_bytes() == (full / "summary.json").read_bytes()
    resumed_from = json.loads((cut / "timing.json").read_text())["resumed_from_update"]
    assert resumed_from == (1 if where == crash.IN_UPDATE else 2)


def test_resume_with_a_different_config_fails(tmp_path):
    train.run_training(config("algo=random", *TINY), tmp_path)
    with pytest.raises(train.TrainConfigError, match="resume=true: the config differs"):
        train.run_training(config("algo=random", "resume=true", "seed=5", *TINY), tmp_path)


@pytest.mark.parametrize("override,message", [
    ("algo.epsilon=-1", r"^algo.epsilon must be > 0.0 \(got -1.0\)"),
    ("algo.variant=fancy", r"^algo.variant must be one of \['robust', 'thesis', 'lab'\]"),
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
    with pytest.raises(train.TrainConfigError, match=r"^unknown key 'updatess' \(= 3\); allowed: seed, "):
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
    assert proc.returncode == 2 and "unknown key 'updatess'" in proc.stderr
    proc = cli("algo=cmaes", "algo.popsize=3", check=False)
    assert proc.returncode == 2 and "unknown key 'algo.popsize'" in proc.stderr
    proc = cli("algo.shrinkage=1.5", f"hydra.run.dir={tmp_path / 'cli'}", check=False)
    assert proc.returncode == 2 and "algo.shrinkage must be >= 0.0 and < 1.0 (got 1.5)" in proc.stderr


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


def test_eval_every_evaluates_update_0_every_kth_and_the_last(tmp_path):
    summary = train.run_training(config("algo=random", "seed=2", "rollouts_per_update=4", "updates=5",
                                        "eval_rollouts=2", "eval_every=2", "env.time_limit=1.0",
                                        "env.num_threads=1", "progress=false"), tmp_path)
    assert summary["evaluated_updates"] == [0, 2, 4, 5] and summary["eval_every"] == 2
    assert summary["eval_rollouts_used"] == 8 and len(summary["mean_policy_duration_per_update"]) == 4
    assert summary["rollouts_used"] == 20
    with pytest.raises(train.TrainConfigError, match=r"eval_every must be an int in \[1, "):
        train.run_training(config("eval_every=0", *TINY), tmp_path / "bad")


