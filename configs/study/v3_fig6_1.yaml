# [thesis] Fig. 6.1 on physics v3: eREPS (variant robust, the default, and variant lab, the group's
# public code) at N = 10 / 25 / 50 rollouts per update, 20 updates, 60 seeds; the mean policy is
# evaluated at updates 0 and 20. Drawn by python -m benchmark.figures fig6_1 study=v3_fig6_1
#   --out results/figures/v3/fig6_1.png
note: "Fig. 6.1 on physics v3: eREPS variants robust and lab, N = 10 / 25 / 50 rollouts per update, 20 updates"
seeds: 0-59
overrides: [env.physics=v3, eval_every=20]
learners:
  robust_n10: {algo: ereps, overrides: [algo.variant=robust, rollouts_per_update=10], label: eREPS N=10}
  robust_n25: {algo: ereps, overrides: [algo.variant=robust, rollouts_per_update=25], label: eREPS N=25}
  robust_n50: {algo: ereps, overrides: [algo.variant=robust, rollouts_per_update=50], label: eREPS N=50}
  lab_n10: {algo: ereps, overrides: [algo.variant=lab, rollouts_per_update=10], label: eREPS (lab) N=10}
  lab_n25: {algo: ereps, overrides: [algo.variant=lab, rollouts_per_update=25], label: eREPS (lab) N=25}
  lab_n50: {algo: ereps, overrides: [algo.variant=lab, rollouts_per_update=50], label: eREPS (lab) N=50}
