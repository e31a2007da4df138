# separable CMA-ES (diagonal covariance) via pycma: algos.cmaes.SepCmaesConfig (popsize = rollouts_per_update, seed = run seed)
defaults:
  - schema_sepcmaes   # its config dataclass (benchmark.train.register_configs): a typo fails at once
  - _self_
name: sepcmaes
lower: null           # optional bounds (a list of 21, or of 1 for all)
upper: null
options: null         # further cma.CMAOptions
