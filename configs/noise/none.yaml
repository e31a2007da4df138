# the noise-free simulation
release_pos_std: 0.0
release_vel_std: 0.0
release_time_std: 0.0
init_qpos_std: 0.0
