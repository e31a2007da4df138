"""benchmark.robustness_report: robustness per training condition, from study files and robustness JSONs."""

import json
import subprocess
import sys
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]


def _rob(nominal: float, kept: dict[str, tuple[float, float]]) -> dict:
    shifts = {p: [{"shift": -0.05, "kept": a, "mean_duration": a * nominal},
                  {"shift": 0.05, "kept": b, "mean_duration": b * nominal}] for p, (a, b) in kept.items()}
    return {"nominal_mean_duration": nominal, "shifts": shifts, "rollouts": 10, "physics": "v1",
            "worst_kept": min(min(v) for v in kept.values())}


def test_report_over_a_study_and_a_directory_through_the_command_line(tmp_path):
    # condition 1: a study JSON whose per-run files carry train's robustness
    (tmp_path / "small.json").write_text(json.dumps({"algos": {"cmaes": {}}}))
    runs = tmp_path / "small" / "cmaes"
    runs.mkdir(parents=True)
    for s, (nom, kp) in enumerate([(10.0, (0.4, 0.9)), (10.0, (0.8, 0.9)), (2.0, (1.0, 1.0))]):
        (runs / f"seed{s}.json").write_text(json.dumps({"final_success": nom == 10.0, "final_mean_duration": nom,
                                                        "robustness": _rob(nom, {"controller.kp": kp})}))
    # condition 2: a directory of benchmark.robustness files
    nom_dir = tmp_path / "nominal"
    nom_dir.mkdir()
    for s, kp in enumerate([(0.6, 0.7), (0.3, 0.2)]):
        (nom_dir / f"seed{s}.json").write_text(json.dumps(_rob(10.0, {"controller.kp": kp})))
    out = tmp_path / "report.json"
    p = subprocess.run([sys.executable, "-m", "benchmark.robustness_report", f"randomised={tmp_path / 'small.json'}",
                        f"nominal={nom_dir}", "--out", str(out)], cwd=REPO, capture_output=True, text=True, timeout=120)
    assert p.returncode == 0, p.stderr
    rep = json.loads(out.read_text())
    c = rep["conditions"]
    assert c["randomised"]["policies"] == 3 and c["randomised"]["policies_keeping_threshold"] == 2
    juggling = c["randomised, nominal >= 9 s"]
    assert juggling["policies"] == 2 and juggling["policies_keeping_threshold"] == 1  # 0.4 < 0.5
    assert abs(juggling["median_kept"]["controller.kp"]["-5%"] - 0.6) < 1e-12  # median of 0.4 and 0.8
    assert c["nominal"]["worst_kept_per_policy"] == [0.6, 0.2] and c["nominal"]["policies_keeping_threshold"] == 1
    assert "| randomised, nominal >= 9 s | 2 |" in p.stdout

    bad = subprocess.run([sys.executable, "-m", "benchmark.robustness_report", f"x={tmp_path / 'none'}", "--out",
                          str(out)], cwd=REPO, capture_output=True, text=True, timeout=120)
    assert bad.returncode == 2 and "not a study JSON or a directory" in bad.stderr
    bad = subprocess.run([sys.executable, "-m", "benchmark.robustness_report", f"nominal={nom_dir}", "--keep", "2",
                          "--out", str(out)], cwd=REPO, capture_output=True, text=True, timeout=120)
    assert bad.returncode == 2 and "--keep must lie in (0, 1]" in bad.stderr
