#!/usr/bin/env bash
# Fig. 6.3 on physics v1: 30 rollouts of up to 120 s of hand_tuned (v1) and of the best learned
# policy of the thesis-protocol study on v1 (results/train/v1/study*: the 12 final mean policies
# that juggled 10 s in 10 of 10 evaluations).
# "Best" is chosen on screening rollouts (5 x 120 s, seeds 1000-1004) that are disjoint from the
# 30 reported ones (seeds 0-29), so the reported figure carries no selection bias.
# Resumable: an evaluation whose JSON exists is skipped.
set -euo pipefail
cd "$(dirname "$0")/../../.."
PY=${PY:-.venv/bin/python}
T=${THREADS:-1}
ev() { [ -f "$1" ] || "$PY" -m benchmark.evaluate "${@:2}" duration=120 num_threads="$T" out="$1"; }
ev results/evaluate/v1/hand_tuned_120s.json policy=hand_tuned rollouts=30 seed=0
for f in results/train/v1/study/*/seed*.json results/train/v1/study_more/*/seed*.json; do
    ok=$("$PY" -c "import json,sys; print(json.load(open(sys.argv[1]))['final_success'])" "$f")
    [ "$ok" = "True" ] || continue
    algo=$(basename "$(dirname "$f")"); seed=$(basename "$f" .json)
    ev "results/evaluate/v1/screen/${algo}_${seed}.json" params="$f" rollouts=5 seed=1000
done
best=$("$PY" - <<'PY'
import json, pathlib
scores = {p: json.loads(p.read_text())["mean_duration"] for p in pathlib.Path("results/evaluate/v1/screen").glob("*.json")}
print(max(sorted(scores), key=scores.get).stem)
PY
)
algo=${best%_seed*}; seed=${best#*_}
src=results/train/v1/study/$algo/$seed.json; [ -f "$src" ] || src=results/train/v1/study_more/$algo/$seed.json
ev "results/evaluate/v1/best_learned_120s.json" params="$src" rollouts=30 seed=0
echo "best learned: $src"
