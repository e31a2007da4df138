# Training under drawn models on physics v1 (+experiment=robust: env.model_noise preset small; the
# mean-policy evaluations run on the nominal model), thesis protocol, seeds 0-9; each run ends with
# its final mean on the nominal model and on +-5 % one-parameter shifts, 10 rollouts per model
# (<learner>/seed<N>.json: robustness). The nominal-trained counterparts are v1_thesis's runs.
note: "physics v1, thesis protocol: trained under env.model_noise=small, robustness at +-5 %, 10 rollouts per model"
seeds: 0-9
overrides: [env.physics=v1, +experiment=robust, robustness.rollouts=10]
learners:
  cmaes_small: {algo: cmaes, label: CMA-ES (model noise small)}
  ereps_small: {algo: ereps, label: eREPS (model noise small)}
