"""benchmark.study: a study config run as idempotent jobs, through its real command line.

The tiny study (2 learners x 2 seeds x 2 updates of 4 rollouts of 1 s) lives outside the
repository, found through hydra.searchpath as a user's study is."""

from __future__ import annotations

import json
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from benchmark import study

REPO = Path(__file__).resolve().parents[1]
TINY = """note: tiny
seeds: 0-1
overrides: [updates=2, rollouts_per_update=4, eval_rollouts=2, env.time_limit=1.0]
learners:
  cmaes: {algo: cmaes, label: CMA-ES}
  random: {algo: random, overrides: [algo.recenter=true], label: random search}
"""


def write_study(conf: Path, name: str, text: str) -> Path:
    (conf / "study").mkdir(parents=True, exist_ok=True)
    (conf / "study" / f"{name}.yaml").write_text(text)
    return conf


def cli(conf: Path, *args: str, name: str = "tiny", timeout: float = 600, **kw) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "benchmark.study", f"study={name}",
                           f"hydra.searchpath=[file://{conf}]", *args], capture_output=True, text=True,
                          timeout=timeout, cwd=REPO, **kw)


def results(out: Path) -> dict:
    return study.results_of(json.loads((out / "study.json").read_text()))


def starts(log: Path) -> int:
    """How often a job's process started (one header line per start)."""
    return log.read_text().count("==== ") if log.exists() else 0


@pytest.fixture(scope="module")
def local_run(tmp_path_factory):
    """The tiny study run once by launcher=local (2 workers)."""
    tmp = tmp_path_factory.mktemp("local")
    conf = write_study(tmp / "conf", "tiny", TINY)
    proc = cli(conf, f"out={tmp / 'out'}", f"runs={tmp / 'runs'}", "launcher.workers=2")
    assert proc.returncode == 0, proc.stderr[-2000:]
    return tmp, conf, proc


def test_local_study_writes_per_run_files_and_the_study_json(local_run):
    tmp, conf, proc = local_run
    out = tmp / "out"
    data = json.loads((out / "study.json").read_text())
    assert data["complete"] and set(data["learners"]) == {"cmaes", "random"}
    assert data["learners"]["random"]["label"] == "random search" and data["learners"]["cmaes"]["seeds"] == [0, 1]
    for key in ("cmaes", "random"):
        for seed in (0, 1):
            rec = json.loads((out / key / f"seed{seed}.json").read_text())
            assert rec["seed"] == seed and rec["learner"] == key and len(rec["definition"]) == 64
            assert rec["machine"]["cpu"] and rec["updates"] == 2 and rec["rollouts_used"] == 8
            assert starts(tmp / "runs" / key / f"seed{seed}.log") == 1
    assert f"study JSON: {out / 'study.json'}" in proc.stdout
    assert proc.stdout.count(" done, 0 failed") == 4  # one line per finished job
    # seeds differ, so do their definitions; the learners' too
    defs = {json.loads((out / k / f"seed{s}.json").read_text())["definition"] for k in ("cmaes", "random") for s in (0, 1)}
    assert len(defs) == 4


def test_a_finished_study_is_skipped_without_simulating_and_dry_run_says_done(local_run):
    tmp, conf, _ = local_run
    out, runs = tmp / "out", tmp / "runs"
    before = (out / "study.json").stat().st_mtime_ns
    again = cli(conf, f"out={out}", f"runs={runs}")
    assert again.returncode == 0, again.stderr[-2000:]
    assert all(starts(runs / k / f"seed{s}.log") == 1 for k in ("cmaes", "random") for s in (0, 1))
    assert (out / "study.json").stat().st_mtime_ns == before  # nothing ran, the results are the file's
    dry = cli(conf, f"out={out}", f"runs={runs}", "dry_run=true")
    assert dry.returncode == 0 and "jobs: 4 done of 4" in dry.stdout
    assert dry.stdout.count("done ") >= 4


def test_a_job_another_study_ran_is_copied_not_rerun(local_run):
    """A study beside the tiny one whose learner has the tiny study's random-search config under
    another key: its jobs are copied from the tiny study's per-run files (no process starts), name
    where they come from, and aggregate to the same results; reuse=false would run them."""
    tmp, conf, _ = local_run
    twin = TINY.replace("note: tiny", "note: twin").replace("  cmaes: {algo: cmaes, label: CMA-ES}\n", "") \
        .replace("  random:", "  rs_again:")
    write_study(conf, "twin", twin)
    out, runs = tmp / "twin", tmp / "twin_runs"  # beside tmp / "out"
    dry = cli(conf, f"out={out}", f"runs={runs}", "dry_run=true", name="twin")
    assert dry.returncode == 0 and "jobs: 2 copy of 2" in dry.stdout and "<- " in dry.stdout, dry.stdout
    off = cli(conf, f"out={out}", f"runs={runs}", "dry_run=true", "reuse=false", name="twin")
    assert off.returncode == 0 and "jobs: 2 to run of 2" in off.stdout, off.stdout
    proc = cli(conf, f"out={out}", f"runs={runs}", name="twin")
    assert proc.returncode == 0, proc.stderr[-2000:]
    assert proc.stdout.count("copied from") == 2 and not list(runs.rglob("seed*.log"))  # no job started
    for seed in (0, 1):
        mine = json.loads((out / "rs_again" / f"seed{seed}.json").read_text())
        theirs = json.loads((tmp / "out" / "random" / f"seed{seed}.json").read_text())
        assert mine["copied_from"] == f"out/random/seed{seed}.json"
        assert mine["study"] == "twin" and mine["learner"] == "rs_again"
        assert mine["definition"] == theirs["definition"] and mine["final_mean"] == theirs["final_mean"]
    a = json.loads((out / "study.json").read_text())["learners"]["rs_again"]
    b = json.loads((tmp / "out" / "study.json").read_text())["learners"]["random"]
    for key in ("seeds", "final_success_fraction", "final_mean_duration_per_seed", "rollouts_used_per_seed"):
        assert a[key] == b[key], key
    bad = cli(conf, f"out={out}", "reuse=maybe", name="twin")
    assert bad.returncode == 2 and "reuse must be true or false" in bad.stderr, bad.stderr


@pytest.mark.slow
def test_ray_and_submitit_give_the_local_study_json(local_run):
    """The same jobs on a Ray instance the command starts here, and through submitit's
    LocalExecutor, end with the study JSON of launcher=local."""
    tmp, conf, _ = local_run
    want = results(tmp / "out")
    for launcher in (["launcher=ray", "launcher.num_cpus=2"], ["launcher=slurm", "launcher.cluster=local"]):
        name = launcher[0].split("=")[1]
        proc = cli(conf, f"out={tmp / name}", f"runs={tmp / (name + '_runs')}", *launcher)
        assert proc.returncode == 0, (name, proc.stdout[-2000:], proc.stderr[-3000:])
        assert results(tmp / name) == want, name


@pytest.mark.slow
def test_kill_9_of_the_study_then_the_same_command_ends_as_an_uninterrupted_run(local_run, tmp_path):
    """One job at a time; the study process is killed with SIGKILL once two jobs are done and, if
    the timing allows, a third has checkpointed its first update. Its job dies with it
    (PR_SET_PDEATHSIG); the rerun starts no finished job again (counted by the job logs' start
    lines), resumes the checkpointed one, and ends with the uninterrupted run's study JSON."""
    conf = write_study(tmp_path / "conf", "tiny", TINY)
    out, runs = tmp_path / "out", tmp_path / "runs"
    proc = subprocess.Popen([sys.executable, "-m", "benchmark.study", "study=tiny", f"hydra.searchpath=[file://{conf}]",
                             f"out={out}", f"runs={runs}", "launcher.workers=1"], cwd=REPO,
                            stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)

    from benchmark.runlog import checkpoint_paths

    def unfinished_checkpointed() -> list[Path]:  # a complete checkpoint, no summary yet
        return [d for d in runs.glob("*/seed*") if d.is_dir() and checkpoint_paths(d)
                and not (d / "summary.json").exists()]

    deadline = time.time() + 600
    while time.time() < deadline:
        n = len(list(out.glob("*/seed*.json")))
        if n >= 3 or (n == 2 and unfinished_checkpointed()):
            break
        time.sleep(0.01)
    proc.send_signal(signal.SIGKILL)
    proc.wait(timeout=60)
    finished = {p.relative_to(out) for p in out.glob("*/seed*.json")}
    interrupted = [d for d in unfinished_checkpointed()]
    assert 2 <= len(finished) < 4
    time.sleep(1.0)
    alive = subprocess.run(["pgrep", "-f", f"benchmark.launchers.*{runs}"], capture_output=True, text=True).stdout
    assert not alive.strip(), "a job outlived the killed study"
    again = cli(conf, f"out={out}", f"runs={runs}", "launcher.workers=1")
    assert again.returncode == 0, again.stderr[-2000:]
    for rel in finished:
        assert starts(runs / rel.parent / f"{rel.stem}.log") == 1, f"{rel} ran again"
    for d in interrupted:
        assert "resuming" in (d.parent / f"{d.name}.log").read_text()
    assert results(out) == results(local_run[0] / "out")


def test_a_failing_job_fails_alone_and_is_named(tmp_path):
    """A learner whose override the env refuses (only when it is built): its jobs fail with their
    log and exit status, the other learner's finish, the study exits 1, and a rerun retries only
    the failed jobs."""
    conf = write_study(tmp_path / "conf", "mixed", """note: one learner cannot run
seeds: 0
overrides: [updates=1, rollouts_per_update=3, eval_rollouts=1, env.time_limit=0.5]
learners:
  good: {algo: random}
  heavy: {algo: random, overrides: [env.model.ball.mass=-1]}
""")
    out, runs = tmp_path / "out", tmp_path / "runs"
    proc = cli(conf, f"out={out}", f"runs={runs}", name="mixed")
    assert proc.returncode == 1, proc.stdout + proc.stderr
    log = runs / "heavy" / "seed0.log"
    assert f"FAILED heavy seed 0: exit status 2; log {log}" in proc.stderr
    assert "ball.mass" in log.read_text()
    assert (out / "good" / "seed0.json").exists() and not (out / "heavy" / "seed0.json").exists()
    data = json.loads((out / "study.json").read_text())
    assert not data["complete"] and data["learners"]["good"]["n_seeds"] == 1
    again = cli(conf, f"out={out}", f"runs={runs}", name="mixed")
    assert again.returncode == 1 and starts(log) == 2 and starts(runs / "good" / "seed0.log") == 1


@pytest.mark.parametrize("text, args, message", [
    (TINY.replace("note: tiny", "note: tiny\nseedz: 3"), [], "unknown key 'study.seedz' (= 3); allowed: study.note,"),
    (TINY.replace("{algo: cmaes, label", "{algo: cmaes, lable"), [], "unknown key 'study.learners.cmaes.lable'"),
    (TINY.replace("seeds: 0-1", "seeds: 0-1\nthreads: two"), [], "study.threads must be an int (got 'two')"),
    (TINY.replace("seeds: 0-1", "seeds: 0-1\nthreads: 0"), [], "study.threads must be an int >= 1 (got 0)"),
    (TINY.replace("{algo: cmaes, label: CMA-ES}", "{label: CMA-ES}"), [], "study.learners.cmaes.algo is required"),
    (TINY.replace("algo: cmaes", "algo: nosuch"), [], "study.learners.cmaes:"),
    (TINY.replace("overrides: [updates=2", "overrides: [updatez=2"), [], "study.learners.cmaes:"),
    (TINY.replace("overrides: [updates=2", "overrides: [seed=3, updates=2"), [], "sets seed"),
    (TINY.replace("seeds: 0-1", "seeds: 3-1"), [], "study.seeds must list ints"),
    (TINY, ["launcher.adress=auto"], "unknown key 'launcher.adress' (= auto); allowed: launcher.name, launcher.workers"),
    (TINY, ["launcher=kubernetes"], "launcher"),
    (TINY, ["updates=3"], "unknown key 'updates'"),
    (TINY, ["dry_run=maybe"], "dry_run"),
    (TINY, ["learners=cmaes,ppo"], "learners = 'cmaes,ppo' must name learners of the study: a comma list of ['cmaes', 'random']"),
])
def test_a_bad_study_config_fails_in_one_line_before_any_job(tmp_path, text, args, message):
    conf = write_study(tmp_path / "conf", "tiny", text)
    proc = cli(conf, f"out={tmp_path / 'out'}", f"runs={tmp_path / 'runs'}", *args, timeout=300)
    assert proc.returncode == 2, proc.stdout + proc.stderr
    lines = proc.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("error: ") and message in lines[0], lines
    assert not (tmp_path / "runs").exists() and not (tmp_path / "out").exists()


def test_a_selection_runs_its_jobs_and_the_study_json_counts_the_whole_study(tmp_path):
    conf = write_study(tmp_path / "conf", "tiny", TINY)
    out, runs = tmp_path / "out", tmp_path / "runs"
    proc = cli(conf, f"out={out}", f"runs={runs}", "learners=random", "seeds=0,1")
    assert proc.returncode == 0, proc.stderr[-2000:]
    assert sorted(p.name for p in out.glob("*/seed*.json")) == ["seed0.json", "seed1.json"]
    assert not (out / "cmaes").exists() and "(2/4 jobs done (2/2 selected))" in proc.stdout
    data = json.loads((out / "study.json").read_text())
    assert not data["complete"] and data["learners"]["random"]["seeds"] == [0, 1]
    assert data["learners"]["cmaes"]["jobs"] == 2 and "seeds" not in data["learners"]["cmaes"]
    dry = cli(conf, f"out={out}", f"runs={runs}", "dry_run=true")
    assert dry.returncode == 0 and "jobs: 2 to run, 2 done of 4" in dry.stdout, dry.stdout


def test_unknown_study_names_the_known_ones(tmp_path):
    proc = subprocess.run([sys.executable, "-m", "benchmark.study", "study=nosuch"], capture_output=True, text=True,
                          cwd=REPO, timeout=300)
    assert proc.returncode == 2 and "v1_thesis" in proc.stderr and "hydra.searchpath" in proc.stderr
    helped = subprocess.run([sys.executable, "-m", "benchmark.study", "--help"], capture_output=True, text=True,
                            cwd=REPO, timeout=300)
    assert helped.returncode == 0 and "launcher=ray" in helped.stdout and "v1_fig6_1" in helped.stdout


def test_every_committed_study_is_exactly_what_its_config_defines():
    """dry_run's answer for every committed study: every job with a per-run file done (the file
    carries the definition today's config gives), the others still to run only in a study whose
    JSON says it is not complete, and the study JSON aggregates exactly those files."""
    committed = sorted(p.parent.name for p in (REPO / "results" / "studies").glob("*/study.json"))
    assert len(committed) >= 10 and set(committed) <= set(study.study_names())
    for name in committed:
        _, cfg, _, _ = study.load([f"study={name}"])
        jobs = study.plan(name, cfg, None, REPO / "results" / "studies" / name, REPO / "outputs" / "studies" / name)
        states = {j.label: study.status(j) if Path(j.result).exists() else "no file" for j in jobs}
        data = json.loads((REPO / "results" / "studies" / name / "study.json").read_text())
        allowed = {"done"} if data["complete"] else {"done", "no file"}
        assert set(states.values()) <= allowed and "done" in states.values(), \
            (name, {k: v for k, v in states.items() if v != "done"})
        again = study.study_json(name, cfg, jobs, data["provenance"]["command"], time.time())
        assert study.results_of(again) == study.results_of(data), name


def test_definitions_ignore_the_thread_count_and_follow_what_decides_results():
    base = ["algo=random", "seed=0", "progress=false", "updates=2"]
    d = study.definition_hash(study.train_definition(study.compose_train(base)))
    assert d == study.definition_hash(study.train_definition(study.compose_train([*base, "env.num_threads=2"])))
    for change in ("seed=1", "env.physics=v0", "env.model.ball.mass=0.0571", "noise=none", "updates=3",
                   "algo.recenter=true"):
        assert study.definition_hash(study.train_definition(study.compose_train([*base, change]))) != d, change


def test_a_learner_field_at_its_neutral_value_leaves_the_definition_as_before_the_field():
    """CrepsConfig.context_columns at null (every column: the code that ran before the field) is
    not in the fingerprint, so runs from before the field keep their definition; any other value
    is, and changes it. A committed per-run file from before the field has the definition that
    today's config gives (v2_learners' creps_ctx_500 seed 0, run before context_columns existed)."""
    from benchmark import train

    base = ["algo=creps", "seed=0", "progress=false", "env.physics=v2", "env=contextual"]
    fp = train.fingerprint(train.resolve(study.compose_train(base))[0])
    assert "context_columns" not in fp["algo"] and "ridge" in fp["algo"]
    d = study.definition_hash(study.train_definition(study.compose_train(base)))
    assert d == study.definition_hash(study.train_definition(study.compose_train([*base, "algo.context_columns=null"])))
    assert d != study.definition_hash(study.train_definition(study.compose_train([*base, "algo.context_columns=[4]"])))
    _, cfg, _, _ = study.load(["study=v2_learners"])
    job, = [j for j in study.plan("v2_learners", cfg, [0], REPO / "results" / "studies" / "v2_learners",
                                  Path("/tmp/runs")) if j.learner == "creps_ctx_500"]
    committed = json.loads(Path(job.result).read_text())
    assert committed["definition"] == job.definition
    assert train.neutral_fields("ereps") == {} and train.neutral_fields("no-such-learner") == {}


def test_plan_sets_the_seed_as_composing_it_would():
    """plan() composes each learner once and sets the seed in its definition: the same hash as
    composing the job's own overrides."""
    _, cfg, _, _ = study.load(["study=smoke"])
    jobs = study.plan("smoke", cfg, [1], Path("/tmp/out"), Path("/tmp/runs"))
    assert [j.seed for j in jobs] == [1, 1]
    for j in jobs:
        assert j.definition == study.definition_hash(study.train_definition(study.compose_train(j.overrides)))


@settings(max_examples=200, deadline=None)
@given(st.lists(st.one_of(st.integers(0, 300).map(str),
                          st.tuples(st.integers(0, 300), st.integers(0, 300)).map(lambda t: f"{min(t)}-{max(t)}")),
                min_size=1, max_size=6))
def test_parse_seeds_reads_what_it_is_given(parts):
    want = set()
    for p in parts:
        lo, _, hi = p.partition("-")
        want |= set(range(int(lo), int(hi or lo) + 1))
    assert study.parse_seeds(",".join(parts)) == sorted(want)


@settings(max_examples=300, deadline=None)
@given(st.text(max_size=20))
def test_parse_seeds_refuses_anything_else_with_a_config_error(text):
    try:
        seeds = study.parse_seeds(text)
    except study.ConfigError as exc:
        assert "seeds must list ints" in str(exc)
    else:
        assert seeds and all(isinstance(s, int) and s >= 0 for s in seeds)
