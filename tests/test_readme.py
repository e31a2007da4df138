"""Item 7 of issue 12: the README's code blocks are run, so that an id, a key or a command in
the README cannot go stale.

- ```python blocks are executed as they stand (in a subprocess, outside the repository), with
  the budgets of PY_BUDGET substituted (the thesis evaluation, 30 x 120 s, becomes 2 x 0.3 s).
- ```bash blocks: every `python -m benchmark.<command>` line runs through the real command.
  Lines in RUN run in full with tiny budgets appended (Hydra: the last value of a key wins);
  every other Hydra command is composed with `--cfg job` (every key, group and value type
  checked, nothing simulated); argparse commands run with their arguments up to `--out`
  redirected (benchmark.report: --out and --readme into the test's directory, 200 resamples);
  lines of SKIP are not run, each with its reason.
- The plug-in block (a learner and its config outside the repository) runs in full, in a
  temporary directory, with the example learner copied from examples/.
"""

from __future__ import annotations

import json
import os
import re
import shlex
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
README = (REPO / "README.md").read_text()
PY = sys.executable

PY_BUDGET = [("population=25", "population=2"), ("expand(25, 21)", "expand(2, 21)"),
             ("time_limit=10.0", "time_limit=0.3"), ("rollouts=30, duration=120.0", "rollouts=2, duration=0.3")]
TINY = {"train": ["updates=1", "rollouts_per_update=2", "eval_rollouts=1", "env.time_limit=0.3",
                  "env.num_threads=1", "progress=false"],
        "evaluate": ["rollouts=1", "duration=0.3", "num_threads=1"],
        "render": ["duration=0.2", "frame_at=0.1", "width=64", "height=48", "fps=10"]}
# commands run in full (tiny budgets); other Hydra lines are composed only (--cfg job)
RUN = ("benchmark.train algo=ereps updates=5", "benchmark.evaluate policy=hand_tuned",
       "benchmark.evaluate params=path/to/theta.json", "benchmark.render policy=hand_tuned")
SKIP = {
    "benchmark.figures fig6_2": "reads run directories of a study under outputs/",
    "benchmark.figures curves": "reads the study of the block before",
    "benchmark.analysis.speed_stepwise": "a 20 s measurement (tests/test_stepwise.py)",
    "benchmark.analysis.learner_cost": "a measurement of about a minute (tests/test_turbo.py runs it tiny)",
    "envs.hardware": "the robot server and its twin (tests/test_hardware*.py)",
    "env=wam": "needs the robot server (tests/test_hardware.py)",
    "<the run's dir>": "a placeholder: resume is tested in tests/test_first_contact.py",
    "resume=true": "continues a run that is not there (tests/test_first_contact.py)",
    "pytest": "the test suite itself",
    "study=mine": "the README's own study (test_the_study_block_is_a_study_the_command_plans)",
    "study=results/studies/mine": "draws the study of the line before",
    "PYTHONPATH=": "the plug-in block: test_the_plugin_block_runs_outside_the_repository",
    "tensorboard": "a server",
}


def blocks(lang: str) -> list[str]:
    return re.findall(rf"^```{lang}\n(.*?)^```", README, flags=re.S | re.M)


def commands() -> list[str]:
    out = []
    for block in blocks("bash"):
        for line in block.replace("\\\n", " ").splitlines():
            line = line.split(" #")[0].strip()
            if line.startswith("#") or "benchmark." not in line and "envs." not in line and "pytest" not in line:
                continue
            out.append(line)
    return out


def env() -> dict:
    return {k: v for k, v in os.environ.items() if k != "HYDRA_FULL_ERROR"}


def test_the_readme_has_the_blocks_this_test_runs():
    assert len(blocks("python")) >= 2 and len(commands()) >= 20
    assert 'gymnasium.make("Juggling-v0")' not in README and 'gymnasium.make("JugglingEpisodic-v0")' not in README


@pytest.mark.parametrize("i", range(len(blocks("python"))))
def test_python_blocks_run(i, tmp_path):
    code = blocks("python")[i]
    for a, b in PY_BUDGET:
        code = code.replace(a, b)
    p = subprocess.run([PY, "-c", code], cwd=tmp_path, capture_output=True, text=True, env=env(), timeout=300)
    assert p.returncode == 0, code + "\n" + p.stderr[-3000:]


def _argv(line: str, tmp_path: Path) -> list[str] | None:
    for key in SKIP:
        if key in line:
            return None
    line = re.sub(r"^(\.ci/setup && )?(\.venv/bin/)?python ", "", line)  # .ci/setup: done by CI
    line = re.sub(r" \[([\w.]+=[^\]\s]+)\]", r" \1", line)  # [key=value]: an optional override, included
    argv = shlex.split(line)
    assert argv[0] == "-m", line
    cmd = argv[1].removeprefix("benchmark.").removeprefix("analysis.")  # a Hydra command: its config name
    argv = [a.replace("path/to/theta.json", str(tmp_path / "theta.json")).replace("path/to/run", str(tmp_path / "run"))
            for a in argv]
    if cmd in ("train", "evaluate", "render", "speed", "convergence", "calibrate", "robustness"):
        out = [f"hydra.run.dir={tmp_path / 'hydra'}"]
        if any(line.startswith(r) or f"-m {r}" in line for r in RUN) and cmd in TINY:
            extra = [a for a in argv if a.startswith("out=")]
            argv = [a for a in argv if not a.startswith("out=")]
            out += [f"out={tmp_path / Path(a[4:]).name}" for a in extra]
            return [*argv, *TINY[cmd], *out]
        return ["--compose", cmd, *argv[2:]]
    # study=<name> reads results/studies/<name> where the command runs: the committed one here
    argv = [f"study={REPO / 'results' / 'studies' / a[6:]}" if a.startswith("study=") and "/" not in a
            and cmd in ("figures", "report") else a for a in argv]
    if cmd == "figures":
        i = argv.index("--out")
        argv[i + 1] = str(tmp_path / Path(argv[i + 1]).name)
        return [a if not a.startswith("results/") else str(REPO / a) for a in argv]
    if cmd == "report":  # on the committed studies, into tmp_path (and a copy of the README), few resamples
        argv[argv.index("--out") + 1] = str(tmp_path / "report")
        if "--readme" in argv:
            shutil.copy(REPO / "README.md", tmp_path / "README.md")
            argv[argv.index("--readme") + 1] = str(tmp_path / "README.md")
        def at_repo(a: str) -> str:  # a study path, or label=path
            label, sep, path = a.rpartition("=") if "=results/" in a else ("", "", a)
            return label + sep + str(REPO / path) if path.startswith("results/") else a
        return [at_repo(a) for a in argv] + ["--reps", "200"]
    if cmd == "study":  # dry runs as they stand; a run into tmp_path; a cluster launch as a dry run
        if "launcher=" in line and "dry_run=true" not in line:
            return [*argv, "dry_run=true"]
        if "dry_run=true" not in line:
            return [*argv, f"out={tmp_path / 'study'}", f"runs={tmp_path / 'study_runs'}"]
        return argv
    if cmd == "controller_model":  # two short rollouts per policy and model, into tmp_path
        return [*argv, "--rollouts", "2", "--duration", "0.3", "--out", str(tmp_path / "controller_model.json")]
    raise AssertionError(f"a README command this test does not know how to run: {line}")


def test_bash_commands_run(tmp_path):
    """Each README command through the real command, outside the repository (see the module doc)."""
    import json

    ran = []
    theta = json.loads((REPO / "envs/hand_tuned_v1.json").read_text())["theta"]
    (tmp_path / "theta.json").write_text(json.dumps(theta))  # path/to/theta.json
    (tmp_path / "run").mkdir()  # path/to/run: a run directory's summary.json
    (tmp_path / "run" / "summary.json").write_text(json.dumps({"final_mean": theta}))
    compose = []
    for line in commands():
        argv = _argv(line, tmp_path)
        if argv is None:
            continue
        if argv[0] == "--compose":
            compose.append((line, argv[1], argv[2:]))
            continue
        shutil.rmtree(tmp_path / "hydra", ignore_errors=True)
        p = subprocess.run([PY, *argv], cwd=tmp_path, capture_output=True, text=True, env=env(), timeout=300)
        assert p.returncode == 0, f"README: {line}\nran: {argv}\n{p.stderr[-3000:]}"
        ran.append(line)
    # the composed-only lines, in one process: Hydra checks every key, group and type
    code = ("import sys, json\nfrom hydra import compose, initialize_config_dir\nfrom benchmark import train\n"
            "import benchmark.schemas\nfrom benchmark.cli import preset_shorthand\n"
            "for line, name, ov in json.loads(sys.argv[1]):\n"
            "    with initialize_config_dir(config_dir=train.CONFIG_DIR, version_base='1.3'):\n"
            "        try:\n            compose(name, overrides=preset_shorthand(ov))  # as benchmark.cli's commands\n"
            "        except Exception as e:\n            sys.exit(f'README: {line}: {e}')\n")
    p = subprocess.run([PY, "-c", code, json.dumps(compose)], cwd=tmp_path, capture_output=True, text=True,
                       env=env(), timeout=300)
    assert p.returncode == 0, p.stderr[-3000:]
    ran += [c[0] for c in compose]
    assert len(ran) >= 10 and len(compose) >= 5, ran
    assert any("benchmark.train algo=ereps updates=5" in r for r in ran)


def test_the_study_block_is_a_study_the_command_plans(tmp_path):
    """The README's own study (its yaml block), found through hydra.searchpath outside the
    repository: every job planned, none done."""
    block = next(b for b in blocks("yaml") if "learners:" in b)
    (tmp_path / "conf" / "study").mkdir(parents=True)
    (tmp_path / "conf" / "study" / "mine.yaml").write_text(block)
    p = subprocess.run([PY, "-m", "benchmark.study", "study=mine", f"hydra.searchpath=[file://{tmp_path / 'conf'}]",
                        "dry_run=true", f"out={tmp_path / 'out'}"], cwd=tmp_path, capture_output=True, text=True,
                       env=env(), timeout=300)
    assert p.returncode == 0, p.stderr[-3000:]
    assert "jobs: 20 to run of 20" in p.stdout


def test_the_plugin_block_runs_outside_the_repository(tmp_path):
    """The README's plug-in section: a learner and its config in a user's directory, nothing in
    the repository touched."""
    block = next(b for b in blocks("bash") if "hydra.searchpath" in b)
    (tmp_path / "examples").mkdir()
    shutil.copy(REPO / "examples/my_learner.py", tmp_path / "examples/my_learner.py")
    script = block.replace("python -m benchmark.train", f"{shlex.quote(PY)} -m benchmark.train")
    script = script.replace("updates=2", "updates=1 rollouts_per_update=4 eval_rollouts=1 env.time_limit=0.3 "
                                         f"env.num_threads=1 progress=false hydra.run.dir={tmp_path / 'run'}")
    p = subprocess.run(["bash", "-euo", "pipefail", "-c", script], cwd=tmp_path, capture_output=True, text=True,
                       env=env(), timeout=300)
    assert p.returncode == 0, script + "\n" + p.stderr[-3000:]
    assert json.loads((tmp_path / "run" / "summary.json").read_text())["algo"] == "my_cem2"

