# the noise-free simulation
defaults:
  - /noise_schema@_here_   # envs.config.NoiseConfig's fields (benchmark.schemas)
  - _self_
release_pos_std: 0.0
release_vel_std: 0.0
release_time_std: 0.0
init_qpos_std: 0.0
