"""benchmark.report: learners of a study compared with rliable, on study folders made by hand
from committed per-run files (results/studies/v1_thesis), so that no training runs here.

The report runs through its own command line where the exit status and the one-line error
matter, in-process elsewhere (seconds each).
"""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
from pathlib import Path

import imageio.v2 as imageio
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as hs
from scipy.stats import trim_mean

from benchmark import report, style
from benchmark import study as st

REPO = Path(__file__).resolve().parents[1]
THESIS = REPO / "results/studies/v1_thesis"
REPS = ["--reps", "200"]


def _env() -> dict:
    return {k: v for k, v in os.environ.items() if k != "HYDRA_FULL_ERROR"}


def _run(*args, cwd=REPO) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, *map(str, args)], cwd=cwd, capture_output=True, text=True, env=_env(),
                          timeout=300)


def make_study(folder: Path, learners: dict[str, dict], name: str | None = None, complete: bool = True,
               edit=None) -> Path:
    """A study folder as benchmark.study writes it, from committed per-run files: learners maps a
    key to {"from": (committed study, its learner key), "seeds": [...], "label": ...}; edit(key,
    run) may change a per-run file before it is written. Returns the folder."""
    entries = {}
    for key, spec in learners.items():
        src_study, src_key = spec["from"]
        runs = []
        for seed in spec["seeds"]:
            run = json.loads((REPO / "results/studies" / src_study / src_key / f"seed{seed}.json").read_text())
            run.update(study=name or folder.name, learner=key)
            if edit is not None:
                edit(key, run)
            st.write_run_file(folder / key / f"seed{seed}.json", run)
            runs.append(run)
        entry = {"label": spec.get("label", key), "algo": runs[0]["algo"] if runs else None, "overrides": [],
                 "jobs": len(runs)}
        if runs:
            entry.update(**st.aggregate(runs))
        entries[key] = entry
    data = {"study": name or folder.name, "note": "made by hand from committed per-run files", "complete": complete,
            "learners": entries, "provenance": {"command": "python -m benchmark.study study=" + (name or folder.name)}}
    (folder / "study.json").write_text(json.dumps(data, indent=1))
    return folder


@pytest.fixture(scope="module")
def tiny_study(tmp_path_factory) -> Path:
    """CMA-ES and random search of v1_thesis, 3 seeds each, labelled by hand."""
    return make_study(tmp_path_factory.mktemp("s") / "tiny", {
        "cmaes": {"from": ("v1_thesis", "cmaes"), "seeds": [0, 1, 2], "label": "my CMA-ES"},
        "random": {"from": ("v1_thesis", "random"), "seeds": [0, 1, 2], "label": "my random search"}})


def _png(path: Path) -> None:
    img = imageio.imread(path)
    assert img.ndim == 3 and img.shape[0] > 150 and img.shape[1] > 150 and img.std() > 5, path


def test_the_report_of_a_study_folder_through_the_command_line(tiny_study, tmp_path):
    out = tmp_path / "report"
    p = _run("-m", "benchmark.report", f"study={tiny_study}", "--out", out, *REPS)
    assert p.returncode == 0, p.stderr[-3000:]
    rep = json.loads((out / "report.json").read_text())
    assert set(rep["figures"]) == set(report.FIGURES)
    text = (out / "README.md").read_text()
    for name in report.FIGURES.values():
        _png(out / name)
        assert f"]({name})" in text  # embedded
    assert set(rep["learners"]) == {"random", "cmaes"}
    for name, a in rep["learners"].items():
        finals = [json.loads((tiny_study / name / f"seed{s}.json").read_text())["final_mean_duration"] for s in (0, 1, 2)]
        assert a["final_mean_duration_per_seed"] == pytest.approx(finals)
        iqm = a["iqm_final_mean_duration"]
        assert iqm["point"] == pytest.approx(trim_mean(finals, 0.25))
        assert min(finals) - 1e-9 <= iqm["ci_low"] <= iqm["point"] <= iqm["ci_high"] <= max(finals) + 1e-9
        sr = a["success_rate"]
        assert sr["n"] == 3 and 0 <= sr["wilson_ci"][0] <= sr["point"] <= sr["wilson_ci"][1] <= 1
        assert sr["bootstrap_ci"][0] <= sr["bootstrap_point"] <= sr["bootstrap_ci"][1]
        prof = rep["performance_profile"]["learners"][name]
        assert len(prof["fraction"]) == len(rep["performance_profile"]["tau"]) == report.PROFILE_POINTS
        assert prof["fraction"][0] == 1.0 and prof["fraction"][-1] == sr["point"]  # at tau = the limit: success
        for axis in ("rollouts", "experience_seconds"):
            c = rep["sample_efficiency"][axis]["learners"][name]
            assert len(c["x"]) == len(c["iqm"]) == len(c["ci_low"]) == len(c["ci_high"]) >= 3
            assert all(lo - 1e-9 <= m <= hi + 1e-9 for lo, m, hi in zip(c["ci_low"], c["iqm"], c["ci_high"]))
        assert a["cpu_kinds"] == {"Intel(R) Xeon(R) Processor": 3}
    se = rep["sample_efficiency"]
    assert not se["rollouts"]["interpolated"] and se["rollouts"]["learners"]["random"]["x"] == list(range(0, 501, 25))
    assert se["experience_seconds"]["interpolated"]  # seeds juggle differently long: a common grid
    (poi,) = rep["probability_of_improvement"]
    assert {poi["x"], poi["y"]} == {"random", "cmaes"} and 0 <= poi["ci_low"] <= poi["p"] <= poi["ci_high"] <= 1
    assert rep["command"].startswith("python -m benchmark.report study=") and rep["machine"]["cpu_count"] >= 1
    assert rep["inputs"] == [f"study={tiny_study}"] and rep["sources"][0]["study"] == "tiny"
    assert rep["versions"]["rliable"].startswith("1.")
    assert "IQM [95 % CI]" in text and "Wilson" in text and rep["command"] in text
    assert "interpolated linearly onto a common grid" in text


def test_many_warnings_do_not_widen_the_figures(tiny_study, tmp_path):
    """Thirty long warnings above a figure wrap to the width of what is drawn and stop after
    WARN_LINES lines: each figure is as wide as without them."""
    out = tmp_path / "report"
    assert _run("-m", "benchmark.report", f"study={tiny_study}", "--out", out, *REPS).returncode == 0
    rep = json.loads((out / "report.json").read_text())
    warns = [f"learner number {i} has a long warning that goes on and on about its seeds (details)" for i in range(30)]
    report.draw(rep, tmp_path / "warned", warns)
    for name in report.FIGURES.values():
        plain, warned = imageio.imread(out / name), imageio.imread(tmp_path / "warned" / name)
        assert warned.shape[1] <= plain.shape[1] * 1.02, name
        assert plain.shape[0] < warned.shape[0] < plain.shape[0] + 150 * report.WARN_LINES, name


@pytest.mark.parametrize("warning, headline", [
    ("eREPS (lab M-step), 500 rollouts has 3 completed seeds: its IQM trims none of them (int(0.25 x 3) = 0 "
     "from each end), so there the IQM is the plain mean", "eREPS (lab M-step), 500 rollouts has 3 completed seeds"),
    ("the runs mix protocols (ereps_500 a/seed0.json vs ppo_500 b/seed0.json: updates: 20 vs 15)",
     "the runs mix protocols"),
    ("the study s (results/studies/s/study.json) is not complete (complete: false): its runs so far; not "
     "started yet: a, b", "the study s is not complete"),
    ("the runs mix physics versions (v0: a; v1: b): the learners did not solve the same task",
     "the runs mix physics versions"),
    ("the runs come from 2 CPU kinds (3 runs on AMD, 2 runs on Intel): the same physics definition rounded",
     "the runs come from 2 CPU kinds (3 runs on AMD, 2 runs on Intel)"),
    ("an unbalanced (warning", "an unbalanced (warning"),
])
def test_a_figure_shows_a_warnings_headline_with_the_learners_label_whole(warning, headline):
    """Above a figure a warning is cut at its first ": " outside parentheses, and loses the
    parenthesised details that hold a path or a colon; a label's own parentheses stay."""
    assert report.short_warning(warning) == headline


def test_labels_and_colours_come_from_the_study_config(tiny_study, tmp_path):
    """The table and figures name a learner by its study config's label, coloured by its place in
    the config, whichever learners are drawn; no name table lives in the report."""
    assert not hasattr(report, "ALGO_DISPLAY") and not hasattr(report, "display_name")
    rep = report.main([f"study={tiny_study}", "--out", str(tmp_path / "r"), *REPS])
    assert {k: a["display"] for k, a in rep["learners"].items()} == {"cmaes": "my CMA-ES", "random": "my random search"}
    assert {k: a["colour"] for k, a in rep["learners"].items()} == {"cmaes": style.PALETTE[0], "random": style.PALETTE[1]}
    assert "| my CMA-ES | 500 rollouts | 3 |" in (tmp_path / "r" / "README.md").read_text()
    only = report.main([f"study={tiny_study}", "--learners", "random", "--out", str(tmp_path / "r2"), *REPS])
    assert only["learners"]["random"]["colour"] == style.PALETTE[1]  # its place in the config, not in this report
    assert only["learners"]["random"]["display"] == "my random search"
    # a learner without a label is named by its key
    data = json.loads((tiny_study / "study.json").read_text())
    nolabel = tmp_path / "nolabel"
    shutil.copytree(tiny_study, nolabel)
    data["learners"]["cmaes"]["label"] = None
    (nolabel / "study.json").write_text(json.dumps(data))
    assert report.main([str(nolabel), "--out", str(tmp_path / "r3"), *REPS])["learners"]["cmaes"]["display"] == "cmaes"


def test_one_key_in_two_studies_is_two_learners(tiny_study, tmp_path):
    other = make_study(tmp_path / "other", {
        "cmaes": {"from": ("v1_thesis", "cmaes_tuned"), "seeds": [0, 1, 2], "label": "my CMA-ES"},
        "random": {"from": ("v1_thesis", "random"), "seeds": [3, 4, 5], "label": "random, other seeds"}})
    rep = report.main([f"study={tiny_study}", f"study={other}", "--out", str(tmp_path / "r"), *REPS])
    names = {k: a["display"] for k, a in rep["learners"].items()}
    assert names == {"tiny:cmaes": "tiny: my CMA-ES", "other:cmaes": "other: my CMA-ES",  # one label: prefixed
                     "tiny:random": "my random search", "other:random": "random, other seeds"}  # distinct: kept
    assert rep["learners"]["other:cmaes"]["colour"] == style.PALETTE[2]  # after the first study's two
    assert len({a["colour"] for a in rep["learners"].values()}) == 4
    p = _run("-m", "benchmark.report", f"study={tiny_study}", f"study={other}", "--learners", "cmaes",
             "--out", tmp_path / "r2", *REPS)
    assert p.returncode == 2 and p.stderr.count("\n") == 1 and "--learners: ['cmaes'] not in the studies" in p.stderr
    assert "tiny:cmaes" in p.stderr


@pytest.mark.parametrize("n", [3, 4, 5])
def test_with_fewer_than_5_seeds_the_report_says_what_the_iqm_is(n, tmp_path):
    """rliable's IQM (scipy's trim_mean, int(0.25 n) cut from each end) is the plain mean for
    n <= 3 and the median for n = 4; the report says so in README.md and report.json, and not
    from 5 seeds on."""
    folder = make_study(tmp_path / "s", {
        "random": {"from": ("v1_thesis", "random"), "seeds": list(range(n)), "label": "random search"},
        "ereps": {"from": ("v1_thesis", "ereps"), "seeds": list(range(10)), "label": "eREPS"}})
    rep = report.main([f"study={folder}", "--out", str(tmp_path / "r"), *REPS])
    finals = np.asarray(rep["learners"]["random"]["final_mean_duration_per_seed"])
    iqm = rep["learners"]["random"]["iqm_final_mean_duration"]["point"]
    text = (tmp_path / "r" / "README.md").read_text()
    said = [w for w in rep["warnings"] if w.startswith("random search has")]
    assert not [w for w in rep["warnings"] if w.startswith("eREPS has")]  # 10 seeds: nothing to say
    if n == 3:
        assert iqm == pytest.approx(finals.mean())
        assert said == ["random search has 3 completed seeds: its IQM trims none of them (int(0.25 x 3) = 0 from each end), "
                        "so there the IQM is the plain mean"]
    elif n == 4:
        assert iqm == pytest.approx(np.median(finals)) and not np.isclose(finals.mean(), np.median(finals))
        assert said and "the mean of the middle two (the median)" in said[0]
    else:
        assert said == []
    for w in said:
        assert f"> **WARNING:** {w}." in text


def test_the_bootstrap_is_seeded():
    """rliable 1.2 draws from numpy's global generator: the report seeds it, and puts it back."""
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


# scores as the report's bootstrap hands them over: [seeds, 1] of final durations, rounded so that
# ties (and identical samples) occur as they do between learners that all reach the limit
def _scores(draw, n):
    return np.round(np.asarray(draw(hs.lists(hs.floats(0, 10), min_size=n, max_size=n))), 1)[:, None]


@settings(max_examples=200, deadline=None)
@given(hs.data())
def test_the_report_statistics_equal_rliables(data):
    """The report's numpy forms of rliable's statistics return the same floats as rliable's
    aggregate_iqm and probability_of_improvement (and scipy's trim_mean on curves), with ties,
    identical samples and 1 to 20 seeds."""
    from rliable import metrics

    n, m = data.draw(hs.integers(1, 20)), data.draw(hs.integers(1, 20))
    x = _scores(data.draw, n)
    y = x.copy() if data.draw(hs.booleans()) and n == m else _scores(data.draw, m)
    assert report.aggregate_iqm(x)[0] == metrics.aggregate_iqm(x)
    assert report.probability_of_improvement(x, y) == metrics.probability_of_improvement(x, y)
    curves = np.round(np.random.default_rng(n).uniform(0, 10, size=(n, 1, 7)), 1)
    assert (report.iqm_columns(curves) == trim_mean(curves.reshape(n, 7), 0.25, axis=0)).all()
    taus = np.linspace(0, 10, 11)
    assert (report.fraction_at_least(x, taus) == np.array([np.mean(x >= t - 1e-9) for t in taus])).all()


def test_wilson_interval():
    assert report.wilson(8, 10) == pytest.approx((0.4902, 0.9433), abs=1e-4)
    assert report.wilson(0, 10) == pytest.approx((0.0, 0.2775), abs=1e-4)
    assert report.wilson(10, 10)[1] == 1.0


def test_a_learner_with_one_seed_is_refused_or_drawn_with_a_warning(tmp_path):
    one = make_study(tmp_path / "one", {"cmaes": {"from": ("v1_thesis", "cmaes"), "seeds": [0, 1]},
                                        "random": {"from": ("v1_thesis", "random"), "seeds": [0]}})
    p = _run("-m", "benchmark.report", f"study={one}", "--out", tmp_path / "r1", *REPS)
    assert p.returncode == 2 and p.stderr.count("\n") == 1, p.stderr
    assert p.stderr.startswith("error: learner random has 1 completed seed") and "intervals need at least 2 seeds" in p.stderr
    assert "--allow-single-seed" in p.stderr and not (tmp_path / "r1").exists()

    rep = report.main([f"study={one}", "--out", str(tmp_path / "r2"), "--allow-single-seed", *REPS])
    assert rep["warnings"] and "learner random has 1 completed seed" in rep["warnings"][0]
    assert "> **WARNING:** learner random has 1 completed seed" in (tmp_path / "r2" / "README.md").read_text()
    assert "1 seed: no interval" in report.comparison_table(rep)
    assert all((tmp_path / "r2" / f).is_file() for f in report.FIGURES.values())
    iqm = rep["learners"]["random"]["iqm_final_mean_duration"]
    assert iqm["ci_low"] == iqm["point"] == iqm["ci_high"]  # what the warning says


def test_a_study_still_running_is_reported_with_a_warning(tmp_path):
    partial = make_study(tmp_path / "partial", {"cmaes": {"from": ("v1_thesis", "cmaes"), "seeds": [0, 1, 2, 3, 4]},
                                                "random": {"from": ("v1_thesis", "random"), "seeds": []}},
                         complete=False)
    rep = report.main([f"study={partial}", "--out", str(tmp_path / "r"), *REPS])
    assert set(rep["learners"]) == {"cmaes"}
    assert rep["warnings"] == [f"the study partial ({partial / 'study.json'}) is not complete (complete: false): "
                               "its runs so far; not started yet: random"]


def test_runs_from_two_cpu_kinds_are_reported_with_a_warning(tmp_path):
    """Runs reused from another CPU kind (the per-run files' machine.cpu) are said to be alike in
    distribution, not bit for bit."""
    def epyc(key, run):
        if key == "cmaes" and run["seed"] == 1:
            run["machine"] = {"cpu": "AMD EPYC"}

    mixed = make_study(tmp_path / "mixed", {"cmaes": {"from": ("v1_thesis", "cmaes"), "seeds": [0, 1, 2]},
                                            "random": {"from": ("v1_thesis", "random"), "seeds": [0, 1, 2]}},
                       edit=epyc)
    rep = report.main([f"study={mixed}", "--out", str(tmp_path / "r"), *REPS])
    [w] = [w for w in rep["warnings"] if "CPU kinds" in w]
    assert w.startswith("the runs come from 2 CPU kinds (5 runs on Intel(R) Xeon(R) Processor, 1 runs on AMD EPYC)")
    assert "not bit for bit" in w and "CPU kinds" in (tmp_path / "r" / "README.md").read_text()
    assert rep["learners"]["cmaes"]["cpu_kinds"] == {"AMD EPYC": 1, "Intel(R) Xeon(R) Processor": 2}
    assert "5 on Intel(R) Xeon(R) Processor, 1 on AMD EPYC" in (tmp_path / "r" / "README.md").read_text()


def test_mixed_physics_and_protocols_are_refused(tmp_path):
    def v0(key, run):  # a summary from before physics versions: v0
        if key == "random":
            run.pop("physics")

    old = make_study(tmp_path / "v0", {"cmaes": {"from": ("v1_thesis", "cmaes"), "seeds": [0, 1]},
                                       "random": {"from": ("v1_thesis", "random"), "seeds": [0, 1]}}, edit=v0)
    p = _run("-m", "benchmark.report", f"study={old}", "--out", tmp_path / "r", *REPS)
    assert p.returncode == 2 and p.stderr.count("\n") == 1, p.stderr
    assert p.stderr.startswith("error: the runs mix physics versions (v0: random; v1: cmaes)")
    assert "--allow-mixed-physics" in p.stderr

    # PPO (a step-based learner, its own budget) beside an episodic one: another protocol
    ppo = make_study(tmp_path / "ppo", {"cmaes": {"from": ("v1_thesis", "cmaes"), "seeds": [0, 1]},
                                        "ppo": {"from": ("v1_thesis", "ppo"), "seeds": [0, 1], "label": "PPO"}})
    p = _run("-m", "benchmark.report", f"study={ppo}", "--out", tmp_path / "r", *REPS)
    assert p.returncode == 2 and p.stderr.count("\n") == 1, p.stderr
    assert "the runs mix protocols" in p.stderr and "updates: 20 vs 15" in p.stderr
    assert "--allow-mixed-protocols" in p.stderr
    rep = report.main([f"study={ppo}", "--allow-mixed-protocols", "--out", str(tmp_path / "r2"), *REPS])
    assert rep["learners"]["ppo"]["kind"] == "stepwise" and rep["learners"]["ppo"]["display"] == "PPO"
    assert rep["sample_efficiency"]["rollouts"]["interpolated"]  # PPO's episodes per update vary
    assert [w for w in rep["warnings"] if w.startswith("the runs mix protocols")]


def test_inputs_that_are_not_studies_are_refused_on_one_line(tiny_study, tmp_path):
    p = _run("-m", "benchmark.report", "study=no_such_study", "--out", tmp_path / "r", *REPS)
    assert p.returncode == 2 and p.stderr.count("\n") == 1 and "no_such_study" in p.stderr, p.stderr
    p = _run("-m", "benchmark.report", tiny_study / "cmaes" / "seed0.json", "--out", tmp_path / "r", *REPS)
    assert p.returncode == 2 and p.stderr.count("\n") == 1 and "is not a study JSON" in p.stderr, p.stderr
    p = _run("-m", "benchmark.report", f"cmaes={tiny_study}", "--out", tmp_path / "r", *REPS)
    assert p.returncode == 2 and p.stderr.count("\n") == 1 and "give study=<name>" in p.stderr, p.stderr
    p = _run("-m", "benchmark.report", f"study={tiny_study}", f"study={tiny_study / 'study.json'}", "--out",
             tmp_path / "r", *REPS)
    assert p.returncode == 2 and "study 'tiny' is given twice" in p.stderr, p.stderr


def test_the_readme_block_is_generated_and_its_rewrite_idempotent(tiny_study, tmp_path):
    readme = tmp_path / "README.md"
    readme.write_text(f"# title\n\nbefore\n\n{report.BEGIN}\nhand-typed, stale\n{report.END}\n\nafter\n")
    args = [f"study={tiny_study}", "--out", str(tmp_path / "r"), "--readme", str(readme), *REPS]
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
    p = _run("-m", "benchmark.report", f"study={tiny_study}", "--out", tmp_path / "r3", "--readme", readme, *REPS)
    assert p.returncode == 2 and "needs exactly one <!-- report:begin --> ... <!-- report:end --> block" in p.stderr
    p = _run("-m", "benchmark.report", f"study={tiny_study}", "--out", tmp_path / "r3", "--readme", readme,
             "--readme-block", "long", *REPS)
    assert p.returncode == 2 and "needs exactly one <!-- report:long:begin --> ... <!-- report:long:end -->" in p.stderr
    p = _run("-m", "benchmark.report", f"study={tiny_study}", "--out", tmp_path / "r3", "--readme-block", "Bad Name",
             *REPS)
    assert p.returncode == 2 and "--readme-block" in p.stderr


COMMITTED = {  # the committed reports: folder, README block, the study's learners it covers
    "v1_thesis": ("results/studies/v1_thesis/report", "v1", None),
    "v1_2500": ("results/studies/v1_2500/report", "budget2500", None),
    "v1_fig6_1": ("results/studies/v1_fig6_1/report_n25", False, ["robust_n25", "lab_n25"]),
    "v2_thesis": ("results/studies/v2_thesis/report", "v2", None),
    "v3_thesis": ("results/studies/v3_thesis/report", None, None),
    "v3_learners": ("results/studies/v3_learners/report", None, None),
}


@pytest.mark.parametrize("name", sorted(COMMITTED))
def test_the_committed_reports_are_of_their_study_folders(name):
    """Each committed report was made from its study folder: it names every learner of the study
    that has a run (of a study in progress, those), each labelled as the config labels it, with
    the study's seeds and final durations; its README.md renders from its report.json."""
    folder, _, only = COMMITTED[name]
    rep = json.loads((REPO / folder / "report.json").read_text())
    data, runs = st.read_study(name)
    assert rep["inputs"] == [f"study={name}"] and f" --out {folder}" in rep["command"]
    assert sorted(rep["learners"]) == sorted(only or [k for k, v in data["learners"].items() if v.get("seeds")])
    for k, a in rep["learners"].items():
        assert a["display"] == data["learners"][k]["label"] and a["seeds"] == data["learners"][k]["seeds"]
        assert a["final_mean_duration_per_seed"] == [r["final_mean_duration"] for _, r in runs[k]]
    assert report.comparison_table(rep) in (REPO / folder / "README.md").read_text()
    for f in rep["figures"].values():
        assert (REPO / folder / f).is_file()


README_TABLES = {"v3_thesis": "README.md", "v2_thesis": "results/README.md", "v1_thesis": "results/README.md",
                 "v1_2500": "results/README.md"}  # where each report's table is


@pytest.mark.parametrize("name", sorted(README_TABLES))
def test_the_repository_readme_tables_are_the_committed_reports(name):
    """The READMEs' comparison blocks (README.md's, results/README.md's) are what the committed
    reports render, not typed."""
    folder, block, _ = COMMITTED[name]
    rep = json.loads((REPO / folder / "report.json").read_text())
    begin, end = report.markers(block)
    readme = README_TABLES[name]
    body = (REPO / readme).read_text()
    assert body.count(begin) == 1 and body.count(end) == 1, f"{readme} has no one {begin} block"
    text = body.split(begin, 1)[1].split(end, 1)[0]
    assert f"--out {folder}" in text, f"{readme}'s {begin} block is not generated from {folder}"
    assert text.strip() == report.readme_block(rep).strip()


def test_a_learner_far_longer_than_the_rest_is_cut_off_the_sample_efficiency_axis():
    """PPO's 2600 episodes beside eight episodic learners' 500 rollouts: the axis ends at 500 and
    PPO's label says it runs on; learners of similar budgets, or one alone, keep the whole axis."""
    eps = {f"e{i}": 500.0 for i in range(8)}
    assert report.x_cut({**eps, "ppo": 2600.0}) == (500.0, {"ppo"})
    assert report.x_cut({"a": 500.0, "b": 700.0}) == (None, set())
    assert report.x_cut({"ppo": 2600.0}) == (None, set())
    assert report.x_cut({}) == (None, set())
    assert report.x_cut({"a": 500.0, "b": 2500.0, "c": 2500.0})[0] is None  # the median is the long budget
