# [thesis] Fig. 6.1 on physics v0: eREPS (variant robust) at N = 10 / 25 / 50 rollouts per update,
# 20 updates, 60 seeds; the mean policy evaluated at updates 0 and 20.
note: "Fig. 6.1 on physics v0: eREPS, N = 10 / 25 / 50 rollouts per update, 20 updates"
seeds: 0-59
overrides: [env.physics=v0, eval_every=20]
learners:
  n10: {algo: ereps, overrides: [rollouts_per_update=10], label: eREPS N=10}
  n25: {algo: ereps, overrides: [rollouts_per_update=25], label: eREPS N=25}
  n50: {algo: ereps, overrides: [rollouts_per_update=50], label: eREPS N=50}
