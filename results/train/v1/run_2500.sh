#!/usr/bin/env bash
# Issue 14 item 5, the longer budget on physics v1: every learner at 5x the thesis budget
# (25 rollouts x 100 updates = 2500 rollouts, 10 s cut, from expert_init; PPO: 75 updates x 320 s
# = 24000 s of experience, at most what 2500 rollouts of 10 s can hold), 10 seeds each; the mean
# policy is evaluated every 5 updates. Resumable: benchmark.study reuses the per-run files already
# under results/train/v1/study_2500*/ (same overrides, same physics), so a killed or re-started
# script continues. Seeds go in blocks (0-4, then 0-9) so that a partial result covers every
# learner of a worker. Two workers (one simulation process each):
#     bash results/train/v1/run_2500.sh A & bash results/train/v1/run_2500.sh B &
# then, when both are done, `BLOCKS=0-9 bash results/train/v1/run_2500.sh aggregate` (nothing is rerun), and
# the report: python -m benchmark.report results/train/v1/study_2500.json ... --out results/report_2500
set -euo pipefail
cd "$(dirname "$0")/../../.."
PY=${PY:-.venv/bin/python}
D=results/train/v1
NOTE="physics v1: 5x the thesis budget (25 rollouts x 100 updates = 2500 rollouts, 10 s cut, from expert_init)"
study() {  # seeds out algos... -- overrides
    local seeds=$1 out=$2; shift 2
    "$PY" -m benchmark.study --seeds "$seeds" --out "$D/$out.json" "$@"
}
for seeds in ${BLOCKS:-0-4 0-9}; do
    case "${1:?A, B or aggregate}" in
    A)
        study "$seeds" study_2500 --algos cmaes --note "$NOTE" -- updates=100 eval_every=5 env.num_threads=2
        study "$seeds" study_2500_more --algos sepcmaes random --note "$NOTE" -- updates=100 eval_every=5 env.num_threads=2
        study "$seeds" study_2500_bo --algos turbo --note "$NOTE: TuRBO-1 (BoTorch)" -- updates=100 eval_every=5 env.num_threads=2
        ;;
    B)
        study "$seeds" study_2500 --algos ereps --note "$NOTE" -- updates=100 eval_every=5 env.num_threads=2
        study "$seeds" study_2500_lab --algos ereps --note "$NOTE: eREPS variant=lab" \
            -- algo.variant=lab updates=100 eval_every=5 env.num_threads=2
        study "$seeds" study_2500_ppo --algos ppo --note "physics v1: PPO, 75 updates x 320 s of experience (5x the thesis budget)" \
            -- updates=75 eval_every=5 env.num_threads=2
        ;;
    aggregate)  # both workers write study_2500.json (cmaes / ereps): rewrite it with both from the per-run files
        study "$seeds" study_2500 --algos ereps cmaes --note "$NOTE" -- updates=100 eval_every=5 env.num_threads=2
        ;;
    *) echo "unknown worker $1: A, B or aggregate" >&2; exit 2 ;;
    esac
done
