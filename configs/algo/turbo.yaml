# TuRBO-1 Bayesian optimisation on BoTorch: algos.turbo.TurboConfig (popsize = rollouts_per_update, seed = run seed)
#   python -m benchmark.train algo=turbo +experiment=thesis
defaults:
  - /algo_turbo_schema@_here_   # its config dataclass (benchmark.train.register_configs): a typo fails at once
  - _self_
name: turbo
box_sigmas: 6.0         # the GP's domain: x0 +- box_sigmas * sigma0, scaled to [0, 1]^21
length_init: 0.1        # trust-region side in units of that box (+-0.6 sigma0), also after a restart
length_min: 0.0078125   # below this the region restarts around the incumbent (TuRBO: 0.5**7)
length_max: 1.6
success_tolerance: 3    # successes in a row that double the side (the TuRBO paper)
incumbent_lcb: 1.0      # the incumbent (mean) maximises posterior mean - this x posterior std over the GP's points
success_margin: 0.1     # a point replaces the centre if its bound beats the centre's by this (return stds)
failure_tolerance: null # failures in a row that halve it; null: ceil(max(4, d) / popsize) (1 at 25)
acquisition: ts         # ts: Thompson sampling on Sobol candidates | ei: batch qLogEI (costlier)
n_candidates: 300       # Thompson-sampling candidates per batch
lengthscale_init: 0.3   # the GP's lengthscales before a region's first fit, units of the box
max_train: 100          # most points the GP is fitted to (best quarter, the incumbent, the most recent)
fit_maxiter: 10         # L-BFGS-B iterations per fit, warm-started
refit_every: 2          # fit the hyperparameters at every 2nd tell (and a region's first); else only condition the GP
mll: direct             # the fit's loss: direct (the exact marginal likelihood in torch) | gpytorch (ExactMarginalLogLikelihood)
ei_restarts: 2          # acquisition=ei: optimize_acqf num_restarts
ei_raw_samples: 128     # acquisition=ei: optimize_acqf raw_samples
ei_maxiter: 20          # acquisition=ei: L-BFGS-B iterations over the 25 x 21 batch
