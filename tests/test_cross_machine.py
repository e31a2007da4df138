"""benchmark.analysis.cross_machine: a committed evaluation rerun here and compared rollout by rollout."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]


def _run(*args) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, *map(str, args)], cwd=REPO, capture_output=True, text=True, timeout=300)


def test_a_rerun_matches_its_reference_and_a_changed_one_does_not(tmp_path):
    ref = tmp_path / "ref.json"
    p = _run("-m", "benchmark.evaluate", "policy=expert_init", "rollouts=3", "duration=1", "seed=0",
             "num_threads=1", f"out={ref}")
    assert p.returncode == 0, p.stderr[-2000:]
    changed = tmp_path / "changed.json"
    d = json.loads(ref.read_text())
    d["durations"][1] += 0.5
    d["peak_acc_g"] = [a + 1e-9 for a in d["peak_acc_g"]]
    changed.write_text(json.dumps(d))
    out = tmp_path / "cmp.json"
    p = _run("-m", "benchmark.analysis.cross_machine", ref, changed, "--out", out)
    assert p.returncode == 0, p.stderr[-2000:]
    same, other = json.loads(out.read_text())["comparisons"]
    assert same["same_outcomes"] and same["durations_equal"] == same["catches_equal"] == 3
    assert same["peak_acc_g_bit_equal"] == 3 and same["peak_acc_g_max_abs_diff"] == 0.0
    assert not other["same_outcomes"] and other["durations_equal"] == 2 and other["catches_equal"] == 3
    assert other["peak_acc_g_bit_equal"] == 0 and 0 < other["peak_acc_g_max_abs_diff"] < 1e-8
    assert json.loads(out.read_text())["same_outcomes"] is False


def test_a_reference_that_is_not_an_evaluation_is_refused_on_one_line(tmp_path):
    bad = tmp_path / "bad.json"
    bad.write_text(json.dumps({"durations": [1.0], "catches": [1], "peak_acc_g": [1.0], "full_length": 0,
                               "mean_duration": 1.0, "command": "python -m benchmark.train algo=ereps"}))
    p = _run("-m", "benchmark.analysis.cross_machine", bad, "--out", tmp_path / "o.json")
    assert p.returncode == 2 and "its command is 'python -m benchmark.train algo=ereps'" in p.stderr
    assert len(p.stderr.strip().splitlines()) == 1
    (tmp_path / "nope.json").write_text("{}")
    p = _run("-m", "benchmark.analysis.cross_machine", tmp_path / "nope.json", "--out", tmp_path / "o.json")
    assert p.returncode == 2 and "no durations, catches" in p.stderr
    assert not (tmp_path / "o.json").exists()


def test_the_pinned_reference_comparison_fails_on_any_change_beyond_rounding(monkeypatch):
    """tests/machine_rounding.py: bit for bit on the pinned CPU kind; on another, floats to 1e-9
    but outcomes (durations, catches) and everything not a float exactly."""
    import pytest

    import machine_rounding as mr

    ref = [{"seed": 7, "duration": 1.466, "catches": 1, "theta": [0.1, 1.0], "clipped": False}]
    rounded = [{**ref[0], "theta": [0.1 + 1e-13, 1.0]}]
    monkeypatch.setattr(mr, "machine_kind", lambda: "0" * 12)
    mr.assert_same_up_to_rounding(rounded, ref)                                   # another CPU kind: fine
    for bad in ({"theta": [0.1 + 1e-6, 1.0]}, {"duration": 1.466 + 1e-13}, {"catches": 2}, {"seed": 8},
                {"clipped": True}):
        with pytest.raises(AssertionError, match="machine kind 000000000000"):
            mr.assert_same_up_to_rounding([{**ref[0], **bad}], ref)
    with pytest.raises(AssertionError):
        mr.assert_same_up_to_rounding(ref + ref, ref)
    monkeypatch.setattr(mr, "machine_kind", lambda: mr.PINNED_PHYSICS)
    monkeypatch.setattr(mr, "PINNED_BLAS", "openblas:Pinned")
    monkeypatch.setattr(mr, "blas_kind", lambda: "openblas:Other")  # physics alike, learners' BLAS not
    mr.assert_same_up_to_rounding(rounded, ref)
    monkeypatch.setattr(mr, "blas_kind", lambda: "openblas:Pinned")
    with pytest.raises(AssertionError):
        mr.assert_same_up_to_rounding(rounded, ref)                               # the pinned kind: bit for bit
    mr.assert_same_up_to_rounding(ref, [dict(ref[0])])
