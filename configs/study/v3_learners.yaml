# Every learner of the suite on physics v3, at the thesis budget (25 rollouts x 20 updates = 500
# rollouts, the mean policy evaluated after every update) and at five times it (25 x 100 = 2500,
# evaluated every 5 updates), 20 seeds each, 10 s cut, from expert_init. PPO has the same
# experience: 15 / 75 updates x 320 s, at most what 500 / 2500 rollouts of 10 s hold. creps_ctx is
# contextual REPS on the contextual env (env=contextual: it sees ball 2's measured release before
# each rollout); every other learner runs the plain task. creps_ctx_mf is contextual REPS with
# eREPS's weights (no context baseline) and the mean's step first (algos.creps, steps 1 and 3:
# chosen on synthetic batches, where the default gives a rare good rollout's deviation to the
# baseline and to K instead of the mean). creps_ctx_mfr also pulls K toward its old value with the
# weight of a whole batch (ridge 25 = popsize): chosen after creps_ctx_mf's seed 0, whose mu alone
# juggled longer than its mu + K phi; it is first run on seeds 10-13, which no creps variant had run. creps_ctx_vel is
# creps_ctx_mfr answering only ball 2's release velocity (context columns 3-5: 21 x 3 gains instead of
# 21 x 7), the set-up noise group whose removal rescues 87 % of good eREPS policies' failed rollouts on
# v3 (results/physics_v3/noise_attribution.json); it is first run on seeds 14-17, as is eREPS beside it.
# creps_ctx_vy answers only its lateral component (column 4: 21 gains), where the failure rate is 20 %
# below -1.5 sd against 5 % within; it is first run on seeds 4-7, which no contextual variant had run.
# creps_ctx_velw_2500 is creps_ctx_vel fitting K to its last 20 batches (algo.gain_window=20: 500
# rollouts of evidence per fit instead of 25), at 2500 rollouts; chosen on the linear-quadratic test
# problem (tests/test_contextual_learner.py) and first run on seeds 18-19.
# cmaes_pkg is the LRA-CMA-ES adapter with lr_adapt=false, the cmaes package's plain CMA-ES: beside
# pycma's CMA-ES (cmaes) it separates what learning-rate adaptation does from what the adapter does. PGPE's antithetic pairs need an even
# population, so it samples 25 independent directions (algo.symmetric=false). The thesis-budget
# jobs of eREPS, CMA-ES, sep-CMA-ES, TuRBO, random search and PPO are the v3_thesis study's jobs
# under other keys (same config, same seeds, same results), and so is the KL-geometric eREPS
# (configured on v1 in v1_remedies; its bound falls from 1 to 0.5 over the first 20 updates, and stays 0.5 after). Its report and the reliability of the
# final policies, contextual against non-contextual:
#   python -m benchmark.report study=v3_learners --allow-mixed-protocols --out results/studies/v3_learners/report
#   python -m benchmark.analysis.reliability study=v3_learners --rollouts 100 --num-threads 1 --also-mu \
#       --out results/studies/v3_learners/reliability.json
note: "physics v3: every learner at the thesis budget (25 x 20) and at 5x (25 x 100), 20 seeds"
seeds: 0-19
overrides: [env.physics=v3]
learners:
  ereps_500: {algo: ereps, label: "eREPS, 500 rollouts"}
  ereps_lab_500: {algo: ereps, overrides: [algo.variant=lab], label: "eREPS (lab M-step), 500 rollouts"}
  ereps_kl_geometric_500:
    algo: ereps
    overrides: [algo.variant=robust, algo.epsilon_final=0.5, algo.epsilon_schedule=geometric]
    label: "eREPS (KL bound 1 -> 0.5, geometric), 500 rollouts"
  cmaes_500: {algo: cmaes, label: "CMA-ES, 500 rollouts"}
  sepcmaes_500: {algo: sepcmaes, label: "sep-CMA-ES, 500 rollouts"}
  lracmaes_500: {algo: lracmaes, label: "LRA-CMA-ES (cmaes), 500 rollouts"}
  cmaes_pkg_500: {algo: lracmaes, overrides: [algo.lr_adapt=false], label: "CMA-ES (cmaes package, no learning-rate adaptation), 500 rollouts"}
  pgpe_500: {algo: pgpe, overrides: [algo.symmetric=false], label: "PGPE + ClipUp (EvoTorch), 500 rollouts"}
  turbo_500: {algo: turbo, label: "TuRBO, 500 rollouts"}
  random_500: {algo: random, label: "random search, 500 rollouts"}
  ppo_500: {algo: ppo, overrides: [updates=15], label: "PPO, 4800 s"}
  creps_ctx_500: {algo: creps, overrides: [env=contextual], label: "contextual REPS (contextual env), 500 rollouts"}
  creps_ctx_mf_500:
    algo: creps
    overrides: [env=contextual, algo.value_features=none, algo.mean_map=mean_first]
    label: "contextual REPS, no baseline, mean first (contextual env), 500 rollouts"
  creps_ctx_mfr_500:
    algo: creps
    overrides: [env=contextual, algo.value_features=none, algo.mean_map=mean_first, algo.ridge=25]
    label: "contextual REPS, no baseline, mean first, ridge 25 (contextual env), 500 rollouts"
  creps_ctx_vel_500:
    algo: creps
    overrides: [env=contextual, algo.value_features=none, algo.mean_map=mean_first, algo.ridge=25, "algo.context_columns=[3,4,5]"]
    label: "contextual REPS on ball 2's release velocity, no baseline, mean first, ridge 25 (contextual env), 500 rollouts"
  creps_ctx_vy_500:
    algo: creps
    overrides: [env=contextual, algo.value_features=none, algo.mean_map=mean_first, algo.ridge=25, "algo.context_columns=[4]"]
    label: "contextual REPS on ball 2's lateral release velocity, no baseline, mean first, ridge 25 (contextual env), 500 rollouts"
  ereps_2500: {algo: ereps, overrides: [updates=100, eval_every=5], label: "eREPS, 2500 rollouts"}
  ereps_lab_2500: {algo: ereps, overrides: [algo.variant=lab, updates=100, eval_every=5], label: "eREPS (lab M-step), 2500 rollouts"}
  ereps_kl_geometric_2500:
    algo: ereps
    overrides: [algo.variant=robust, algo.epsilon_final=0.5, algo.epsilon_schedule=geometric, updates=100, eval_every=5]
    label: "eREPS (KL bound 1 -> 0.5 geometric over 20 updates, then 0.5), 2500 rollouts"
  cmaes_2500: {algo: cmaes, overrides: [updates=100, eval_every=5], label: "CMA-ES, 2500 rollouts"}
  sepcmaes_2500: {algo: sepcmaes, overrides: [updates=100, eval_every=5], label: "sep-CMA-ES, 2500 rollouts"}
  lracmaes_2500: {algo: lracmaes, overrides: [updates=100, eval_every=5], label: "LRA-CMA-ES (cmaes), 2500 rollouts"}
  pgpe_2500: {algo: pgpe, overrides: [algo.symmetric=false, updates=100, eval_every=5], label: "PGPE + ClipUp (EvoTorch), 2500 rollouts"}
  turbo_2500: {algo: turbo, overrides: [updates=100, eval_every=5], label: "TuRBO, 2500 rollouts"}
  random_2500: {algo: random, overrides: [updates=100, eval_every=5], label: "random search, 2500 rollouts"}
  ppo_2500: {algo: ppo, overrides: [updates=75, eval_every=5], label: "PPO, 24000 s"}
  creps_ctx_velw_2500:
    algo: creps
    overrides: [env=contextual, algo.value_features=none, algo.mean_map=mean_first, algo.ridge=25, "algo.context_columns=[3,4,5]", algo.gain_window=20, updates=100, eval_every=5]
    label: "contextual REPS on ball 2's release velocity, K fitted to the last 20 batches, ridge 25 (contextual env), 2500 rollouts"
  creps_ctx_2500: {algo: creps, overrides: [env=contextual, updates=100, eval_every=5], label: "contextual REPS (contextual env), 2500 rollouts"}
  creps_ctx_mf_2500:
    algo: creps
    overrides: [env=contextual, algo.value_features=none, algo.mean_map=mean_first, updates=100, eval_every=5]
    label: "contextual REPS, no baseline, mean first (contextual env), 2500 rollouts"
