# The contextual episodic env (envs.contextual.JugglingContextualEpisodicEnv): the simulated task of
# env=sim, whose reset reports each rollout's measured release of ball 2 (the context [7]: x, y, z,
# vx, vy, vz, t) to a contextual learner (algo=creps); any other learner runs the plain task's
# rollouts. The runner adds population, noise (the noise group) and seed.
#   python -m benchmark.train algo=creps env=contextual env.context_noise.release_vel_std=0.01
#   python -m benchmark.train algo=creps env=contextual env/context_noise=none
defaults:
  - /env_contextual_schema@_here_   # benchmark.schemas.ContextualEnvConfig
  - context_noise: default          # configs/env/context_noise/: default | none (env/context_noise=none)
  - _self_
_target_: envs.contextual.JugglingContextualEpisodicEnv
time_limit: 10.0          # s: rollouts stop after 10 s of juggling ([thesis] 6.2)
reward_threshold: 0.6     # m: a ball below this has dropped ([thesis])
num_threads: null         # C threads per batch (null: every CPU this process may use)
physics: v3               # the physics version: v3 (the WAM's held 500 Hz torque, RK4 at the 2 ms tick) | v2 (the same, Euler at 0.5 ms) | v1 (PD in the step) | v0 (the first model)
# context_noise: the measurement noise of the reported release (envs.contextual.ContextNoiseConfig,
# stds >= 0), from configs/env/context_noise/ (default, or none: the exact set-up), each field
# settable (env.context_noise.release_vel_std=0.01); the set-up noise itself is the noise group's
# env.model.<field>, env.task.<field>, env.model_noise: as in configs/env/sim.yaml
