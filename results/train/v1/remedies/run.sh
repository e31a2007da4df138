#!/usr/bin/env bash
# Issue 14 items 1 and 2 on physics v1, thesis protocol (25 rollouts x 20 updates, 10 s cut, from
# expert_init), seeds 0-9: each eREPS remedy one at a time against the plain update (variant lab
# and robust) (algos/ereps.py), and CMA-ES plain, with noise handling, with IPOP restarts
# (algos/cmaes.py). One study JSON per cell: results/train/v1/remedies/<name>.json, its per-run
# summaries in results/train/v1/remedies/<name>/<algo>/seed<s>.json. With restarts, an update is
# still 25 rollouts (a grown CMA-ES generation spans several updates), so the rollout budget is the
# protocol's for every cell.
# Resumable: benchmark.study reuses the per-run files already there (same overrides, same envs/),
# so a killed or re-started script continues where it stopped.
#     bash results/train/v1/remedies/run.sh                 # every cell, one after the other
#     bash results/train/v1/remedies/run.sh lab_ cmaes_     # only the cells whose name starts so
# Smoke test (not the measurement; its own OUT and RUNS, so that nothing is reused by the real one):
#     OUT=/tmp/remedies RUNS=/tmp/remedies_runs SEEDS=0-1 \
#     EXTRA="updates=3 rollouts_per_update=5 env.time_limit=2" bash results/train/v1/remedies/run.sh
set -euo pipefail
cd "$(dirname "$0")/../../../.."
PY=${PY:-.venv/bin/python}
OUT=${OUT:-results/train/v1/remedies}    # study JSONs; per-run summaries in $OUT/<name>/<algo>/
RUNS=${RUNS:-outputs/study/remedies}     # the run directories (rollouts.jsonl, checkpoints)
SEEDS=${SEEDS:-0-9}
read -r -a EXTRA_ARGS <<< "${EXTRA:-}"

# name | algo | overrides (the remedy under test; everything else at its default)
CELLS=(
    # the plain updates are the thesis-protocol studies' runs on the same seeds (same config; the
    # thread count changes no bit): variant lab results/train/v1/study_lab.json, variant robust (the
    # default) the ereps of results/train/v1/study.json
    "lab_eps_linear|ereps|algo.variant=lab algo.epsilon_final=0.5 algo.epsilon_schedule=linear"
    "lab_eps_geometric|ereps|algo.variant=lab algo.epsilon_final=0.5 algo.epsilon_schedule=geometric"
    "lab_reuse2|ereps|algo.variant=lab algo.reuse_updates=2"
    "lab_entropy_step|ereps|algo.variant=lab algo.entropy_floor=step algo.entropy_budget=1.0"
    "lab_entropy_schedule|ereps|algo.variant=lab algo.entropy_floor=schedule algo.entropy_budget=1.0"
    "robust_eps_linear|ereps|algo.variant=robust algo.epsilon_final=0.5 algo.epsilon_schedule=linear"
    "robust_eps_geometric|ereps|algo.variant=robust algo.epsilon_final=0.5 algo.epsilon_schedule=geometric"
    "robust_reuse2|ereps|algo.variant=robust algo.reuse_updates=2"
    "robust_entropy_step|ereps|algo.variant=robust algo.entropy_floor=step algo.entropy_budget=1.0"
    "robust_entropy_schedule|ereps|algo.variant=robust algo.entropy_floor=schedule algo.entropy_budget=1.0"
    # the plain CMA-ES (noise_handling=false, no restarts: the defaults) is the thesis-protocol
    # study's cmaes, results/train/v1/study.json (same config; the thread count changes no bit)
    "cmaes_noise|cmaes|algo.noise_handling=true"
    "cmaes_ipop|cmaes|algo.restarts=4 algo.incpopsize=2.0"
    "cmaes_noise_ipop|cmaes|algo.noise_handling=true algo.restarts=4 algo.incpopsize=2.0"
)

want() {  # no prefixes given: every cell; else the cells whose name starts with one of them
    [ ${#PREFIXES[@]} -eq 0 ] && return 0
    for prefix in "${PREFIXES[@]}"; do [[ $1 == "$prefix"* ]] && return 0; done
    return 1
}
PREFIXES=("$@")
for cell in "${CELLS[@]}"; do
    IFS='|' read -r name algo overrides <<< "$cell"
    want "$name" || continue
    read -r -a ov <<< "$overrides"
    echo "== $name: $algo ${overrides}" >&2
    "$PY" -m benchmark.study --algos "$algo" --seeds "$SEEDS" \
        --out "$OUT/$name.json" --runs-dir "$RUNS/$name" \
        --note "issue 14 remedies on physics v1, thesis protocol: $name ($algo $overrides)" \
        -- "${ov[@]}" env.num_threads=1 progress=false ${EXTRA_ARGS[@]+"${EXTRA_ARGS[@]}"}
done
