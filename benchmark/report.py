"""The comparison report: learners compared with honest uncertainty, built on rliable.

    python -m benchmark.report study=v1_thesis --allow-mixed-protocols --out results/studies/v1_thesis/report
    python -m benchmark.report study=v1_fig6_1 --learners robust_n25 lab_n25 --out DIR

Per learner of the studies given (benchmark.study's per-run files, read through the one summary
schema): the IQM of the final mean-policy duration, the success rate, the performance profile,
the probability of improvement of every pair and sample-efficiency curves, each with a
stratified bootstrap 95 % interval over seeds. Runs of different physics versions or protocols
are refused unless a flag allows them. Writes <out>/README.md, <out>/report.json and the figures;
`--readme FILE` rewrites a marked block of FILE with the comparison table. The details: HELP
(`--help`).
"""

from __future__ import annotations

import argparse
import json
import re
import shlex
import sys
import warnings
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Optional

import numpy as np

from benchmark.cli import ConfigError, argparse_command, check_writable
from benchmark.common import wilson_interval as wilson

BEGIN, END = "<!-- report:begin -->", "<!-- report:end -->"

#: the command's --help: what it reads, computes, refuses and writes
HELP = """The comparison report: learners compared with honest uncertainty, built on rliable.

    python -m benchmark.report study=v1_thesis --allow-mixed-protocols --out results/studies/v1_thesis/report
    python -m benchmark.report study=v1_fig6_1 --learners robust_n25 lab_n25 --out DIR
    python -m benchmark.report study=v1_thesis study=mine --allow-mixed-protocols --out DIR

Inputs: studies of `benchmark.study`, each `study=<name>` (results/studies/<name>),
`study=<folder>` or a study folder or study.json path; their per-run files are read through
benchmark.study.read_study. A learner is (study, learner key), named by its study config's
`label` and coloured by its place in the study config (benchmark.style: the same name and colour
as in benchmark.figures); `--learners` keeps some of them (a key, or <study>:<key> where two
studies share a key). Every run is read through the one summary schema
(benchmark.contract.TrainSummary), so episodic learners and PPO are read alike.

Per learner, over its seeds (rliable; one task, so the stratified bootstrap resamples seeds):
- IQM (rliable.metrics.aggregate_iqm: scipy's trim_mean cutting int(0.25 n) seeds from each end)
  of the final mean-policy duration, with a stratified bootstrap 95 % interval
  (rliable.library.get_interval_estimates, percentile method). With n <= 3 seeds it cuts none (the
  IQM is the plain mean), with n = 4 one from each end (the mean of the middle two: the median);
  the report says so for every learner with fewer than 5 seeds;
- success rate: the share of seeds whose final mean policy reached the time limit in every one
  of its evaluations (`final_success`), with a Wilson 95 % interval and rliable's bootstrap one;
- the performance profile: the share of seeds whose final mean-policy duration is >= tau, for
  tau from 0 to the time limit (at tau = the limit it is the success rate), with bootstrap bands;
- the probability of improvement P(X > Y) of every pair (Mann-Whitney U / (n m): ties count
  half), with bootstrap intervals;
- sample-efficiency curves: the IQM of the mean-policy duration with 95 % intervals against
  learning rollouts and against experience seconds (simulated robot time of the learning
  rollouts). Where the runs were not all evaluated at the same points (experience seconds
  always differ between seeds; a step-based learner's episodes per update vary) each run's
  curve is interpolated linearly onto a common grid (GRID_POINTS even steps up to each
  learner's end, merged, so that a short budget beside a long one still gets its points), and a
  learner's curve stops where its shortest run ends (never extrapolated); report.json and
  README.md say which axis was interpolated.

Refused, each on one line (exit 2), unless a flag allows it: runs of different physics
versions (`physics`; a summary without it ran v0; --allow-mixed-physics), of different
protocols (benchmark.contract.PROTOCOL: budget, evaluations, time limit, init, noise;
--allow-mixed-protocols), a learner with fewer than 2 completed seeds (intervals need at least
2 seeds; --allow-single-seed draws it with a visible warning). A run that failed (a per-run file
with `error`) counts as not successful and has no duration; it is listed. A study still running
(`complete: false`) is reported with the runs it has, with a warning (a learner with none yet is
left out and named). Runs made on more than one CPU kind (the per-run files' `machine.cpu`) are
reported with a warning: the same physics definition rounded differently, alike in distribution,
not bit for bit.

Writes <out>/README.md (tables, the figures, the command and machine), <out>/report.json (every
number) and the figures as PNG. `--readme FILE` rewrites the block between
`<!-- report:begin -->` and `<!-- report:end -->` in FILE with the comparison table (generated,
never typed); everything outside the block is left as it is, and a second run changes nothing
(the bootstrap is seeded: --seed). `--readme-block NAME` writes the block between
`<!-- report:NAME:begin -->` and `<!-- report:NAME:end -->` instead, so that one README holds the
tables of several reports (the thesis budget's and the longer one's).
"""


def markers(name: Optional[str] = None) -> tuple[str, str]:
    """The begin and end markers of the README block `name` (None: the default block)."""
    if name is None:
        return BEGIN, END
    if not re.fullmatch(r"[a-z0-9][a-z0-9_-]*", name):
        raise ConfigError(f"--readme-block must be lower-case letters, digits, - and _ (got {name!r})")
    return f"<!-- report:{name}:begin -->", f"<!-- report:{name}:end -->"

Z95 = 1.959963984540054  # the normal quantile of 0.975
FIGURES = {
    "aggregates": "aggregates.png",
    "performance_profile": "performance_profile.png",
    "probability_of_improvement": "probability_of_improvement.png",
    "sample_efficiency_rollouts": "sample_efficiency_rollouts.png",
    "sample_efficiency_experience": "sample_efficiency_experience.png",
}
GRID_POINTS = 61  # even steps per learner of the common grid of an interpolated sample-efficiency axis
PROFILE_POINTS = 101


# --- reading the runs -------------------------------------------------------------------------


@dataclass
class Run:
    learner: str  # the learner's id (benchmark.style.Learner.id)
    seed: int
    path: str  # the per-run file it was read from
    source: str  # the study it belongs to
    summary: Any  # TrainSummary, None for a failed run
    error: Optional[str] = None
    cpu: Optional[str] = None  # the CPU kind it ran on (its per-run file's machine.cpu)


def load_runs(inputs: list[str], select: Optional[list[str]] = None
              ) -> tuple[dict[str, list[Run]], list[dict[str, Any]], dict[str, Any]]:
    """Every run of the studies `inputs` (benchmark.style.load), grouped by learner id in
    study-config order; one record per study; and the learners (benchmark.style.Learner) by id.
    A learner without runs in a study still running is left out (its study's record names it)."""
    from benchmark import style
    from benchmark.contract import TrainSummary

    meta, sources = style.load(inputs, select)
    learners: dict[str, list[Run]] = {}
    for lr in meta:
        if not lr.runs:
            src = next(s for s in sources if s["study"] == lr.study)
            if src["complete"] is False:
                src.setdefault("not_started", []).append(lr.id)
                continue
        runs = []
        for f, raw in lr.runs:
            cpu = (raw.get("machine") or {}).get("cpu")
            if raw.get("error"):
                runs.append(Run(lr.id, int(raw["seed"]), str(f), lr.study, None, str(raw["error"]), cpu))
            else:
                runs.append(Run(lr.id, int(raw["seed"]), str(f), lr.study, TrainSummary.from_dict(raw), cpu=cpu))
        learners[lr.id] = sorted(runs, key=lambda r: r.seed)
    for src in sources:
        src["learners"] = [k for k in src["learners"] if k in learners]
    return learners, sources, {lr.id: lr for lr in meta if lr.id in learners}


def _diff(a: dict, b: dict) -> str:
    keys = sorted(set(a) | set(b), key=str)
    return ", ".join(f"{k}: {a.get(k)!r} vs {b.get(k)!r}" for k in keys if a.get(k) != b.get(k))


def protocol_of(s: Any) -> dict[str, Any]:
    from benchmark.contract import PROTOCOL

    return {k: getattr(s, k) for k in PROTOCOL}


def check_runs(learners: dict[str, list[Run]], allow_mixed_physics: bool, allow_mixed_protocols: bool,
               allow_single_seed: bool) -> list[str]:
    """The refusals of the module docstring (ConfigError, one line); the warnings it draws anyway."""
    warns = []
    physics: dict[str, list[str]] = {}
    for learner, runs in learners.items():
        for r in runs:
            if r.summary is not None:
                physics.setdefault(r.summary.physics or "v0", [])
                if learner not in physics[r.summary.physics or "v0"]:
                    physics[r.summary.physics or "v0"].append(learner)
    if len(physics) > 1:
        what = "; ".join(f"{v}: {', '.join(ls)}" for v, ls in sorted(physics.items()))
        msg = f"the runs mix physics versions ({what})"
        if not allow_mixed_physics:
            raise ConfigError(f"{msg}; a report compares one physics version (--allow-mixed-physics draws them anyway)")
        warns.append(msg + ": the learners did not solve the same task")
    first: Optional[tuple[Run, dict]] = None
    for learner, runs in learners.items():
        for r in runs:
            if r.summary is None:
                continue
            p = protocol_of(r.summary)
            if first is None:
                first = (r, p)
            elif p != first[1]:
                msg = (f"the runs mix protocols ({first[0].learner} {first[0].path} vs {learner} {r.path}: "
                       f"{_diff(first[1], p)})")
                if not allow_mixed_protocols:
                    raise ConfigError(msg + "; --allow-mixed-protocols compares them anyway")
                if not any(w.startswith("the runs mix protocols") for w in warns):
                    warns.append(msg)
    if first is None:
        raise ConfigError("no completed run to report on (every run failed)")
    for learner, runs in learners.items():
        n = sum(r.summary is not None for r in runs)
        if n < 2:
            msg = (f"learner {learner} has {n} completed seed{'s' if n != 1 else ''} "
                   f"({', '.join(sorted({r.source for r in runs}))}): intervals need at least 2 seeds")
            if n == 0 or not allow_single_seed:
                raise ConfigError(msg + ("" if n == 0 else "; run more seeds, or --allow-single-seed draws it with a warning"))
            warns.append(msg + ": its intervals are a single point, not an uncertainty")
    return warns


def machine_kinds(learners: dict[str, list[Run]]) -> list[str]:
    """A warning where the runs come from more than one CPU kind (their per-run files'
    machine.cpu): benchmark.study reuses a run by its machine-independent definition, and another
    CPU rounds the same physics differently, so the runs agree in distribution, not bit for bit."""
    kinds: dict[str, int] = {}
    for runs in learners.values():
        for r in runs:
            if r.cpu:
                kinds[r.cpu] = kinds.get(r.cpu, 0) + 1
    if len(kinds) < 2:
        return []
    what = ", ".join(f"{n} runs on {k}" for k, n in sorted(kinds.items(), key=lambda kv: (-kv[1], kv[0])))
    return [f"the runs come from {len(kinds)} CPU kinds ({what}): the same physics definition rounded differently "
            "by other CPUs, alike in distribution, not bit for bit"]


def few_seeds(learners: dict[str, list[Run]], names: dict[str, str]) -> list[str]:
    """What rliable's IQM is for a learner with fewer than 5 completed seeds: scipy's trim_mean
    cuts int(0.25 n) seeds from each end, none for n <= 3, one for n = 4."""
    out = []
    for k, runs in learners.items():
        n = sum(r.summary is not None for r in runs)
        if 1 <= n <= 3:
            out.append(f"{names[k]} has {n} completed seed{'s' if n > 1 else ''}: its IQM trims none of them (int(0.25 x {n}) = 0 "
                       "from each end), so there the IQM is the plain mean")
        elif n == 4:
            out.append(f"{names[k]} has 4 completed seeds: its IQM drops the lowest and the highest, so there the "
                       "IQM is the mean of the middle two (the median), not a mean of all four")
    return out


# --- the statistics ---------------------------------------------------------------------------


def _bootstrap(scores: dict, func, reps: int, seed: int) -> tuple[dict, dict]:
    """rliable.library.get_interval_estimates, seeded. rliable 1.2's bootstraps draw their
    indices from numpy's global generator (np.random.choice; the random_state it passes to arch
    is not used for them), so the global generator is seeded here, freshly for every call (a
    learner's intervals do not depend on which other learners are in the report), and the
    caller's state is put back afterwards."""
    from rliable import library as rly

    state = np.random.get_state()
    try:
        np.random.seed(seed)
        with warnings.catch_warnings():
            warnings.filterwarnings("ignore", category=FutureWarning, module="arch")  # arch: RandomState deprecated
            warnings.filterwarnings("ignore", category=RuntimeWarning)  # a constant sample's edge cases
            return rly.get_interval_estimates(scores, func, reps=reps, random_state=np.random.RandomState(seed))
    finally:
        np.random.set_state(state)


def _estimates(scores: np.ndarray, func, reps: int, seed: int) -> tuple[np.ndarray, np.ndarray]:
    """The bootstrap of func on one learner's scores: the point estimate and [2, ...] interval."""
    point, ci = _bootstrap({"x": scores}, func, reps, seed)
    return np.asarray(point["x"], dtype=float), np.asarray(ci["x"], dtype=float)


# The statistics the bootstrap evaluates once per resample (10000 times per learner or pair) are
# numpy forms of rliable's: the same values, computed without scipy's per-call input handling,
# which costs about 1 ms a call and makes the report's pairwise part grow as learners^2 x reps
# (19 learners at 10000 resamples: about 45 min in scipy's wrappers). tests/test_report.py checks
# each against rliable's function on random and tied scores.


def trim_mean_25(a: np.ndarray) -> np.ndarray:
    """scipy.stats.trim_mean(a, 0.25, axis=0) as scipy computes it (partition, slice, mean): the
    same elements summed in the same order, so the same floats."""
    n = a.shape[0]
    low = int(0.25 * n)
    high = n - low
    return np.mean(np.partition(a, (low, high - 1), axis=0)[low:high], axis=0)


def aggregate_iqm(scores: np.ndarray) -> np.ndarray:
    """rliable.metrics.aggregate_iqm (trim_mean over all entries, axis=None) as a 1-element array."""
    return np.array([trim_mean_25(np.ravel(scores))])


def probability_of_improvement(scores_x: np.ndarray, scores_y: np.ndarray) -> float:
    """rliable.metrics.probability_of_improvement: P(X > Y) per task, ties counting half (the
    Mann-Whitney U of X over n m, which is what scipy's mannwhitneyu returns for X), averaged over
    tasks. Identical columns give 0.5 in both."""
    x = np.asarray(scores_x, dtype=float)[:, None, :]
    y = np.asarray(scores_y, dtype=float)[None, :, :]
    u = (x > y).sum(axis=(0, 1)) + 0.5 * (x == y).sum(axis=(0, 1))
    return float(np.mean(u / (x.shape[0] * y.shape[1])))


def iqm_columns(scores: np.ndarray) -> np.ndarray:
    """rliable.metrics.aggregate_iqm of each column of scores [runs, 1, points] (vectorised)."""
    return np.atleast_1d(trim_mean_25(scores.reshape(scores.shape[0] * scores.shape[1], -1)))


def fraction_at_least(scores: np.ndarray, taus: np.ndarray) -> np.ndarray:
    """The performance profile: for each tau, the share of scores >= tau (within 1e-9)."""
    return np.mean(np.ravel(scores)[:, None] >= taus[None, :] - 1e-9, axis=0)


def _curve(runs: list[Run], axis: str, grid: Optional[np.ndarray]) -> Optional[tuple[np.ndarray, np.ndarray]]:
    """[runs, points] mean-policy durations on grid (None: exact shared points), the x values used."""
    xs, ys = [], []
    for r in runs:
        x = getattr(r.summary, axis)
        if x is None:
            return None
        xs.append(np.asarray(x, dtype=float))
        ys.append(np.asarray(r.summary.mean_policy_duration_per_update, dtype=float))
    if grid is None:
        return xs[0], np.stack(ys)
    end = min(x[-1] for x in xs)
    g = grid[grid <= end + 1e-9]
    return g, np.stack([np.interp(g, x, y) for x, y in zip(xs, ys)])


def sample_efficiency(learners: dict[str, list[Run]], axis: str, reps: int, seed: int) -> dict[str, Any]:
    done = {k: [r for r in v if r.summary is not None] for k, v in learners.items()}
    have = {k: v for k, v in done.items() if all(getattr(r.summary, axis) is not None for r in v)}
    missing = sorted(set(done) - set(have))
    if not have:
        return {"axis": axis, "learners": {}, "missing": missing, "interpolated": False, "grid": None}
    points = {tuple(getattr(r.summary, axis)) for v in have.values() for r in v}
    interpolated = len(points) > 1
    grid = None
    if interpolated:
        ends = [min(float(getattr(r.summary, axis)[-1]) for r in v) for v in have.values()]
        grid = np.unique(np.concatenate([np.linspace(0.0, e, GRID_POINTS) for e in ends]))
    out: dict[str, Any] = {}
    for learner, runs in have.items():
        x, y = _curve(runs, axis, grid)
        point, ci = _estimates(y[:, None, :], iqm_columns, reps, seed)
        out[learner] = {"x": x.tolist(), "iqm": point.tolist(), "ci_low": ci[0].tolist(), "ci_high": ci[1].tolist(),
                        "n_seeds": len(runs)}
    return {"axis": axis, "interpolated": interpolated, "grid": None if grid is None else grid.tolist(),
            "learners": out, "missing": missing}


def compute(learners: dict[str, list[Run]], reps: int, seed: int, meta: dict[str, Any]) -> dict[str, Any]:
    """Every number of the report; meta: the learners (benchmark.style.Learner) by id."""
    from rliable import metrics  # aggregate_mean is plain numpy; the other statistics: the numpy forms above

    per: dict[str, Any] = {}
    for learner, runs in learners.items():
        done = [r for r in runs if r.summary is not None]
        final = np.asarray([r.summary.final_mean_duration for r in done], dtype=float)
        success = np.asarray([r.summary is not None and bool(r.summary.final_success) for r in runs])  # failed: no
        iqm, iqm_ci = _estimates(final[:, None], aggregate_iqm, reps, seed)
        rate, rate_ci = _estimates(success.astype(float)[:, None], lambda s: np.array([metrics.aggregate_mean(s)]),
                                   reps, seed)
        k, n = int(success.sum()), len(runs)
        ever = [r.summary.rollouts_to_first_success for r in done if r.summary.first_success_update is not None]
        s0 = done[0].summary
        per[learner] = {
            "display": meta[learner].label, "study": meta[learner].study, "key": meta[learner].key,
            "position": meta[learner].position, "colour": meta[learner].colour,
            "algo": s0.algo, "kind": s0.kind, "physics": s0.physics or "v0", "protocol": protocol_of(s0),
            "algo_config": {k2: v for k2, v in (s0.algo_config or {}).items() if k2 != "seed"},
            "sources": sorted({r.source for r in runs}),
            "seeds": [r.seed for r in runs], "n_seeds": n, "n_completed": len(done),
            "failed_runs": [{"seed": r.seed, "error": r.error, "path": r.path} for r in runs if r.summary is None],
            "cpu_kinds": {c: sum((r.cpu or "unknown") == c for r in runs)
                          for c in sorted({r.cpu or "unknown" for r in runs})},
            "completed_seeds": [r.seed for r in done],
            "final_mean_duration_per_seed": final.tolist(),  # of completed_seeds
            "final_success_per_seed": success.tolist(),  # of seeds
            "iqm_final_mean_duration": {"point": float(iqm[0]), "ci_low": float(iqm_ci[0, 0]),
                                        "ci_high": float(iqm_ci[1, 0])},
            "median_final_mean_duration": float(np.median(final)),
            "mean_final_mean_duration": float(final.mean()),
            "success_rate": {"successes": k, "n": n, "point": k / n,
                             "wilson_ci": list(wilson(k, n)),
                             "bootstrap_point": float(rate[0]),
                             "bootstrap_ci": [float(rate_ci[0, 0]), float(rate_ci[1, 0])]},
            "ever_success": {"seeds": len(ever), "n": n,
                             "median_rollouts_to_first_success": None if not ever or any(e is None for e in ever)
                             else float(np.median(ever))},
            "rollouts_used": sorted({int(r.summary.rollouts_used) for r in done}),
            "experience_seconds_mean": float(np.mean([r.summary.experience_seconds for r in done])),
            "time_limit": float(s0.time_limit),
        }
    order = sorted(per, key=lambda k: -per[k]["iqm_final_mean_duration"]["point"])
    limit = max(p["time_limit"] for p in per.values())
    taus = np.linspace(0.0, limit, PROFILE_POINTS)
    profile = {}
    for learner in order:
        final = np.asarray(per[learner]["final_mean_duration_per_seed"])[:, None]
        pt, ci = _estimates(final, lambda s: fraction_at_least(s, taus), reps, seed)
        profile[learner] = {"fraction": pt.tolist(), "ci_low": ci[0].tolist(), "ci_high": ci[1].tolist()}
    poi = []
    for i, x in enumerate(order):
        for y in order[i + 1:]:
            fx = np.asarray(per[x]["final_mean_duration_per_seed"])[:, None]
            fy = np.asarray(per[y]["final_mean_duration_per_seed"])[:, None]
            p, c = _bootstrap({"p": (fx, fy)}, probability_of_improvement, reps, seed)
            poi.append({"x": x, "y": y, "p": float(np.asarray(p["p"]).ravel()[0]),
                        "ci_low": float(np.asarray(c["p"]).ravel()[0]), "ci_high": float(np.asarray(c["p"]).ravel()[1])})
    return {
        "order": order, "learners": per,
        "performance_profile": {"tau": taus.tolist(), "score": "final mean-policy duration (s) >= tau",
                                "learners": profile},
        "probability_of_improvement": poi,
        "sample_efficiency": {"rollouts": sample_efficiency(learners, "rollouts_used_per_evaluated_update", reps, seed),
                              "experience_seconds": sample_efficiency(
                                  learners, "experience_seconds_per_evaluated_update", reps, seed)},
    }


# --- the figures ------------------------------------------------------------------------------


WARN_LINES = 4  # lines of warnings above a figure; the rest are in the report's README.md


def short_warning(w: str) -> str:
    """A warning's headline for a figure: its text up to the first ": " outside parentheses,
    without the parenthesised details that hold a path or a colon. A learner's label keeps its
    own parentheses ("eREPS (lab M-step), 500 rollouts has 3 completed seeds")."""
    out, group, depth = [], "", 0
    for i, ch in enumerate(w):
        if depth == 0 and w.startswith(": ", i):
            break
        if depth == 0 and ch != "(":
            out.append(ch)
            continue
        depth += (ch == "(") - (ch == ")")
        group += ch
        if depth == 0:
            if "/" not in group and ":" not in group:
                out.append(group)
            group = ""
    return re.sub(r"\s+", " ", "".join(out) + group).strip()


def _warn_title(ax, warns: list[str]) -> None:
    """The warnings, short (`short_warning`), in red above the figure, wrapped
    to the width of what is drawn and cut at WARN_LINES lines (the README has them all), so that
    many warnings do not widen the figure."""
    if warns:
        import textwrap

        short = [short_warning(w) for w in warns]
        fig = ax.figure
        box = fig.get_tightbbox(fig.canvas.get_renderer())  # inches: just above what is drawn
        w, h = fig.get_size_inches()
        width = max(40, int((box.x1 - box.x0) * 72 / (9 * 0.55)))  # characters of 9 pt text in the box
        lines = textwrap.wrap("WARNING: " + "; ".join(short), width)
        if len(lines) > WARN_LINES:
            lines = lines[:WARN_LINES - 1] + [f"... ({len(warns)} warnings in all: the report's README.md)"]
        fig.text((box.x0 + box.x1) / 2 / w, (box.y1 + 0.08) / h, "\n".join(lines), ha="center",
                 va="bottom", color="red", fontsize=9)


def draw(rep: dict[str, Any], out: Path, warns: list[str]) -> dict[str, str]:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from rliable import plot_utils

    from benchmark import style

    order = rep["order"]
    per = rep["learners"]
    names = {k: per[k]["display"] + ("  (1 seed!)" if per[k]["n_completed"] < 2 else "") for k in order}
    palette = {k: per[k]["colour"] for k in order}  # benchmark.style: the learner's colour in every figure
    colors = {names[k]: palette[k] for k in order}
    written = {}

    point = {names[k]: np.array([per[k]["iqm_final_mean_duration"]["point"], per[k]["success_rate"]["bootstrap_point"]])
             for k in order}
    interval = {names[k]: np.array([[per[k]["iqm_final_mean_duration"]["ci_low"], per[k]["success_rate"]["bootstrap_ci"][0]],
                                    [per[k]["iqm_final_mean_duration"]["ci_high"], per[k]["success_rate"]["bootstrap_ci"][1]]])
                for k in order}
    fig, axes = plot_utils.plot_interval_estimates(
        point, interval, metric_names=["IQM final duration (s)", "success rate"], algorithms=[names[k] for k in order],
        colors=colors, xlabel="final mean policy over seeds: point, 95 % bootstrap interval", subfigure_width=4.0,
        row_height=0.75, xlabel_y_coordinate=0.11 - 0.7 / (0.75 * max(len(order), 1)))  # 0.7 in under the axes
    limit = max(per[k]["time_limit"] for k in order)
    axes[0].set_xlim(0, limit * 1.02)
    axes[1].set_xlim(-0.02, 1.02)
    _warn_title(axes[0], warns)
    written["aggregates"] = _save(fig, out / FIGURES["aggregates"])

    pp = rep["performance_profile"]
    fig, ax = plt.subplots(figsize=(7, 4.5))
    plot_utils.plot_performance_profiles(
        {names[k]: np.asarray(pp["learners"][k]["fraction"]) for k in order}, np.asarray(pp["tau"]),
        performance_profile_cis={names[k]: (np.asarray(pp["learners"][k]["ci_low"]), np.asarray(pp["learners"][k]["ci_high"]))
                                 for k in order},
        colors=colors, xlabel=r"final mean-policy duration $\tau$ (s)", ylabel=r"fraction of seeds $\geq \tau$",
        ax=ax, labelsize="large", ticklabelsize="large")
    _legend_outside(ax)
    _warn_title(ax, warns)
    written["performance_profile"] = _save(fig, out / FIGURES["performance_profile"])

    poi = rep["probability_of_improvement"]
    if poi:
        fig, ax = plt.subplots(figsize=(5, 0.6 * len(poi) + 1.2))
        plot_utils.plot_probability_of_improvement(
            {f"{per[p['x']]['display']};{per[p['y']]['display']}": p["p"] for p in poi},
            {f"{per[p['x']]['display']};{per[p['y']]['display']}": np.array([p["ci_low"], p["ci_high"]]) for p in poi},
            pair_separator=";", ax=ax, xticks=[0.0, 0.25, 0.5, 0.75, 1.0])
        _warn_title(ax, warns)
        written["probability_of_improvement"] = _save(fig, out / FIGURES["probability_of_improvement"])

    for key, axis, xlabel in (("sample_efficiency_rollouts", "rollouts", "learning rollouts"),
                              ("sample_efficiency_experience", "experience_seconds", "experience (s of simulated robot time)")):
        se = rep["sample_efficiency"][axis]
        ls = [k for k in order if k in se["learners"]]
        if not ls:
            continue
        fig, ax = plt.subplots(figsize=(7, 4.5))
        # by rollouts, PPO's many short episodes would squeeze the rest: cut; experience seconds
        # are every learner's common currency, so that axis is drawn whole
        cut, beyond = x_cut({k: se["learners"][k]["x"][-1] for k in ls}) if axis == "rollouts" else (None, set())
        for k in ls:
            c = se["learners"][k]
            label = names[k] + (f" (to {c['x'][-1]:,.0f}: past the axis)" if k in beyond else "")
            ax.plot(c["x"], c["iqm"], color=palette[k], ls=style.linestyle(per[k]["position"]), lw=2,
                    marker=None if se["interpolated"] else "o", ms=3,
                    label=label)
            ax.fill_between(c["x"], c["ci_low"], c["ci_high"], color=palette[k], alpha=0.2)
        limit = max(per[k]["time_limit"] for k in order)
        ax.axhline(limit, color="k", lw=0.8, ls=":")
        ax.set_ylim(0, limit * 1.05)
        ends = [se["learners"][k]["x"][-1] for k in ls if k not in beyond]
        wide = min(ends) > 0 and max(ends) / min(ends) > 20  # e.g. a short budget beside a long one
        if wide:
            ax.set_xscale("symlog", linthresh=min(ends) / 5)
            ax.set_xlim(0, max(ends) * 1.1)
        elif cut is not None:
            ax.set_xlim(0, cut * 1.05)
        ax.set_xlabel(xlabel + (" (interpolated onto a common grid)" if se["interpolated"] else "")
                      + ("; symlog axis" if wide else ""))
        ax.set_ylabel("mean policy: IQM duration (s)")
        ax.set_title("IQM over seeds, 95 % stratified bootstrap intervals", fontsize=10)
        _legend_outside(ax)
        ax.grid(alpha=0.25)
        _warn_title(ax, warns)
        written[key] = _save(fig, out / FIGURES[key])
    return written


def x_cut(ends: dict[str, float]) -> tuple[Optional[float], set[str]]:
    """Where a sample-efficiency figure's x axis ends when a few learners run far longer than
    the rest (PPO's thousands of short episodes beside the episodic learners' 500 rollouts): at
    the longest of the learners that end within 1.5x the median end, with the learners that run
    past 1.5x that cut off (their labels say how far they go). (None, {}) when none does."""
    if not ends:
        return None, set()
    med = float(np.median(list(ends.values())))
    cut = max(e for e in ends.values() if e <= 1.5 * med)
    beyond = {k for k, e in ends.items() if e > 1.5 * cut}
    return (cut, beyond) if beyond else (None, set())


def _legend_outside(ax) -> None:
    """The legend right of the axes, so that it never covers a curve (savefig's tight bbox keeps it)."""
    ax.legend(loc="upper left", bbox_to_anchor=(1.01, 1.0), fontsize=9, frameon=False, borderaxespad=0.0)


def _save(fig, path: Path) -> str:
    import matplotlib.pyplot as plt

    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=110, bbox_inches="tight")
    plt.close(fig)
    return path.name


# --- the text ---------------------------------------------------------------------------------


def _ci(lo: float, hi: float, f: str = "{:.2f}") -> str:
    return f"[{f.format(lo)}, {f.format(hi)}]"


def _pct(lo: float, hi: float) -> str:
    return f"[{lo:.0%}, {hi:.0%}]"


def _budget(p: dict[str, Any]) -> str:
    if p["kind"] == "episodic" and len(p["rollouts_used"]) == 1:
        return f"{p['rollouts_used'][0]} rollouts"
    return f"{p['experience_seconds_mean']:,.0f} s of experience"


def comparison_table(rep: dict[str, Any]) -> str:
    """The one table (results/report/README.md and the --readme block)."""
    per = rep["learners"]
    limit = max(p["time_limit"] for p in per.values())
    n_eval = {p["protocol"]["eval_rollouts"] for p in per.values()}
    ev = f"{n_eval.pop()} " if len(n_eval) == 1 else ""
    lines = [f"| learner | budget | seeds | final mean-policy duration, IQM [95 % CI] (s) | median (s) | "
             f"final mean policy at {limit:g} s in all {ev}evals: seeds, rate [Wilson 95 %] [bootstrap 95 %] | "
             "seeds that ever did (median rollouts to the first) |",
             "|---|---|---|---|---|---|---|"]
    for k in rep["order"]:
        p = per[k]
        iqm, sr, ever = p["iqm_final_mean_duration"], p["success_rate"], p["ever_success"]
        med = ever["median_rollouts_to_first_success"]
        seeds = f"{p['n_seeds']}" + (f" ({p['n_seeds'] - p['n_completed']} failed)" if p["n_completed"] < p["n_seeds"] else "")
        warn = " (**1 seed: no interval**)" if p["n_completed"] < 2 else ""
        lines.append(
            f"| {p['display']}{warn} | {_budget(p)} | {seeds} | {iqm['point']:.2f} {_ci(iqm['ci_low'], iqm['ci_high'])} | "
            f"{p['median_final_mean_duration']:.2f} | {sr['successes']}/{sr['n']}, {sr['point']:.0%} "
            f"{_pct(*sr['wilson_ci'])} {_pct(*sr['bootstrap_ci'])} | "
            f"{ever['seeds']}/{ever['n']}" + ("" if med is None else f" ({med:.0f})") + " |")
    return "\n".join(lines) + "\n"


def readme_block(rep: dict[str, Any]) -> str:
    """What --readme writes between the markers: the table, what it is, and the command."""
    phys = sorted({p["physics"] for p in rep["learners"].values()})
    s = rep["settings"]
    return (f"Physics {', '.join(phys)}; generated by `{rep['command']}` from "
            f"{', '.join(f'`{x}`' for x in rep['inputs'])} (every number, the figures and the machine: "
            f"`{rep['out']}/README.md`, `{rep['out']}/report.json`). IQM: the interquartile mean over seeds "
            f"(rliable, stratified bootstrap, {s['reps']} resamples, percentile 95 % intervals).\n\n"
            + comparison_table(rep)
            + ("\n" + "\n".join(f"**Warning:** {w}." for w in rep["warnings"]) + "\n" if rep["warnings"] else ""))


def check_readme(path: Path, name: Optional[str] = None) -> str:
    """path's text, if it holds exactly one block `name` (else a ConfigError saying what is needed)."""
    begin, end = markers(name)
    text = path.read_text()
    if text.count(begin) != 1 or text.count(end) != 1 or text.index(begin) > text.index(end):
        raise ConfigError(f"--readme {path}: needs exactly one {begin} ... {end} block (the generated table goes there)")
    return text


def rewrite_readme(path: Path, block: str, name: Optional[str] = None) -> bool:
    """Replace the block `name` (between its markers) in path; True if the file changed."""
    begin, end = markers(name)
    text = check_readme(path, name)
    head, rest = text.split(begin, 1)
    _, tail = rest.split(end, 1)
    new = f"{head}{begin}\n{block.rstrip()}\n{end}{tail}"
    if new != text:
        path.write_text(new)
    return new != text


def report_readme(rep: dict[str, Any]) -> str:
    per, s = rep["learners"], rep["settings"]
    out = ["# Learners compared (benchmark.report)", ""]
    for w in rep["warnings"]:
        out.append(f"> **WARNING:** {w}.")
        out.append("")
    out += ["Generated by", "", "```bash", rep["command"], "```", "",
            f"Machine: {rep['machine']['platform']}, {rep['machine']['cpu']}, {rep['machine']['cpu_count']} CPUs; "
            f"Python {rep['machine']['python']}; " + ", ".join(f"{k} {v}" for k, v in rep["versions"].items()) + ".",
            "", "## Inputs", "", "| study | learners (label: key) | runs | physics | made by | the runs' CPUs |",
            "|---|---|---|---|---|---|"]
    for src in rep["sources"]:
        ph = sorted({per[k]["physics"] for k in src["learners"]})
        made = f"`{src['command']}`" if src.get("command") else "n/a"
        cpus: dict[str, int] = {}
        for k in src["learners"]:
            for c, n in per[k]["cpu_kinds"].items():
                cpus[c] = cpus.get(c, 0) + n
        on = ", ".join(f"{n} on {c}" for c, n in sorted(cpus.items(), key=lambda kv: (-kv[1], kv[0]))) or "n/a"
        learners = ", ".join(f"{per[k]['display']}: `{per[k]['key']}`" for k in src["learners"])
        out.append(f"| `{src['input']}` ({src['path']}) | {learners} | {src['runs']} | {', '.join(ph)} | {made} | {on} |")
        if src.get("not_started"):
            out.append(f"| | not started yet: {', '.join(src['not_started'])} | | | | |")
    protos = {json.dumps(per[k]["protocol"], sort_keys=True) for k in rep["order"]}
    out += [""]
    if len(protos) == 1:
        p = per[rep["order"][0]]["protocol"]
        out.append(f"Protocol (every run): {p['updates']} updates"
                   + (f" of {p['rollouts_per_update']} rollouts" if p["rollouts_per_update"] else "")
                   + f", mean policy evaluated {p['eval_rollouts']} times every {p['eval_every']} update(s), "
                   f"{p['time_limit']:g} s time limit, from {p['init_policy']}, noise {p['noise']}.")
    else:
        out.append("Protocols differ between learners (--allow-mixed-protocols):")
        out.append("")
        for k in rep["order"]:
            out.append(f"- {per[k]['display']}: `{json.dumps(per[k]['protocol'], sort_keys=True)}`")
    failed = [(k, f) for k in rep["order"] for f in per[k]["failed_runs"]]
    if failed:
        out += ["", "Failed runs (counted as not successful, no duration): "
                + "; ".join(f"{per[k]['display']} seed {f['seed']}: {f['error']}" for k, f in failed) + "."]
    out += ["", "## Final performance", "", comparison_table(rep),
            "The final mean policy is the learner's policy after its last update (an episodic learner's mean, "
            "PPO's policy network), evaluated `eval_rollouts` times and not told to the learner; its duration is "
            "the mean of those evaluations, and it succeeds when every one reached the time limit. IQM: the mean of the middle 50 % of seeds (25 % trimmed mean, "
            "`rliable.metrics.aggregate_iqm`, which cuts int(0.25 n) of n seeds from each end: none for n <= 3, where "
            "it is the plain mean, one for n = 4, where it is the median); intervals: `rliable.library.get_interval_estimates`, "
            f"{s['reps']} bootstrap resamples of the seeds (one task: the stratified bootstrap resamples seeds), "
            f"percentile 95 %, seeded ({s['seed']}). The success rate's Wilson interval is the binomial one for "
            "k of n seeds; its bootstrap interval collapses to a point when all or none of the seeds succeed, "
            "the Wilson interval does not.", "",
            f"![IQM and success rate]({FIGURES['aggregates']})", "",
            "## Performance profiles", "",
            "The share of seeds whose final mean-policy duration is at least tau (rliable's score distribution, "
            "with >= so that its right end is the success rate), with 95 % bootstrap bands.", "",
            f"![performance profiles]({FIGURES['performance_profile']})", ""]
    if rep["probability_of_improvement"]:
        out += ["## Probability of improvement", "",
                "P(X > Y): the probability that a seed of X ends with a longer final mean-policy duration than a "
                "seed of Y (Mann-Whitney U / (n m), ties count half; `rliable.metrics.probability_of_improvement`), "
                "with 95 % bootstrap intervals (seeds of X and Y resampled independently). P(Y > X) = 1 - P(X > Y).",
                "", "| X | Y | P(X > Y) [95 % CI] |", "|---|---|---|"]
        for p in rep["probability_of_improvement"]:
            out.append(f"| {per[p['x']]['display']} | {per[p['y']]['display']} | {p['p']:.2f} "
                       f"{_ci(p['ci_low'], p['ci_high'])} |")
        out += ["", f"![probability of improvement]({FIGURES['probability_of_improvement']})", ""]
    out += ["## Sample efficiency", ""]
    for axis, key, what in (("rollouts", "sample_efficiency_rollouts", "learning rollouts"),
                            ("experience_seconds", "sample_efficiency_experience", "experience seconds")):
        se = rep["sample_efficiency"][axis]
        if not se["learners"]:
            out += [f"Against {what}: no learner records it.", ""]
            continue
        how = (f"each run's curve interpolated linearly onto a common grid ({len(se['grid'])} points: "
               f"{GRID_POINTS} even steps up to each learner's end, merged), because the runs were not all evaluated "
               "at the same values; a learner's curve stops where its shortest run ends (never extrapolated)"
               if se["interpolated"] else "every run evaluated at the same points (no interpolation)")
        miss = f" Not drawn (they do not record it): {', '.join(se['missing'])}." if se["missing"] else ""
        out += [f"The mean policy's IQM duration against {what}, 95 % stratified bootstrap intervals; {how}.{miss}", "",
                f"![sample efficiency: {what}]({FIGURES[key]})", ""]
    out += ["## Files", "", "`report.json`: every number above (per-seed values, intervals, curves, the inputs, "
            "the command and the machine); the PNGs: the figures."]
    return "\n".join(out).rstrip() + "\n"


# --- the command ------------------------------------------------------------------------------


@argparse_command
def main(argv: list[str] | None = None) -> dict[str, Any]:
    argv = sys.argv[1:] if argv is None else argv
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0],
                                formatter_class=argparse.RawDescriptionHelpFormatter, epilog=HELP)
    p.add_argument("inputs", nargs="+", metavar="study=<name>",
                   help="studies: study=<name> (results/studies/<name>), study=<folder>, or a study folder or study.json")
    p.add_argument("--learners", nargs="+", default=None, metavar="KEY",
                   help="only these learners (a key, or <study>:<key> where two studies share it)")
    p.add_argument("--out", type=Path, required=True,
                   help="the report's directory (a study's own: results/studies/<name>/report)")
    p.add_argument("--readme", type=Path, default=None,
                   help=f"rewrite the {BEGIN} ... {END} block of this file with the comparison table")
    p.add_argument("--readme-block", default=None, metavar="NAME",
                   help="with --readme: the block <!-- report:NAME:begin --> ... <!-- report:NAME:end --> instead")
    p.add_argument("--reps", type=int, default=10000, help="bootstrap resamples (rliable's default: 50000)")
    p.add_argument("--seed", type=int, default=0, help="the bootstrap's seed")
    p.add_argument("--allow-single-seed", action="store_true", help="draw a learner with one seed (with a warning)")
    p.add_argument("--allow-mixed-physics", action="store_true", help="compare runs of different physics versions")
    p.add_argument("--allow-mixed-protocols", action="store_true", help="compare runs of different protocols")
    args = p.parse_args(argv)
    if args.reps < 100:
        raise ConfigError(f"--reps must be an int >= 100 (got {args.reps})")
    if args.out.exists() and not args.out.is_dir():
        raise ConfigError(f"--out = {str(args.out)!r} is a file; give a directory")
    for name in ("README.md", "report.json", *FIGURES.values()):
        check_writable(args.out / name, field="--out")
    if args.readme is not None:
        if not args.readme.is_file():
            raise ConfigError(f"--readme {args.readme} does not exist")
        check_readme(args.readme, args.readme_block)
        check_writable(args.readme, field="--readme")
    elif args.readme_block is not None:
        raise ConfigError("--readme-block names a block of --readme: give --readme FILE too")

    learners, sources, meta = load_runs(args.inputs, args.learners)
    if not learners:
        raise ConfigError(f"no learner of {args.inputs} has a run yet")
    warns = check_runs(learners, args.allow_mixed_physics, args.allow_mixed_protocols, args.allow_single_seed)
    warns += [f"the study {src['study']} ({src['path']}) is not complete (complete: false): its runs so far"
              + (f"; not started yet: {', '.join(src['not_started'])}" if src.get("not_started") else "")
              for src in sources if src.get("complete") is False]
    warns += machine_kinds(learners)
    warns += few_seeds(learners, {k: lr.label for k, lr in meta.items()})
    for w in warns:
        print(f"WARNING: {w}", file=sys.stderr, flush=True)

    import arch
    import scipy

    from benchmark.common import machine

    rep = compute(learners, args.reps, args.seed, meta)
    rep = {"command": "python -m benchmark.report " + shlex.join(argv), "inputs": args.inputs, "out": str(args.out),
           "sources": sources, "warnings": warns,
           "settings": {"reps": args.reps, "seed": args.seed, "confidence": 0.95, "bootstrap": "percentile",
                        "iqm": "25 % trimmed mean over seeds (rliable.metrics.aggregate_iqm): int(0.25 n) of n seeds "
                               "cut from each end, so the plain mean for n <= 3 and the median for n = 4",
                        "success": "final_success: the final mean policy reached the time limit in every evaluation",
                        "wilson_z": Z95},
           "versions": {"rliable": _dist_version("rliable"),
                        "arch": arch.__version__, "numpy": np.__version__, "scipy": scipy.__version__},
           "machine": machine(), **rep}
    rep["figures"] = draw(rep, args.out, warns)
    (args.out / "report.json").write_text(json.dumps(rep, indent=1) + "\n")
    (args.out / "README.md").write_text(report_readme(rep))
    print(comparison_table(rep))
    print(f"wrote {args.out}/README.md, {args.out}/report.json and {len(rep['figures'])} figures")
    if args.readme is not None:
        changed = rewrite_readme(args.readme, readme_block(rep), args.readme_block)
        print(f"{args.readme}: the report block {markers(args.readme_block)[0]} "
              f"{'rewritten' if changed else 'unchanged'}")
    return rep


def _dist_version(name: str) -> str:
    from importlib.metadata import version

    return version(name)


if __name__ == "__main__":
    main()
