# the exact set-up: no measurement noise on the reported release (env/context_noise=none)
release_pos_std: 0.0
release_vel_std: 0.0
release_time_std: 0.0
