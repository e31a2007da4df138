# python -m benchmark.analysis.convergence [families=...] [rollouts=100] [out=results/convergence.json]
# Do outcome statistics of the juggling simulation depend on the integration step? For every
# contact family x integrator x (physics step, substeps) and every policy: `rollouts` noisy
# rollouts (seeds seed .. seed + rollouts - 1), mean duration and mean catches with bootstrap
# 95 % intervals. A setting is converged when, for every policy, its intervals overlap those of
# the next finer step (durations widened by one 2 ms tick). Resumable: cells already in `out` are skipped.
defaults:
  - convergence_schema   # benchmark.analysis.schemas.ConvergenceConfig
  - noise: default
  - _self_
policies: [expert_init, hand_tuned@v0, hand_tuned@v1, results/studies/v0_budget/ereps_5000/seed0.json]  # names or saved vectors
rollouts: 100
duration: 10.0          # s per rollout (the learning cut)
seed: 0
bootstrap: 2000         # resamples of the 95 % intervals
# (physics.timestep s, physics.substeps): every step keeps the 2 ms control tick of the WAM
steps: [[0.002, 1], [0.001, 2], [0.0005, 4], [0.00025, 8]]
integrators: [Euler, implicitfast]
# contact families: a physics version (physics_version) with ModelConfig overrides (envs.config)
# on top, run at every step; solref is (time constant s, damping ratio); v0's 4 ms is the least a
# 2 ms step allows
families:
  v0: {physics_version: v0}
  tc10: {physics_version: v0, ball: {solref: [0.01, 1.0]}, funnel: {solref: [0.01, 1.0]}, floor: {solref: [0.01, 1.0]}}
  tc20: {physics_version: v0, ball: {solref: [0.02, 1.0]}, funnel: {solref: [0.02, 1.0]}, floor: {solref: [0.02, 1.0]}}
  # the calibrated contacts (results/calibration.json's chosen candidate)
  v1: {physics_version: v1}
  # the thesis simulator's direct (-stiffness, -damping) contacts ([facts], kploeger/mujoco_robots)
  mr: {physics_version: v0, ball: {solref: [-160000, -200]}, funnel: {solref: [-16000, -300]}, floor: {solref: [-16000, -200]}}
only: null              # a list of family names to run now (null: all); others stay as they are
num_threads: null
out: results/convergence.json
figure: results/convergence.png
hydra:
  run:
    dir: outputs/convergence/${now:%Y-%m-%d_%H-%M-%S}
  output_subdir: null
