# python -m benchmark.evaluate policy=hand_tuned rollouts=30 duration=10 noise=default seed=0
# The thesis evaluation (Fig. 6.3) is rollouts=30 duration=120.
defaults:
  - evaluate_schema   # benchmark.schemas.EvaluateConfig (Hydra ConfigStore)
  - noise: default   # the set-up noise group: none | default (configs/noise/)
  - _self_
policy: hand_tuned      # a named policy: hand_tuned | expert_init (ignored when params is set)
params: null            # or a saved vector: .json (a list, or a dict with theta/mean), .npy, .pt
rollouts: 30            # >= 1
duration: 10.0          # s per rollout (> 0)
seed: 0                 # rollout k uses seed + k
num_threads: null       # C threads (null: every CPU this process may use)
out: null               # JSON path (null: evaluate.json in the run directory)
physics: v3             # the physics version (v3 | v2 | v1 | v0); policy=hand_tuned is that version's
# model.<field> / task.<field>: any envs.config ModelConfig / TaskConfig field on top of the version,
# e.g. model.ball.mass=0.057 task.release.height=2.9 (unset fields keep the version's)
hydra:
  run:
    dir: outputs/evaluate/${now:%Y-%m-%d_%H-%M-%S}
