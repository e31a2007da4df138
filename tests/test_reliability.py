"""benchmark.reliability (issue 14): the final mean policies' share of fresh rollouts at the limit.

A tiny real study is made once by the real command line; the command runs through its own command
line (exit status, one-line errors) on it.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from benchmark import seeds

REPO = Path(__file__).resolve().parents[1]
TINY = ["updates=2", "rollouts_per_update=4", "eval_rollouts=2", "env.time_limit=1.0", "env.num_threads=1",
        "progress=false"]


def _run(*args) -> subprocess.CompletedProcess:
    env = {k: v for k, v in os.environ.items() if k != "HYDRA_FULL_ERROR"}
    return subprocess.run([sys.executable, *map(str, args)], cwd=REPO, capture_output=True, text=True, env=env,
                          timeout=300)


@pytest.fixture(scope="module")
def tiny_study(tmp_path_factory) -> Path:
    d = tmp_path_factory.mktemp("study")
    out = d / "tiny.json"
    p = _run("-m", "benchmark.study", "--algos", "cmaes", "--seeds", "0-1", "--out", out, "--runs-dir", d / "runs",
             "--", *TINY)
    assert p.returncode == 0, p.stderr[-3000:]
    return out


@settings(max_examples=200, deadline=None)
@given(run=st.integers(0, 5 * 10**4 - 1), other=st.integers(0, 5 * 10**4 - 1), update=st.integers(0, 9999),
       index=st.integers(0, 999), j=st.integers(0, seeds.RELIABILITY_ROLLOUTS_MAX - 1))
def test_reliability_seeds_are_no_training_evaluation_or_episode_seed(run, other, update, index, j):
    r = seeds.reliability_seed(run, j)
    assert r != seeds.rollout_seed(other, update, index)
    assert seeds.rollout_seed(other, update, index) < r < seeds.episode_seed(0, 0, 0)
    assert r == seeds.reliability_seed(run, 0) + j  # contiguous: one evaluate call covers a policy
    assert (run, j) == divmod(r - seeds.reliability_seed(0, 0), seeds.RELIABILITY_ROLLOUTS_MAX)


def test_each_final_mean_is_rerun_on_fresh_seeds_and_a_rerun_reuses_the_file(tiny_study, tmp_path):
    from envs.episodic import JugglingEpisodicEnv

    out = tmp_path / "rel.json"
    p = _run("-m", "benchmark.reliability", tiny_study, "--rollouts", "4", "--num-threads", "1", "--out", out)
    assert p.returncode == 0, p.stderr[-3000:]
    rep = json.loads(out.read_text())
    assert rep["complete"] and [r["seed"] for r in rep["policies"]] == [0, 1]
    row = rep["policies"][1]
    summary = json.loads(Path(row["run_file"]).read_text())
    env = JugglingEpisodicEnv(population=1, noise=summary["noise"], time_limit=summary["time_limit"], num_threads=1,
                              physics=summary["physics"])
    try:
        d = env.evaluate(np.asarray(summary["final_mean"]), rollouts=4, seed=seeds.reliability_seed(1, 0),
                         duration=summary["time_limit"])["duration"]
    finally:
        env.close()
    assert row["durations"] == pytest.approx(d.tolist())
    assert row["at_limit"] == int((d >= summary["time_limit"] - 1e-9).sum())
    assert row["p_pass_all_k"] == pytest.approx(row["share_at_limit"] ** summary["eval_rollouts"])
    c = rep["learners"]["cmaes"]
    assert c["n"] == 2 and 0 <= c["expected_protocol_success_rate"] <= 1
    assert "| cmaes | 2 |" in rep["table"]
    # resumable: a row already in --out (same run file, rollouts, seeds) is kept, not rerun
    rep["policies"][0]["at_limit"] = 999
    out.write_text(json.dumps(rep))
    p = _run("-m", "benchmark.reliability", tiny_study, "--rollouts", "4", "--out", out)
    assert p.returncode == 0, p.stderr[-3000:]
    assert json.loads(out.read_text())["policies"][0]["at_limit"] == 999


def test_bad_input_names_the_field_and_a_changed_model_is_refused(tiny_study, tmp_path):
    p = _run("-m", "benchmark.reliability", tiny_study, "--rollouts", "0", "--out", tmp_path / "a.json")
    assert p.returncode != 0 and "--rollouts must lie in [1, 100000], got 0" in p.stderr
    p = _run("-m", "benchmark.reliability", tiny_study, "--out", tmp_path / "a.txt")
    assert p.returncode != 0 and "--out" in p.stderr and ".json" in p.stderr
    run = json.loads(next((tiny_study.parent / tiny_study.stem).glob("cmaes/seed0.json")).read_text())
    run["study_overrides"] = ["env.model.ball.mass=0.06"]
    (tmp_path / "changed" / "cmaes").mkdir(parents=True)
    (tmp_path / "changed" / "cmaes" / "seed0.json").write_text(json.dumps(run))
    p = _run("-m", "benchmark.reliability", tmp_path / "changed", "--out", tmp_path / "b.json")
    assert p.returncode != 0 and "env.model.ball.mass=0.06" in p.stderr and "change the model" in p.stderr
    assert not (tmp_path / "b.json").exists()
