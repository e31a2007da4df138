#!/usr/bin/env bash
# The PPO study (issue 5): both action modes x 3 seeds, one run at a time, each 105 updates of
# 32 envs x 500 steps at 50 Hz = 33,600 s of simulated experience (10 x the thesis's 56 min of
# eREPS experience on the robot). Run dirs under outputs/ppo_study/ (not committed); then
#   python -m benchmark.train_ppo aggregate outputs/ppo_study results/ppo
# writes results/ppo/study.json and results/ppo/runs/*.json.
set -u
cd "$(dirname "$0")/../.."
UPDATES=${UPDATES:-105}
for seed in 0 1 2; do
  for mode in residual absolute; do
    dir=outputs/ppo_study/${mode}/seed${seed}
    nice -n 10 .venv/bin/python -m benchmark.train algo=ppo algo.mode=${mode} seed=${seed} \
      updates=${UPDATES} keep_checkpoints=2 resume=true hydra.run.dir=${dir} \
      > outputs/ppo_study/${mode}_seed${seed}.log 2>&1 || echo "run ${mode} seed ${seed} failed" >&2
  done
done
