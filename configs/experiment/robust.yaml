# @package _global_
# Training under model uncertainty: python -m benchmark.train +experiment=robust algo=ereps seed=0
# The thesis protocol (+experiment=thesis's numbers), but every learning rollout runs on a model
# drawn from its seed (env.model_noise preset small, envs/model_noise.py; README "Model
# uncertainty"). The mean-policy evaluations run on the nominal model (as in every run), and at
# the end the final mean runs on the nominal model and on envs.model_shift's one-parameter
# shifted models (+-5 %): <run dir>/robustness.json.
defaults:
  - override /noise: default
rollouts_per_update: 25
updates: 20
eval_rollouts: 10
env:
  time_limit: 10.0
  model_noise:
    preset: small
robustness:
  rollouts: 30
  duration: null          # null: env.time_limit
  shifts: [-0.05, 0.05]
  parameters: null        # null: every envs.model_shift.PARAMETERS
