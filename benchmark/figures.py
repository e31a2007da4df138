"""The thesis's result figures (Ploeger 2020, Ch. 6), drawn from this suite's own runs.

    python -m benchmark.figures fig6_1 study=v1_fig6_1 --out results/figures/v1/fig6_1.png
    python -m benchmark.figures curves study=v1_thesis --out results/figures/v1/curves_thesis.png

fig6_1 (final mean-policy durations over seeds per learner and batch size), fig6_2 (every
learning rollout of a run against its update), fig6_3 (repeated evaluations of policies) and
curves (the mean policy against learning rollouts, per learner). Each figure is written as PNG
with a JSON next to it that holds the plotted numbers, the inputs, the command and the machine.
The details: HELP (`--help`).
"""

from __future__ import annotations

import argparse
import json
import shlex
import sys
from pathlib import Path
from typing import Any

import matplotlib

matplotlib.use("Agg")  # headless: no display needed
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

from benchmark import style  # noqa: E402
from benchmark.cli import ConfigError, argparse_command, check_writable
from benchmark.common import machine, wilson_interval, write_json  # noqa: E402
from benchmark.contract import TrainSummary  # noqa: E402
from benchmark.runlog import ROLLOUTS  # noqa: E402
from envs.durable import read_lines  # noqa: E402

THESIS = {
    "curves": "eREPS reaches consistent 10 s juggling within 20 updates of 25 rollouts on the robot",
    "fig6_1": "N = 25 converges to consistent 10 s juggling most reliably (60 seeds, simulation)",
    "fig6_2": "20 updates of 25 rollouts on the robot: consistent 10 s from update 10, all 25 at update 20",
    "fig6_3": "30 rollouts of up to 120 s on the robot: hand-tuned 66.51 s mean, learned 106.82 s",
}

#: the command's --help: what it reads, computes, refuses and writes
HELP = """The thesis's result figures (Ploeger 2020, Ch. 6), drawn from this suite's own runs.

    python -m benchmark.figures fig6_1 study=v1_fig6_1 --out results/figures/v1/fig6_1.png
    python -m benchmark.figures fig6_2 --run results/train/v1/fig6_2/ereps_seed1 \
        results/train/v1/fig6_2/cmaes_seed0 --out results/figures/v1/fig6_2.png
    python -m benchmark.figures fig6_3 --evals results/evaluate/v1/hand_tuned_120s.json \
        results/evaluate/v1/best_learned_120s.json --labels "hand-tuned (v1)" "CMA-ES (seed 0)" \
        --out results/figures/v1/fig6_3.png
    python -m benchmark.figures curves study=v1_thesis --out results/figures/v1/curves_thesis.png

fig6_1: the distribution over seeds of the final mean policy's mean juggling duration, one box per
        learner of the study, placed by its batch size N (the thesis: N = 10, 25, 50 over 60
        seeds) with the learner variants (the learner config's `variant`) side by side, and the
        share of seeds whose final mean policy juggles the time limit with its Wilson 95 %
        interval. A study still running (`complete: false`) is drawn with the seeds it has.
fig6_2: every learning rollout's duration against its update (episode), from a run directory of
        `benchmark.train` (its rollouts.jsonl), with the per-update mean.
fig6_3: the durations of repeated evaluations of policies (the thesis: 30 rollouts of up to
        120 s, hand-tuned against learned), from `benchmark.evaluate` JSONs.
curves: learners compared: the mean policy's mean duration against learning rollouts, median
        and quartiles over seeds, one line per learner of the study (a learner whose seeds were
        evaluated at different rollout counts, a step-based one, is left out and named).

fig6_1 and curves read studies of `benchmark.study`: `study=<name>` (results/studies/<name>),
`study=<folder>` or a study.json, through benchmark.study.read_study; `--learners` keeps some of
their learners. A learner is named by its study config's label and coloured by its place in the
study config (benchmark.style), as in benchmark.report. Each figure is written as PNG with a JSON
next to it (same name, .json) that holds the plotted numbers, the inputs, the command and the
machine, so that the figure can be checked without reading the image.
"""


def _read_json(path: Path, what: str) -> dict:
    if not path.is_file():
        raise SystemExit(f"{what}: {path} does not exist")
    try:
        return json.loads(path.read_text())
    except json.JSONDecodeError as e:
        raise SystemExit(f"{what}: {path} is not JSON ({e})") from None


def _final(lr) -> dict[str, Any]:
    """One learner's final mean policies over its seeds, from its per-run files."""
    runs = [(f, raw) for f, raw in lr.runs]
    done = [TrainSummary.from_dict(raw) for _, raw in runs if not raw.get("error")]
    physics = sorted({str(r.physics) for r in done})
    if len(physics) > 1:
        raise ConfigError(f"study {lr.study}: learner {lr.key} mixes physics versions {physics}")
    return {"runs": runs, "done": done, "physics": physics[0] if physics else None}


def fig6_1(studies: list[str], select: list[str] | None) -> tuple[plt.Figure, dict]:
    learners, sources = style.load(studies, select)
    groups = []
    for lr in learners:
        if not lr.runs:
            continue  # a study still running: not started yet
        fin = _final(lr)
        if not fin["done"]:
            raise ConfigError(f"study {lr.study}: every run of learner {lr.key} failed; leave it out with --learners")
        s0 = fin["done"][0]  # the protocol: the same for every seed of a learner
        if s0.rollouts_per_update is None:
            raise ConfigError(f"study {lr.study}: learner {lr.key} is step-based (no rollouts per update); "
                              "fig6_1 draws episodic learners")
        d = np.asarray([r.final_mean_duration for r in fin["done"]], dtype=float)
        n_seeds = len(fin["runs"])
        successes = sum(bool(r.final_success) for r in fin["done"])
        limit = float(s0.time_limit)
        groups.append({"study": lr.study, "learner": lr.id, "label": lr.label, "colour": lr.colour,
                       "variant": str((s0.algo_config or {}).get("variant") or ""),
                       "physics": fin["physics"],
                       "complete": next(s["complete"] for s in sources if s["study"] == lr.study),
                       "rollouts_per_update": int(s0.rollouts_per_update),
                       "updates": int(s0.updates), "seeds": [int(raw["seed"]) for _, raw in fin["runs"]],
                       "time_limit": limit, "final_mean_durations": d.tolist(),
                       "median": float(np.median(d)) if d.size else None, "mean": float(d.mean()) if d.size else None,
                       "failed_runs": n_seeds - len(fin["done"]), "seeds_at_limit": successes,
                       "success_share": successes / n_seeds,
                       "success_share_wilson95": list(wilson_interval(successes, n_seeds)),
                       "seeds_over_9s": int((d > 9.0).sum()), "n_seeds": n_seeds})
    if not groups:
        raise ConfigError(f"study: {studies} has no runs to draw yet")
    physics = sorted({str(g["physics"]) for g in groups})
    if len(physics) > 1:
        raise ConfigError(f"study: the learners ran different physics versions {physics}; draw one at a time")
    cells: dict[tuple, str] = {}
    for g in groups:
        cell = (g["variant"], g["rollouts_per_update"])
        if cell in cells:
            raise ConfigError(f"study: learners {cells[cell]} and {g['learner']} are both variant {cell[0] or '(none)'!r} "
                              f"at N = {cell[1]}; keep one with --learners")
        cells[cell] = g["learner"]
    groups.sort(key=lambda g: (g["rollouts_per_update"], g["variant"]))
    variants = sorted({g["variant"] for g in groups}, key=lambda v: (v != "robust", v))
    sizes = sorted({g["rollouts_per_update"] for g in groups})
    fig, (ax, bx) = plt.subplots(1, 2, figsize=(10, 4), gridspec_kw={"width_ratios": [3, 2]})
    width = 0.8 / len(variants)
    rng = np.random.default_rng(0)
    for g in sorted(groups, key=lambda g: next(lr.position for lr in learners if lr.id == g["learner"])):
        k, i = variants.index(g["variant"]), sizes.index(g["rollouts_per_update"])
        color = g["colour"]
        x = i + 1 + (k - (len(variants) - 1) / 2) * width
        d = g["final_mean_durations"]
        ax.boxplot([d], positions=[x], widths=width * 0.8, showfliers=False,
                   medianprops={"color": color}, boxprops={"color": color})
        ax.scatter(x + rng.uniform(-0.25, 0.25, len(d)) * width, d, s=8, alpha=0.5, color=color)
        lo, hi = g["success_share_wilson95"]
        bx.errorbar(x, g["success_share"], yerr=[[g["success_share"] - lo], [hi - g["success_share"]]],
                    fmt="o", color=color, capsize=3, label=g["label"])
    labels = [f"N = {n}\n" + ", ".join(f"{g['seeds_at_limit']}/{g['n_seeds']}" for v in variants for g in groups
                                       if g["variant"] == v and g["rollouts_per_update"] == n) for n in sizes]
    for a_ in (ax, bx):
        a_.set_xticks(range(1, len(sizes) + 1), labels)
        a_.set_xlim(0.4, len(sizes) + 0.6)
    limit = max(g["time_limit"] for g in groups)
    ax.set_ylabel("final mean policy: mean duration (s)")
    ax.set_ylim(0, limit * 1.05)
    ax.set_title(f"{', '.join(s['study'] for s in sources)} ({', '.join(v or 'default' for v in variants)}): "
                 f"{groups[0]['updates']} updates of N rollouts, physics {physics[0]}", fontsize=9)
    bx.set_ylabel(f"seeds whose final mean policy juggles {limit:g} s\n(share, Wilson 95 % interval)")
    bx.set_ylim(0, 1)
    bx.legend(fontsize=7)
    fig.tight_layout()
    return fig, {"studies": [s["path"] for s in sources], "physics": physics[0], "variants": variants,
                 "groups": groups}


def _rollouts(run: Path) -> list[dict]:
    path = run / ROLLOUTS
    if not path.is_file():
        raise SystemExit(f"--run: {path} does not exist (a benchmark.train run directory holds {ROLLOUTS})")
    out = read_lines(path)  # without the torn last line of a killed run
    if not out:
        raise SystemExit(f"--run: {path} holds no rollouts")
    return out


def fig6_2(runs: list[Path]) -> tuple[plt.Figure, dict]:
    fig, axes = plt.subplots(len(runs), 1, figsize=(8, 3.2 * len(runs)), squeeze=False)
    panels = []
    for ax, run in zip(axes[:, 0], runs):
        recs = _rollouts(run)
        summary = run / "summary.json"
        s = json.loads(summary.read_text()) if summary.is_file() else {}
        upd = np.array([r["update"] for r in recs])
        dur = np.array([r["duration"] for r in recs], dtype=float)
        ups = np.unique(upd)
        means = [float(dur[upd == u].mean()) for u in ups]
        ax.scatter(upd + np.random.default_rng(0).uniform(-0.25, 0.25, len(upd)), dur, s=4, alpha=0.4)
        ax.plot(ups, means, color="C3", lw=1.5, label="mean of the update's rollouts")
        limit = float(s.get("time_limit", dur.max()))
        at_limit = [int((dur[upd == u] >= limit - 1e-9).sum()) for u in ups]
        ax.set_xlabel("update (episode)")
        ax.set_ylabel("rollout duration (s)")
        ax.set_ylim(0, limit * 1.05)
        ax.set_title(f"{s.get('algo', '?')} seed {s.get('seed', '?')}: {len(recs)} rollouts ({run})", fontsize=9)
        ax.legend(loc="upper left", fontsize=8)
        panels.append({"run": str(run), "algo": s.get("algo"), "seed": s.get("seed"), "time_limit": limit,
                       "updates": ups.tolist(), "mean_duration_per_update": means,
                       "rollouts_at_limit_per_update": at_limit,
                       "rollouts_per_update": int(np.bincount(upd).max()),
                       "first_update_all_at_limit": next((int(u) for u, k in zip(ups, at_limit)
                                                          if k == (upd == u).sum()), None)})
    fig.tight_layout()
    return fig, {"panels": panels}


def fig6_3(evals: list[Path], labels: list[str] | None) -> tuple[plt.Figure, dict]:
    if labels is not None and len(labels) != len(evals):
        raise SystemExit(f"--labels: give one label per --evals file ({len(evals)}), got {len(labels)}")
    items = []
    for k, path in enumerate(evals):
        e = _read_json(path, "--evals")
        if "durations" not in e:
            raise SystemExit(f"--evals: {path} is not a benchmark.evaluate JSON (no 'durations')")
        d = np.asarray(e["durations"], dtype=float)
        items.append({"label": labels[k] if labels else str(e.get("policy", path.stem)), "file": str(path),
                      "durations": d.tolist(), "mean": float(d.mean()), "median": float(np.median(d)),
                      "over_90s": int((d > 90).sum()), "rollouts": int(d.size),
                      "duration_limit": float(e["duration_limit"]), "noise": e.get("noise")})
    fig, ax = plt.subplots(figsize=(6, 4))
    limit = max(i["duration_limit"] for i in items)
    bins = np.linspace(0, limit, 13)
    for k, it in enumerate(items):
        ax.hist(it["durations"], bins=bins, alpha=0.55, color=f"C{k}",
                label=f"{it['label']}: mean {it['mean']:.1f} s, {it['over_90s']}/{it['rollouts']} > 90 s")
        ax.axvline(it["mean"], color=f"C{k}", ls="--", lw=1)
    ax.set_xlabel("juggling duration (s)")
    ax.set_ylabel("rollouts")
    ax.set_title(f"{items[0]['rollouts']} rollouts of up to {limit:g} s each")
    ax.legend(fontsize=8)
    fig.tight_layout()
    return fig, {"items": items}


def curves(studies: list[str], select: list[str] | None) -> tuple[plt.Figure, dict]:
    learners, sources = style.load(studies, select)
    fig, ax = plt.subplots(figsize=(10.5, 4.5))  # the legend beside the axes
    lines, skipped = [], []
    for lr in learners:
        fin = _final(lr)
        xs = {tuple(r.rollouts_used_per_evaluated_update or ()) for r in fin["done"]}
        if not fin["done"]:
            skipped.append({"learner": lr.id, "why": "no completed run"})
            continue
        if len(xs) > 1 or not next(iter(xs)):
            skipped.append({"learner": lr.id, "why": "its seeds were evaluated at different rollout counts "
                                                     "(a step-based learner's episodes per update vary)"})
            continue
        x = list(next(iter(xs)))
        d = np.asarray([r.mean_policy_duration_per_update for r in fin["done"]], dtype=float)
        q25, med, q75 = np.percentile(d, [25, 50, 75], axis=0)
        ax.plot(x, med, color=lr.colour, ls=lr.linestyle, label=f"{lr.label} ({len(d)} seeds)")
        ax.fill_between(x, q25, q75, color=lr.colour, alpha=0.2)
        lines.append({"study": lr.study, "learner": lr.id, "label": lr.label, "colour": lr.colour,
                      "time_limit": float(fin["done"][0].time_limit), "rollouts": x,
                      "median": med.tolist(), "q25": q25.tolist(), "q75": q75.tolist(), "n_seeds": len(d)})
    for sk in skipped:
        print(f"curves: {sk['learner']} left out: {sk['why']}", file=sys.stderr)
    if not lines:
        raise ConfigError(f"study: {studies} has no learner with completed runs at common rollout counts to draw")
    limit = max(ln["time_limit"] for ln in lines)
    ax.axhline(limit, color="k", lw=0.8, ls=":")
    ax.set_xlabel("learning rollouts")
    ax.set_ylabel("mean policy: mean duration (s)")
    ax.set_ylim(0, limit * 1.05)
    ax.set_title("median and quartiles over seeds", fontsize=10)
    ax.legend(fontsize=8, loc="upper left", bbox_to_anchor=(1.01, 1.0), frameon=False)
    fig.tight_layout()
    return fig, {"studies": [s["path"] for s in sources], "time_limit": limit, "lines": lines, "skipped": skipped}


@argparse_command
def main(argv: list[str] | None = None) -> dict[str, Any]:
    argv = sys.argv[1:] if argv is None else argv
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0],
                                formatter_class=argparse.RawDescriptionHelpFormatter, epilog=HELP)
    sub = p.add_subparsers(dest="figure", required=True)
    a = sub.add_parser("fig6_1", help="final-policy durations over seeds per batch size")
    b = sub.add_parser("fig6_2", help="every rollout's duration against its update")
    b.add_argument("--run", type=Path, nargs="+", required=True)
    c = sub.add_parser("fig6_3", help="repeated evaluations of policies")
    c.add_argument("--evals", type=Path, nargs="+", required=True)
    c.add_argument("--labels", nargs="+", default=None)
    d = sub.add_parser("curves", help="learners compared: mean-policy duration against rollouts")
    for q in (a, d):
        q.add_argument("studies", nargs="+", metavar="study=<name>",
                       help="studies: study=<name> (results/studies/<name>), study=<folder>, or a study.json")
        q.add_argument("--learners", nargs="+", default=None, metavar="KEY",
                       help="only these learners (a key, or <study>:<key> where two studies share it)")
    for q in (a, b, c, d):
        q.add_argument("--out", type=Path, required=True, help="the PNG (its data: the same name, .json)")
    args = p.parse_args(argv)
    if args.out.suffix.lower() != ".png":
        raise SystemExit(f"--out must end in .png, got {args.out}")
    check_writable(args.out, field="--out")  # and its .json, before anything is read or drawn
    check_writable(args.out.with_suffix(".json"), field="--out (its .json)")
    if args.figure == "fig6_1":
        fig, data = fig6_1(args.studies, args.learners)
    elif args.figure == "fig6_2":
        fig, data = fig6_2(args.run)
    elif args.figure == "curves":
        fig, data = curves(args.studies, args.learners)
    else:
        fig, data = fig6_3(args.evals, args.labels)
    args.out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(args.out, dpi=120)
    plt.close(fig)
    record = {"figure": args.figure, "thesis": THESIS[args.figure], **data,
              "command": "python -m benchmark.figures " + shlex.join(argv), "machine": machine()}
    write_json(args.out.with_suffix(".json"), record)
    print(f"wrote {args.out} and {args.out.with_suffix('.json')}")
    return record


if __name__ == "__main__":
    main()
