"""PPO through benchmark.train on tiny budgets: finite losses, logs on the shared axes, resume."""

from __future__ import annotations

import json
import math
import os
import subprocess
import sys
from pathlib import Path

import pytest
import torch
from hydra import compose, initialize_config_dir

import algos
from algos.ppo import PPOConfig
from algos.validation import ConfigError
import crash
from benchmark import train
from benchmark.contract import TrainSummary
from benchmark.seeds import episode_seed, eval_seed

REPO = Path(__file__).resolve().parents[1]
# 4 envs x 25 steps per update at 50 Hz = 2 s of experience per update; 1 s episodes
TINY = ["algo=ppo", "updates=2", "eval_rollouts=2", "env.time_limit=1.0", "env.num_threads=1",
        "algo.num_envs=4", "algo.steps_per_env=25", "algo.minibatch_size=50", "eval_every=1",
        "progress=false"]


def config(*overrides: str):
    with initialize_config_dir(config_dir=train.CONFIG_DIR, version_base="1.3"):
        return compose("train", overrides=list(overrides))


def lines(path: Path) -> list[dict]:
    return [json.loads(x) for x in path.read_text().splitlines()]


def test_ppo_is_a_registered_step_based_learner_with_a_config_group():
    assert algos.is_stepwise("ppo") and algos.REGISTRY_STEPWISE["ppo"] == (PPOConfig, "benchmark.ppo_trainer:PPOTrainer")
    assert (REPO / "configs" / "algo" / "ppo.yaml").is_file()


@pytest.mark.parametrize("mode", ["residual", "absolute"])
def test_ppo_runs_two_iterations_through_benchmark_train(mode, tmp_path):
    summary = train.run_training(config(*TINY, f"algo.mode={mode}", "seed=4"), tmp_path)
    assert summary["algo"] == "ppo" and summary["seed"] == 4 and summary["algo_config"]["mode"] == mode
    assert list(summary) == list(TrainSummary.KEYS) and summary["kind"] == "stepwise"
    assert summary["experience_seconds"] == pytest.approx(2 * 4 * 25 / 50)
    assert 0 < summary["final_mean_duration"] <= 1.0
    records = lines(tmp_path / "rollouts.jsonl")
    assert len(records) == summary["rollouts_used"] > 0
    assert [r["episode"] for r in records] == list(range(len(records)))
    assert {r["update"] for r in records} == {1, 2}
    assert all(0 <= r["duration"] <= 1.0 and r["steps"] >= 1 for r in records)
    # seeds: a function of (run seed, update, index in the update)
    for u in (1, 2):
        base = episode_seed(4, u, 0)
        rec = [r for r in records if r["update"] == u]
        seeds = [r["seed"] for r in rec]
        assert len(set(seeds)) == len(seeds) and set(seeds) <= set(range(base, base + len(rec)))
        # every env's first episode of the update has the seed base + env (the update's reset)
        assert [min(r["seed"] for r in rec if r["env"] == b) for b in range(4)] == [base + b for b in range(4)]
    exp = [r["experience_seconds"] for r in records]
    assert exp == sorted(exp) and exp[-1] <= summary["experience_seconds"]
    # finite losses in every checkpointed iteration
    ckpt = torch.load(tmp_path / "checkpoints" / "update_000002.pt", weights_only=False)
    history = ckpt["state"]["trainer"]["counters"]["history"]
    assert [h["update"] for h in history] == [1, 2]
    for h in history:
        for k in ("loss_objective", "loss_critic", "kl_approx", "grad_norm"):
            assert math.isfinite(h[k]), (k, h[k])
    assert sorted(p.name for p in (tmp_path / "checkpoints").iterdir()) == ["update_000001.pt", "update_000002.pt"]
    assert any((tmp_path / "tensorboard").iterdir())
    assert json.loads((tmp_path / "summary.json").read_text()) == summary
    assert summary["evaluated_updates"] == [0, 1, 2]
    assert summary["rollouts_used_per_evaluated_update"][-1] == summary["rollouts_used"]
    assert summary["experience_seconds_per_evaluated_update"] == [0.0, 2.0, 4.0]


def test_the_initial_policy_is_the_reference_up_to_a_tiny_residual(tmp_path):
    """At update 0 the deterministic action is near 0 (the actor's last layer starts at 1 % of its
    default scale): a residual below 0.05 * 0.01 rad = 0.5 mrad around the reference. Its update-0
    evaluation uses benchmark.train's evaluation seeds: with 1 s episodes (expert_init drops a
    ball after 1 to 3 s) it equals the episodic env's evaluation of the reference."""
    from torchrl.envs.utils import ExplorationType, set_exploration_type

    from algos.ppo import PPOAgent
    from envs.episodic import JugglingEpisodicEnv
    from envs.policies import expert_init
    from envs.stepwise import JugglingStepEnv

    env = JugglingStepEnv(4, reference="expert_init", time_limit=1.0, num_threads=1)
    agent = PPOAgent(env.observation_spec, env.action_spec_unbatched, PPOConfig(num_envs=4))
    td = env.reset()
    with torch.no_grad(), set_exploration_type(ExplorationType.DETERMINISTIC):
        for _ in range(10):
            td = agent.policy(td)
            assert td["action"].abs().max() < 0.01
            td = env.step(td)["next"]
    env.close()
    summary = train.run_training(config(*TINY, "updates=1", "seed=2"), tmp_path)
    ev0 = summary["mean_policy_duration_per_update"][0]
    epi = JugglingEpisodicEnv(2, noise="default", time_limit=1.0)
    ref = epi.evaluate(expert_init(), rollouts=2, seed=eval_seed(2, 0))["duration"]
    assert ev0 == pytest.approx(float(ref.mean()), abs=1e-12)
    epi.close()


def test_kill_and_resume_gives_identical_logs(tmp_path):
    args = [*TINY, "updates=3", "seed=1"]
    full, cut = tmp_path / "full", tmp_path / "cut"

    def cli(*extra, env=None):
        return subprocess.run([sys.executable, "-m", "benchmark.train", *args, *extra], cwd=REPO,
                              capture_output=True, text=True, env={**os.environ, **(env or {})}, timeout=300)

    assert cli(f"hydra.run.dir={full}").returncode == 0
    # killed inside update 2 (its episodes logged, no checkpoint), as the episodic runs are
    killed = cli(f"hydra.run.dir={cut}", env=crash.killed(crash.IN_UPDATE, 2))
    assert killed.returncode == 75, killed.stderr
    assert not (cut / "summary.json").exists() and {r["update"] for r in lines(cut / "rollouts.jsonl")} == {1, 2}
    done = cli(f"hydra.run.dir={cut}", "resume=true")
    assert done.returncode == 0, done.stderr
    assert lines(cut / "rollouts.jsonl") == lines(full / "rollouts.jsonl")
    assert (cut / "summary.json").read_bytes() == (full / "summary.json").read_bytes()
    assert json.loads((cut / "timing.json").read_text())["resumed_from_update"] == 1


@pytest.mark.parametrize("override,message", [
    ("algo.mode=torque", r"^algo.mode = 'torque'; allowed: one of \['residual', 'absolute'\]"),
    ("algo.gamma=1.5", r"^algo.gamma = 1.5; allowed: \(0, 1\]"),
    ("algo.control_hz=30", "^algo.control_hz = 30; allowed: a positive integer dividing 500"),

])
def test_bad_ppo_config_fails_before_any_rollout(override, message, tmp_path):
    with pytest.raises((ConfigError, train.TrainConfigError, TypeError, ValueError), match=message):
        train.run_training(config(*TINY, override), tmp_path)
    assert not (tmp_path / "rollouts.jsonl").exists() or not (tmp_path / "rollouts.jsonl").read_text()


def test_ppo_module_imports_no_env_and_no_mujoco():
    """algos.ppo builds its networks from the specs it is given: no envs, benchmark or MuJoCo
    import in its source, and importing it loads no module of envs or benchmark (torchrl itself
    imports mujoco for its own envs, so sys.modules cannot be checked for that one)."""
    import ast

    tree = ast.parse((REPO / "algos" / "ppo.py").read_text())
    imported = {a.name for n in ast.walk(tree) if isinstance(n, ast.Import) for a in n.names}
    imported |= {n.module for n in ast.walk(tree) if isinstance(n, ast.ImportFrom) and n.module}
    assert not {m for m in imported if m.split(".")[0] in ("envs", "benchmark", "mujoco", "dm_control")}
    code = ("import sys; import algos.ppo; "
            "bad = [m for m in sys.modules if m.split('.')[0] in ('envs', 'benchmark')]; assert not bad, bad")
    proc = subprocess.run([sys.executable, "-c", code], cwd=REPO, capture_output=True, text=True, timeout=120)
    assert proc.returncode == 0, proc.stdout + proc.stderr


@pytest.mark.parametrize("override,key", [
    ("rollouts_per_update=8", "rollouts_per_update"), ("init.policy=hand_tuned", "init.policy"),
    ("init.std_rad=0.01", "init.std_rad"), ("out_of_bounds=clip", "out_of_bounds"),
    ("+experiment=thesis", "rollouts_per_update"),
])
def test_settings_ppo_cannot_honour_are_refused_naming_the_key(override, key, tmp_path):
    with pytest.raises(train.TrainConfigError, match=rf"^{key} = .* cannot be honoured by algo=ppo"):
        train.run_training(config(*TINY, override), tmp_path)
    assert not (tmp_path / "rollouts.jsonl").exists()


def test_ppo_refuses_the_robot_env_and_unknown_algo_keys(tmp_path):
    with pytest.raises(train.TrainConfigError, match="algo=ppo runs on the simulation only"):
        train.run_training(config(*[o for o in TINY if not o.startswith("env.")], "env=wam",
                                  f"env.journal_dir={tmp_path}"), tmp_path)
    from hydra.errors import ConfigCompositionException

    with pytest.raises(ConfigCompositionException, match="Could not override 'algo.eval_every'"):
        config(*TINY, "algo.eval_every=5")  # the cadence is the run's top-level eval_every, as for every learner
    with pytest.raises(train.TrainConfigError, match=r"^unknown key 'algo.gama' \(= 0.9\); allowed: algo.name, "):
        train.run_training(config(*TINY, "+algo.gama=0.9"), tmp_path)  # '+' passes Hydra's schema; the runner's check


def test_the_command_line_refuses_a_setting_ppo_cannot_honour(tmp_path):
    proc = subprocess.run([sys.executable, "-m", "benchmark.train", *TINY, "rollouts_per_update=8",
                           f"hydra.run.dir={tmp_path}"], cwd=REPO, capture_output=True, text=True, timeout=300)
    assert proc.returncode != 0
    assert "rollouts_per_update = 8 cannot be honoured by algo=ppo" in proc.stderr, proc.stderr[-2000:]
