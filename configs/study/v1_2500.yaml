# Five times the thesis budget on physics v1: 25 rollouts x 100 updates = 2500 rollouts, 10 s cut,
# from expert_init, the mean policy evaluated every 5 updates; PPO: 75 updates x 320 s = 24000 s of
# experience, at most what 2500 rollouts of 10 s hold.
note: "physics v1: 5x the thesis budget (25 rollouts x 100 updates = 2500 rollouts, 10 s cut, from expert_init)"
seeds: 0-9
overrides: [env.physics=v1, updates=100, eval_every=5]
learners:
  ereps: {algo: ereps, label: eREPS}
  ereps_lab: {algo: ereps, overrides: [algo.variant=lab], label: eREPS (lab M-step)}
  cmaes: {algo: cmaes, label: CMA-ES}
  sepcmaes: {algo: sepcmaes, label: sep-CMA-ES}
  turbo: {algo: turbo, label: TuRBO}
  random: {algo: random, label: random search}
  ppo: {algo: ppo, overrides: [updates=75], label: PPO}
