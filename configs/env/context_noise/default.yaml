# the measurement noise of the reported release (envs.contextual.ContextNoiseConfig's defaults,
# stds >= 0): env=contextual's default; pick another with env/context_noise=<name>
release_pos_std: 0.001  # m, per axis
release_vel_std: 0.005  # m/s, per axis
release_time_std: 0.001 # s
