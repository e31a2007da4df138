# envs.config.NoiseConfig() defaults: set-up noise of each rollout (std devs)
defaults:
  - /noise_schema@_here_   # envs.config.NoiseConfig's fields (benchmark.schemas)
  - _self_
release_pos_std: 0.002    # m, per axis
release_vel_std: 0.01     # m/s, per axis
release_time_std: 0.002   # s
init_qpos_std: 0.002      # rad, per arm joint
