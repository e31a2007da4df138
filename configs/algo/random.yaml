# Random search around the initial mean with the fixed initial covariance, keeping the best:
# algos.random_search.RandomSearchConfig (popsize and seed come from the run config)
defaults:
  - /algo_random_schema@_here_   # its config dataclass (benchmark.train.register_configs): a typo fails at once
  - _self_
name: random
recenter: false       # true: sample around the best sample so far ((1 + lambda)-ES)
