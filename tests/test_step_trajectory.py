"""benchmark.analysis.step_trajectory: a noise-free rollout against the physics step and integrator."""

import json
import subprocess
import sys
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]


def _run(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "benchmark.analysis.step_trajectory", *args], cwd=REPO,
                          capture_output=True, text=True, timeout=300)


def test_command_line_writes_cells_pairs_and_orders(tmp_path):
    out = tmp_path / "st.json"
    p = _run("--policy", "hand_tuned@v2", "--duration", "0.1", "--cells", "Euler:0.002:1", "Euler:0.001:2",
             "Euler:0.0005:4", "implicitfast:0.002:1", "--reference", "Euler:0.0005:4", "--out", str(out))
    assert p.returncode == 0, p.stderr[-2000:]
    r = json.loads(out.read_text())
    assert r["command"].startswith("python -m benchmark.analysis.step_trajectory --policy hand_tuned@v2")
    assert r["physics"] == "v3" and r["control_tick"] == 0.002 and len(r["theta"]) == 21 and "machine" in r
    assert r["windows"] == [0.05, 0.1] and r["reference"] == "Euler|0.0005|4"
    cells = {c["key"]: c for c in r["cells"]}
    assert list(cells) == ["Euler|0.002|1", "Euler|0.001|2", "Euler|0.0005|4", "implicitfast|0.002|1"]
    for c in cells.values():
        assert c["juggling_duration"] == 0.1 and c["physics_steps"] == round(0.1 / c["timestep"])
        assert set(c["vs_reference"]) == {"arm_rad", "ball_m"} and set(c["vs_reference"]["arm_rad"]) == {"0.05", "0.1"}
    # the reference compared with itself: 0 in every window; another step: a positive difference
    ref = cells["Euler|0.0005|4"]["vs_reference"]
    assert all(v == 0.0 for qty in ref.values() for v in qty.values())
    assert all(v > 0 for qty in cells["Euler|0.002|1"]["vs_reference"].values() for v in qty.values())
    pairs = {(p["coarse"], p["fine"]): p for p in r["pairs"]}
    assert set(pairs) == {("Euler|0.002|1", "Euler|0.001|2"), ("Euler|0.001|2", "Euler|0.0005|4")}
    assert all(pairs[k]["step_ratio"] == 2.0 and pairs[k]["arm_rad"]["0.05"] > 0 for k in pairs)
    # the finer pair of a chain is the finer cell's difference to the reference (it is the reference's pair)
    assert pairs[("Euler|0.001|2", "Euler|0.0005|4")]["arm_rad"] == cells["Euler|0.001|2"]["vs_reference"]["arm_rad"]
    from_pairs = [o for o in r["orders"] if o["from"] == "pairs"]
    assert len(from_pairs) == 1 and from_pairs[0]["cells"] == ["Euler|0.002|1", "Euler|0.001|2", "Euler|0.0005|4"]
    assert from_pairs[0]["arm_rad"]["0.05"] > 0  # the differences shrink with the step


def test_bad_cells_fail_on_one_line_before_any_simulation(tmp_path):
    out = tmp_path / "st.json"
    p = _run("--cells", "Euler:0.0005:3", "--out", str(out))
    assert p.returncode == 2 and not out.exists()
    assert p.stderr.strip().splitlines() == [
        "error: --cells 'Euler:0.0005:3': timestep x substeps must be the 2 ms control tick "
        "(got 1.5 ms; e.g. Euler:0.0005:4)"]
    p = _run("--cells", "Verlet:0.002:1", "--duration", "0", "--out", str(out))
    assert p.returncode == 2 and len(p.stderr.strip().splitlines()) == 1 and "--duration must be in" in p.stderr
    p = _run("--cells", "Verlet:0.002:1", "--out", str(out))
    assert p.returncode == 2 and "the integrator must be one of" in p.stderr


def test_default_cells_are_euler_halvings_against_euler_at_a_32nd_of_the_tick(tmp_path):
    out = tmp_path / "st.json"
    p = _run("--duration", "0.01", "--out", str(out))
    assert p.returncode == 0, p.stderr[-2000:]
    r = json.loads(out.read_text())
    assert r["reference"] == "Euler|6.25e-05|32" and r["windows"] == [0.01]
    assert [c["key"] for c in r["cells"]] == ["Euler|0.0005|4", "Euler|0.00025|8", "Euler|0.000125|16",
                                               "Euler|6.25e-05|32"]
    assert [(p["coarse"], p["fine"]) for p in r["pairs"]] == [
        ("Euler|0.0005|4", "Euler|0.00025|8"), ("Euler|0.00025|8", "Euler|0.000125|16"),
        ("Euler|0.000125|16", "Euler|6.25e-05|32")]
    # Euler's first order: each halving of the step halves the successive differences
    for o in (o for o in r["orders"] if o["from"] == "pairs"):
        assert abs(o["arm_rad"]["0.01"] - 1.0) < 0.1, o


def test_rk4_cells_run_under_the_hold_and_with_the_pd_in_the_step(tmp_path):
    out = tmp_path / "st.json"
    p = _run("--duration", "0.01", "--cells", "RK4:0.002:1", "RK4:0.001:2", "--out", str(out))
    assert p.returncode == 0, p.stderr[-2000:]
    r = json.loads(out.read_text())
    assert r["physics"] == "v3" and [c["key"] for c in r["cells"]] == ["RK4|0.002|1", "RK4|0.001|2"]
    p = _run("--physics", "v1", "--policy", "hand_tuned@v1", "--duration", "0.01", "--cells", "RK4:0.002:1",
             "RK4:0.001:2", "--out", str(out))
    assert p.returncode == 0, p.stderr[-2000:]
    r = json.loads(out.read_text())
    assert r["physics"] == "v1" and r["reference"] == "RK4|0.001|2"
    assert [c["key"] for c in r["cells"]] == ["RK4|0.002|1", "RK4|0.001|2"]
