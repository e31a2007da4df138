# separable CMA-ES (diagonal covariance) via pycma: algos.cmaes.SepCmaesConfig (popsize = rollouts_per_update, seed = run seed)
defaults:
  - /algo_sepcmaes_schema@_here_   # its config dataclass (benchmark.train.register_configs): a typo fails at once
  - _self_
name: sepcmaes
sigma_scale: 1.0      # initial step size, a factor on the initial stds (1: the protocol's), in (0, 100]
lower: null           # optional bounds (a list of 21, or of 1 for all)
upper: null
options: null         # further cma.CMAOptions
noise_handling: false # pycma's uncertainty handling (cma.NoiseHandler; re-evaluations are rows of the batch)
noise_reevals: null   # re-evaluations per generation (null: int(2 + rows / 20))
restarts: 0           # IPOP restarts when pycma's stop fires (its termination criteria are on only then)
incpopsize: 2.0       # population factor per restart (rounded up to whole batches of rollouts_per_update)
