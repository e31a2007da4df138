"""Where a study's jobs run: parallel processes here, a Slurm job array (submitit), a Ray cluster.

Every launcher runs the same unit, run_job_process(spec): a child Python process that runs one
job (benchmark.study.run_job) with its output appended to the job's log, and that dies with the
process that started it (Linux PR_SET_PDEATHSIG), so that a killed study, Ray worker or Slurm
task leaves no job running behind it. Its exit status is the job's: 0 done, 2 a config error the
job's log names, anything else a failure (a signal: minus its number).

    python -m benchmark.launchers '<job spec JSON>'     # one job in this process (what the child runs)
"""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
import traceback
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable

ROOT = Path(__file__).resolve().parents[1]  # the directory holding benchmark/, envs/, algos/


def _die_with_parent() -> None:
    """In the child, before exec: SIGKILL when the thread that started it ends (Linux)."""
    if sys.platform.startswith("linux"):
        import ctypes

        ctypes.CDLL("libc.so.6", use_errno=True).prctl(1, signal.SIGKILL)  # PR_SET_PDEATHSIG


def run_job_process(spec: dict[str, Any]) -> int:
    """One job in a child process, its output appended to spec['log']; returns the exit status."""
    log = Path(spec["log"])
    log.parent.mkdir(parents=True, exist_ok=True)
    env = dict(os.environ)
    env["PYTHONPATH"] = os.pathsep.join([str(ROOT), *filter(None, [env.get("PYTHONPATH")])])
    with open(log, "ab") as f:
        f.write(f"==== {time.strftime('%Y-%m-%d %H:%M:%S')} {spec['learner']} seed {spec['seed']} on "
                f"{os.uname().nodename}\n".encode())
        f.flush()
        return subprocess.run([sys.executable, "-m", "benchmark.launchers", json.dumps(spec)], stdin=subprocess.DEVNULL,
                              stdout=f, stderr=subprocess.STDOUT, env=env, preexec_fn=_die_with_parent).returncode


@dataclass
class Failure:
    job: Any  # benchmark.study.Job
    status: str  # the exit status, or what the engine reported
    log: str


@dataclass
class Outcome:
    ran: int = 0  # jobs that ran (or were collected from a finished run directory)
    failed: list[Failure] = field(default_factory=list)


class Progress:
    """The study's jobs as they finish: a progress bar (done, reused, running, failed, ETA) on a
    terminal, and one line per finished job on stdout, ending in the counts so far (so that a
    log, where no bar is drawn, says as much)."""

    def __init__(self, jobs: list, todo: list):
        from tqdm import tqdm

        self.total = len(jobs)
        self.counts = {"done": len(jobs) - len(todo), "reused": 0, "running": 0, "failed": 0}
        self.t0 = time.time()
        self.first = self.counts["done"]
        self.bar = tqdm(total=len(jobs), initial=self.counts["done"], unit="job", dynamic_ncols=True,
                        file=sys.stderr, smoothing=0.0, disable=not sys.stderr.isatty())
        self._show()

    def _show(self) -> None:
        self.bar.set_postfix(self.counts, refresh=True)

    def running(self, n: int) -> None:
        if n != self.counts["running"]:
            self.counts["running"] = n
            self._show()

    def _eta(self) -> str:
        finished = sum(self.counts[k] for k in ("done", "reused", "failed")) - self.first
        left = self.total - sum(self.counts[k] for k in ("done", "reused", "failed"))
        if finished <= 0 or left <= 0:
            return ""
        return f", ETA {time.strftime('%H:%M:%S', time.gmtime((time.time() - self.t0) / finished * left))}"

    def finished(self, line: str, kind: str) -> None:
        from tqdm import tqdm

        self.counts[kind] += 1
        self.bar.update(1)
        c = self.counts
        tqdm.write(f"{line}  [{c['done'] + c['reused']}/{self.total} done, {c['failed']} failed{self._eta()}]",
                   file=sys.stdout)
        sys.stdout.flush()
        self._show()

    def close(self) -> None:
        self.bar.close()


def launch(launcher: Any, threads: int, jobs: list, todo: list, runs: Path, on_finish: Callable[[], Any]) -> Outcome:
    """Run the jobs of `todo` on the launcher; on_finish() after each finished one (the study
    rewrites its JSON). A finished run directory is collected here, without simulating."""
    from benchmark import study

    outcome = Outcome()
    progress = Progress(jobs, todo)

    def done(job, rc: int | str, engine_log: str | None = None) -> None:
        ok = rc == 0 and study.status(job) == "done"
        if ok:
            outcome.ran += 1
            progress.finished(study._result_line(job), "done")
            on_finish()
        else:
            outcome.failed.append(Failure(job, str(rc), engine_log or job.log))
            progress.finished(f"{job.label}: FAILED (exit status {rc}; log {engine_log or job.log})", "failed")

    try:
        rest = []
        for job in todo:
            if study.status(job) == "reusable":
                study.run_job(job.spec())
                outcome.ran += 1
                progress.finished(study._result_line(job) + " (reused from its run directory)", "reused")
            else:
                rest.append(job)
        if rest:
            on_finish()
            {"local": _local, "slurm": _slurm, "ray": _ray}[launcher.name](launcher, threads, rest, runs, progress, done)
        elif outcome.ran:
            on_finish()
    finally:
        progress.close()
    return outcome


def _local(launcher: Any, threads: int, todo: list, runs: Path, progress: Progress, done: Callable) -> None:
    from concurrent.futures import FIRST_COMPLETED, ThreadPoolExecutor, wait

    workers = launcher.workers or max(1, len(os.sched_getaffinity(0)) // threads)
    pool = ThreadPoolExecutor(max_workers=workers)
    try:
        futures = {pool.submit(run_job_process, job.spec()): job for job in todo}
        pending = set(futures)
        while pending:
            progress.running(min(workers, len(pending)))
            finished, pending = wait(pending, timeout=1.0, return_when=FIRST_COMPLETED)
            for fut in finished:
                try:
                    rc = fut.result()
                except Exception as exc:  # noqa: BLE001  (the child could not start: named, not raised)
                    rc = f"{type(exc).__name__}: {exc}"
                done(futures[fut], rc)
        progress.running(0)
    finally:  # on Ctrl-C no queued job starts (the running ones got the terminal's SIGINT too)
        pool.shutdown(wait=True, cancel_futures=True)


def _slurm(launcher: Any, threads: int, todo: list, runs: Path, progress: Progress, done: Callable) -> None:
    import submitit

    folder = Path(launcher.folder) if launcher.folder else runs / "submitit"
    ex = submitit.AutoExecutor(folder=str(folder), cluster=launcher.cluster)
    params: dict[str, Any] = {"timeout_min": launcher.time_min, "cpus_per_task": launcher.cpus_per_task or threads,
                              "mem_gb": launcher.mem_gb, "slurm_array_parallelism": launcher.array_parallelism,
                              "name": f"study-{todo[0].study}"}
    if launcher.partition:
        params["slurm_partition"] = launcher.partition
    if launcher.account:
        params["slurm_account"] = launcher.account
    if launcher.setup:
        params["slurm_setup"] = list(launcher.setup)
    ex.update_parameters(**params)
    sub = ex.map_array(run_job_process, [j.spec() for j in todo])
    pending = dict(zip(sub, todo))
    print(f"submitted {len(sub)} jobs through submitit ({ex.cluster}); their logs: {folder}", file=sys.stderr)
    while pending:
        progress.running(len(pending))
        for sj in [s for s in pending if s.done()]:
            job = pending.pop(sj)
            try:
                rc: int | str = sj.result()
            except Exception as exc:  # noqa: BLE001  (killed, timed out, preempted: named, not raised)
                rc = f"submitit: {str(exc).strip().splitlines()[0] if str(exc).strip() else type(exc).__name__}"
            done(job, rc, None if rc == 0 or isinstance(rc, int) else str(sj.paths.stderr))
        if pending:
            time.sleep(1.0)
    progress.running(0)


def _ray(launcher: Any, threads: int, todo: list, runs: Path, progress: Progress, done: Callable) -> None:
    import ray

    started = not ray.is_initialized()
    if started:
        kwargs: dict[str, Any] = {"include_dashboard": False, "log_to_driver": False,
                                  "runtime_env": {"env_vars": {"PYTHONPATH": str(ROOT)}}}
        if launcher.address is None and launcher.num_cpus is not None:
            kwargs["num_cpus"] = launcher.num_cpus
        ray.init(address=launcher.address, **kwargs)
    try:
        task = ray.remote(num_cpus=threads, max_retries=0)(run_job_process)
        pending = {task.remote(job.spec()): job for job in todo}
        while pending:
            progress.running(len(pending))
            ready, _ = ray.wait(list(pending), num_returns=1, timeout=1.0)
            for ref in ready:
                job = pending.pop(ref)
                try:
                    rc: int | str = ray.get(ref)
                except Exception as exc:  # noqa: BLE001  (a lost worker or node: named, not raised)
                    rc = f"ray: {type(exc).__name__}"
                done(job, rc)
        progress.running(0)
    finally:
        if started:
            ray.shutdown()


def main(argv: list[str] | None = None) -> int:
    """The child: one job in this process. Exit 0 when its per-run file is written, 2 on a config
    error (one line), 1 on any other exception (its traceback in the log)."""
    from benchmark import study
    from benchmark.cli import is_checked, one_line

    argv = sys.argv[1:] if argv is None else argv
    try:
        study.run_job(json.loads(argv[0]))
    except Exception as exc:  # noqa: BLE001
        if is_checked(exc):
            print(f"error: {one_line(exc)}", flush=True)
            return 2
        traceback.print_exc()
        return 1
    return 0


if __name__ == "__main__":
    sys.exit(main())
