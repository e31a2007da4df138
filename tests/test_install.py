"""A non-editable install works from any directory.

The wheel is built from this checkout (`pip wheel --no-deps --no-build-isolation`: no network),
installed with `--no-deps` into a fresh virtual environment, and its console scripts run a tiny
train and evaluate from a directory outside the repository. The fresh environment reuses this
environment's third-party packages (torch, mujoco, ...) through a path line in a .pth file:
reinstalling them would download gigabytes (a plain `pip install torch` pulls a CUDA build).
A path line adds that site-packages directory after the fresh one without running its .pth
files, so this checkout's editable install is not seen: the project comes from the wheel (the
test checks where `benchmark` and `configs` are imported from). About 40 s: marked slow.
"""

from __future__ import annotations

import json
import os
import site
import subprocess
import sys
import sysconfig
import zipfile
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]


@pytest.mark.slow
def test_wheel_installs_and_its_commands_run_outside_the_repository(tmp_path):
    env = {k: v for k, v in os.environ.items() if k not in ("PYTHONPATH", "HYDRA_FULL_ERROR")}

    def run(*args, cwd=tmp_path, check=True):
        p = subprocess.run([str(a) for a in args], cwd=cwd, capture_output=True, text=True, env=env, timeout=300)
        if check:
            assert p.returncode == 0, f"{args}\n{p.stdout[-2000:]}\n{p.stderr[-3000:]}"
        return p

    dist = tmp_path / "dist"
    run(sys.executable, "-m", "pip", "wheel", "--no-deps", "--no-build-isolation", "-q", "-w", dist, REPO)
    wheel = next(dist.glob("juggling_bench-*.whl"))
    # the investigations ship as the subpackage benchmark.analysis (juggling-speed is one of them)
    shipped = set(zipfile.ZipFile(wheel).namelist())
    assert {"benchmark/analysis/__init__.py", "benchmark/analysis/speed.py"} <= shipped, sorted(shipped)[:50]
    venv = tmp_path / "venv"
    run(sys.executable, "-m", "venv", "--without-pip", venv)
    vpy = venv / "bin" / "python"
    fresh = run(vpy, "-c", "import sysconfig; print(sysconfig.get_paths()['purelib'])").stdout.strip()
    ours = sysconfig.get_paths()["purelib"]
    (Path(fresh) / "_reuse_outer_site_packages.pth").write_text(ours + "\n")
    run(sys.executable, "-m", "pip", "--python", vpy, "install", "--no-deps", "--no-index", "-q", wheel)

    work = tmp_path / "elsewhere"
    work.mkdir()
    where = run(vpy, "-c", "import benchmark, configs, envs; print(benchmark.__file__, configs.__file__)", cwd=work)
    assert str(REPO) not in where.stdout and str(venv) in where.stdout, where.stdout

    train = run(venv / "bin" / "juggling-train", "algo=random", "updates=1", "rollouts_per_update=2",
                "eval_rollouts=1", "env.time_limit=0.3", "env.num_threads=1", "progress=false",
                "hydra.run.dir=run", cwd=work)
    assert "result: final mean-policy duration" in train.stdout
    summary = json.loads((work / "run" / "summary.json").read_text())
    assert summary["updates"] == 1 and summary["rollouts_used"] == 2
    ev = run(venv / "bin" / "juggling-evaluate", "params=run", "rollouts=1", "duration=0.3", "num_threads=1",
             "out=e.json", cwd=work)
    assert "mean duration" in ev.stdout and json.loads((work / "e.json").read_text())["theta"] == summary["final_mean"]
    bad = run(venv / "bin" / "juggling-evaluate", "rollouts=0", cwd=work, check=False)
    assert bad.returncode == 2 and bad.stderr.strip() == "error: rollouts must be an int >= 1 (got 0)"
    rep = run(venv / "bin" / "juggling-report", "study=nothing", "--out", "rep", cwd=work, check=False)
    assert rep.returncode == 2 and rep.stderr.strip().startswith("error: study 'nothing':"), rep.stderr
    assert len(rep.stderr.strip().splitlines()) == 1 and not (work / "rep").exists()
    # the study configs ship with the package: a committed study is planned outside the repository
    dry = run(venv / "bin" / "juggling-study", "study=smoke", "dry_run=true", cwd=work, check=False)
    assert dry.returncode == 0 and "jobs: 4 to run of 4" in dry.stdout, dry.stderr
    for script in ("juggling-render", "juggling-speed", "juggling-study", "juggling-figures", "juggling-report"):
        assert (venv / "bin" / script).exists(), script
