"""One-off: the per-run files of the v1 studies, from results/train/v1 (one folder per study JSON,
made by the bash scripts) into results/studies/<study>/<learner>/seed<N>.json, each checked
against its study config (configs/study/) and stamped with its job definition.

    python -m benchmark.migrate_studies [--check]
"""

from __future__ import annotations

import dataclasses
import json
import sys
from pathlib import Path

from benchmark import study as st
from benchmark import train

OLD = Path("results/train/v1")
EPYC_OUTCOMES = {"efc804b79225"}  # the 2500 study's reference outcomes on the AMD EPYC (its only runs there)
XEON, EPYC = "Intel(R) Xeon(R) Processor", "AMD EPYC"

MAP = {
    "v1_thesis": {"ereps": "study/ereps", "ereps_lab": "study_lab/ereps",
                  "ereps_kl_geometric": "remedies/robust_eps_geometric/ereps", "cmaes": "study/cmaes",
                  "cmaes_tuned": "study_tuned/cmaes", "sepcmaes": "study_more/sepcmaes", "random": "study_more/random",
                  "turbo": "study_bo/turbo", "ppo": "study_ppo/ppo"},
    "v1_2500": {"ereps": "study_2500/ereps", "ereps_lab": "study_2500_lab/ereps", "cmaes": "study_2500/cmaes",
                "sepcmaes": "study_2500_more/sepcmaes", "random": "study_2500_more/random",
                "turbo": "study_2500_bo/turbo", "ppo": "study_2500_ppo/ppo"},
    "v1_fig6_1": {f"{v}_n{n}": f"fig6_1/{v}_n{n}/ereps" for v in ("robust", "lab") for n in (10, 25, 50)},
    "v1_remedies": {"lab": "study_lab/ereps", "robust": "study/ereps", "cmaes": "study/cmaes",
                    **{k: f"remedies/{k}/ereps" for k in (
                        "lab_eps_linear", "lab_eps_geometric", "lab_reuse2", "lab_entropy_step", "lab_entropy_schedule",
                        "robust_eps_linear", "robust_eps_geometric", "robust_reuse2", "robust_entropy_step",
                        "robust_entropy_schedule")},
                    "cmaes_noise": "remedies/cmaes_noise/cmaes", "cmaes_ipop": "remedies/cmaes_ipop/cmaes"},
    "v1_tuning": {k: f"tuning/{k}/cmaes" for k in ("cmaes_plain", "cmaes_s05", "cmaes_s07", "cmaes_s14")},
    "v1_model_noise": {"cmaes_small": "model_noise/small_cmaes/cmaes", "ereps_small": "model_noise/small_ereps/ereps"},
}
OLD_V0 = Path("results/train")
MAP_V0 = {
    "v0_thesis": {k: f"study/{k}" for k in ("ereps", "cmaes", "random", "sepcmaes")},
    "v0_budget": {"ereps_2500": "study_2500/ereps", "cmaes_2500": "study_2500/cmaes", "ereps_5000": "study_5000/ereps"},
    "v0_noise_none": {k: f"study_noise_none/{k}" for k in ("ereps", "cmaes", "random")},
    "v0_fig6_1": {k: f"fig6_1/{k}/ereps" for k in ("n10", "n25", "n50")},
}


def expected(job: st.Job) -> dict:
    """What today's config says a run of this job records."""
    import algos

    cfg, _ = train.resolve(st.compose_train(job.overrides))
    tc = train.check_train_config(cfg)
    name, algo_cfg = train.learner_fields(cfg, tc)
    defaults = dataclasses.asdict(algos.config_class(name)())
    return {"algo": name, "seed": job.seed, "updates": tc.updates, "rollouts_per_update": tc.rollouts_per_update,
            "eval_rollouts": tc.eval_rollouts, "eval_every": tc.eval_every, "time_limit": cfg.env.time_limit,
            "noise": train.noise_fields(cfg), "physics": cfg.env.physics, "init": dataclasses.asdict(tc.init),
            "algo_config": algo_cfg, "algo_defaults": defaults}


def mismatches(rec: dict, exp: dict) -> list[str]:
    out = []
    rec = dict(rec)
    if "physics" not in rec:  # a summary without it ran v0 (before physics versions)
        rec["physics"] = "v0"
    if "eval_every" not in rec and rec.get("evaluated_updates"):  # before eval_every: every update
        ev = rec["evaluated_updates"]
        rec["eval_every"] = ev[1] - ev[0] if len(ev) > 1 else rec.get("updates")
    if "eval_every" not in rec and len(rec.get("mean_policy_duration_per_update") or []) == rec.get("updates", -1) + 1:
        rec["eval_every"] = 1  # an evaluation after every update
    for k in ("algo", "seed", "updates", "eval_rollouts", "eval_every", "time_limit", "noise", "physics", "init"):
        if k == "init" and rec.get("kind") == "stepwise":
            continue  # a step-based learner records no initial distribution
        if rec.get(k) != exp[k]:
            out.append(f"{k}: recorded {rec.get(k)!r}, config {exp[k]!r}")
    if rec.get("kind") != "stepwise" and rec.get("rollouts_per_update") != exp["rollouts_per_update"]:
        out.append(f"rollouts_per_update: recorded {rec.get('rollouts_per_update')!r}, config {exp['rollouts_per_update']!r}")
    got, want = rec.get("algo_config") or {}, exp["algo_config"]
    for k in sorted(set(got) | set(want)):
        if k in got and k in want and got[k] != want[k]:
            out.append(f"algo_config.{k}: recorded {got[k]!r}, config {want[k]!r}")
        elif k not in got and want.get(k) != exp["algo_defaults"].get(k):
            out.append(f"algo_config.{k}: not recorded, config {want[k]!r} (not the default)")
        elif k not in want:
            out.append(f"algo_config.{k}: recorded {got[k]!r}, not in the config")
    return out


def main() -> int:
    check = "--check" in sys.argv
    bad = 0
    for name, learners in [*MAP.items(), *MAP_V0.items()]:
        if not any(name.startswith(p) for p in [a for a in sys.argv[1:] if not a.startswith("--")] or [""]):
            continue
        old = OLD_V0 if name.startswith("v0_") else OLD
        _, study, _, _ = st.load([f"study={name}"])
        out = st.DEFAULT_OUT / name
        jobs = st.plan(name, study, None, out, st.DEFAULT_RUNS / name)
        assert set(learners) == set(study.learners), (name, set(learners) ^ set(study.learners))
        for job in jobs:
            src = old / learners[job.learner] / f"seed{job.seed}.json"
            if not src.exists():
                print(f"{name}/{job.learner} seed {job.seed}: MISSING {src}")
                bad += 1
                continue
            rec = json.loads(src.read_text())
            problems = mismatches(rec, expected(job))
            if problems:
                print(f"{name}/{job.learner} seed {job.seed} ({src}): " + "; ".join(problems))
                bad += 1
                continue
            if check:
                continue
            sha = ((rec.get("physics_fingerprint") or {}).get("sha256") or "")[:12]
            rec.pop("study_overrides", None)
            rec.update(study=name, learner=job.learner, job_overrides=job.overrides, definition=job.definition,
                       machine={"cpu": EPYC if sha in EPYC_OUTCOMES else XEON})
            st.write_run_file(Path(job.result), rec)
        print(f"{name}: {len(jobs)} jobs checked", flush=True)
    return 1 if bad else 0


if __name__ == "__main__":
    sys.exit(main())
