"""The one training contract: every learner through one loop, one summary schema, one seed module,
and the same rollouts as before the contract (tests/data/train_reference, made on commit 760adb5)."""

from __future__ import annotations

import dataclasses
import json
import subprocess
import sys
from pathlib import Path

from machine_rounding import assert_same_up_to_rounding

import pytest
from hydra import compose, initialize_config_dir

import algos
from benchmark import seeds, train
from benchmark.contract import Trainer, TrainSummary

REPO = Path(__file__).resolve().parents[1]
REFERENCE = REPO / "tests" / "data" / "train_reference"
C = ["eval_rollouts=2", "env.time_limit=2.0", "env.num_threads=1", "env.physics=v0", "progress=false"]
# the commands of tests/data/train_reference/README.md
REFERENCE_RUNS = {
    "ereps": ["algo=ereps", "seed=1", "rollouts_per_update=6", "updates=3", "eval_every=2", *C],
    "cmaes": ["algo=cmaes", "seed=1", "rollouts_per_update=6", "updates=2", *C],
    "random": ["algo=random", "seed=2", "init.std_rad=5.0", "rollouts_per_update=6", "updates=2", *C],
    "ppo": ["algo=ppo", "seed=1", "updates=2", "eval_rollouts=2", "env.time_limit=2.5", "env.num_threads=1", "env.physics=v0",
            "algo.num_envs=4", "algo.steps_per_env=125", "algo.minibatch_size=250", "progress=false"],
}
# the package's own learners, both registries (tests register more, e.g. test_algos' test_hillclimb)
REGISTERED = [n for n in algos.registered_names() if algos.config_class(n).__module__.startswith("algos.")]
# tiny budgets per learner kind, for the loops over every registered learner
TINY = {"episodic": ["rollouts_per_update=4", "updates=2", "eval_rollouts=2", "env.time_limit=1.0",
                     "env.num_threads=1", "progress=false"],
        "stepwise": ["updates=2", "eval_rollouts=2", "env.time_limit=1.0", "env.num_threads=1", "algo.num_envs=2",
                     "algo.steps_per_env=25", "algo.minibatch_size=50", "progress=false"]}


def config(*overrides: str):
    with initialize_config_dir(config_dir=train.CONFIG_DIR, version_base="1.3"):
        return compose("train", overrides=list(overrides))


def rollouts(path: Path) -> list[dict]:
    return [{k: v for k, v in json.loads(x).items() if k != "wall_time"} for x in path.read_text().splitlines()]


@pytest.mark.parametrize("name", ["ereps", "cmaes", "random"])
def test_episodic_runs_are_those_of_the_code_before_the_contract(name, tmp_path):
    """Same rollouts.jsonl (but wall_time) and, for every key the old summary had, the same value;
    ereps through the real command line, the others in this process."""
    if name == "ereps":
        proc = subprocess.run([sys.executable, "-m", "benchmark.train", *REFERENCE_RUNS[name],
                               f"hydra.run.dir={tmp_path}"], cwd=REPO, capture_output=True, text=True, timeout=300)
        assert proc.returncode == 0, proc.stderr[-3000:]
    else:
        train.run_training(config(*REFERENCE_RUNS[name]), tmp_path)
    # bit for bit on the CPU kind that made the references, up to rounding on another (tests/machine_rounding.py)
    assert_same_up_to_rounding(rollouts(tmp_path / "rollouts.jsonl"), rollouts(REFERENCE / name / "rollouts.jsonl"))
    old = json.loads((REFERENCE / name / "summary.json").read_text())
    new = json.loads((tmp_path / "summary.json").read_text())
    # algo_config: the reference's fields keep their values; fields it lacks (e.g. eREPS's remedies,
    # off by default) must be at their defaults, the values that leave the update as it is
    added = {k: v for k, v in new["algo_config"].items() if k not in old["algo_config"]}
    defaults = dataclasses.asdict(algos.config_class(name)())
    assert added == {k: defaults[k] for k in added}
    new["algo_config"] = {k: v for k, v in new["algo_config"].items() if k in old["algo_config"]}
    assert_same_up_to_rounding({k: new.get(k) for k in old}, old,
                               exact_keys=("final_mean_duration", "mean_policy_duration_per_update"))
    assert list(new) == sorted(TrainSummary.KEYS)  # written with sorted keys
    if name == "random":
        assert new["clipped_samples"] > 0  # the clipping path is pinned too


def test_ppo_runs_are_those_of_the_code_before_the_contract(tmp_path):
    """PPO's rollouts.jsonl, evaluations and curves are unchanged; its summary moved to the one schema."""
    summary = train.run_training(config(*REFERENCE_RUNS["ppo"]), tmp_path)
    assert rollouts(tmp_path / "rollouts.jsonl") == rollouts(REFERENCE / "ppo" / "rollouts.jsonl")
    old = TrainSummary.from_dict(json.loads((REFERENCE / "ppo" / "summary.json").read_text())).to_dict()
    for key in ("first_success_update", "final_mean_duration", "final_success", "final_success_fraction",
                "rollouts_used", "experience_seconds", "evaluated_updates", "mean_policy_duration_per_update",
                "mean_policy_success_per_update", "experience_seconds_per_evaluated_update", "time_limit", "noise"):
        assert summary[key] == old[key], key
    for key in ("frames", "juggling_seconds", "final_eval_durations", "final_train_mean_duration", "train_curve"):
        assert summary["learner_metrics"][key] == old["learner_metrics"][key], key
    assert {k: v for k, v in summary["algo_config"].items()} == {
        k: v for k, v in old["algo_config"].items() if k != "eval_every"}


@pytest.mark.parametrize("name", REGISTERED)
def test_every_registered_learner_runs_the_one_loop_and_writes_the_one_schema(name, tmp_path):
    kind = "stepwise" if algos.is_stepwise(name) else "episodic"
    summary = train.run_training(config(f"algo={name}", "seed=2", *TINY[kind]), tmp_path)
    assert list(summary) == list(TrainSummary.KEYS)
    assert summary["kind"] == kind and summary["algo"] == name and summary["seed"] == 2
    assert summary["evaluated_updates"] == [0, 1, 2] and summary["eval_rollouts_used"] == 6
    assert summary["rollouts_used_per_evaluated_update"][0] == 0
    assert summary["rollouts_used_per_evaluated_update"][-1] == summary["rollouts_used"] > 0
    assert summary["experience_seconds_per_evaluated_update"][-1] == pytest.approx(summary["experience_seconds"])
    assert 0 < summary["final_mean_duration"] <= 1.0
    records = rollouts(tmp_path / "rollouts.jsonl")
    assert len(records) == summary["rollouts_used"] and {r["update"] for r in records} == {1, 2}
    assert json.loads((tmp_path / "code.json").read_text())["envs_sha256"]


def test_every_registered_learner_has_a_trainer_a_config_group_and_a_schema():
    from hydra.core.config_store import ConfigStore

    store = ConfigStore.instance().repo
    assert {"ereps", "cmaes", "sepcmaes", "random", "ppo"} <= set(REGISTERED)
    for name in REGISTERED:
        assert issubclass(train.trainer_class(name), Trainer)
        assert (REPO / "configs" / "algo" / f"{name}.yaml").is_file(), name
        assert f"algo_{name}_schema.yaml" in store, name
        assert f"/algo_{name}_schema@_here_" in (REPO / "configs" / "algo" / f"{name}.yaml").read_text()


def test_resume_checks_the_fingerprint_for_ppo_too(tmp_path):
    args = TINY["stepwise"]
    train.run_training(config("algo=ppo", "updates=1", *args[1:]), tmp_path)
    with pytest.raises(train.TrainConfigError, match="resume=true: the config differs"):
        train.run_training(config("algo=ppo", "updates=1", "resume=true", "algo.lr=1e-3", *args[1:]), tmp_path)


def test_seed_formulas_are_one_module_and_never_collide():
    assert not hasattr(sys.modules["benchmark.train"], "_MAX_BATCH")
    assert train.rollout_seed is seeds.rollout_seed and train.eval_seed is seeds.eval_seed
    learn = {seeds.rollout_seed(s, u, i) for s in range(3) for u in range(1, 4) for i in range(seeds.MAX_BATCH)}
    evals = {seeds.eval_seed(s, u) + j for s in range(3) for u in range(0, 4) for j in range(seeds.MAX_BATCH)}
    episodes = {seeds.episode_seed(s, u, i) for s in range(3) for u in range(0, 4) for i in range(1000)}
    assert not (learn & evals) and not (learn & episodes) and not (evals & episodes)
    # no second copy of a formula in benchmark/
    for path in (REPO / "benchmark").rglob("*.py"):
        if path.name != "seeds.py":
            text = path.read_text()
            assert "def rollout_seed" not in text and "def eval_seed" not in text, path
            assert "10_000 + " not in text and "10**12" not in text, path


def test_one_machine_and_one_envs_sha256():
    for path in (REPO / "benchmark").rglob("*.py"):
        text = path.read_text()
        if path.name != "common.py":
            assert "def machine(" not in text and "hashlib" not in text, path
    from benchmark.common import code_version, envs_sha256, machine

    assert code_version()["envs_sha256"] == envs_sha256() and len(envs_sha256()) == 64
    assert {"platform", "cpu", "cpu_count", "python", "mujoco", "torch"} <= set(machine())


def test_committed_summaries_are_read_by_the_one_schema():
    """benchmark.study's per-run summaries (results/studies, many written before the schema) and
    the PPO study's (results/ppo), read without loss of the values the tables and figures use."""
    paths = sorted((REPO / "results" / "studies").glob("*/*/seed*.json")) + sorted(
        (REPO / "results" / "ppo").glob("**/summaries/*.json"))
    assert len(paths) > 50
    kinds = set()
    for path in paths:
        raw = json.loads(path.read_text())
        if raw.get("error") or ("shifts" in raw and "final_mean_duration" not in raw):
            continue  # a failed run, or a benchmark.analysis.robustness file
        s = TrainSummary.from_dict(raw)
        kinds.add(s.kind)
        assert s.final_mean_duration == raw["final_mean_duration"] and s.first_success_update == raw[
            "first_success_update"], path
        assert len(s.evaluated_updates) == len(s.mean_policy_duration_per_update) > 0, path
        if s.kind == "episodic":
            assert s.rollouts_used_per_evaluated_update == [u * raw["rollouts_per_update"] for u in s.evaluated_updates]
        elif "config" in raw:  # the PPO study's summaries from before the schema (results/ppo)
            assert s.algo_config == raw["config"] and s.learner_metrics["envs_sha256_train_ppo"] == raw.get("envs_sha256")
        else:  # a step-based learner's run in the schema (results/studies/v1_thesis/ppo)
            assert s.algo_config == raw["algo_config"] and s.rollouts_used == raw["rollouts_used"], path
    assert kinds == {"episodic", "stepwise"}


def test_study_runs_ppo_beside_the_episodic_learners_with_the_same_summary_keys(tmp_path):
    """The real command line: one study over ereps, cmaes and ppo on a tiny budget."""
    (tmp_path / "conf" / "study").mkdir(parents=True)
    (tmp_path / "conf" / "study" / "mixed.yaml").write_text(
        "seeds: 0\noverrides: [updates=1, eval_rollouts=2, env.time_limit=0.5]\n"
        "learners: {ereps: {algo: ereps}, cmaes: {algo: cmaes}, ppo: {algo: ppo}}\n")
    out = tmp_path / "out"
    proc = subprocess.run([sys.executable, "-m", "benchmark.study", "study=mixed", f"hydra.searchpath=[file://{tmp_path / 'conf'}]",
                           f"out={out}", f"runs={tmp_path / 'runs'}"],
                          cwd=REPO, capture_output=True, text=True, timeout=900)
    assert proc.returncode == 0, proc.stderr[-3000:]
    per_run = {a: json.loads((out / a / "seed0.json").read_text()) for a in ("ereps", "cmaes", "ppo")}
    assert set(per_run["ppo"]) == set(per_run["ereps"]) == set(per_run["cmaes"]) >= set(TrainSummary.KEYS)
    assert per_run["ppo"]["kind"] == "stepwise" and per_run["ereps"]["kind"] == "episodic"
    study = json.loads((out / "study.json").read_text())
    assert set(study["learners"]["ppo"]) == set(study["learners"]["ereps"])
    assert study["learners"]["ppo"]["rollouts_used"] == per_run["ppo"]["rollouts_used"] > 0
    assert study["learners"]["ppo"]["protocol"]["rollouts_per_update"] is None
    assert study["learners"]["ereps"]["protocol"]["rollouts_per_update"] == 25
