# The thesis protocol on physics v0 without set-up noise (noise=none), seeds 0-4.
note: "physics v0: the thesis protocol without set-up noise (noise=none)"
seeds: 0-4
overrides: [env.physics=v0, noise=none]
learners:
  ereps: {algo: ereps, label: eREPS}
  cmaes: {algo: cmaes, label: CMA-ES}
  random: {algo: random, label: random search}
