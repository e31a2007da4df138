# Longer budgets on physics v0: 2500 rollouts (100 updates) for eREPS and CMA-ES, 5000 (200
# updates) for eREPS, otherwise the thesis protocol; seeds 0-4.
note: "physics v0: the thesis protocol at 2500 and 5000 rollouts (100 and 200 updates of 25)"
seeds: 0-4
overrides: [env.physics=v0]
learners:
  ereps_2500: {algo: ereps, overrides: [updates=100], label: eREPS 2500 rollouts}
  cmaes_2500: {algo: cmaes, overrides: [updates=100], label: CMA-ES 2500 rollouts}
  ereps_5000: {algo: ereps, overrides: [updates=200], label: eREPS 5000 rollouts}
