# CMA-ES's initial step size (algo.sigma_scale, a factor on the protocol's initial stds) on held-out
# seeds 100-109, never on the reported seeds 0-19: the chosen one (0.7: the most seeds at success)
# is v1_thesis's cmaes_tuned. Thesis protocol, physics v1.
note: "physics v1, thesis protocol: CMA-ES step size on held-out seeds 100-109"
seeds: 100-109
overrides: [env.physics=v1]
learners:
  cmaes_plain: {algo: cmaes, overrides: [algo.sigma_scale=1.0], label: CMA-ES sigma_scale 1.0}
  cmaes_s05: {algo: cmaes, overrides: [algo.sigma_scale=0.5], label: CMA-ES sigma_scale 0.5}
  cmaes_s07: {algo: cmaes, overrides: [algo.sigma_scale=0.7], label: CMA-ES sigma_scale 0.7}
  cmaes_s14: {algo: cmaes, overrides: [algo.sigma_scale=1.4], label: CMA-ES sigma_scale 1.4}
