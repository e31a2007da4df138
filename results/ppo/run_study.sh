#!/usr/bin/env bash
# The PPO study (issue 5): both action modes x 3 seeds, one run at a time, each 105 updates of
# 32 envs x 500 steps at 50 Hz = 33,600 s of simulated experience (10 x the thesis's 56 min of
# eREPS experience on the robot; 45 x what eREPS uses here under the thesis protocol). Run dirs
# under outputs/ppo_study/ (not committed). Then the eREPS reference and the table:
#   for s in 0 1 2; do python -m benchmark.train algo=ereps seed=$s hydra.run.dir=outputs/ereps_ref/seed$s; done
#   python -m benchmark.train_ppo aggregate study_dir=outputs/ppo_study out=results/ppo \
#       "ereps=[outputs/ereps_ref/seed0,outputs/ereps_ref/seed1,outputs/ereps_ref/seed2]" note="..."
# writes results/ppo/study.json and results/ppo/summaries/<mode>_seed<k>.json.
# Measured on the shared 2-core machine: 7 to 8.5 min of wall time per run.
set -u
cd "$(dirname "$0")/../.."
UPDATES=${UPDATES:-105}
mkdir -p outputs/ppo_study
for seed in 0 1 2; do
  for mode in residual absolute; do
    dir=outputs/ppo_study/${mode}/seed${seed}
    nice -n 10 .venv/bin/python -m benchmark.train algo=ppo algo.mode=${mode} seed=${seed} \
      updates=${UPDATES} keep_checkpoints=2 resume=true hydra.run.dir=${dir} \
      > outputs/ppo_study/${mode}_seed${seed}.log 2>&1 || echo "run ${mode} seed ${seed} failed" >&2
  done
done
