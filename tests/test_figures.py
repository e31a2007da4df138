"""benchmark.figures draws the thesis figures from real (tiny) runs and says what it plotted."""

import json

import imageio.v2 as imageio
import pytest

from benchmark import figures, study

TINY = ["updates=2", "eval_rollouts=1", "env.time_limit=0.6", "env.num_threads=1", "progress=false"]


def _png(path):
    img = imageio.imread(path)
    assert img.ndim == 3 and img.shape[0] > 200 and img.shape[1] > 200
    assert img.std() > 5  # not a blank canvas


def test_fig6_1_and_6_2_from_a_study_and_its_runs(tmp_path):
    outs = []
    for n in (6, 4):
        out = tmp_path / f"n{n}.json"
        study.main(["--algos", "random", "--seeds", "0-1", "--out", str(out), "--runs-dir", str(tmp_path / f"runs{n}"),
                    "--", f"rollouts_per_update={n}", *TINY])
        outs.append(out)
    r = figures.main(["fig6_1", "--studies", *map(str, outs), "--algo", "random", "--out", str(tmp_path / "f1.png")])
    _png(tmp_path / "f1.png")
    side = json.loads((tmp_path / "f1.json").read_text())
    assert [g["rollouts_per_update"] for g in side["groups"]] == [4, 6]  # sorted by N
    assert all(g["n_seeds"] == 2 and len(g["final_mean_durations"]) == 2 for g in side["groups"])
    assert all(0 < d <= 0.6 for g in side["groups"] for d in g["final_mean_durations"])
    assert side["command"].startswith("python -m benchmark.figures fig6_1") and r["figure"] == "fig6_1"
    for g in side["groups"]:
        assert g["physics"] == "v1" and g["complete"] is True
        lo, hi = g["success_share_wilson95"]
        assert lo <= g["success_share"] <= hi and (lo, hi) == figures.wilson_interval(g["seeds_at_limit"], 2)

    figures.main(["curves", "--study", str(outs[0]), "--out", str(tmp_path / "c.png")])
    _png(tmp_path / "c.png")
    line = json.loads((tmp_path / "c.json").read_text())["lines"][0]
    assert line["algo"] == "random" and line["n_seeds"] == 2 and line["rollouts"] == [0, 6, 12]
    per_run = [json.loads((tmp_path / "n6" / "random" / f"seed{k}.json").read_text()) for k in (0, 1)]
    med = [sorted(r["mean_policy_duration_per_update"][u] for r in per_run) for u in range(3)]
    assert line["median"] == pytest.approx([(a + b) / 2 for a, b in med])
    (tmp_path / "n6" / "random" / "seed1.json").unlink()
    with pytest.raises(SystemExit, match="seed1.json does not exist"):
        figures.main(["curves", "--study", str(outs[0]), "--out", str(tmp_path / "c2.png")])

    run = tmp_path / "runs4" / "random" / "seed0"
    figures.main(["fig6_2", "--run", str(run), "--out", str(tmp_path / "f2.png")])
    _png(tmp_path / "f2.png")
    panel = json.loads((tmp_path / "f2.json").read_text())["panels"][0]
    assert panel["updates"] == [1, 2] and panel["rollouts_per_update"] == 4
    lines = [json.loads(x) for x in (run / "rollouts.jsonl").read_text().splitlines()]
    assert panel["mean_duration_per_update"][0] == pytest.approx(
        sum(x["duration"] for x in lines if x["update"] == 1) / 4)


def test_wilson_interval_known_values():
    assert figures.wilson_interval(5, 10) == pytest.approx((0.2366, 0.7634), abs=1e-4)
    assert figures.wilson_interval(0, 60) == pytest.approx((0.0, 0.0602), abs=1e-4)
    assert figures.wilson_interval(60, 60)[1] == 1.0


def test_fig6_1_draws_variants_side_by_side_and_refuses_mixed_physics(tmp_path):
    def fake(name, variant, n, durations, physics="v1"):
        out = tmp_path / f"{name}.json"
        seeds = list(range(len(durations)))
        out.write_text(json.dumps({"protocol": {"time_limit": 10.0, "rollouts_per_update": n, "updates": 20},
                                   "algos": {"ereps": {"config": {"variant": variant}, "seeds": seeds,
                                                       "n_seeds": len(seeds), "final_mean_duration_per_seed": durations,
                                                       "final_success_fraction": sum(d == 10.0 for d in durations)
                                                       / len(durations)}}}))
        for s_ in seeds:
            run = tmp_path / name / "ereps" / f"seed{s_}.json"
            run.parent.mkdir(parents=True, exist_ok=True)
            run.write_text(json.dumps({"physics": physics}))
        return str(out)

    studies = [fake("r10", "robust", 10, [10.0, 3.0]), fake("l10", "lab", 10, [2.0, 2.5]),
               fake("r25", "robust", 25, [10.0, 10.0])]
    r = figures.main(["fig6_1", "--studies", *studies, "--out", str(tmp_path / "f.png")])
    _png(tmp_path / "f.png")
    assert r["variants"] == ["robust", "lab"] and r["physics"] == "v1"
    cells = {(g["variant"], g["rollouts_per_update"]): g["seeds_at_limit"] for g in r["groups"]}
    assert cells == {("robust", 10): 1, ("lab", 10): 0, ("robust", 25): 2}
    with pytest.raises(SystemExit, match=r"different physics versions \['v0', 'v1'\]"):
        figures.main(["fig6_1", "--studies", *studies, fake("old", "robust", 50, [1.0], physics="v0"),
                      "--out", str(tmp_path / "g.png")])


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


@pytest.mark.parametrize("name,args", [
    ("curves", ["--study", "results/train/study.json"]),
    ("fig6_1", ["--studies", "results/train/fig6_1/n10.json", "results/train/fig6_1/n25.json",
                "results/train/fig6_1/n50.json"]),
])
def test_committed_figures_are_redrawn_from_the_committed_results(name, args, tmp_path, monkeypatch):
    """The readers of results/ still read the files committed before the one summary schema:
    the plotted numbers equal the committed figure JSON's."""
    from pathlib import Path

    repo = Path(__file__).resolve().parents[1]
    monkeypatch.chdir(repo)
    figure = "curves" if name.startswith("curves") else name
    new = figures.main([figure, *args, "--out", str(tmp_path / "f.png")])
    old = json.loads((repo / "results" / "figures" / f"{name}.json").read_text())
    key = "lines" if figure == "curves" else "groups"
    new = json.loads(json.dumps(new[key]))
    assert [{k: n[k] for k in o} for n, o in zip(new, old[key])] == old[key]  # (new keys added since)
    if figure == "fig6_1":
        assert {n["physics"] for n in new} == {"v0"}  # committed before v1: legacy files are v0
