# PGPE with ClipUp via EvoTorch's functional API: algos.pgpe.PgpeConfig (popsize = rollouts_per_update, seed = run seed)
# symmetric sampling needs an even rollouts_per_update (e.g. 24 or 26), or symmetric: false
defaults:
  - /algo_pgpe_schema@_here_   # its config dataclass (benchmark.train.register_configs): a typo fails at once
  - _self_
name: pgpe
sigma_scale: 1.0            # initial stdev, a factor on the initial stds (1: the protocol's), in (0, 100]
max_speed: 0.06666666666666667 # ClipUp's velocity cap, a fraction of the initial search radius (1/15), in (0, 10]
center_learning_rate: null  # ClipUp's step size, a fraction of the initial radius (null: max_speed / 2)
momentum: 0.9               # ClipUp's momentum, in [0, 1)
stdev_learning_rate: 0.1    # step size of the stdev gradient, in (0, 10]
stdev_max_change: 0.2       # largest relative stdev change per update, in (0, 1]
ranking: centered           # centered | linear | nes | normalized | raw
symmetric: true             # antithetic pairs (needs an even rollouts_per_update)
