# The thesis protocol on physics v3 ([thesis] 6.1/6.2): 25 rollouts x 20 updates, 10 s cut, from
# expert_init; PPO: 15 updates x 320 s = 4800 s of experience, at most what 500 rollouts of 10 s
# hold; physics v3, the WAM's own 500 Hz torque hold integrated by RK4 at the 2 ms tick. Its report:
#   python -m benchmark.report study=v3_thesis --allow-mixed-protocols --out results/studies/v3_thesis/report
note: "physics v3: the thesis protocol (25 rollouts x 20 updates, 10 s cut, from expert_init)"
seeds: 0-19
overrides: [env.physics=v3]
learners:
  ereps: {algo: ereps, label: eREPS}
  ereps_lab: {algo: ereps, overrides: [algo.variant=lab], label: eREPS (lab M-step)}
  ereps_kl_geometric:
    algo: ereps
    overrides: [algo.variant=robust, algo.epsilon_final=0.5, algo.epsilon_schedule=geometric]
    label: eREPS (KL bound 1 -> 0.5, geometric)
  cmaes: {algo: cmaes, label: CMA-ES}
  cmaes_tuned:
    algo: cmaes
    overrides: [algo.sigma_scale=0.7]
    label: CMA-ES (sigma_scale 0.7, chosen on v1 in v1_tuning)
  sepcmaes: {algo: sepcmaes, label: sep-CMA-ES}
  turbo: {algo: turbo, label: TuRBO}
  random: {algo: random, label: random search}
  ppo: {algo: ppo, overrides: [updates=15], label: PPO}
