"""benchmark.figures draws the thesis figures from study folders (made by hand from committed
per-run files, so that no training runs here) and run directories, and says what it plotted."""

import json
import subprocess
import sys
from pathlib import Path

import imageio.v2 as imageio
import pytest
from test_report import make_study

from benchmark import figures, style

REPO = Path(__file__).resolve().parents[1]
FIG6_1 = {f"{v}_n{n}": {"from": ("v1_fig6_1", f"{v}_n{n}"), "seeds": [0, 1, 2], "label": f"{v} at N={n}"}
          for v in ("robust", "lab") for n in (10, 25, 50)}


def _png(path):
    img = imageio.imread(path)
    assert img.ndim == 3 and img.shape[0] > 200 and img.shape[1] > 200
    assert img.std() > 5  # not a blank canvas


def test_fig6_1_of_a_study_through_the_command_line(tmp_path):
    folder = make_study(tmp_path / "fig", FIG6_1)
    p = subprocess.run([sys.executable, "-m", "benchmark.figures", "fig6_1", f"study={folder}",
                        "--out", str(tmp_path / "f1.png")], cwd=REPO, capture_output=True, text=True, timeout=300)
    assert p.returncode == 0, p.stderr[-3000:]
    _png(tmp_path / "f1.png")
    side = json.loads((tmp_path / "f1.json").read_text())
    assert side["command"] == f"python -m benchmark.figures fig6_1 study={folder} --out {tmp_path / 'f1.png'}"
    assert [(g["rollouts_per_update"], g["variant"]) for g in side["groups"]] == [
        (10, "lab"), (10, "robust"), (25, "lab"), (25, "robust"), (50, "lab"), (50, "robust")]  # sorted by N
    assert side["variants"] == ["robust", "lab"] and side["physics"] == "v1"
    for g in side["groups"]:
        key = g["learner"]
        assert g["label"] == FIG6_1[key]["label"]  # the study config's label
        assert g["colour"] == style.colour(list(FIG6_1).index(key))  # its place in the config
        runs = [json.loads((folder / key / f"seed{s}.json").read_text()) for s in (0, 1, 2)]
        assert g["final_mean_durations"] == [r["final_mean_duration"] for r in runs]
        assert g["seeds_at_limit"] == sum(r["final_success"] for r in runs) and g["n_seeds"] == 3
        lo, hi = g["success_share_wilson95"]
        assert lo <= g["success_share"] <= hi and (lo, hi) == figures.wilson_interval(g["seeds_at_limit"], 3)
        assert g["complete"] is True


def test_curves_name_and_colour_learners_as_the_report_does(tmp_path):
    folder = make_study(tmp_path / "s", {
        "cmaes": {"from": ("v1_thesis", "cmaes"), "seeds": [0, 1, 2], "label": "CMA-ES, mine"},
        "ppo": {"from": ("v1_thesis", "ppo"), "seeds": [0, 1], "label": "PPO"},
        "random": {"from": ("v1_thesis", "random"), "seeds": [0, 1], "label": "random search"}})
    r = figures.main(["curves", f"study={folder}", "--out", str(tmp_path / "c.png")])
    _png(tmp_path / "c.png")
    lines = {ln["learner"]: ln for ln in r["lines"]}
    assert set(lines) == {"cmaes", "random"}
    assert r["skipped"] == [{"learner": "ppo", "why": "its seeds were evaluated at different rollout counts "
                                                      "(a step-based learner's episodes per update vary)"}]
    assert lines["cmaes"]["label"] == "CMA-ES, mine" and lines["random"]["colour"] == style.PALETTE[2]
    runs = [json.loads((folder / "cmaes" / f"seed{k}.json").read_text()) for k in (0, 1, 2)]
    assert lines["cmaes"]["rollouts"] == list(range(0, 501, 25)) and lines["cmaes"]["n_seeds"] == 3
    med = [sorted(x["mean_policy_duration_per_update"][u] for x in runs)[1] for u in range(21)]
    assert lines["cmaes"]["median"] == pytest.approx(med)
    one = figures.main(["curves", f"study={folder}", "--learners", "random", "--out", str(tmp_path / "c1.png")])
    assert [ln["colour"] for ln in one["lines"]] == [style.PALETTE[2]]  # the same colour in every figure


def test_fig6_1_refuses_mixed_physics_and_two_learners_of_one_cell(tmp_path):
    def v0(key, run):
        if key == "lab_n10":
            run.pop("physics")

    folder = make_study(tmp_path / "mixed", {k: FIG6_1[k] for k in ("robust_n10", "lab_n10")}, edit=v0)
    p = subprocess.run([sys.executable, "-m", "benchmark.figures", "fig6_1", f"study={folder}", "--out",
                        str(tmp_path / "g.png")], cwd=REPO, capture_output=True, text=True, timeout=300)
    assert p.returncode == 2 and p.stderr.count("\n") == 1, p.stderr
    assert "different physics versions ['v0', 'v1']" in p.stderr
    twice = make_study(tmp_path / "twice", {"a": FIG6_1["robust_n10"], "b": FIG6_1["robust_n10"]})
    with pytest.raises(SystemExit):
        figures.main(["fig6_1", f"study={twice}", "--out", str(tmp_path / "h.png")])
    r = figures.main(["fig6_1", f"study={twice}", "--learners", "b", "--out", str(tmp_path / "h.png")])
    assert [g["learner"] for g in r["groups"]] == ["b"] and r["groups"][0]["colour"] == style.PALETTE[1]


def test_fig6_2_from_a_run_directory(tmp_path):
    run = tmp_path / "run"
    run.mkdir()
    recs = [{"update": u, "index": i, "duration": 0.1 * u + 0.01 * i} for u in (1, 2) for i in range(4)]
    (run / "rollouts.jsonl").write_text("".join(json.dumps(x) + "\n" for x in recs))
    (run / "summary.json").write_text(json.dumps({"algo": "random", "seed": 0, "time_limit": 1.0}))
    figures.main(["fig6_2", "--run", str(run), "--out", str(tmp_path / "f2.png")])
    _png(tmp_path / "f2.png")
    panel = json.loads((tmp_path / "f2.json").read_text())["panels"][0]
    assert panel["updates"] == [1, 2] and panel["rollouts_per_update"] == 4
    assert panel["mean_duration_per_update"][0] == pytest.approx(sum(x["duration"] for x in recs[:4]) / 4)


def test_wilson_interval_known_values():
    assert figures.wilson_interval(5, 10) == pytest.approx((0.2366, 0.7634), abs=1e-4)
    assert figures.wilson_interval(0, 60) == pytest.approx((0.0, 0.0602), abs=1e-4)
    assert figures.wilson_interval(60, 60)[1] == 1.0


def test_fig6_3_and_clear_errors(tmp_path):
    a, b = tmp_path / "a.json", tmp_path / "b.json"
    a.write_text(json.dumps({"policy": "hand_tuned", "durations": [10.0, 120.0, 30.0], "duration_limit": 120.0}))
    b.write_text(json.dumps({"policy": "learned", "durations": [120.0, 120.0, 95.0], "duration_limit": 120.0}))
    figures.main(["fig6_3", "--evals", str(a), str(b), "--out", str(tmp_path / "f3.png")])
    _png(tmp_path / "f3.png")
    items = json.loads((tmp_path / "f3.json").read_text())["items"]
    assert [i["label"] for i in items] == ["hand_tuned", "learned"]
    assert items[0]["mean"] == pytest.approx(160 / 3) and items[1]["over_90s"] == 3 and items[0]["over_90s"] == 1
    with pytest.raises(SystemExit, match="--labels: give one label per --evals file"):
        figures.main(["fig6_3", "--evals", str(a), str(b), "--labels", "x", "--out", str(tmp_path / "x.png")])
    with pytest.raises(SystemExit, match="--evals: .*nope.json does not exist"):
        figures.main(["fig6_3", "--evals", str(tmp_path / "nope.json"), "--out", str(tmp_path / "x.png")])
    with pytest.raises(SystemExit, match="--run: .*rollouts.jsonl does not exist"):
        figures.main(["fig6_2", "--run", str(tmp_path), "--out", str(tmp_path / "x.png")])
    with pytest.raises(SystemExit, match="--out must end in .png"):
        figures.main(["fig6_3", "--evals", str(a), "--out", str(tmp_path / "x.jpg")])
    with pytest.raises(SystemExit):
        figures.main(["curves", "study=no_such_study", "--out", str(tmp_path / "x.png")])


@pytest.mark.parametrize("name", ["v1/fig6_1", "fig6_1", "curves", "curves_2500"])
def test_the_committed_figures_are_drawn_from_their_studies(name, tmp_path, monkeypatch):
    """results/figures/<name>.json is what its command draws from the study folders now."""
    import shlex

    monkeypatch.chdir(REPO)
    old = json.loads((REPO / "results/figures" / f"{name}.json").read_text())
    args = shlex.split(old["command"])[3:]
    assert any(a.startswith("study=") for a in args) and args[args.index("--out") + 1] == f"results/figures/{name}.png"
    args[args.index("--out") + 1] = str(tmp_path / "f.png")
    new = figures.main(args)
    key = "groups" if old["figure"] == "fig6_1" else "lines"
    assert json.loads(json.dumps(new[key])) == old[key]
    if name == "v1/fig6_1":
        assert [g["n_seeds"] for g in new["groups"]] == [60] * 6
