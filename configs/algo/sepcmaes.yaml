# separable CMA-ES (diagonal covariance) via pycma: algos.cmaes.SepCmaesConfig (popsize = rollouts_per_update, seed = run seed)
name: sepcmaes
lower: null           # optional bounds (a list of 21, or of 1 for all)
upper: null
options: null         # further cma.CMAOptions
