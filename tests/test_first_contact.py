"""What a new user meets first, through the real commands (subprocess, sys.executable):
one-line checked errors with no run directory left, resume, output paths checked before any
simulation, every params= format, unknown keys refused, what train prints and logs, the Python
API's messages = the CLI's. Every command runs from a temporary directory outside the
repository, as a user's would."""

from __future__ import annotations

import json
import os
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

REPO = Path(__file__).resolve().parents[1]
PY = sys.executable
TINY = ["rollouts_per_update=4", "eval_rollouts=2", "env.time_limit=1.0", "env.num_threads=1", "progress=false"]


def run(args: list[str], cwd: Path, env: dict | None = None, timeout: float = 300) -> subprocess.CompletedProcess:
    e = {k: v for k, v in os.environ.items() if k != "HYDRA_FULL_ERROR"}
    e.update(env or {})
    return subprocess.run([PY, *args], cwd=cwd, capture_output=True, text=True, env=e, timeout=timeout)


def one_error_line(p: subprocess.CompletedProcess) -> str:
    """The checked error: exit 2, stderr exactly one line `error: ...`."""
    lines = [x for x in p.stderr.splitlines() if x.strip()]
    assert p.returncode == 2, (p.returncode, p.stdout[-2000:], p.stderr[-3000:])
    assert len(lines) == 1 and lines[0].startswith("error: "), p.stderr[-3000:]
    assert "Traceback" not in p.stderr and "Error executing job" not in p.stderr
    return lines[0]


# (command args, words the one line must contain: the field, its value, what it allows)
BAD = {
    "train_range": (["-m", "benchmark.train", "rollouts_per_update=0"], ["rollouts_per_update", "0", "[2, 500]"]),
    "train_unknown_plus": (["-m", "benchmark.train", "+foo=1"], ["'foo'", "allowed", "updates"]),
    "train_env_model": (["-m", "benchmark.train", "+env.model.ball.mass=-1"], ["ball.mass", "-1", "(0, 1]"]),
    "train_group_choice": (["-m", "benchmark.train", "algo=nope"], ["algo/nope", "ereps", "cmaes"]),
    "evaluate_range": (["-m", "benchmark.evaluate", "rollouts=-1"], ["rollouts", "-1", ">= 1"]),
    "evaluate_unknown_plus": (["-m", "benchmark.evaluate", "+model_cfg.ball.mass=0.2"], ["model_cfg", "allowed", "model"]),
    "evaluate_model": (["-m", "benchmark.evaluate", "+model.ball.masss=0.2"], ["ball.masss", "allowed", "mass"]),
    "render_fps": (["-m", "benchmark.render", "fps=0"], ["fps", "0", "[1, 500]"]),
    "speed_unknown": (["-m", "benchmark.analysis.speed", "+repeat=2"], ["repeat", "allowed", "repeats"]),
    "robustness_unknown": (["-m", "benchmark.analysis.robustness", "+rollout=2"], ["rollout", "allowed", "rollouts"]),
    "calibrate_unknown": (["-m", "benchmark.analysis.calibrate", "+camera.zoom=2"], ["camera", "allowed", "rollouts"]),
    "calibrate_range": (["-m", "benchmark.analysis.calibrate", "rollouts=2"], ["rollouts", "2", ">= 3"]),
    "convergence_range": (["-m", "benchmark.analysis.convergence", "duration=0"], ["duration", "0", "> 0"]),
    "robustness_shift": (["-m", "benchmark.analysis.robustness", "shifts=[0.7]"], ["shifts", "0.7", "(-0.5, 0.5)"]),
    "study_seeds": (["-m", "benchmark.study", "study=smoke", "seeds=0-x"], ["seeds", "'0-x'", "0-9"]),
    "figures_missing": (["-m", "benchmark.figures", "curves", "study=nope", "--out", "c.png"],
                        ["study 'nope'", "is not a study JSON"]),
}


@pytest.mark.parametrize("case", sorted(BAD))
def test_checked_errors_are_one_line_and_leave_no_run_directory(case, tmp_path):
    """Items 1 and 5: one line naming the field, its value and what it allows; exit 2; the
    directory the command ran in is left as it was (no outputs/<command>/<time>/)."""
    args, words = BAD[case]
    t0 = time.time()
    p = run(args, tmp_path)
    line = one_error_line(p)
    for w in words:
        assert w in line, (w, line)
    assert list(tmp_path.iterdir()) == [], [str(x) for x in tmp_path.rglob("*")]
    assert time.time() - t0 < 120  # refused before anything was simulated (generous: CI machines are shared)


def test_full_error_shows_the_traceback(tmp_path):
    p = run(["-m", "benchmark.evaluate", "rollouts=-1"], tmp_path, env={"HYDRA_FULL_ERROR": "1"})
    assert p.returncode != 0 and "Traceback" in p.stderr and "rollouts must be an int >= 1 (got -1)" in p.stderr


def test_unwritable_output_paths_fail_before_simulating(tmp_path):
    """Evaluate (30 x 120 s would take minutes), render, figures: the path
    under a regular file cannot be written; refused at once, nothing simulated or printed."""
    (tmp_path / "afile").write_text("x")
    bad = str(tmp_path / "afile" / "out")
    cases = [["-m", "benchmark.evaluate", "rollouts=30", "duration=120", f"out={bad}.json"],
             ["-m", "benchmark.render", "duration=60", f"out={bad}.mp4"],
             ["-m", "benchmark.figures", "fig6_3", "--evals", str(REPO / "results/evaluate/hand_tuned_120s.json"),
              "--out", f"{bad}.png"],
             ]  # speed, robustness, study, convergence, calibrate: the same check_writable (benchmark/cli.py)
    for args in cases:
        t0 = time.time()
        p = run(args, tmp_path)
        line = one_error_line(p)
        assert "--out" in line or "out = " in line, line
        assert "cannot be written" in line or "must end in" in line, line
        assert p.stdout == "" and time.time() - t0 < 30, (args, p.stdout)
    assert sorted(x.name for x in tmp_path.iterdir()) == ["afile"]


@pytest.fixture(scope="module")
def finished_run(tmp_path_factory):
    """A finished tiny cmaes run (2 updates), made by the command."""
    d = tmp_path_factory.mktemp("run")
    p = run(["-m", "benchmark.train", "algo=cmaes", "updates=2", *TINY, f"hydra.run.dir={d / 'r'}"], d)
    assert p.returncode == 0, p.stderr[-3000:]
    return d, p


def test_train_ends_with_the_run_directory_and_a_result_line_and_logs_to_train_log(finished_run):
    """With progress=false: the run directory and the one-line result are printed, the
    update lines name their units, and train.log holds the same log."""
    d, p = finished_run
    run_dir = d / "r"
    summary = json.loads((run_dir / "summary.json").read_text())
    out = p.stdout.splitlines()
    assert any(line.endswith(f"run directory: {run_dir}") for line in out), p.stdout
    result = [line for line in out if "result: final mean-policy duration" in line]
    assert len(result) == 1, p.stdout
    assert f"{summary['final_mean_duration']:.2f} s" in result[0]
    assert f"{summary['rollouts_used']} learning rollouts" in result[0]
    assert ("success yes" if summary["final_success"] else "success no") in result[0]
    assert "learn_mean_s" in p.stdout and "learn_at_limit" in p.stdout
    log = (run_dir / "train.log").read_text()
    assert "update 2:" in log and "result: final mean-policy duration" in log and f"run directory: {run_dir}" in log


def test_resume_without_a_checkpoint_fails_saying_where_it_looked(tmp_path):
    """A resume in a directory without checkpoints (a typo'd hydra.run.dir) never
    starts a new run from update 0."""
    p = run(["-m", "benchmark.train", "updates=1", *TINY, f"hydra.run.dir={tmp_path / 'typo'}", "resume=true"],
            tmp_path)
    line = one_error_line(p)
    assert "resume=true: no checkpoint in" in line and str(tmp_path / "typo" / "checkpoints") in line
    assert "without resume=true" in line
    assert not (tmp_path / "typo").exists()


def test_refused_resume_lists_only_the_changed_keys(finished_run, tmp_path):
    d, _ = finished_run
    p = run(["-m", "benchmark.train", "algo=cmaes", "updates=2", *TINY, "seed=3", "noise=none",
             f"hydra.run.dir={d / 'r'}", "resume=true"], tmp_path)
    line = one_error_line(p)
    assert "seed: 0 -> 3" in line and "noise.release_vel_std: 0.01 -> 0.0" in line, line
    assert "rollouts_per_update" not in line and "eval_rollouts" not in line  # unchanged keys are not listed
    # and a new run into a directory that holds one is refused, naming it
    q = run(["-m", "benchmark.train", "algo=cmaes", "updates=2", *TINY, f"hydra.run.dir={d / 'r'}"], tmp_path)
    assert "already holds a run" in one_error_line(q)


def test_raising_updates_extends_a_finished_run_like_an_uninterrupted_one(finished_run, tmp_path):
    """resume=true, updates=3: continues the finished 2-update run; its rollouts and
    summary equal those of a 3-update run made at once; lowering updates is refused."""
    d, _ = finished_run
    ext = tmp_path / "ext"
    import shutil

    shutil.copytree(d / "r", ext)
    low = run(["-m", "benchmark.train", "algo=cmaes", "updates=1", *TINY, f"hydra.run.dir={ext}", "resume=true"],
              tmp_path)
    assert "updates = 1 is below the 2 updates" in one_error_line(low)
    p = run(["-m", "benchmark.train", "algo=cmaes", "updates=3", *TINY, f"hydra.run.dir={ext}", "resume=true"],
            tmp_path)
    assert p.returncode == 0, p.stderr[-3000:]
    q = run(["-m", "benchmark.train", "algo=cmaes", "updates=3", *TINY, f"hydra.run.dir={tmp_path / 'full'}"],
            tmp_path)
    assert q.returncode == 0, q.stderr[-3000:]

    def rollouts(r):
        return [{k: v for k, v in json.loads(x).items() if k != "wall_time"}
                for x in (r / "rollouts.jsonl").read_text().splitlines()]

    assert rollouts(ext) == rollouts(tmp_path / "full")
    a, b = (json.loads((r / "summary.json").read_text()) for r in (ext, tmp_path / "full"))
    assert a == b and a["updates"] == 3


def test_params_takes_every_format_a_user_holds(finished_run, tmp_path):
    """A vector (.json list, .npy, .pt tensor), summary.json, a checkpoint, a run
    directory: all evaluate the run's final mean."""
    import torch

    d, _ = finished_run
    r = d / "r"
    mean = json.loads((r / "summary.json").read_text())["final_mean"]
    (tmp_path / "v.json").write_text(json.dumps(mean))
    np.save(tmp_path / "v.npy", np.asarray(mean))
    torch.save(torch.tensor(mean, dtype=torch.float64), tmp_path / "v.pt")
    ckpt = sorted((r / "checkpoints").glob("update_*.pt"))[-1]
    from benchmark.common import load_params

    for params in (tmp_path / "v.json", tmp_path / "v.npy", tmp_path / "v.pt", r / "summary.json", ckpt, r):
        assert load_params(params).tolist() == mean, params
    for i, params in enumerate([ckpt]):  # and through the command (the other formats: the same load_params)
        out = tmp_path / f"e{i}.json"
        p = run(["-m", "benchmark.evaluate", f"params={params}", "rollouts=1", "duration=0.2",
                 "num_threads=1", f"out={out}"], tmp_path)
        assert p.returncode == 0, (params, p.stderr[-3000:])
        assert json.loads(out.read_text())["theta"] == pytest.approx(mean, abs=0, rel=0), params
    (tmp_path / "bad.json").write_text(json.dumps({"loss": 1}))
    line = one_error_line(run(["-m", "benchmark.evaluate", f"params={tmp_path / 'bad.json'}"], tmp_path))
    assert "params" in line and "bad.json" in line and "summary.json" in line and "checkpoint" in line


def test_evaluate_prints_its_table_before_it_writes(tmp_path):
    out = tmp_path / "sub" / "e.json"
    p = run(["-m", "benchmark.evaluate", "rollouts=2", "duration=0.2", "num_threads=1", f"out={out}"], tmp_path)
    assert p.returncode == 0, p.stderr[-3000:]
    lines = p.stdout.splitlines()
    table_end = next(i for i, x in enumerate(lines) if x.startswith("mean duration"))
    wrote = next(i for i, x in enumerate(lines) if x.startswith("wrote "))
    assert table_end < wrote and out.exists()


def test_python_api_checks_its_arguments_with_the_cli_messages(tmp_path):
    """env.evaluate(theta, rollouts=-1) raises the message benchmark.evaluate prints."""
    code = ("from envs import JugglingEpisodicEnv\nfrom envs.policies import hand_tuned\n"
            "env = JugglingEpisodicEnv(population=1, num_threads=1)\n"
            "for kw in (dict(rollouts=-1), dict(rollouts=1, duration=0.0), dict(rollouts=1, seed=-2)):\n"
            "    try:\n        env.evaluate(hand_tuned(), **kw)\n    except ValueError as e:\n        print(e)\n")
    api = run(["-c", code], tmp_path)
    assert api.returncode == 0, api.stderr[-2000:]
    api_lines = api.stdout.splitlines()
    assert len(api_lines) == 3 and "rollouts must be an int >= 1 (got -1)" in api_lines[0]
    for a, expected in zip((["rollouts=-1"], ["rollouts=1", "duration=0.0"], ["rollouts=1", "seed=-2"]), api_lines):
        if a == ["rollouts=-1"] or os.environ.get("JB_SLOW"):  # one through the command (4 s each)
            assert one_error_line(run(["-m", "benchmark.evaluate", *a], tmp_path)) == "error: " + expected
    from omegaconf import OmegaConf

    from benchmark import evaluate  # the command's schema, in process: the same messages
    from benchmark.cli import ConfigError, check_command

    for a, expected in zip(({"rollouts": -1}, {"rollouts": 1, "duration": 0.0}, {"rollouts": 1, "seed": -2}),
                           api_lines):
        cfg = OmegaConf.merge(OmegaConf.structured(evaluate.EvaluateConfig), a)
        with pytest.raises(ConfigError) as e:
            check_command(cfg, evaluate.EvaluateConfig)
        assert str(e.value) == expected
