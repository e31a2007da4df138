# contextual REPS, a linear-Gaussian policy theta ~ N(mu + K phi, Sigma): algos.creps.CrepsConfig
# (popsize = rollouts_per_update, seed = run seed). On the contextual env (env=contextual,
# configs/env/contextual.yaml) phi is the standardised measured release; on the plain env phi = 0
# and it runs as eREPS with the same remedies
defaults:
  - /algo_creps_schema@_here_   # its config dataclass (benchmark.train.register_configs): a typo fails at once
  - _self_
name: creps
epsilon: 1.0              # KL bound over (context, theta), > 0
value_features: linear    # the dual's baseline V(phi): linear | quadratic (needs many more samples than 2c) | none (eREPS's weights)
ridge: 1.0                # weight of the old gain K in the mean-map regression (units of the weighted sample), >= 0
mean_map: joint           # joint: (mu, K) by one weighted ridge regression | mean_first: mu eREPS's step, then K from what is left
shrinkage: 0.8            # Sigma' = (1 - b) Sigma_fit + b Sigma_old, in [0, 1)
eig_floor: 1.0e-4         # eigenvalue floor of Sigma in units of the initial std squared, in [0, 1]
eta_min: 1.0e-8           # lower bound of the dual's temperature (standardised returns), > 0
context_columns: null     # the context columns K answers (0-2 release x, y, z; 3-5 vx, vy, vz; 6 time: envs.contextual.CONTEXT_KEYS); null: all
gain_window: 1            # batches (this and the ones before) K is fitted to, each weighing 1; > 1 needs mean_map: mean_first
