# python -m benchmark.train algo=ereps|cmaes|sepcmaes|random|ppo env=sim noise=default seed=0
# The thesis protocol ([thesis] 6.1/6.2): 25 rollouts per update, 20 updates, rollouts cut at
# 10 s (env.time_limit), from the expert initialisation. The keys and their types are
# benchmark.train.TrainConfig (Hydra's ConfigStore: train_schema), and this file holds its
# defaults (tests/test_configs.py). null: the learner kind's default (the episodic learners: the
# thesis protocol, benchmark.trainers.EpisodicTrainer.defaults); a key a learner cannot honour
# (for ppo: rollouts_per_update, init.*, out_of_bounds) must stay null. Many runs (learners x
# seeds, in parallel, on Slurm or Ray): a study, python -m benchmark.study study=<name>.
defaults:
  - train_schema                     # benchmark.train.TrainNode, in Hydra's ConfigStore
  - algo: ereps
  - env: sim
  - noise: default
  - _self_

seed: 0                   # run seed: learner seed, and rollout seeds = f(seed, update, index)
rollouts_per_update: null # N per update (null: [thesis] 25); every episodic learner's popsize
updates: 20               # updates ([thesis] 20 episodes)
eval_rollouts: 10         # evaluations of the current policy per evaluated update
eval_every: 1             # k: evaluate after update 0, every k-th update and the last only
init:
  policy: null            # expert_init | hand_tuned: the initial mean (envs.policies); null: expert_init
  # initial std per parameter: joint angles (rad) and via-point times (s); null: 0.005, the step
  # that works for CMA-ES from expert_init ([facts], envs/config.py's sources); 0.02 is too wide
  # (almost every sample drops a ball at once).
  std_rad: null
  std_s: null
  std: null               # or a list of 21 stds (overrides std_rad/std_s)
out_of_bounds: null       # clip | error: samples outside envs.policy's parameter box; null: clip
resume: false             # continue the run in hydra.run.dir from its last checkpoint
keep_checkpoints: null    # null: keep one checkpoint per update; k: only the last k
progress: true            # tqdm progress bar
# at the end, the final mean on the nominal and envs.model_shift's shifted models, into
# <run dir>/robustness.json (benchmark.train.RobustnessEvalConfig; +experiment=robust sets it)
robustness: null

hydra:
  run:
    dir: outputs/train/${algo.name}/seed${seed}_${now:%Y-%m-%d_%H-%M-%S}
  sweep:
    dir: multirun/train/${now:%Y-%m-%d_%H-%M-%S}
    subdir: ${algo.name}/seed${seed}
  job:
    chdir: false
