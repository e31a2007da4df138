# A study in seconds (a check that the machinery works, not a measurement): two learners, two
# seeds, two updates of four 1 s rollouts each.
note: "smoke test: 2 learners x 2 seeds x 2 updates of 4 rollouts of 1 s"
seeds: 0-1
overrides: [updates=2, rollouts_per_update=4, eval_rollouts=2, env.time_limit=1.0]
learners:
  cmaes: {algo: cmaes, label: CMA-ES}
  random: {algo: random, label: random search}
