"""The thesis's result figures (Ploeger 2020, Ch. 6), drawn from this suite's own runs.

    python -m benchmark.figures fig6_1 --studies results/train/fig6_1/n10.json \
        results/train/fig6_1/n25.json results/train/fig6_1/n50.json --out results/figures/fig6_1.png
    python -m benchmark.figures fig6_2 --run outputs/study/study_5000/ereps/seed0 \
        --out results/figures/fig6_2.png
    python -m benchmark.figures fig6_3 --evals results/evaluate/hand_tuned_120s.json \
        results/evaluate/ereps_5000_seed0_120s.json --labels hand-tuned "eREPS, 5000 rollouts" \
        --out results/figures/fig6_3.png
    python -m benchmark.figures curves --study results/train/study.json --out results/figures/curves.png

fig6_1: the distribution over seeds of the final mean policy's mean juggling duration, one box per
        batch size N (the thesis: N = 10, 25, 50 over 60 seeds) and learner variant (the algo
        config's `variant`, side by side), and the share of seeds whose final mean policy juggles
        the time limit with its Wilson 95 % interval, from `benchmark.study` JSONs (a partial
        study, `complete: false`, is drawn with the seeds it has).
fig6_2: every learning rollout's duration against its update (episode), from a run directory of
        `benchmark.train` (its rollouts.jsonl), with the per-update mean.
fig6_3: the durations of repeated evaluations of policies (the thesis: 30 rollouts of up to
        120 s, hand-tuned against learned), from `benchmark.evaluate` JSONs.
curves: learners compared: the mean policy's mean duration against learning rollouts, median
        and quartiles over seeds, one line per learner, from a `benchmark.study` JSON and the
        per-run summaries it keeps beside it.

Each figure is written as PNG with a JSON next to it (same name, .json) that holds the plotted
numbers, the inputs, the command and the machine, so that the figure can be checked without
reading the image.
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

from benchmark.cli import argparse_command, check_writable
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


def _read_json(path: Path, what: str) -> dict:
    if not path.is_file():
        raise SystemExit(f"{what}: {path} does not exist")
    try:
        return json.loads(path.read_text())
    except json.JSONDecodeError as e:
        raise SystemExit(f"{what}: {path} is not JSON ({e})") from None


def _study_physics(path: Path, algo: str, seeds: list[int]) -> str | None:
    """The physics of a study's runs (from its per-run files, read by the one summary schema, which
    reads files written before physics versions as v0)."""
    names = set()
    for seed in seeds:
        run = path.parent / path.stem / algo / f"seed{seed}.json"
        if run.is_file():
            names.add(TrainSummary.from_dict(json.loads(run.read_text())).physics)
    if len(names) > 1:
        raise SystemExit(f"--studies: {path} mixes physics versions {sorted(names)}")
    return names.pop() if names else None


def fig6_1(studies: list[Path], algo: str) -> tuple[plt.Figure, dict]:
    groups = []
    for path in studies:
        s = _read_json(path, "--studies")
        if algo not in s.get("algos", {}):
            raise SystemExit(f"--studies: {path} has no learner {algo!r} (has {sorted(s.get('algos', {}))})")
        a = s["algos"][algo]
        protocol = a.get("protocol") or s["protocol"]
        d = np.asarray([x for x in a["final_mean_duration_per_seed"] if x is not None], dtype=float)
        limit = float(protocol["time_limit"])
        n_seeds = int(a["n_seeds"])
        successes = int(round(a["final_success_fraction"] * n_seeds))
        variant = (a.get("config") or {}).get("variant", "")
        groups.append({"study": str(path), "variant": variant, "physics": _study_physics(path, algo, a["seeds"]),
                       "complete": s.get("complete", True),
                       "rollouts_per_update": int(protocol["rollouts_per_update"]),
                       "updates": int(protocol["updates"]), "seeds": a["seeds"], "time_limit": limit,
                       "final_mean_durations": d.tolist(), "median": float(np.median(d)) if d.size else None,
                       "mean": float(d.mean()) if d.size else None, "failed_runs": len(a.get("failed_runs", [])),
                       "seeds_at_limit": successes, "success_share": successes / n_seeds,
                       "success_share_wilson95": list(wilson_interval(successes, n_seeds)),
                       "seeds_over_9s": int((d > 9.0).sum()), "n_seeds": n_seeds})
    physics = sorted({str(g["physics"]) for g in groups})
    if len(physics) > 1:
        raise SystemExit(f"--studies: the studies ran different physics versions {physics}; draw one at a time")
    groups.sort(key=lambda g: (g["rollouts_per_update"], g["variant"]))
    variants = sorted({g["variant"] for g in groups}, key=lambda v: (v != "robust", v))
    sizes = sorted({g["rollouts_per_update"] for g in groups})
    fig, (ax, bx) = plt.subplots(1, 2, figsize=(10, 4), gridspec_kw={"width_ratios": [3, 2]})
    width = 0.8 / len(variants)
    rng = np.random.default_rng(0)
    for k, v in enumerate(variants):
        color = f"C{k}"
        for i, n in enumerate(sizes):
            g = next((g for g in groups if g["variant"] == v and g["rollouts_per_update"] == n), None)
            if g is None:
                continue
            x = i + 1 + (k - (len(variants) - 1) / 2) * width
            d = g["final_mean_durations"]
            ax.boxplot([d], positions=[x], widths=width * 0.8, showfliers=False,
                       medianprops={"color": color}, boxprops={"color": color})
            ax.scatter(x + rng.uniform(-0.25, 0.25, len(d)) * width, d, s=8, alpha=0.5, color=color)
            lo, hi = g["success_share_wilson95"]
            bx.errorbar(x, g["success_share"], yerr=[[g["success_share"] - lo], [hi - g["success_share"]]],
                        fmt="o", color=color, capsize=3, label=(v or algo) if i == 0 else None)
    labels = [f"N = {n}\n" + ", ".join(f"{g['seeds_at_limit']}/{g['n_seeds']}" for v in variants for g in groups
                                       if g["variant"] == v and g["rollouts_per_update"] == n) for n in sizes]
    for a_ in (ax, bx):
        a_.set_xticks(range(1, len(sizes) + 1), labels)
        a_.set_xlim(0.4, len(sizes) + 0.6)
    limit = max(g["time_limit"] for g in groups)
    ax.set_ylabel("final mean policy: mean duration (s)")
    ax.set_ylim(0, limit * 1.05)
    ax.set_title(f"{algo} ({', '.join(v or 'default' for v in variants)}): {groups[0]['updates']} updates of N "
                 f"rollouts, physics {physics[0]}", fontsize=9)
    bx.set_ylabel(f"seeds whose final mean policy juggles {limit:g} s\n(share, Wilson 95 % interval)")
    bx.set_ylim(0, 1)
    bx.legend(fontsize=8)
    fig.tight_layout()
    return fig, {"algo": algo, "physics": physics[0], "variants": variants, "groups": groups}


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


def curves(study_path: Path) -> tuple[plt.Figure, dict]:
    s = _read_json(study_path, "--study")
    runs_dir = study_path.parent / study_path.stem
    fig, ax = plt.subplots(figsize=(7, 4))
    lines = []
    for k, (algo, agg) in enumerate(s.get("algos", {}).items()):
        per_seed, x = [], None
        for seed in agg["seeds"]:
            path = runs_dir / algo / f"seed{seed}.json"
            raw = _read_json(path, "--study (a per-run summary)")
            if raw.get("error"):
                continue
            r = TrainSummary.from_dict(raw)  # the one schema (also reads summaries written before it)
            xs = r.rollouts_used_per_evaluated_update
            if x is not None and xs != x:
                raise SystemExit(f"--study: {path} was evaluated at other rollout counts than seed {agg['seeds'][0]}"
                                 " (a step-based learner's episodes per update vary: draw it on its own)")
            x = xs
            per_seed.append(r.mean_policy_duration_per_update)
        if not per_seed:
            continue
        d = np.asarray(per_seed, dtype=float)
        q25, med, q75 = np.percentile(d, [25, 50, 75], axis=0)
        ax.plot(x, med, color=f"C{k}", label=f"{algo} ({len(per_seed)} seeds)")
        ax.fill_between(x, q25, q75, color=f"C{k}", alpha=0.2)
        lines.append({"algo": algo, "rollouts": x, "median": med.tolist(), "q25": q25.tolist(),
                      "q75": q75.tolist(), "n_seeds": len(per_seed)})
    if not lines:
        raise SystemExit(f"--study: {study_path} has no successful runs to draw")
    limit = float((s.get("protocol") or {}).get("time_limit", 10.0))
    ax.axhline(limit, color="k", lw=0.8, ls=":")
    ax.set_xlabel("learning rollouts")
    ax.set_ylabel("mean policy: mean duration (s)")
    ax.set_ylim(0, limit * 1.05)
    ax.set_title("median and quartiles over seeds", fontsize=10)
    ax.legend(fontsize=8, loc="upper left")
    fig.tight_layout()
    return fig, {"study": str(study_path), "time_limit": limit, "lines": lines}


@argparse_command
def main(argv: list[str] | None = None) -> dict[str, Any]:
    argv = sys.argv[1:] if argv is None else argv
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0],
                                formatter_class=argparse.RawDescriptionHelpFormatter, epilog=__doc__)
    sub = p.add_subparsers(dest="figure", required=True)
    a = sub.add_parser("fig6_1", help="final-policy durations over seeds per batch size")
    a.add_argument("--studies", type=Path, nargs="+", required=True)
    a.add_argument("--algo", default="ereps")
    b = sub.add_parser("fig6_2", help="every rollout's duration against its update")
    b.add_argument("--run", type=Path, nargs="+", required=True)
    c = sub.add_parser("fig6_3", help="repeated evaluations of policies")
    c.add_argument("--evals", type=Path, nargs="+", required=True)
    c.add_argument("--labels", nargs="+", default=None)
    d = sub.add_parser("curves", help="learners compared: mean-policy duration against rollouts")
    d.add_argument("--study", type=Path, required=True)
    for q in (a, b, c, d):
        q.add_argument("--out", type=Path, required=True, help="the PNG (its data: the same name, .json)")
    args = p.parse_args(argv)
    if args.out.suffix.lower() != ".png":
        raise SystemExit(f"--out must end in .png, got {args.out}")
    check_writable(args.out, field="--out")  # and its .json, before anything is read or drawn
    check_writable(args.out.with_suffix(".json"), field="--out (its .json)")
    if args.figure == "fig6_1":
        fig, data = fig6_1(args.studies, args.algo)
    elif args.figure == "fig6_2":
        fig, data = fig6_2(args.run)
    elif args.figure == "curves":
        fig, data = curves(args.study)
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
