# The simulated episodic env (envs.episodic.JugglingEpisodicEnv). The runner adds population,
# noise (the noise group) and seed.
defaults:
  - /env_sim_schema@_here_   # benchmark.schemas.SimEnvConfig
  - _self_
_target_: envs.JugglingEpisodicEnv
time_limit: 10.0          # s: rollouts stop after 10 s of juggling ([thesis] 6.2)
reward_threshold: 0.6     # m: a ball below this has dropped ([thesis])
num_threads: null         # C threads per batch (null: every CPU this process may use)
physics: v3               # the physics version: v3 (the WAM's held 500 Hz torque, RK4 at the 2 ms tick) | v2 (the same, Euler at 0.5 ms) | v1 (PD in the step) | v0 (the first model)
# env.model.<field> / env.task.<field>: any envs.config ModelConfig / TaskConfig field on top of
# the version, e.g. env.model.ball.mass=0.057 (the schema lists them all; unset fields keep the version's)
# env.model_noise: per-rollout model draws (envs/model_noise.py; README "Model uncertainty"): the
# preset none (default: the nominal model, bit for bit) | small | large, e.g. env.model_noise=small
# (short for env.model_noise.preset=small), and per field by its dotted name,
# env.model_noise.ball.mass.std=0.03 or env.model_noise.controller.latency_ms.high=2 (a YAML file
# writes model_noise: {preset: small})
