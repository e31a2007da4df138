"""benchmark.analysis.reliability: the final mean policies' share of fresh rollouts at the limit.

A study folder is made by hand from committed per-run files (results/studies/v1_thesis; their time
limit cut to 2 s here, so that the fresh rollouts take seconds); the command runs through its own
command line (exit status, one-line errors) on it.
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
from test_report import make_study

from benchmark import seeds

REPO = Path(__file__).resolve().parents[1]


def _run(*args) -> subprocess.CompletedProcess:
    env = {k: v for k, v in os.environ.items() if k != "HYDRA_FULL_ERROR"}
    return subprocess.run([sys.executable, *map(str, args)], cwd=REPO, capture_output=True, text=True, env=env,
                          timeout=300)


def _short(key, run):
    run["time_limit"] = 2.0


@pytest.fixture(scope="module")
def tiny_study(tmp_path_factory) -> Path:
    return make_study(tmp_path_factory.mktemp("s") / "tiny", {
        "cmaes": {"from": ("v1_thesis", "cmaes"), "seeds": [0, 1]},
        "ppo": {"from": ("v1_thesis", "ppo"), "seeds": [0]}}, edit=_short)


@settings(max_examples=200, deadline=None)
@given(run=st.integers(0, 5 * 10**4 - 1), other=st.integers(0, 5 * 10**4 - 1), update=st.integers(0, 9999),
       index=st.integers(0, 999), j=st.integers(0, seeds.RELIABILITY_ROLLOUTS_MAX - 1))
def test_reliability_seeds_are_no_training_evaluation_or_episode_seed(run, other, update, index, j):
    r = seeds.reliability_seed(run, j)
    assert r != seeds.rollout_seed(other, update, index)
    assert seeds.rollout_seed(other, update, index) < r < seeds.episode_seed(0, 0, 0)
    assert r == seeds.reliability_seed(run, 0) + j  # contiguous: one evaluate call covers a policy
    assert (run, j) == divmod(r - seeds.reliability_seed(0, 0), seeds.RELIABILITY_ROLLOUTS_MAX)


def _direct(summary: dict, physics: str, rollouts: int, seed: int) -> np.ndarray:
    """The durations a direct evaluation of the run's final mean gives on reliability's seeds."""
    from envs.episodic import JugglingEpisodicEnv

    env = JugglingEpisodicEnv(population=1, noise=summary["noise"], time_limit=summary["time_limit"], num_threads=1,
                              physics=physics)
    try:
        return env.evaluate(np.asarray(summary["final_mean"]), rollouts=rollouts, seed=seeds.reliability_seed(seed, 0),
                            duration=summary["time_limit"])["duration"]
    finally:
        env.close()


def test_each_final_mean_is_rerun_on_fresh_seeds_and_a_rerun_reuses_the_file(tiny_study, tmp_path):
    out = tmp_path / "rel.json"
    p = _run("-m", "benchmark.analysis.reliability", f"study={tiny_study}", "--rollouts", "4", "--num-threads", "1",
             "--out", out)
    assert p.returncode == 0, p.stderr[-3000:]
    rep = json.loads(out.read_text())
    assert rep["complete"] and [r["seed"] for r in rep["policies"]] == [0, 1]
    assert rep["skipped"] == [{"learner": "ppo", "seed": 0, "why": "stepwise run: no parameter vector"}]
    assert rep["policies"][0]["run_file"] == str(tiny_study / "cmaes" / "seed0.json")
    row = rep["policies"][1]
    summary = json.loads(Path(row["run_file"]).read_text())
    d = _direct(summary, summary["physics"], 4, 1)
    assert row["durations"] == pytest.approx(d.tolist())
    assert row["at_limit"] == int((d >= summary["time_limit"] - 1e-9).sum())
    assert row["p_pass_all_k"] == pytest.approx(row["share_at_limit"] ** summary["eval_rollouts"])
    c = rep["learners"]["cmaes"]
    assert c["n"] == 2 and 0 <= c["expected_protocol_success_rate"] <= 1
    assert "| cmaes | 2 |" in rep["table"]
    # resumable: a row already in --out (same run file, rollouts, seeds) is kept, not rerun
    rep["policies"][0]["at_limit"] = 999
    out.write_text(json.dumps(rep))
    p = _run("-m", "benchmark.analysis.reliability", f"study={tiny_study}", "--learners", "cmaes", "--rollouts", "4",
             "--out", out)
    assert p.returncode == 0, p.stderr[-3000:]
    assert json.loads(out.read_text())["policies"][0]["at_limit"] == 999


def test_policies_run_on_another_physics_and_keep_their_own_apart(tiny_study, tmp_path):
    """--physics v2 runs v1-learned policies on v2 (rows keep trained_physics); --seeds keeps
    some seeds; a row of one physics is never reused for another."""
    out = tmp_path / "cross.json"
    p = _run("-m", "benchmark.analysis.reliability", f"study={tiny_study}", "--learners", "cmaes", "--seeds", "1",
             "--physics", "v2", "--rollouts", "3", "--num-threads", "1", "--out", out)
    assert p.returncode == 0, p.stderr[-3000:]
    (row,) = json.loads(out.read_text())["policies"]
    assert (row["seed"], row["physics"], row["trained_physics"]) == (1, "v2", "v1")
    summary = json.loads(Path(row["run_file"]).read_text())
    d = _direct(summary, "v2", 3, 1)
    assert row["durations"] == pytest.approx(d.tolist())
    p = _run("-m", "benchmark.analysis.reliability", f"study={tiny_study}", "--learners", "cmaes", "--seeds", "1",
             "--rollouts", "3", "--num-threads", "1", "--out", out)
    assert p.returncode == 0, p.stderr[-3000:]
    (own,) = json.loads(out.read_text())["policies"]
    assert own["physics"] == own["trained_physics"] == "v1"
    p = _run("-m", "benchmark.analysis.reliability", f"study={tiny_study}", "--physics", "v9", "--out", out)
    assert p.returncode == 2 and "--physics must be one of ['v0', 'v1', 'v2', 'v3'], got 'v9'" in p.stderr


CONTEXTUAL_STUDY = """note: contextual REPS on the contextual env, tiny
seeds: "4"
overrides: [env=contextual, env.context_noise.release_vel_std=0.01, updates=2, rollouts_per_update=6, eval_rollouts=3,
            env.time_limit=2.0]
learners:
  creps_ctx: {algo: creps, label: contextual REPS}
"""


def _contextual_direct(run_dir: Path, context_noise: dict, time_limit: float, first: int, rollouts: int):
    """(thetas, durations) of the run's learner, restored from its last checkpoint, evaluated
    directly: mu + K phi at each rollout's context on the contextual env, projected onto its box
    as the trainer projects (out_of_bounds clip)."""
    import torch

    import algos
    from benchmark.runlog import read_latest_checkpoint
    from envs.contextual import JugglingContextualEpisodicEnv

    _, saved = read_latest_checkpoint(run_dir)
    state = saved["trainer"]["learner"]
    learner = algos.make("creps", torch.zeros(state["dim"], dtype=torch.float64),
                         torch.ones(state["dim"], dtype=torch.float64), **state["config"])
    learner.load_state_dict(state)
    env = JugglingContextualEpisodicEnv(1, time_limit=time_limit, num_threads=1, context_noise=context_noise)
    try:
        ctx = env.contexts(range(first, first + rollouts))
        phi = torch.as_tensor((ctx - env.context_nominal) / env.context_scale, dtype=torch.float64)
        thetas = env.action_spec_unbatched.project(learner.policy(phi))
        durations = env.evaluate(thetas, rollouts=rollouts, seed=first, duration=time_limit)["duration"]
    finally:
        env.close()
    return thetas, durations, learner


def test_a_contextual_run_is_rerun_with_its_contextual_policy(tmp_path):
    """A study of contextual REPS on env=contextual (through the study command): reliability reruns
    mu + K phi at each fresh rollout's measured release, with the run's context noise, to the bit of
    a direct evaluation of the checkpointed learner's own policy; its row says so, a mean-policy row
    of the run is not reused for it, and benchmark.evaluate takes the run's summary.json the same way."""
    conf = tmp_path / "conf" / "study"
    conf.mkdir(parents=True)
    (conf / "tiny_ctx.yaml").write_text(CONTEXTUAL_STUDY)
    out, runs = tmp_path / "study", tmp_path / "runs"
    p = _run("-m", "benchmark.study", "study=tiny_ctx", f"hydra.searchpath=[file://{tmp_path / 'conf'}]", f"out={out}",
             f"runs={runs}")
    assert p.returncode == 0, p.stderr[-3000:]
    rel = tmp_path / "rel.json"
    p = _run("-m", "benchmark.analysis.reliability", f"study={out}", "--rollouts", "4", "--num-threads", "1",
             "--out", rel)
    assert p.returncode == 0, p.stderr[-3000:]
    (row,) = json.loads(rel.read_text())["policies"]
    summary = json.loads(Path(row["run_file"]).read_text())
    noise = summary["learner_metrics"]["context_noise"]
    assert noise == {"release_pos_std": 0.001, "release_vel_std": 0.01, "release_time_std": 0.001}
    assert row["policy"] == "contextual" and row["context_noise"] == noise
    first = seeds.reliability_seed(4, 0)
    thetas, d, learner = _contextual_direct(runs / "creps_ctx" / "seed4", noise, 2.0, first, 4)
    assert row["durations"] == d.tolist() and row["first_seed"] == first
    assert learner.gain.abs().max() > 0 and len({tuple(t) for t in thetas.tolist()}) == 4  # one theta per rollout
    assert summary["final_mean"] == learner.mean.tolist()
    # a row of the run's mean policy (no "policy" key) is not this policy's: measured again
    rep = json.loads(rel.read_text())
    mean_row = {k: v for k, v in row.items() if k not in ("policy", "context_noise")}
    rep["policies"] = [{**mean_row, "at_limit": 999}]
    rel.write_text(json.dumps(rep))
    p = _run("-m", "benchmark.analysis.reliability", f"study={out}", "--rollouts", "4", "--out", rel)
    assert p.returncode == 0, p.stderr[-3000:]
    assert json.loads(rel.read_text())["policies"] == [row]
    # --also-mu: the run's mu alone (K = 0) on the plain task's rollouts of the same seeds, its own row
    p = _run("-m", "benchmark.analysis.reliability", f"study={out}", "--rollouts", "4", "--num-threads", "1",
             "--also-mu", "--out", rel)
    assert p.returncode == 0, p.stderr[-3000:]
    both = json.loads(rel.read_text())
    assert both["policies"][0] == row and both["policies"][1]["policy"] == "mu"
    assert set(both["learners"]) == {"creps_ctx", "creps_ctx (mu, K = 0)"}
    from envs.episodic import JugglingEpisodicEnv
    plain = JugglingEpisodicEnv(population=1, noise=summary["noise"], time_limit=2.0, num_threads=1,
                                physics=summary["physics"])
    try:
        d_mu = plain.evaluate(np.asarray(summary["final_mean"]), rollouts=4, seed=first, duration=2.0)["duration"]
    finally:
        plain.close()
    assert both["policies"][1]["durations"] == d_mu.tolist() and both["policies"][1]["first_seed"] == first
    # contextual_vs_mu: the two policies' rollouts paired by seed, those at the limit with one only
    limit = 2.0 - 1e-9
    ctx_only = sum(x >= limit > y for x, y in zip(d.tolist(), d_mu.tolist()))
    mu_only = sum(y >= limit > x for x, y in zip(d.tolist(), d_mu.tolist()))
    pair = both["contextual_vs_mu"]["creps_ctx"]
    assert (pair["seeds"], pair["rollouts"], pair["contextual_only"], pair["mu_only"]) == ([4], 4, ctx_only, mu_only)
    assert "| creps_ctx | 1 | 4 |" in both["table"]
    # benchmark.evaluate: the run's summary.json (and the JSON it writes) is the contextual policy
    for params, name in ((runs / "creps_ctx" / "seed4" / "summary.json", "e1.json"), (tmp_path / "e1.json", "e2.json")):
        p = _run("-m", "benchmark.evaluate", f"params={params}", "rollouts=3", "duration=2", f"seed={first}",
                 "num_threads=1", f"out={tmp_path / name}")
        assert p.returncode == 0, p.stderr[-3000:]
        ev = json.loads((tmp_path / name).read_text())
        assert ev["durations"] == d.tolist()[:3] and ev["thetas"] == thetas.tolist()[:3]
        assert ev["theta"] == summary["final_mean"] and ev["contextual_policy"]["context_noise"] == noise
    assert "contextual: each rollout runs mu + K phi" in p.stdout
    # noise_attribution reruns the contextual policy's failed rollouts with it: unchanged, bit for bit
    failed = [x for x in row["durations"] if x < 2.0 - 1e-9]
    assert 0 < len(failed) and row["share_at_limit"] < 1  # else the check says nothing
    attr = tmp_path / "attr.json"
    p = _run("-m", "benchmark.analysis.noise_attribution", rel, "--min-share", "0", "--num-threads", "1", "--out", attr)
    assert p.returncode == 0, p.stderr[-3000:]
    cf = json.loads(attr.read_text())["counterfactuals"]
    c = cf[next(k for k in cf if k.endswith("@contextual"))]
    assert c["unchanged"]["durations"] == failed
    failed_mu = [x for x in d_mu.tolist() if x < 2.0 - 1e-9]
    assert set(cf) <= {k for k in cf if k.endswith(("@contextual", "@mu"))}  # the mu row is its own policy
    if failed_mu:
        assert cf[next(k for k in cf if k.endswith("@mu"))]["unchanged"]["durations"] == failed_mu
    # a command that runs one theta refuses the contextual policy rather than drop K
    p = _run("-m", "benchmark.analysis.robustness", f"params={runs / 'creps_ctx' / 'seed4'}", f"out={tmp_path / 'r.json'}")
    assert p.returncode == 2 and "holds a contextual policy" in p.stderr and not (tmp_path / "r.json").exists()


def test_bad_input_names_the_field_and_a_changed_model_is_refused(tiny_study, tmp_path):
    p = _run("-m", "benchmark.analysis.reliability", f"study={tiny_study}", "--rollouts", "0", "--out", tmp_path / "a.json")
    assert p.returncode != 0 and "--rollouts must lie in [1, 100000], got 0" in p.stderr
    p = _run("-m", "benchmark.analysis.reliability", f"study={tiny_study}", "--out", tmp_path / "a.txt")
    assert p.returncode != 0 and "--out" in p.stderr and ".json" in p.stderr
    p = _run("-m", "benchmark.analysis.reliability", f"study={tiny_study}", "--learners", "sepcmaes",
             "--out", tmp_path / "a.json")
    assert p.returncode == 2 and "--learners: ['sepcmaes'] not in the studies" in p.stderr

    def heavier(key, run):
        run["job_overrides"] = [*run["job_overrides"], "env.model.ball.mass=0.06"]

    changed = make_study(tmp_path / "changed", {"cmaes": {"from": ("v1_thesis", "cmaes"), "seeds": [0]}}, edit=heavier)
    p = _run("-m", "benchmark.analysis.reliability", f"study={changed}", "--out", tmp_path / "b.json")
    assert p.returncode != 0 and "env.model.ball.mass=0.06" in p.stderr and "change the model" in p.stderr
    assert not (tmp_path / "b.json").exists()


def test_the_committed_reliability_files_name_their_study_runs():
    """Each committed reliability JSON's command names its study and learners, and every row's
    per-run file is that study's, holding the protocol outcome the row recorded."""
    import shlex

    from benchmark import study as st_

    for f in sorted((REPO / "results/train/v1/reliability").glob("*.json")):
        rel = json.loads(f.read_text())
        # a committed file keeps the command it was made with, under either module path
        made_by = ("python -m benchmark.reliability", "python -m benchmark.analysis.reliability")
        if not rel.get("command", "").startswith(made_by):
            continue
        args = shlex.split(rel["command"])[3:]
        name = args[0].removeprefix("study=")
        keys = args[args.index("--learners") + 1:args.index("--rollouts")]
        _, runs = st_.read_study(REPO / "results/studies" / name)
        files = {str(p.relative_to(REPO)): r for k in keys for p, r in runs[k]}
        assert [row["run_file"] for row in rel["policies"]] == list(files), f
        for row in rel["policies"]:
            run = files[row["run_file"]]
            assert row["protocol_final_success"] == run["final_success"] and row["seed"] == run["seed"], f


def test_setup_draws_are_the_set_up_noise_and_one_std_off_keeps_the_others():
    """envs.physics_loop.setup_draws is what initial_state scales: the arm's start offset is the
    joint draws times their std, with any other std at 0 or not."""
    import mujoco

    import dataclasses

    from envs.config import NoiseConfig, physics_configs
    from envs.model import build_model
    from envs.physics_loop import initial_state, setup_draws
    from envs.policy import PolicyConfig

    model_cfg, task_cfg = physics_configs("v1")
    model = build_model(model_cfg)
    data = mujoco.MjData(model)
    pol = PolicyConfig()
    z = setup_draws(123)
    assert [len(v) for v in z.values()] == [4, 3, 3, 1] and np.array_equal(setup_draws(123)["release_vel"], z["release_vel"])
    q = []
    for vel_std in (0.01, 0.0):
        task = dataclasses.replace(task_cfg, noise=NoiseConfig(init_qpos_std=0.002, release_vel_std=vel_std))
        q.append(initial_state(model, data, model_cfg, task, pol, 123)[1:5])  # mjSTATE_FULLPHYSICS: time, then qpos
    np.testing.assert_allclose(q[0] - np.asarray(pol.stroke_q0), z["init_qpos"] * 0.002, atol=1e-15)
    assert np.array_equal(q[0], q[1])


def test_noise_attribution_reproduces_each_failure_and_reruns_it_with_each_group_off(tmp_path):
    """On real rollouts of expert_init (on v1 it drops a ball at 1.1 to 1.7 s, so at a 1.65 s limit
    some of its rollouts fail): the failed set-ups rerun unchanged fail again bit for bit, the statistics
    count every rollout, and the table and a resumed run follow from the JSON."""
    from benchmark.common import resolve_theta
    from envs.episodic import JugglingEpisodicEnv

    theta, _ = resolve_theta("expert_init", None, "v1")
    noise = {"release_pos_std": 0.002, "release_vel_std": 0.01, "release_time_std": 0.002, "init_qpos_std": 0.002}
    env = JugglingEpisodicEnv(population=1, noise=noise, time_limit=1.65, num_threads=1, physics="v1")
    first = 10**6
    d = env.evaluate(theta, rollouts=8, seed=first, duration=1.65)["duration"]
    env.close()
    failed = int((d < 1.65).sum())
    assert 0 < failed < 8, d  # else the test says nothing: pick another first seed
    run = tmp_path / "run.json"
    run.write_text(json.dumps({"final_mean": np.asarray(theta).tolist(), "noise": noise, "physics": "v1"}))
    rel = tmp_path / "rel.json"
    rel.write_text(json.dumps({"policies": [{"learner": "x", "seed": 0, "run_file": str(run), "time_limit": 1.65,
                                             "first_seed": first, "durations": d.tolist(),
                                             "share_at_limit": 1 - failed / 8}]}))
    out = tmp_path / "attr.json"
    p = _run("-m", "benchmark.analysis.noise_attribution", rel, "--min-share", "0", "--num-threads", "1", "--out", out)
    assert p.returncode == 0, p.stderr[-3000:]
    rep = json.loads(out.read_text())
    assert rep["complete"] and rep["statistics"]["rollouts"] == 8 and rep["statistics"]["failed"] == failed
    (c,) = rep["counterfactuals"].values()
    assert c["unchanged"]["durations"] == [x for x in d.tolist() if x < 1.65] and c["unchanged"]["rescued"] == 0
    assert all(len(c[g]["durations"]) == failed for g in ("init_qpos", "release_pos", "release_vel", "release_time"))
    assert len(rep["draw_names"]) == 11 and f"The {failed} failed set-ups again" in rep["table"]
    # resumed: nothing rerun
    again = _run("-m", "benchmark.analysis.noise_attribution", rel, "--min-share", "0", "--out", out)
    assert again.returncode == 0 and json.loads(out.read_text())["counterfactuals"] == rep["counterfactuals"]
    bad = _run("-m", "benchmark.analysis.noise_attribution", rel, "--min-share", "1.5", "--out", out)
    assert bad.returncode == 2 and "--min-share must lie in [0, 1)" in bad.stderr
    bad = _run("-m", "benchmark.analysis.noise_attribution", run, "--out", tmp_path / "x.json")
    assert bad.returncode == 2 and "not a benchmark.analysis.reliability JSON" in bad.stderr


def test_committed_reliability_files_name_their_runs_by_repository_paths():
    """Every run a committed reliability or noise-attribution JSON names is a path inside the
    repository, relative to it (the same on every checkout), and that per-run file exists."""
    files = sorted(REPO.glob("results/**/reliability*.json")) + sorted(REPO.glob("results/**/noise_attribution*.json"))
    assert len(files) >= 4
    for f in files:
        data = json.loads(f.read_text())
        named = [row["run_file"] for row in data.get("policies", [])]
        assert named, f
        for run_file in named:
            assert not Path(run_file).is_absolute() and (REPO / run_file).is_file(), (f, run_file)


def test_a_run_file_inside_the_repository_is_recorded_relative_to_it(tmp_path):
    from benchmark.common import repo_file, repo_relative

    inside = REPO / "results" / "studies" / "v3_thesis" / "ereps" / "seed0.json"
    assert repo_relative(inside) == "results/studies/v3_thesis/ereps/seed0.json"
    assert repo_file(repo_relative(inside)).resolve() == inside.resolve()
    outside = tmp_path / "seed0.json"
    assert repo_relative(outside) == str(outside)


def test_the_paired_comparison_counts_discordant_rollouts_and_tests_them_exactly():
    """contextual_vs_mu on hand-made rows: 9 rollouts at the limit with mu + K phi only, 1 with mu
    only, 2 with both, 1 with neither: McNemar's exact p = P(|X - 5| >= 4), X ~ B(10, 1/2) = 22/1024."""
    from benchmark.analysis.reliability import contextual_vs_mu

    ctx = [10.0] * 9 + [3.0] + [10.0, 10.0] + [2.0]
    mu = [4.0] * 9 + [10.0] + [10.0, 10.0] + [1.0]
    base = {"learner": "c", "seed": 0, "first_seed": 7, "rollouts": 13, "physics": "v3", "time_limit": 10.0}
    rows = [{**base, "policy": "contextual", "durations": ctx}, {**base, "policy": "mu", "durations": mu},
            {**base, "learner": "plain", "durations": ctx}]
    pairs = contextual_vs_mu(rows)
    assert set(pairs) == {"c"}
    assert (pairs["c"]["contextual_only"], pairs["c"]["mu_only"], pairs["c"]["rollouts"]) == (9, 1, 13)
    assert abs(pairs["c"]["p_value"] - 22 / 1024) < 1e-12
    # a mu row of other rollouts is not this policy's pair
    assert contextual_vs_mu([rows[0], {**rows[1], "first_seed": 8}]) == {}
