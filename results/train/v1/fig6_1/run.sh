#!/usr/bin/env bash
# Fig. 6.1 on physics v1: eREPS (variant robust, the default, and variant lab, the group's public
# code) under the thesis protocol at N = 10 / 25 / 50 rollouts per update, 20 updates, 60 seeds.
# Resumable: each study reuses the per-run files already under results/train/v1/fig6_1/ (same
# overrides, same envs/), so a killed or re-started script continues where it stopped.
# Seeds go in blocks of 20 so that a partial result covers every (variant, N) cell.
# Two workers (one per variant) with one simulation thread each:
#     bash results/train/v1/fig6_1/run.sh robust & bash results/train/v1/fig6_1/run.sh lab &
set -euo pipefail
cd "$(dirname "$0")/../../../.."
variant=${1:?variant: robust or lab}
PY=${PY:-.venv/bin/python}
for upper in ${UPPERS:-19 39 59}; do
    for n in 25 10 50; do
        "$PY" -m benchmark.study --algos ereps --seeds "0-$upper" \
            --out "results/train/v1/fig6_1/${variant}_n${n}.json" \
            --note "Fig. 6.1 on physics v1: eREPS variant=${variant}, N=${n} rollouts per update, 20 updates" \
            -- "algo.variant=${variant}" "rollouts_per_update=${n}" eval_every=20 env.num_threads=1 progress=false
    done
done
