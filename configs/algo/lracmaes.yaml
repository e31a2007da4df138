# LRA-CMA-ES via the `cmaes` package: algos.lra_cmaes.LraCmaesConfig (popsize = rollouts_per_update, seed = run seed)
defaults:
  - /algo_lracmaes_schema@_here_   # its config dataclass (benchmark.train.register_configs): a typo fails at once
  - _self_
name: lracmaes
sigma_scale: 1.0      # initial step size, a factor on the initial stds (1: the protocol's), in (0, 100]
lr_adapt: true        # learning-rate adaptation (false: the package's plain CMA-ES)
