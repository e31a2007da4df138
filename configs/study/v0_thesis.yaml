# The thesis protocol on physics v0 (the first model: 2 ms step, contacts at the step's limit;
# not converged, kept so that its results stay reproducible): 25 rollouts x 20 updates, 10 s cut,
# from expert_init, 10 seeds.
note: "physics v0: the thesis protocol (25 rollouts x 20 updates, 10 s cut, expert_init, init std 0.005 rad/s, noise=default)"
seeds: 0-9
overrides: [env.physics=v0]
learners:
  ereps: {algo: ereps, label: eREPS}
  cmaes: {algo: cmaes, label: CMA-ES}
  random: {algo: random, label: random search}
  sepcmaes: {algo: sepcmaes, label: sep-CMA-ES}
