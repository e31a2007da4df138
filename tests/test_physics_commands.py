"""benchmark.analysis's convergence, calibrate and robustness through their command lines."""

import json
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]


def _run(args, cwd=ROOT, ok=True):
    p = subprocess.run([sys.executable, "-m", *args], cwd=cwd, capture_output=True, text=True, timeout=600)
    if ok:
        assert p.returncode == 0, p.stderr[-3000:]
    return p


def test_convergence_writes_cells_and_verdicts_and_resumes(tmp_path):
    out = tmp_path / "conv.json"
    args = ["benchmark.analysis.convergence", "rollouts=3", "duration=0.3", "steps=[[0.002,1],[0.001,2]]",
            "integrators=[Euler]", "only=[v0]", "policies=[expert_init]", f"out={out}",
            f"figure={tmp_path / 'conv.png'}", f"hydra.run.dir={tmp_path}"]
    first = _run(args)
    data = json.loads(out.read_text())
    cells = data["cells"]
    assert set(cells) == {"v0|Euler|0.002|1|expert_init", "v0|Euler|0.001|2|expert_init"}
    c = cells["v0|Euler|0.002|1|expert_init"]
    assert len(c["durations"]) == 3 and c["ci_duration"][0] <= c["mean_duration"] <= c["ci_duration"][1]
    assert data["verdicts"]["v0|Euler|0.002|1"]["converged"] in (True, False)
    assert (tmp_path / "conv.png").stat().st_size > 0
    assert "dt=2 ms" in first.stdout
    second = _run(args)  # every cell is there: nothing is simulated again
    assert "dt=2 ms" not in second.stdout
    assert json.loads(out.read_text())["cells"] == cells


def test_convergence_takes_the_controller_as_a_family_axis_and_names_the_chosen_step(tmp_path):
    from benchmark.analysis.convergence import chosen_steps

    out = tmp_path / "conv.json"
    _run(["benchmark.analysis.convergence", "rollouts=2", "duration=0.2", "steps=[[0.001,2],[0.0005,4]]",
          "integrators=[Euler]", "+families.hold={physics_version: v1, controller: {loop: torque_hold}}",
          "only=[hold]", "policies=[expert_init]", f"out={out}", "figure=null", f"hydra.run.dir={tmp_path}"])
    data = json.loads(out.read_text())
    assert data["cells"]["hold|Euler|0.001|2|expert_init"]["controller"] == "torque_hold"
    assert "hold|Euler" in data["chosen_step"]
    steps = [(0.001, 2), (0.0005, 4), (0.00025, 8), (0.000125, 16)]

    def verd(*flags):
        return {f"f|Euler|{dt:g}|{sub}": {"converged": v} for (dt, sub), v in zip(steps, flags)}

    assert chosen_steps(verd(False, True, True), ["f"], ["Euler"], steps) == {"f|Euler": [0.0005, 4]}
    assert chosen_steps(verd(True, True, False), ["f"], ["Euler"], steps) == {"f|Euler": [0.001, 2]}
    assert chosen_steps(verd(True, False, True), ["f"], ["Euler"], steps) == {"f|Euler": None}

    from benchmark.analysis.convergence import family_agreement

    def cell(mean):
        return {"ci_duration": (mean - 0.1, mean + 0.1), "ci_catches": (mean, mean + 0.5)}

    cells = {"ref|Euler|0.0005|4|p": cell(5.0), "same|Euler|0.0005|4|p": cell(5.1), "other|Euler|0.0005|4|p": cell(3.0)}
    agree = family_agreement(cells, ["ref", "same", "other"], ["Euler"], [(0.0005, 4)], ["p"])
    assert agree["ref~same|Euler|0.0005|4"]["agree"] and not agree["ref~other|Euler|0.0005|4"]["agree"]


def test_calibrate_scores_a_candidate(tmp_path):
    out = tmp_path / "cal.json"
    _run(["benchmark.analysis.calibrate", "rollouts=3", "duration=1.0", "acc_seconds=0.5",
          "axes=[{field: contact.solref, values: [[0.01, 1.0]]}, {field: task.release.time, values: [-0.17]}]", f"out={out}",
          f"hydra.run.dir={tmp_path}"])
    data = json.loads(out.read_text())
    (cand,) = data["candidates"]
    s = cand["scores"]
    assert cand["model"]["ball"]["solref"] == [0.01, 1.0] == cand["model"]["floor"]["solref"]
    assert set(s["pass"]) == {"a", "b", "c", "d"} and s["passes"] == all(s["pass"].values())
    assert 0 <= s["b_floor_rebound_m"] < 1.0 and s["c_hold_time_s"] == pytest.approx(0.95 / 2 - 0.095, abs=0.05)


def test_robustness_reports_kept_fractions(tmp_path):
    out = tmp_path / "rob.json"
    _run(["benchmark.analysis.robustness", "physics=v0", "rollouts=2", "duration=0.5", "shifts=[-0.05,0.05]",
          "parameters=[ball.mass,controller.kp]", f"out={out}", f"hydra.run.dir={tmp_path}"])
    data = json.loads(out.read_text())
    assert data["physics"] == "v0" and set(data["shifts"]) == {"ball.mass", "controller.kp"}
    assert all(r["kept"] == pytest.approx(r["mean_duration"] / data["nominal_mean_duration"])
               for rows in data["shifts"].values() for r in rows)
    assert out.with_suffix(".png").stat().st_size > 0


def test_a_shift_below_the_contact_limit_is_refused_before_simulating(tmp_path):
    p = _run(["benchmark.analysis.robustness", "physics=v0", "rollouts=2", "duration=0.5", "shifts=[-0.05]",
              "parameters=[contact.timeconst]", f"out={tmp_path / 'r.json'}", f"hydra.run.dir={tmp_path}"], ok=False)
    assert p.returncode != 0 and "ball.solref[0]" in p.stderr and not (tmp_path / "r.json").exists()


def test_physics_fields_from_the_command_line(tmp_path):
    """env.model.* reaches the env (the summary names the physics), a bad value is refused before
    any rollout naming the field, a typo fails at compose."""
    base = ["benchmark.train", "algo=ereps", "updates=1", "rollouts_per_update=4", "eval_rollouts=2",
            "env.time_limit=0.5", "env.num_threads=1", "progress=false"]
    _run([*base, "env.model.ball.mass=0.057", f"hydra.run.dir={tmp_path / 'a'}"])
    assert json.loads((tmp_path / "a" / "summary.json").read_text())["physics"] == "v3+custom"
    _run([*base, "env.physics=v0", f"hydra.run.dir={tmp_path / 'v0'}"])
    assert json.loads((tmp_path / "v0" / "summary.json").read_text())["physics"] == "v0"
    bad = _run([*base, "env.model.ball.mass=-0.05", f"hydra.run.dir={tmp_path / 'b'}"], ok=False)
    assert bad.returncode != 0 and "ball.mass" in bad.stderr
    rollouts = tmp_path / "b" / "rollouts.jsonl"
    assert not rollouts.exists() or rollouts.read_text() == ""
    typo = _run([*base, "env.model.ball.mas=0.05", f"hydra.run.dir={tmp_path / 'c'}"], ok=False)
    assert typo.returncode != 0 and "mas" in typo.stderr


def test_convergence_imports_cells_of_side_by_side_runs(tmp_path):
    from benchmark.analysis.convergence import import_cells

    def cell(fam, pol, dt, sub, **extra):
        return {"family": fam, "policy": pol, "timestep": dt, "substeps": sub, **extra}

    a, b, out = tmp_path / "a.json", tmp_path / "b.json", tmp_path / "out.json"
    a.write_text(json.dumps({"cells": {"v1|Euler|0.001|2|p": cell("v1", "p", 0.001, 2),
                                       "v1|Euler|0.002|1|p": cell("v1", "p", 0.002, 1),
                                       "v1|Euler|0.001|2|q": cell("v1", "q", 0.001, 2)},
                             "family_overrides": {"v1": {"physics_version": "v1"}}}))
    b.write_text(json.dumps({"cells": {"h|Euler|0.001|2|p": cell("h", "p", 0.001, 2, controller="torque_hold")}}))
    out.write_text(json.dumps({"cells": {"h|Euler|0.001|2|p": cell("h", "p", 0.001, 2, controller="x")}}))
    assert import_cells(out, [a, b], policies=["p"], steps=[[0.001, 2]]) == 1
    data = json.loads(out.read_text())
    assert set(data["cells"]) == {"v1|Euler|0.001|2|p", "h|Euler|0.001|2|p"}
    assert data["cells"]["v1|Euler|0.001|2|p"]["controller"] == "pd_in_step"
    assert data["cells"]["h|Euler|0.001|2|p"]["controller"] == "x"  # cells already there are kept
    assert data["imported_from"] == [str(a), str(b)] and data["family_overrides"]["v1"] == {"physics_version": "v1"}
