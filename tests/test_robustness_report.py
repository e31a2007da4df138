"""benchmark.analysis.robustness_report: robustness per training condition, from study files and robustness JSONs."""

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
    # condition 1: a study's learner whose per-run files carry train's robustness
    study = tmp_path / "small"
    (study / "cmaes_small").mkdir(parents=True)
    (study / "study.json").write_text(json.dumps({"study": "small", "learners": {"cmaes_small": {"seeds": [0, 1, 2]}}}))
    runs = study / "cmaes_small"
    for s, (nom, kp) in enumerate([(10.0, (0.4, 0.9)), (10.0, (0.8, 0.9)), (2.0, (1.0, 1.0))]):
        (runs / f"seed{s}.json").write_text(json.dumps({"final_success": nom == 10.0, "final_mean_duration": nom,
                                                        "robustness": _rob(nom, {"controller.kp": kp})}))
    # condition 2: a directory of benchmark.analysis.robustness files
    nom_dir = tmp_path / "nominal"
    nom_dir.mkdir()
    for s, kp in enumerate([(0.6, 0.7), (0.3, 0.2)]):
        (nom_dir / f"seed{s}.json").write_text(json.dumps(_rob(10.0, {"controller.kp": kp})))
    out = tmp_path / "report.json"
    p = subprocess.run([sys.executable, "-m", "benchmark.analysis.robustness_report", f"randomised={study}:cmaes_small",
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

    assert c["randomised"]["policy_files"] == [str(runs / f"seed{s}.json") for s in range(3)]

    bad = subprocess.run([sys.executable, "-m", "benchmark.analysis.robustness_report", f"x={tmp_path / 'none'}", "--out",
                          str(out)], cwd=REPO, capture_output=True, text=True, timeout=120)
    assert bad.returncode == 2 and "neither STUDY:LEARNER (a study's learner) nor a directory" in bad.stderr
    bad = subprocess.run([sys.executable, "-m", "benchmark.analysis.robustness_report", f"x={study}:ereps_small", "--out",
                          str(out)], cwd=REPO, capture_output=True, text=True, timeout=120)
    assert bad.returncode == 2 and "has no learner 'ereps_small'" in bad.stderr
    bad = subprocess.run([sys.executable, "-m", "benchmark.analysis.robustness_report", f"nominal={nom_dir}", "--keep", "2",
                          "--out", str(out)], cwd=REPO, capture_output=True, text=True, timeout=120)
    assert bad.returncode == 2 and "--keep must lie in (0, 1]" in bad.stderr


def test_the_committed_reports_are_their_commands_output(tmp_path):
    """results/train/v1/model_noise/report_<algo>.json: its command, rerun (no simulation), gives
    the same conditions."""
    import shlex

    for algo in ("cmaes", "ereps"):
        committed = json.loads((REPO / f"results/train/v1/model_noise/report_{algo}.json").read_text())
        args = shlex.split(committed["command"])[3:]
        assert args[0] == f"randomised=v1_model_noise:{algo}_small"
        out = tmp_path / f"{algo}.json"
        args[args.index("--out") + 1] = str(out)
        p = subprocess.run([sys.executable, "-m", "benchmark.analysis.robustness_report", *args], cwd=REPO,
                           capture_output=True, text=True, timeout=120)
        assert p.returncode == 0, p.stderr
        assert json.loads(out.read_text())["conditions"] == committed["conditions"]
