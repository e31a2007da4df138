# Remedies for eREPS's premature convergence and CMA-ES's noise on physics v1, thesis protocol,
# seeds 0-9: each one at a time against the plain update (algos/ereps.py, algos/cmaes.py). With
# IPOP restarts an update is still 25 rollouts, so every learner has the protocol's budget.
note: "physics v1, thesis protocol: eREPS and CMA-ES remedies, one at a time against the plain update"
seeds: 0-9
overrides: [env.physics=v1]
learners:
  lab: {algo: ereps, overrides: [algo.variant=lab], label: eREPS lab}
  lab_eps_linear: {algo: ereps, overrides: [algo.variant=lab, algo.epsilon_final=0.5, algo.epsilon_schedule=linear], label: eREPS lab + KL 1 -> 0.5 linear}
  lab_eps_geometric: {algo: ereps, overrides: [algo.variant=lab, algo.epsilon_final=0.5, algo.epsilon_schedule=geometric], label: eREPS lab + KL 1 -> 0.5 geometric}
  lab_reuse2: {algo: ereps, overrides: [algo.variant=lab, algo.reuse_updates=2], label: eREPS lab + reuse 2 updates}
  lab_entropy_step: {algo: ereps, overrides: [algo.variant=lab, algo.entropy_floor=step, algo.entropy_budget=1.0], label: eREPS lab + entropy floor per step}
  lab_entropy_schedule: {algo: ereps, overrides: [algo.variant=lab, algo.entropy_floor=schedule, algo.entropy_budget=1.0], label: eREPS lab + entropy schedule}
  robust: {algo: ereps, overrides: [algo.variant=robust], label: eREPS robust}
  robust_eps_linear: {algo: ereps, overrides: [algo.variant=robust, algo.epsilon_final=0.5, algo.epsilon_schedule=linear], label: eREPS robust + KL 1 -> 0.5 linear}
  robust_eps_geometric: {algo: ereps, overrides: [algo.variant=robust, algo.epsilon_final=0.5, algo.epsilon_schedule=geometric], label: eREPS robust + KL 1 -> 0.5 geometric}
  robust_reuse2: {algo: ereps, overrides: [algo.variant=robust, algo.reuse_updates=2], label: eREPS robust + reuse 2 updates}
  robust_entropy_step: {algo: ereps, overrides: [algo.variant=robust, algo.entropy_floor=step, algo.entropy_budget=1.0], label: eREPS robust + entropy floor per step}
  robust_entropy_schedule: {algo: ereps, overrides: [algo.variant=robust, algo.entropy_floor=schedule, algo.entropy_budget=1.0], label: eREPS robust + entropy schedule}
  cmaes: {algo: cmaes, label: CMA-ES}
  cmaes_noise: {algo: cmaes, overrides: [algo.noise_handling=true], label: CMA-ES + noise handling}
  # 6 of its 10 seeds ran (a grown population makes its runs the slowest of the study)
  cmaes_ipop: {algo: cmaes, seeds: 0-5, overrides: [algo.restarts=4, algo.incpopsize=2.0], label: CMA-ES + IPOP restarts}
