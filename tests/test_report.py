"""benchmark.report (issue 14, item 4): learners compared with rliable on a tiny real study.

The study is made once by the real command line (`python -m benchmark.study`, two learners x two
seeds, 2 updates of 4 rollouts of at most 1 s); the report runs through its own command line
where the exit status and the one-line error matter, in-process elsewhere (seconds each).
"""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
from pathlib import Path

import imageio.v2 as imageio
import pytest
from scipy.stats import trim_mean

from benchmark import report

REPO = Path(__file__).resolve().parents[1]
TINY = ["updates=2", "rollouts_per_update=4", "eval_rollouts=2", "env.time_limit=1.0", "env.num_threads=1",
        "progress=false"]
REPS = ["--reps", "200"]


def _env() -> dict:
    return {k: v for k, v in os.environ.items() if k != "HYDRA_FULL_ERROR"}


def _run(*args, cwd=REPO) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, *map(str, args)], cwd=cwd, capture_output=True, text=True, env=_env(),
                          timeout=300)


@pytest.fixture(scope="module")
def tiny_study(tmp_path_factory) -> Path:
    d = tmp_path_factory.mktemp("study")
    out = d / "tiny.json"
    p = _run("-m", "benchmark.study", "--algos", "random", "cmaes", "--seeds", "0-1", "--out", out,
             "--runs-dir", d / "runs", "--", *TINY)
    assert p.returncode == 0, p.stderr[-3000:]
    return out


def _png(path: Path) -> None:
    img = imageio.imread(path)
    assert img.ndim == 3 and img.shape[0] > 150 and img.shape[1] > 150 and img.std() > 5, path


def test_the_report_of_a_tiny_study_has_every_figure_and_the_intervals(tiny_study, tmp_path):
    out = tmp_path / "report"
    p = _run("-m", "benchmark.report", tiny_study, "--out", out, *REPS)
    assert p.returncode == 0, p.stderr[-3000:]
    rep = json.loads((out / "report.json").read_text())
    assert set(rep["figures"]) == set(report.FIGURES)
    for name in report.FIGURES.values():
        _png(out / name)
        assert f"]({name})" in (out / "README.md").read_text()  # embedded
    assert set(rep["learners"]) == {"random", "cmaes"} and rep["warnings"] == []
    per_run = tiny_study.parent / tiny_study.stem
    for name, a in rep["learners"].items():
        finals = [json.loads((per_run / name / f"seed{s}.json").read_text())["final_mean_duration"] for s in (0, 1)]
        assert a["final_mean_duration_per_seed"] == pytest.approx(finals)
        iqm = a["iqm_final_mean_duration"]
        assert iqm["point"] == pytest.approx(trim_mean(finals, 0.25))
        assert iqm["ci_low"] <= iqm["point"] <= iqm["ci_high"] and min(finals) <= iqm["ci_low"]
        assert iqm["ci_high"] <= max(finals)
        sr = a["success_rate"]
        assert sr["n"] == 2 and 0 <= sr["wilson_ci"][0] <= sr["point"] <= sr["wilson_ci"][1] <= 1
        assert sr["bootstrap_ci"][0] <= sr["bootstrap_point"] <= sr["bootstrap_ci"][1]
        prof = rep["performance_profile"]["learners"][name]
        assert len(prof["fraction"]) == len(rep["performance_profile"]["tau"]) == report.PROFILE_POINTS
        assert prof["fraction"][0] == 1.0 and prof["fraction"][-1] == sr["point"]  # at tau = the limit: success
        for axis in ("rollouts", "experience_seconds"):
            c = rep["sample_efficiency"][axis]["learners"][name]
            assert len(c["x"]) == len(c["iqm"]) == len(c["ci_low"]) == len(c["ci_high"]) >= 3
            assert all(lo - 1e-9 <= m <= hi + 1e-9 for lo, m, hi in zip(c["ci_low"], c["iqm"], c["ci_high"]))
    se = rep["sample_efficiency"]
    assert not se["rollouts"]["interpolated"] and se["rollouts"]["learners"]["random"]["x"] == [0, 4, 8]
    assert se["experience_seconds"]["interpolated"]  # seeds juggle differently long: a common grid
    (poi,) = rep["probability_of_improvement"]
    assert {poi["x"], poi["y"]} == {"random", "cmaes"} and 0 <= poi["ci_low"] <= poi["p"] <= poi["ci_high"] <= 1
    assert rep["command"].startswith("python -m benchmark.report ") and rep["machine"]["cpu_count"] >= 1
    assert rep["versions"]["rliable"].startswith("1.")
    text = (out / "README.md").read_text()
    assert "IQM [95 % CI]" in text and "Wilson" in text and rep["command"] in text
    assert "interpolated linearly onto a common grid" in text


def test_the_bootstrap_is_seeded():
    """rliable 1.2 draws from numpy's global generator: the report seeds it, and puts it back."""
    import numpy as np
    from rliable import metrics

    x = np.random.default_rng(3).uniform(0, 10, size=(10, 1))
    iqm = lambda s: np.array([metrics.aggregate_iqm(s)])  # noqa: E731
    np.random.seed(7)
    before = np.random.get_state()[1].copy()
    a = report._estimates(x, iqm, 300, seed=0)
    assert (np.random.get_state()[1] == before).all()
    b = report._estimates(x, iqm, 300, seed=0)
    c = report._estimates(x, iqm, 300, seed=1)
    assert (a[1] == b[1]).all() and not (a[1] == c[1]).all()


def test_wilson_interval():
    assert report.wilson(8, 10) == pytest.approx((0.4902, 0.9433), abs=1e-4)
    assert report.wilson(0, 10) == pytest.approx((0.0, 0.2775), abs=1e-4)
    assert report.wilson(10, 10)[1] == 1.0


def _copy_runs(tiny_study: Path, dest: Path, edit=None, only=None) -> Path:
    src = tiny_study.parent / tiny_study.stem
    for f in sorted(src.rglob("seed*.json")):
        rel = f.relative_to(src)
        if only is not None and not only(rel):
            continue
        d = json.loads(f.read_text())
        if edit is not None:
            edit(d)
        (dest / rel).parent.mkdir(parents=True, exist_ok=True)
        (dest / rel).write_text(json.dumps(d))
    return dest


def test_a_learner_with_one_seed_is_refused_or_drawn_with_a_warning(tiny_study, tmp_path):
    one = _copy_runs(tiny_study, tmp_path / "one", only=lambda rel: rel.parts[0] == "cmaes" or rel.name == "seed0.json")
    p = _run("-m", "benchmark.report", one, "--out", tmp_path / "r1", *REPS)
    assert p.returncode == 2 and p.stderr.count("\n") == 1, p.stderr
    assert p.stderr.startswith("error: learner random has 1 completed seed") and "intervals need at least 2 seeds" in p.stderr
    assert "--allow-single-seed" in p.stderr and not (tmp_path / "r1").exists()

    rep = report.main([str(one), "--out", str(tmp_path / "r2"), "--allow-single-seed", *REPS])
    assert rep["warnings"] and "learner random has 1 completed seed" in rep["warnings"][0]
    assert "> **WARNING:** learner random has 1 completed seed" in (tmp_path / "r2" / "README.md").read_text()
    assert "1 seed: no interval" in report.comparison_table(rep)
    assert all((tmp_path / "r2" / f).is_file() for f in report.FIGURES.values())
    iqm = rep["learners"]["random"]["iqm_final_mean_duration"]
    assert iqm["ci_low"] == iqm["point"] == iqm["ci_high"]  # what the warning says


def test_a_study_still_running_is_reported_with_a_warning(tiny_study, tmp_path):
    partial = tmp_path / "partial.json"
    partial.write_text(json.dumps({**json.loads(tiny_study.read_text()), "complete": False}))
    _copy_runs(tiny_study, tmp_path / "partial")
    rep = report.main([str(partial), "--out", str(tmp_path / "r"), *REPS])
    assert rep["warnings"] == [f"the study {partial} is not complete (complete: false): its runs so far"]


def test_runs_from_two_machine_kinds_are_reported_with_a_warning(tiny_study, tmp_path):
    """A study whose runs' physics outcome hashes differ (runs reused from another CPU) says so."""
    st = tmp_path / "mixed.json"
    st.write_text(tiny_study.read_text())
    _copy_runs(tiny_study, tmp_path / "mixed")
    f = tmp_path / "mixed" / "cmaes" / "seed1.json"
    raw = json.loads(f.read_text())
    raw["physics_fingerprint"] = {**raw["physics_fingerprint"], "sha256": "ab" * 32}
    f.write_text(json.dumps(raw))
    rep = report.main([str(st), "--out", str(tmp_path / "r"), *REPS])
    [w] = [w for w in rep["warnings"] if "machine kinds" in w]
    assert w.startswith("the runs come from 2 machine kinds (physics outcome hashes: 3 runs ") and "1 runs abababababab" in w
    assert "machine kinds" in (tmp_path / "r" / "README.md").read_text()
    assert report.machine_kinds([{"runs_per_outcome_hash": {"a": 2}}, {"runs_per_outcome_hash": {"a": 1, "none": 3}}]) == []


def test_mixed_physics_and_protocols_are_refused(tiny_study, tmp_path):
    def legacy(d):  # a summary from before physics versions: v0
        d.pop("physics")
        d["algo"] = "random_v0"

    old = _copy_runs(tiny_study, tmp_path / "v0", edit=legacy, only=lambda rel: rel.parts[0] == "random")
    p = _run("-m", "benchmark.report", tiny_study, old, "--out", tmp_path / "r", *REPS)
    assert p.returncode == 2 and p.stderr.count("\n") == 1, p.stderr
    assert p.stderr.startswith("error: the runs mix physics versions (v0: random_v0; v1: random, cmaes)")
    assert "--allow-mixed-physics" in p.stderr

    def longer(d):
        d["updates"] = 40

    other = _copy_runs(tiny_study, tmp_path / "long", edit=longer, only=lambda rel: rel.parts[0] == "random")
    p = _run("-m", "benchmark.report", tiny_study, f"random_long={other}", "--out", tmp_path / "r", *REPS)
    assert p.returncode == 2 and p.stderr.count("\n") == 1, p.stderr
    assert "the runs mix protocols" in p.stderr and "updates: 2 vs 40" in p.stderr
    assert "--allow-mixed-protocols" in p.stderr
    # the same runs under their own name again: one seed twice
    p = _run("-m", "benchmark.report", tiny_study, other, "--out", tmp_path / "r", *REPS)
    assert p.returncode == 2 and "seed 0 twice" in p.stderr


def test_ppo_summaries_are_read_alike_and_v0_is_not_compared_with_v1(tmp_path):
    """The committed PPO runs (v0, written before the one summary schema) through the same report."""
    ppo = [f"ppo_residual={REPO}/results/ppo/summaries/residual_seed{k}.json" for k in range(3)]
    rep = report.main([*ppo, "--out", str(tmp_path / "r"), "--reps", "100"])
    a = rep["learners"]["ppo_residual"]
    assert a["kind"] == "stepwise" and a["physics"] == "v0" and a["n_seeds"] == 3
    assert rep["sample_efficiency"]["rollouts"]["missing"] == ["ppo_residual"]  # not recorded by those runs
    assert rep["sample_efficiency"]["experience_seconds"]["learners"]["ppo_residual"]["x"][-1] == 33600.0
    assert rep["probability_of_improvement"] == []  # one learner: no pair
    assert set(rep["figures"]) == set(report.FIGURES) - {"sample_efficiency_rollouts", "probability_of_improvement"}
    with pytest.raises(SystemExit):
        report.main([f"{REPO}/results/train/v1/study.json", *ppo, "--out", str(tmp_path / "r2"), "--reps", "100"])


def test_the_readme_block_is_generated_and_its_rewrite_idempotent(tiny_study, tmp_path):
    readme = tmp_path / "README.md"
    readme.write_text(f"# title\n\nbefore\n\n{report.BEGIN}\nhand-typed, stale\n{report.END}\n\nafter\n")
    args = [str(tiny_study), "--out", str(tmp_path / "r"), "--readme", str(readme), *REPS]
    rep = report.main(args)
    first = readme.read_text()
    assert first.startswith("# title\n\nbefore\n\n" + report.BEGIN + "\n") and first.endswith(report.END + "\n\nafter\n")
    assert "hand-typed" not in first and report.comparison_table(rep) in first
    report.main(args)
    assert readme.read_text() == first  # a second run changes nothing
    assert report.rewrite_readme(readme, report.readme_block(rep)) is False

    # a named block beside the default one: each report writes its own, the other stays
    b2, e2 = report.markers("long")
    readme.write_text(first + f"\n{b2}\nstale too\n{e2}\n")
    rep2 = report.main([*args, "--readme-block", "long"])
    both = readme.read_text()
    assert both.startswith(first) and both.endswith(f"{b2}\n{report.readme_block(rep2).rstrip()}\n{e2}\n")
    assert "stale too" not in both

    readme.write_text("no block here\n")
    p = _run("-m", "benchmark.report", tiny_study, "--out", tmp_path / "r3", "--readme", readme, *REPS)
    assert p.returncode == 2 and "needs exactly one <!-- report:begin --> ... <!-- report:end --> block" in p.stderr
    p = _run("-m", "benchmark.report", tiny_study, "--out", tmp_path / "r3", "--readme", readme,
             "--readme-block", "long", *REPS)
    assert p.returncode == 2 and "needs exactly one <!-- report:long:begin --> ... <!-- report:long:end -->" in p.stderr
    p = _run("-m", "benchmark.report", tiny_study, "--out", tmp_path / "r3", "--readme-block", "Bad Name", *REPS)
    assert p.returncode == 2 and "--readme-block" in p.stderr


def test_the_repository_readme_table_is_the_committed_report():
    """README.md's comparison block is what results/report/report.json renders, not typed."""
    rep = json.loads((REPO / "results/report/report.json").read_text())
    text = (REPO / "README.md").read_text()
    block = text.split(report.BEGIN, 1)[1].split(report.END, 1)[0]
    assert block.strip() == report.readme_block(rep).strip()
    assert rep["inputs"][:2] == ["results/train/v1/study.json", "results/train/v1/study_more.json"]
    assert all((REPO / p.rpartition("=")[2]).is_file() for p in rep["inputs"])  # committed studies (NAME=PATH too)
    seeds = {k: v["n_seeds"] for k, v in rep["learners"].items()}
    assert {"ereps", "cmaes", "sepcmaes", "random", "turbo"} <= set(seeds) and min(seeds.values()) >= 10, seeds
    for name in rep["figures"].values():
        assert (REPO / "results/report" / name).is_file()


def test_a_config_field_added_after_a_run_counts_as_its_default():
    from types import SimpleNamespace

    old = SimpleNamespace(algo="ereps", algo_config={"epsilon": 2.0, "variant": "robust", "seed": 3})
    new = SimpleNamespace(algo="ereps", algo_config={"epsilon": 2.0, "variant": "robust", "seed": 4,
                                                     "entropy_floor": "off", "reuse_updates": 0})
    other = SimpleNamespace(algo="ereps", algo_config={"epsilon": 2.0, "variant": "robust", "reuse_updates": 2})
    assert report._config_key(old) == report._config_key(new)
    assert report._config_key(old) != report._config_key(other)


def test_a_learner_is_labelled_by_what_it_ran_not_by_its_input_name():
    assert report.display_name("cmaes", {"seed": 3, "popsize": 25, "sigma_scale": 1.0}) == "CMA-ES"  # run-set: no
    assert report.display_name("cmaes", {"popsize": 25, "sigma_scale": 0.7}) == "CMA-ES (sigma_scale 0.7)"
    assert (report.display_name("ereps", {"epsilon_schedule": "geometric", "epsilon_final": 0.5, "variant": "robust"})
            == "eREPS (epsilon_final 0.5, epsilon_schedule geometric)")
    assert report.display_name("my_learner", {"lr": 1}) == "my_learner"  # unknown here: its name, no guessed defaults


def test_two_names_for_one_config_are_told_apart_in_the_labels(tiny_study, tmp_path):
    per_run = tiny_study.parent / tiny_study.stem
    out = tmp_path / "report"
    p = _run("-m", "benchmark.report", f"a={per_run / 'cmaes'}", f"b={per_run / 'cmaes'}", "--out", out, *REPS)
    assert p.returncode == 0, p.stderr[-3000:]
    rep = json.loads((out / "report.json").read_text())
    assert {a["display"] for a in rep["learners"].values()} == {"CMA-ES [a]", "CMA-ES [b]"}
    assert "| CMA-ES [a]" in (out / "README.md").read_text()


def test_a_learner_far_longer_than_the_rest_is_cut_off_the_sample_efficiency_axis():
    """PPO's 2600 episodes beside eight episodic learners' 500 rollouts: the axis ends at 500 and
    PPO's label says it runs on; learners of similar budgets, or one alone, keep the whole axis."""
    eps = {f"e{i}": 500.0 for i in range(8)}
    assert report.x_cut({**eps, "ppo": 2600.0}) == (500.0, {"ppo"})
    assert report.x_cut({"a": 500.0, "b": 700.0}) == (None, set())
    assert report.x_cut({"ppo": 2600.0}) == (None, set())
    assert report.x_cut({}) == (None, set())
    assert report.x_cut({"a": 500.0, "b": 2500.0, "c": 2500.0})[0] is None  # the median is the long budget


def test_the_readme_2500_rollout_table_is_the_committed_report():
    """README.md's budget2500 block is what results/report_2500/report.json renders, not typed."""
    rep = json.loads((REPO / "results/report_2500/report.json").read_text())
    begin, end = report.markers("budget2500")
    block = (REPO / "README.md").read_text().split(begin, 1)[1].split(end, 1)[0]
    assert block.strip() == report.readme_block(rep).strip()
    assert all((REPO / p.rpartition("=")[2]).is_file() for p in rep["inputs"])
    assert {a["protocol"]["updates"] for a in rep["learners"].values()} <= {75, 100}
    for name in rep["figures"].values():
        assert (REPO / "results/report_2500" / name).is_file()
