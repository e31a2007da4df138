# python -m benchmark.analysis.robustness policy=hand_tuned | params=<vector or run file> [physics=v3]
# One model parameter at a time shifted by each of `shifts` (relative), `rollouts` noisy
# rollouts per shifted model (the same seeds as the nominal one): the mean duration kept,
# as a fraction of the nominal model's. JSON + a figure.
defaults:
  - robustness_schema   # benchmark.analysis.schemas.RobustnessConfig
  - noise: default
  - _self_
policy: hand_tuned      # a named policy (ignored when params is set)
params: null            # or a saved vector / summary.json
physics: null           # the physics version (null: the newest, envs.config.DEFAULT_PHYSICS)
rollouts: 30
duration: 10.0
seed: 0
shifts: [-0.10, -0.05, -0.02, 0.02, 0.05, 0.10]
# the parameters: name -> what it scales (envs.config fields; "contact.timeconst" scales the
# time constant of ball, funnel and floor contacts together)
parameters: [controller.kp, controller.kd, funnel.friction, ball.mass, ball.radius, contact.timeconst, task.release.height]
num_threads: null
out: null               # JSON path (null: robustness.json in the run directory)
figure: null            # PNG path (null: beside the JSON)
hydra:
  run:
    dir: outputs/robustness/${now:%Y-%m-%d_%H-%M-%S}
