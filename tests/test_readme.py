"""The READMEs' code blocks are run, so that an id, a key or a command in them cannot go stale.

Every README of READMES (the repository's and the packages'):

- ```python blocks are executed as they stand (in a subprocess, outside the repository), with
  the budgets of PY_BUDGET substituted (the thesis evaluation, 30 x 120 s, becomes 2 x 0.3 s).
- ```bash blocks: every `python -m benchmark.<command>` / `python -m envs.<module>` line runs
  through the real command, outside the repository, once (in the first README that holds it).
  The lines RUN names for a README run in full with tiny budgets appended (Hydra: the last value
  of a key wins); every other Hydra command is composed with its config (every key, group and
  value type checked, nothing simulated); argparse commands run with their outputs redirected
  into the test's directory (benchmark.report: --out and --readme, the latter a copy of the
  README it names, 200 resamples), on the short budgets of ARGPARSE_TINY; the light ones of
  INPROC run in one process with the composed lines, and the measurements of minutes to hours
  (HELP_ONLY) are checked against their own `--help` there (the module exists and takes every
  flag the line gives); lines of SKIP are not run, each with its reason.
- A study runs into the test's directory with its first learner's first seed; dry runs and
  cluster launches are composed (config `studies`); README.md's own study is planned (below).
- A robot server started in the background (`... &`) runs on free loopback ports with its store in
  the test's directory, and the block's `env=wam` training runs against it (the operator `auto`).
- README.md's plug-in block (a learner and its config outside the repository) runs in full, in
  a temporary directory, with the example learner copied from examples/; its study block (yaml) is
  planned by the study command.
"""

from __future__ import annotations

import json
import os
import re
import shlex
import shutil
import socket
import subprocess
import sys
import time
from pathlib import Path

import pytest
import yaml

REPO = Path(__file__).resolve().parents[1]
READMES = ("README.md", "envs/README.md", "envs/hardware/README.md", "algos/README.md", "benchmark/README.md",
           "results/README.md")
PY = sys.executable

PY_BUDGET = [("population=25", "population=2"), ("expand(25, 21)", "expand(2, 21)"),
             ("time_limit=10.0", "time_limit=0.3"), ("rollouts=30, duration=120.0", "rollouts=2, duration=0.3"),
             ("rollout(500,", "rollout(5,")]
TINY = {"train": ["updates=1", "rollouts_per_update=2", "eval_rollouts=1", "env.time_limit=0.3",
                  "env.num_threads=1", "progress=false"],
        "evaluate": ["rollouts=1", "duration=0.3", "num_threads=1"],
        "render": ["duration=0.2", "frame_at=0.1", "width=64", "height=48", "fps=10"]}
TINY_WAM = ["updates=1", "rollouts_per_update=2", "eval_rollouts=1", "env.time_limit=0.3", "progress=false"]
# per README, the Hydra commands run in full (tiny budgets); its other Hydra lines are composed only
RUN = {"README.md": ("benchmark.train algo=ereps updates=5", "benchmark.evaluate policy=hand_tuned"),
       "envs/README.md": ("benchmark.evaluate policy=hand_tuned model.ball.mass",),
       "envs/hardware/README.md": ("benchmark.train algo=ereps env=wam seed=0",),
       "benchmark/README.md": ("benchmark.evaluate params=path/to/theta.json", "benchmark.render policy=hand_tuned")}
HYDRA = {"benchmark.train": "train", "benchmark.evaluate": "evaluate", "benchmark.render": "render",
         "benchmark.analysis.speed": "speed", "benchmark.analysis.convergence": "convergence",
         "benchmark.analysis.calibrate": "calibrate", "benchmark.analysis.robustness": "robustness",
         "envs.hardware.server": "server"}
# argparse commands run in full on short budgets: (flag, its short value) pairs replace the line's
ARGPARSE_TINY = {
    "benchmark.analysis.controller_model": {"--rollouts": "2", "--duration": "0.3"},
    "envs.hardware.tools.twin": {"--rollouts": "2", "--time-limit": "0.3"},
}
# measurements of minutes to hours: checked against their --help (module and flags)
HELP_ONLY = ("benchmark.analysis.reliability", "benchmark.analysis.learner_cost", "benchmark.analysis.protocol_cost",
             "benchmark.analysis.noise_attribution", "benchmark.analysis.cross_machine",
             "benchmark.analysis.robustness_report", "benchmark.analysis.tune_hand_tuned",
             "benchmark.analysis.speed_stepwise", "benchmark.analysis.study_speed", "envs.hardware.tools.bench_latency")
# light argparse commands run as they stand, in one process with the composed lines, with these arguments
# appended: key pairs (into tmp_path, the lines' directories being relative), the safety peaks of 5 samples
INPROC = {"envs.hardware.keys": [], "envs.hardware.safety": ["5"]}
SKIP = {
    "benchmark.figures fig6_2 --run outputs/": "reads run directories of studies under outputs/",
    "study=results/studies/mine": "draws the study of the line before",
    "<the run's dir>": "a placeholder: resume is tested in tests/test_first_contact.py",
    "resume=true": "continues a run that is not there (tests/test_first_contact.py)",
    "pytest": "the test suite itself",
    "study=mine": "the README's own study (test_the_study_block_is_a_study_the_command_plans)",
    "PYTHONPATH=": "the plug-in block: test_the_plugin_block_runs_outside_the_repository",
    "tensorboard": "a server",
}


def text(readme: str) -> str:
    return (REPO / readme).read_text()


def blocks(lang: str, readme: str = "README.md") -> list[str]:
    return re.findall(rf"^```{lang}\n(.*?)^```", text(readme), flags=re.S | re.M)


def commands(readme: str) -> list[str]:
    out = []
    for block in blocks("bash", readme):
        for line in block.replace("\\\n", " ").splitlines():
            line = line.split(" #")[0].strip()
            if line.startswith("#") or "benchmark." not in line and "envs." not in line and "pytest" not in line:
                continue
            out.append(line)
    return out


def env() -> dict:
    return {k: v for k, v in os.environ.items() if k != "HYDRA_FULL_ERROR"}


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


# what each README must hold at least: ```python blocks, commands the test runs, of them composed
MINIMUM = {"README.md": (1, 6, 1), "envs/README.md": (1, 12, 5), "envs/hardware/README.md": (0, 8, 2),
           "algos/README.md": (1, 5, 5), "benchmark/README.md": (0, 15, 6), "results/README.md": (0, 8, 0)}


@pytest.mark.parametrize("readme", READMES)
def test_the_readmes_have_the_blocks_this_test_runs(readme):
    assert len(blocks("python", readme)) >= MINIMUM[readme][0]
    assert len([c for c in commands(readme) if not any(k in c for k in SKIP)]) >= MINIMUM[readme][1]
    body = text(readme)
    # Gymnasium ids need the "envs:" prefix (it imports envs, which registers them)
    assert not re.search(r'gymnasium\.make\("(Juggling|JugglingEpisodic|JugglingContextualEpisodic)-v', body)
    # every document a README links to is in the repository
    for target in re.findall(r"\]\(([^)#\s]+)\)", body):
        if not re.match(r"\w+://", target):
            assert (REPO / readme).parent.joinpath(target).exists(), f"{readme}: a link to {target}"


def test_readme_md_is_a_newcomers_page():
    """README.md: short, the set-up and the test command first, the sections in order, and the
    generated comparison table."""
    body = text("README.md")
    assert len(body.splitlines()) <= 250
    first = blocks("bash")[0]
    assert ".ci/setup && .venv/bin/python -m benchmark.train algo=ereps updates=5" in first
    assert ".venv/bin/python -m pytest -q -n 2 tests" in first
    assert ".venv/bin/python -m pytest -q -n 2 tests" in (REPO / ".ci" / "run").read_text()
    heads = [h for h in re.findall(r"^## (.+)$", body, flags=re.M)]
    order = ["The task", "How the learners compare", "Plug in your own learner", "Run a study", "Physics versions",
             "The robot", "Tests"]
    assert [h for h in heads if h in order] == order, heads
    assert body.count("<!-- report:begin -->") == 1 and body.count("<!-- report:end -->") == 1
    assert 'gymnasium.make("envs:JugglingEpisodic-v3"' in body and "envs:Juggling-v3" in body
    for readme in READMES[1:]:
        assert f"({readme})" in body, f"README.md does not link {readme}"


@pytest.mark.parametrize("i,readme", [(i, r) for r in READMES for i in range(len(blocks("python", r)))])
def test_python_blocks_run(i, readme, tmp_path):
    code = blocks("python", readme)[i]
    for a, b in PY_BUDGET:
        code = code.replace(a, b)
    p = subprocess.run([PY, "-c", code], cwd=tmp_path, capture_output=True, text=True, env=env(), timeout=300)
    assert p.returncode == 0, code + "\n" + p.stderr[-3000:]


def owner(line: str) -> str:
    """The README whose test runs a command line: the first of READMES that holds it (a line
    repeated in a later README is not run twice)."""
    return next(r for r in READMES if line in commands(r))


def _argv(line: str, tmp_path: Path, ctx: dict, readme: str) -> list[str] | None:
    """What the test runs for one README line: argv after `python`, ["--compose", module, config, *overrides],
    ["--inproc", module, args, flags it must know], or None (skipped)."""
    for key in SKIP:
        if key in line:
            return None
    line = re.sub(r"^(\.ci/setup && )?(\.venv/bin/)?python ", "", line)  # .ci/setup: done by CI
    line = re.sub(r" \[([\w.]+=[^\]\s]+)\]", r" \1", line)  # [key=value]: an optional override, included
    argv = shlex.split(line)
    assert argv[0] == "-m", line
    module = argv[1]
    argv = [a.replace("path/to/theta.json", str(tmp_path / "theta.json")).replace("path/to/run", str(tmp_path / "run"))
            for a in argv]
    if module in HYDRA:
        cmd = HYDRA[module]
        run = any(f"-m {r}" in line for r in RUN.get(readme, ()))
        if run and "env=wam" in argv:  # against the block's server
            assert "server" in ctx, f"{line}: no server started before it in its block"
            argv = [a for a in argv if not a.startswith("env.operator=")]
            return [*argv, *TINY_WAM, "env.operator=auto", f"env.address=tcp://127.0.0.1:{ctx['server'][0]}",
                    f"env.heartbeat_address=tcp://127.0.0.1:{ctx['server'][1]}", f"hydra.run.dir={tmp_path / 'hydra'}"]
        if run and cmd in TINY:
            extra = [a for a in argv if a.startswith("out=")]
            argv = [a for a in argv if not a.startswith("out=")]
            out = [f"out={tmp_path / Path(a[4:]).name}" for a in extra]
            return [*argv, *TINY[cmd], *out, f"hydra.run.dir={tmp_path / 'hydra'}"]
        return ["--compose", module, cmd, *argv[2:]]
    if module in HELP_ONLY:  # its --help must list every flag the line gives
        return ["--inproc", module, ["--help"], [a.split("=")[0] for a in argv[2:] if a.startswith("--")]]
    if module in INPROC:  # light commands, as they stand (relative paths land in tmp_path)
        return ["--inproc", module, [*argv[2:], *INPROC[module]], []]
    # study=<name> reads results/studies/<name> where the command runs: the committed one here
    argv = [f"study={REPO / 'results' / 'studies' / a[6:]}" if a.startswith("study=") and "/" not in a
            and module in ("benchmark.figures", "benchmark.report", "benchmark.analysis.reliability") else a
            for a in argv]
    if module == "benchmark.figures":
        i = argv.index("--out")
        argv[i + 1] = str(tmp_path / Path(argv[i + 1]).name)
        return [a if not a.startswith("results/") else str(REPO / a) for a in argv]
    if module == "benchmark.report":  # on the committed studies, into tmp_path (and a copy of the README), few resamples
        argv[argv.index("--out") + 1] = str(tmp_path / "report")
        if "--readme" in argv:
            i = argv.index("--readme") + 1
            shutil.copy(REPO / argv[i], tmp_path / "README_copy.md")
            argv[i] = str(tmp_path / "README_copy.md")

        def at_repo(a: str) -> str:  # a study path, or label=path
            label, sep, path = a.rpartition("=") if "=results/" in a else ("", "", a)
            return label + sep + str(REPO / path) if path.startswith("results/") else a
        return [at_repo(a) for a in argv] + ["--reps", "200"]
    if module == "benchmark.study" and ("launcher=" in line or "dry_run=true" in line):
        return ["--compose", module, "studies", *argv[2:]]  # plans and cluster launches: their keys, groups and types
    if module == "benchmark.study":  # a run into tmp_path: the first seed of the first learner
        name = next(a[6:] for a in argv if a.startswith("study="))
        first = next(iter(yaml.safe_load((REPO / "configs" / "study" / f"{name}.yaml").read_text())["learners"]))
        return [*argv, "seeds=0", f"learners={first}", f"out={tmp_path / 'study'}", f"runs={tmp_path / 'study_runs'}"]
    if module in ARGPARSE_TINY:
        short = ARGPARSE_TINY[module]
        out = []
        it = iter(argv)
        for a in it:
            if a in short:
                next(it)
                continue
            if a == "--out":
                next(it)
                continue
            out.append(a)
        return [*out, *[x for kv in short.items() for x in kv], "--out", str(tmp_path / f"{module}.json")]
    raise AssertionError(f"a README command this test does not know how to run: {line}")


def _start_server(line: str, tmp_path: Path, ctx: dict) -> subprocess.Popen:
    """A README's background server line, on free loopback ports, its store in tmp_path."""
    port, pub = free_port(), free_port()
    argv = shlex.split(line.rstrip("&").strip().removeprefix("python "))
    argv += [f"bind=tcp://127.0.0.1:{port}", f"pub_bind=tcp://127.0.0.1:{pub}", f"store_dir={tmp_path / 'store'}",
             "backend.time_limit=0.3"]
    log = open(tmp_path / "server.log", "ab")
    proc = subprocess.Popen([PY, *argv], cwd=tmp_path, stdout=log, stderr=subprocess.STDOUT,
                            env={**env(), "PYTHONUNBUFFERED": "1"})
    deadline = time.monotonic() + 120
    while True:  # bound: the request socket accepts (requests queue until the loop runs)
        assert proc.poll() is None, (tmp_path / "server.log").read_text()[-3000:]
        try:
            with socket.create_connection(("127.0.0.1", port), timeout=1):
                break
        except OSError:
            assert time.monotonic() < deadline, "the README's server did not bind"
            time.sleep(0.2)
    ctx["server"] = (port, pub)
    return proc


def _in_one_process(compose: list, inproc: list, tmp_path: Path) -> None:
    """In one process: the composed-only lines, each through Hydra's compose with its config (every
    key, group and type checked, as benchmark.cli's commands compose), then the in-process lines,
    each its module run as `python -m` runs it with the given arguments (for HELP_ONLY: --help,
    whose text must list every flag the line gives)."""
    code = ("import contextlib, importlib, io, json, runpy, sys\n"
            "from hydra import compose, initialize_config_dir\n"
            "from benchmark import train\n"
            "from benchmark.cli import preset_shorthand\n"
            "composes, inproc = json.loads(sys.argv[1]), json.loads(sys.argv[2])\n"
            "bad = []\n"
            "for line, module, name, ov in composes:\n"
            "    with initialize_config_dir(config_dir=train.CONFIG_DIR, version_base='1.3'):\n"
            "        try:\n"
            "            importlib.import_module(module)  # the command's module registers its schemas\n"
            "            compose(name, overrides=preset_shorthand(ov))\n"
            "        except Exception as e:\n"
            "            bad.append(f'README: {line}: {e}')\n"
            "for line, module, args, flags in inproc:\n"
            "    sys.argv = [module, *args]\n"
            "    out = io.StringIO()\n"
            "    try:\n"
            "        with contextlib.redirect_stdout(out):\n"
            "            runpy.run_module(module, run_name='__main__', alter_sys=True)\n"
            "    except SystemExit as e:\n"
            "        if e.code not in (0, None):\n"
            "            bad.append(f'README: {line}: exits {e.code}')\n"
            "    except Exception as e:\n"
            "        bad.append(f'README: {line}: {type(e).__name__}: {e}')\n"
            "    missing = [f for f in flags if f not in out.getvalue()]\n"
            "    if missing:\n"
            "        bad.append(f'README: {line}: {module} has no {missing}')\n"
            "sys.exit('\\n'.join(bad) if bad else 0)\n")
    p = subprocess.run([PY, "-c", code, json.dumps(compose), json.dumps(inproc)], cwd=tmp_path, capture_output=True,
                       text=True, env=env(), timeout=300)
    assert p.returncode == 0, p.stderr[-3000:]


@pytest.mark.parametrize("readme", READMES)
def test_bash_commands_run(readme, tmp_path):
    """Each README command through the real command, outside the repository (see the module doc)."""
    ran, compose, inproc, ctx, servers, elsewhere = [], [], [], {}, [], []
    theta = json.loads((REPO / "envs/hand_tuned_v1.json").read_text())["theta"]
    (tmp_path / "theta.json").write_text(json.dumps(theta))  # path/to/theta.json
    (tmp_path / "run").mkdir()  # path/to/run: a run directory's summary.json
    (tmp_path / "run" / "summary.json").write_text(json.dumps({"final_mean": theta}))
    try:
        for line in commands(readme):
            if line.endswith("&"):
                servers.append(_start_server(line, tmp_path, ctx))
                ran.append(line)
                continue
            if owner(line) != readme:  # run where it first appears
                elsewhere.append(line)
                continue
            argv = _argv(line, tmp_path, ctx, readme)
            if argv is None:
                continue
            if argv[0] == "--compose":
                compose.append((line, argv[1], argv[2], argv[3:]))
                continue
            if argv[0] == "--inproc":
                inproc.append((line, *argv[1:]))
                continue
            shutil.rmtree(tmp_path / "hydra", ignore_errors=True)
            p = subprocess.run([PY, *argv], cwd=tmp_path, capture_output=True, text=True, env=env(), timeout=300)
            assert p.returncode == 0, f"{readme}: {line}\nran: {argv}\n{p.stderr[-3000:]}"
            ran.append(line)
    finally:
        for proc in servers:
            proc.terminate()
            proc.wait(timeout=60)
    if compose or inproc:
        _in_one_process(compose, inproc, tmp_path)
    ran += [c[0] for c in compose] + [x[0] for x in inproc]
    assert len(ran) + len(elsewhere) >= MINIMUM[readme][1] and len(compose) >= MINIMUM[readme][2], ran
    if readme == "README.md":
        assert any("benchmark.train algo=ereps updates=5" in r for r in ran)


def test_the_study_block_is_a_study_the_command_plans(tmp_path):
    """README.md's own study (its yaml block), found through hydra.searchpath outside the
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
    """README.md's plug-in section: a learner and its config in a user's directory, nothing in
    the repository touched."""
    block = next(b for b in blocks("bash") if "hydra.searchpath" in b and "PYTHONPATH" in b)
    (tmp_path / "examples").mkdir()
    shutil.copy(REPO / "examples/my_learner.py", tmp_path / "examples/my_learner.py")
    script = block.replace("python -m benchmark.train", f"{shlex.quote(PY)} -m benchmark.train")
    script = script.replace("updates=2", "updates=1 rollouts_per_update=4 eval_rollouts=1 env.time_limit=0.3 "
                                         f"env.num_threads=1 progress=false hydra.run.dir={tmp_path / 'run'}")
    p = subprocess.run(["bash", "-euo", "pipefail", "-c", script], cwd=tmp_path, capture_output=True, text=True,
                       env=env(), timeout=300)
    assert p.returncode == 0, script + "\n" + p.stderr[-3000:]
    assert json.loads((tmp_path / "run" / "summary.json").read_text())["algo"] == "my_cem2"
