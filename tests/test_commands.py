"""The evaluate and render commands, run as a user runs them."""

import json
import os
import subprocess
import sys
from pathlib import Path

import imageio.v2 as imageio
import numpy as np
import pytest

from envs.policies import expert_init

ROOT = Path(__file__).resolve().parents[1]


def run(module, *overrides, tmp_path, check=True):
    env = {**os.environ, "MUJOCO_GL": os.environ.get("MUJOCO_GL", "egl"), "HYDRA_FULL_ERROR": "1"}
    p = subprocess.run([sys.executable, "-m", module, f"hydra.run.dir={tmp_path}/run", *overrides],
                       cwd=ROOT, env=env, capture_output=True, text=True, timeout=300)
    if check:
        assert p.returncode == 0, p.stderr[-3000:]
    return p


def test_evaluate_named_policy_writes_json(tmp_path):
    out = tmp_path / "ev.json"
    p = run("benchmark.evaluate", "policy=expert_init", "rollouts=4", "duration=2", "noise=default",
            "seed=3", f"out={out}", tmp_path=tmp_path)
    r = json.loads(out.read_text())
    assert len(r["durations"]) == len(r["catches"]) == 4
    assert r["seeds"] == [3, 4, 5, 6] and r["noise"] == "default"
    assert r["mean_duration"] == pytest.approx(np.mean(r["durations"]))
    assert r["mean_catches"] == pytest.approx(np.mean(r["catches"]))
    for k in ("peak_acc_g", "torque_limit_fraction", "clips", "machine", "command"):
        assert k in r
    assert "mean duration" in p.stdout


def test_evaluate_saved_vector_and_default_output(tmp_path):
    vec = tmp_path / "theta.json"
    vec.write_text(json.dumps({"theta": expert_init().tolist()}))
    run("benchmark.evaluate", f"params={vec}", "rollouts=2", "duration=1", "noise=none", tmp_path=tmp_path)
    r = json.loads((tmp_path / "run" / "evaluate.json").read_text())
    assert r["durations"] == [1.0, 1.0] and r["policy"] == str(vec)


@pytest.mark.parametrize("override, words", [
    ("rollouts=0", "rollouts must be an int >= 1 (got 0)"),  # envs.episodic.check_evaluate_args's messages
    ("duration=-1", "duration must be a finite number of seconds > 0 (got -1.0)"),
    ("policy=nope", "policy must be one of"),
    ("noise=loud", "noise"),
])
def test_evaluate_bad_input_clear_error(tmp_path, override, words):
    p = run("benchmark.evaluate", override, "rollouts=1" if "rollouts" not in override else override,
            tmp_path=tmp_path, check=False)
    assert p.returncode != 0 and words in p.stderr, p.stderr[-2000:]


def test_render_writes_a_gif_with_moving_frames(tmp_path):
    out = tmp_path / "r.gif"
    run("benchmark.render", "policy=hand_tuned", "duration=0.5", "fps=10", "width=160", "height=120",
        f"out={out}", "frame_at=0.3", tmp_path=tmp_path)
    frames = imageio.mimread(out)
    assert len(frames) == 5 and frames[0].shape[:2] == (120, 160)
    assert np.abs(frames[0].astype(int) - frames[-1].astype(int)).mean() > 0.1  # the arm moved
    png = next(tmp_path.glob("r_t*.png"))
    img = imageio.imread(png)
    assert img.std() > 5  # a scene, not a blank frame


def test_gymnasium_ids_work_from_a_fresh_interpreter():
    code = ("import gymnasium as gym; e = gym.make('envs:JugglingEpisodic-v0', time_limit=0.2); "
            "e.reset(seed=1); print(e.step(e.action_space.sample())[1]); "
            "s = gym.make('envs:Juggling-v0'); print(s.observation_space.shape)")
    p = subprocess.run([sys.executable, "-c", code], cwd=ROOT, capture_output=True, text=True, timeout=120)
    assert p.returncode == 0, p.stderr[-2000:]
    duration, shape = p.stdout.split()[:2]
    assert 0 < float(duration) <= 0.2


def test_speed_benchmark_writes_the_ratios_a_script_reads(tmp_path):
    out = tmp_path / "speed.json"
    run("benchmark.analysis.speed", "population=3", "duration=0.6", "threads=[1,2]", "repeats=1", "stepwise_rollouts=1",
        "stepwise_repeats=1", "stepwise_module=null", "runs=2", f"out={out}", tmp_path=tmp_path)
    r = json.loads(out.read_text())
    for t in ("1", "2"):
        e = r["episodic"][t]
        for k in ("ratio_vs_raw", "ratio_vs_stepwise", "ratio_vs_raw_counted", "stepwise_bound"):
            assert np.isfinite(e[k]) and e[k] > 0, (t, k)
        assert len(e["durations"]) == 3 and max(e["durations"]) <= 0.6
        assert e["raw"]["sim_s_per_s"] > 0 and e["env"]["rollouts_per_s"] > 0
    assert r["dmcontrol_stepwise"]["rollouts"] == 1 and r["thread_speedup_2_vs_1"] > 0
    assert r["raw_juggling_scaling"]["speedup_2_vs_1"] == r["raw_juggling_thread_speedup_2_vs_1"] > 0
    assert r["episodic"]["1"]["durations"] == r["episodic"]["2"]["durations"]
    assert len(r["runs"]) == 2 and r["runs"][-1]["2/ratio_vs_raw"] == r["episodic"]["2"]["ratio_vs_raw"]
    s = r["runs_summary"]["thread_speedup_2_vs_1"]
    assert s["min"] <= s["median"] <= s["max"]
    assert r["physics"] == "v3"


def test_speed_benchmark_runs_any_physics_version_and_field(tmp_path):
    out = tmp_path / "speed.json"
    run("benchmark.analysis.speed", "population=2", "duration=0.3", "threads=[1]", "repeats=1", "stepwise_rollouts=0",
        "stepwise_module=null", "runs=1", "physics=v0", "model.ball.mass=0.06", f"out={out}", tmp_path=tmp_path)
    r = json.loads(out.read_text())
    assert r["physics"] == "v0+custom" and r["config"]["model"]["ball"]["mass"] == 0.06
