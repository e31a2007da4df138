# python -m benchmark.analysis.speed [threads=[1,2]] [population=25] ...
# Throughput of the episodic env against raw mujoco.rollout and against stepping the dm_control
# task through TorchRL's DMControlWrapper, all in one run (ratios are what to compare: the
# machine is shared and noisy).
defaults:
  - speed_schema   # benchmark.analysis.schemas.SpeedConfig (Hydra ConfigStore)
  - noise: default   # the set-up noise group: none | default (configs/noise/)
  - _self_
population: 25          # vectors near hand_tuned() in the batch
perturbation: 0.002     # std (rad, s) of the Gaussian perturbation of hand_tuned() per vector
duration: 10.0          # s per rollout (the learning time limit)
seed: 0
threads: [1, 2]
warmstart: false        # the constraint solver's warm start (envs.config.PhysicsConfig; off by default)
runs: 3                 # whole measurements one after the other; speed.json: the last in full + all ratios
repeats: 5              # each measurement repeated, interleaved; the best (fastest) is kept
stepwise_rollouts: 5    # rollouts stepped through DMControlWrapper (slow: ~0.2 s of wall per sim s)
stepwise_repeats: 3     # passes over them; the fastest is kept, like `repeats`
stepwise_module: benchmark.analysis.speed_stepwise   # the step env's benchmark (null to skip)
out: results/speed.json
physics: v3             # the physics version (v3 | v2 | v1 | v0); the batch is near that version's hand_tuned
# model.<field> / task.<field>: any envs.config ModelConfig / TaskConfig field on top of the version,
# e.g. model.ball.mass=0.057 task.release.height=2.9 (unset fields keep the version's)
hydra:
  run:
    dir: outputs/speed/${now:%Y-%m-%d_%H-%M-%S}
  output_subdir: null
