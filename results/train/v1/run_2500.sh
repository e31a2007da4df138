#!/usr/bin/env bash
# Issue 14 item 5, the longer budget on physics v1: every learner at 5x the thesis budget
# (25 rollouts x 100 updates = 2500 rollouts, 10 s cut, from expert_init; PPO: 75 updates x 320 s
# = 24000 s of experience, at most what 2500 rollouts of 10 s can hold), 10 seeds each; the mean
# policy is evaluated every 5 updates.
#
# The study is a list of jobs, one (learner, seed) each, in seed-major order (seed 0 of every
# learner, then seed 1, ...), so that a study stopped at any point covers seeds 0..k of every
# learner. Workers pull jobs from that list: start one per core,
#     bash results/train/v1/run_2500.sh worker & bash results/train/v1/run_2500.sh worker &
# A worker claims a job (a directory under outputs/claims_2500/ holding its pid, made under a
# lock) and runs it with benchmark.study for that one seed; a claim whose worker is gone is taken
# over. Resumable: benchmark.study reuses the per-run files under results/train/v1/study_2500*/
# (same overrides, same physics), so a killed or re-started worker continues, and a finished job
# costs only the few seconds of its physics fingerprint. SEEDS (default 0-9) limits the seeds.
# Then, when the workers are done, write the study JSONs from the per-run files (nothing is rerun):
#     bash results/train/v1/run_2500.sh aggregate          # SEEDS=0-4 for the first five seeds
# and the report: python -m benchmark.report results/train/v1/study_2500*.json --out results/report_2500
set -euo pipefail
cd "$(dirname "$0")/../../.."
PY=${PY:-.venv/bin/python}
D=results/train/v1
SEEDS=${SEEDS:-0-9}
NOTE="physics v1: 5x the thesis budget (25 rollouts x 100 updates = 2500 rollouts, 10 s cut, from expert_init)"
LEARNERS="cmaes ereps sepcmaes lab turbo ppo random"
CLAIMS=outputs/claims_2500

OV="updates=100 eval_every=5 env.num_threads=2"
study() {  # learners seeds [scratch]: benchmark.study for these learners (of one study JSON) on these
    # seeds, with the study's overrides; its study JSON is results/train/v1/<study>.json, or with
    # `scratch` a scratch file of the job's claim (two workers would overwrite each other's):
    # `aggregate` writes the real ones
    local learners=$1 seeds=$2 scratch=${3:-}
    case "${learners%% *}" in
    cmaes|ereps) set -- study_2500 --algos $learners --note "$NOTE" -- $OV ;;
    sepcmaes|random) set -- study_2500_more --algos $learners --note "$NOTE" -- $OV ;;
    turbo) set -- study_2500_bo --algos turbo --note "$NOTE: TuRBO-1 (BoTorch)" -- $OV ;;
    lab) set -- study_2500_lab --algos ereps --note "$NOTE: eREPS variant=lab" -- algo.variant=lab $OV ;;
    ppo) set -- study_2500_ppo --algos ppo \
            --note "physics v1: PPO, 75 updates x 320 s of experience (5x the thesis budget)" \
            -- updates=75 eval_every=5 env.num_threads=2 ;;
    *) echo "unknown learner $learners" >&2; return 2 ;;
    esac
    local out=$1; shift
    if [ -n "$scratch" ]; then
        "$PY" -m benchmark.study --seeds "$seeds" --out "$CLAIMS/$learners.seed$seeds/study.json" --per-run-dir "$D/$out" "$@"
    else
        "$PY" -m benchmark.study --seeds "$seeds" --out "$D/$out.json" "$@"
    fi
}

claim() {  # job: claim it for this worker (0) or leave it to a live one (1)
    local c=$CLAIMS/$1
    (
        flock 9
        if [ -d "$c" ] && kill -0 "$(cat "$c/pid" 2>/dev/null || echo 0)" 2>/dev/null; then
            exit 1  # a live worker has it
        fi
        mkdir -p "$c" && echo $$ > "$c/pid"
    ) 9>"$CLAIMS/.lock"
}

case "${1:?worker or aggregate}" in
worker)
    mkdir -p "$CLAIMS"
    seeds=$("$PY" -c "from benchmark.study import parse_seeds; print(*parse_seeds('$SEEDS'))")
    for seed in $seeds; do
        for learner in $LEARNERS; do
            if claim "$learner.seed$seed"; then
                study "$learner" "$seed" scratch 2>&1 | sed -u "s/^/[$learner seed $seed] /"
            fi
        done
    done
    ;;
aggregate)  # the study JSONs from the per-run files: each holds every learner that writes to it
    for learners in "ereps cmaes" "sepcmaes random" turbo lab ppo; do study "$learners" "$SEEDS"; done
    ;;
*) echo "unknown command $1: worker or aggregate" >&2; exit 2 ;;
esac
