#!/usr/bin/env bash
# Issue 14 item 5 on physics v1: every learner under the thesis protocol (25 rollouts x 20 updates,
# 10 s cut, from expert_init; PPO: 15 updates x 320 s = 4800 s of experience, at most what 500
# rollouts of 10 s can hold), 20 seeds each. Resumable: benchmark.study reuses the per-run files
# already committed (same overrides, same physics), so a killed or re-started script continues.
# Two workers share the learners (one simulation process each):
#     bash results/train/v1/run_thesis.sh A & bash results/train/v1/run_thesis.sh B &
# (A then runs the CMA-ES cells of results/train/v1/remedies/run.sh; C, TuRBO, runs on its own)
# then, when both are done, `bash results/train/v1/run_thesis.sh aggregate` rewrites every study
# JSON from the per-run files (nothing is rerun) and the report is drawn from them:
#     python -m benchmark.report ereps_robust=results/train/v1/study.json ... (see results/report/README.md)
set -euo pipefail
cd "$(dirname "$0")/../../.."
PY=${PY:-.venv/bin/python}
SEEDS=${SEEDS:-0-19}
D=results/train/v1
study() {  # out algos... -- overrides
    local out=$1; shift
    "$PY" -m benchmark.study --seeds "$SEEDS" --out "$D/$out.json" "$@"
}
NOTE="physics v1: the thesis protocol (25 rollouts x 20 updates, 10 s cut, from expert_init)"
case "${1:?A, B, C or aggregate}" in
A)
    study study --algos cmaes --note "$NOTE" -- env.num_threads=2
    study study_more --algos sepcmaes random --note "$NOTE" -- env.num_threads=2
    bash "$D/remedies/run.sh" cmaes_
    ;;
C)
    study study_bo --algos turbo --note "$NOTE: TuRBO-1 (BoTorch)" -- env.num_threads=2
    ;;
B)
    study study --algos ereps --note "$NOTE" -- env.num_threads=2
    study study_lab --algos ereps --note "$NOTE: eREPS variant=lab" -- algo.variant=lab env.num_threads=2
    study study_ppo --algos ppo --note "physics v1: PPO, 15 updates x 320 s of experience (the thesis budget)" \
        -- updates=15 env.num_threads=2
    ;;
aggregate)
    study study --algos ereps cmaes --note "$NOTE" -- env.num_threads=2
    study study_more --algos sepcmaes random --note "$NOTE" -- env.num_threads=2
    study study_bo --algos turbo --note "$NOTE: TuRBO-1 (BoTorch)" -- env.num_threads=2
    study study_lab --algos ereps --note "$NOTE: eREPS variant=lab" -- algo.variant=lab env.num_threads=2
    study study_ppo --algos ppo --note "physics v1: PPO, 15 updates x 320 s of experience (the thesis budget)" \
        -- updates=15 env.num_threads=2
    ;;
*) echo "unknown worker $1: A, B, C or aggregate" >&2; exit 2 ;;
esac
