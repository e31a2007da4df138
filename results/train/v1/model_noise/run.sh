#!/usr/bin/env bash
# Issue 15 item 4 on physics v1: what training under drawn models (env.model_noise=small) buys.
# CMA-ES (the best learner of the thesis-protocol study, results/report/) and eREPS (robust, the
# default variant), thesis protocol (25 rollouts x 20 updates, 10 s cut, from expert_init):
#   trained on drawn models: `+experiment=robust` (env.model_noise preset small; the mean-policy
#       evaluations run on the nominal model; at the end, <run>/robustness.json: the final mean on
#       the nominal model and on benchmark.robustness's one-parameter +-5 % shifts), ROB_ROLLOUTS
#       rollouts per model;
#   trained on the nominal model: the committed runs of results/train/v1/study.json (the same
#       protocol), whose final means go through `benchmark.robustness` with the same shifts and
#       rollouts (rollout seeds 0..ROB_ROLLOUTS-1; the trained runs' use benchmark.seeds.robustness_seed).
# Resumable: benchmark.study reuses committed per-run files (same overrides, same physics) and a
# robustness file that exists is not redone.
#     bash results/train/v1/model_noise/run.sh train cmaes     # or ereps
#     bash results/train/v1/model_noise/run.sh nominal cmaes   # the nominal-trained policies
set -euo pipefail
cd "$(dirname "$0")/../../../.."
PY=${PY:-.venv/bin/python}
SEEDS=${SEEDS:-0-9}
ROB_ROLLOUTS=${ROB_ROLLOUTS:-10}
D=results/train/v1/model_noise
what=${1:?train or nominal}
algo=${2:?cmaes or ereps}
case "$what" in
train)
    "$PY" -m benchmark.study --algos "$algo" --seeds "$SEEDS" --out "$D/small_$algo.json" \
        --note "issue 15: $algo trained under env.model_noise=small (+experiment=robust), robustness at +-5 %, $ROB_ROLLOUTS rollouts per model" \
        -- +experiment=robust "robustness.rollouts=$ROB_ROLLOUTS" env.num_threads=1 progress=false
    ;;
nominal)
    IFS=- read -r lo hi <<< "$SEEDS"
    for s in $(seq "$lo" "${hi:-$lo}"); do
        out="$D/nominal_$algo/seed$s.json"
        [ -f "$out" ] && continue
        mkdir -p "$D/nominal_$algo"
        "$PY" -m benchmark.robustness "params=results/train/v1/study/$algo/seed$s.json" \
            "rollouts=$ROB_ROLLOUTS" shifts=[-0.05,0.05] num_threads=1 "out=$out" "figure=$D/nominal_$algo/seed$s.png"
    done
    ;;
*) echo "unknown step $what: train or nominal" >&2; exit 2 ;;
esac
