# @package _global_
# The thesis protocol: python -m benchmark.train +experiment=thesis algo=ereps seed=0
defaults:
  - override /noise: default
rollouts_per_update: 25
updates: 20
eval_rollouts: 10
env:
  time_limit: 10.0
