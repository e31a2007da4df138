#!/usr/bin/env bash
# Issue 14: CMA-ES's initial step size (algo.sigma_scale, a factor on the protocol's initial stds)
# chosen on held-out seeds 100-109, never on the reported seeds 0-19 of the thesis-protocol study,
# so that the confirmation on seeds 0-19 (results/train/v1/study_tuned.json) is not a selection on
# its own noise. Thesis protocol (25 rollouts x 20 updates, 10 s cut, from expert_init), physics v1.
# One study JSON per cell: results/train/v1/tuning/cmaes_<name>.json (per-run files beside it).
# Resumable (benchmark.study reuses the per-run files). Two workers, one simulation thread each:
#     bash results/train/v1/tuning/run.sh plain s05 & bash results/train/v1/tuning/run.sh s07 s14 &
# then the chosen cell (the most seeds at success; s07 = 0.7) on the reported seeds, the thesis
# study's 0-19 (two workers: SEEDS=0-9 and SEEDS=10-19, then SEEDS=0-19 to aggregate, all reused):
#     SEEDS=0-9 bash results/train/v1/tuning/run.sh confirm & SEEDS=10-19 bash ... confirm &
set -euo pipefail
cd "$(dirname "$0")/../../../.."
PY=${PY:-.venv/bin/python}
declare -A CELLS=([plain]=1.0 [s05]=0.5 [s07]=0.7 [s14]=1.4)
CHOSEN=s07
if [ "${1:-}" = confirm ]; then
    exec "$PY" -m benchmark.study --algos cmaes --seeds "${SEEDS:-0-19}" \
        --out results/train/v1/study_tuned.json \
        --note "physics v1: the thesis protocol (25 rollouts x 20 updates, 10 s cut, from expert_init); CMA-ES with algo.sigma_scale=${CELLS[$CHOSEN]}, chosen on held-out seeds 100-109 (results/train/v1/tuning)" \
        -- "algo.sigma_scale=${CELLS[$CHOSEN]}" env.num_threads=1 progress=false
fi
SEEDS=${SEEDS:-100-109}
[ $# -gt 0 ] || set -- plain s05 s07 s14
for name in "$@"; do
    scale=${CELLS[$name]:?unknown cell $name (plain s05 s07 s14)}
    "$PY" -m benchmark.study --algos cmaes --seeds "$SEEDS" \
        --out "results/train/v1/tuning/cmaes_$name.json" --runs-dir "outputs/study/tuning/$name" \
        --note "issue 14, CMA-ES step-size study on held-out seeds: algo.sigma_scale=$scale" \
        -- "algo.sigma_scale=$scale" env.num_threads=1 progress=false
done
