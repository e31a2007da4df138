# eREPS ([thesis] 4.3): algos.ereps.ErepsConfig (popsize and seed come from the run config)
defaults:
  - /algo_ereps_schema@_here_   # its config dataclass (benchmark.train.register_configs): a typo fails at once
  - _self_
name: ereps
epsilon: 2.0          # KL bound ([thesis]: 2)
variant: robust       # robust (default remedies) | thesis (the plain formulas) | lab (the group's code: weighted-MAP M-step)
eta_min: 1.0e-8
tie_policy: keep      # robust: all returns equal -> keep the distribution | uniform
shrinkage: 0.8        # robust: Sigma' = (1 - b) Sigma_fit + b Sigma_old
eig_floor: 1.0e-4     # robust: eigenvalue floor in units of sigma0^2
min_ess: 0.0          # robust: raise eta until ESS >= min_ess (0: off)
# remedies (robust and lab, off by default; algos/ereps.py)
entropy_floor: "off"  # off | step (H' >= H_old - budget, MORE-style) | schedule (H' >= H_0 - t budget); robust: replaces shrinkage
entropy_budget: 1.0   # nats of entropy loss allowed per update
reuse_updates: 0      # pool the last K updates' rollouts with self-normalised importance weights (0: off)
reuse_weights: mixture  # mixture (balance heuristic, weights <= K + 1) | own (each sample's own behaviour density)
epsilon_final: null   # KL bound schedule: epsilon -> epsilon_final (null: off)
epsilon_schedule: linear  # linear | geometric
epsilon_updates: 20   # update epsilon_updates - 1 (from 0) and later use epsilon_final
