# PPO from TorchRL's parts on the step-based env (algos.ppo.PPOConfig; benchmark.ppo_trainer.PPOTrainer runs it).
#   python -m benchmark.train algo=ppo seed=0 updates=105 eval_every=5     # residual around expert_init
#   python -m benchmark.train algo=ppo algo.mode=absolute seed=0 updates=105 eval_every=5
# Budget: `updates` iterations of num_envs * steps_per_env frames = updates * 320 s of simulated
# experience with these values (top-level rollouts_per_update, init.* and out_of_bounds do not
# apply to PPO and are refused).
defaults:
  - /algo_ppo_schema@_here_   # its config dataclass (benchmark.train.register_configs): a typo fails at once
  - _self_
name: ppo
# --- the step env (envs.stepwise.JugglingStepEnv); time_limit, reward_threshold from env=sim
mode: residual            # residual: q_ref = reference spline + residual_scale * a | absolute: joint targets
reference: expert_init    # residual mode's reference: expert_init (where the episodic learners start) | hand_tuned
residual_scale: 0.05      # rad per unit action (actions are in [-1, 1])
control_hz: 50            # action rate; the 500 Hz PD + gravity compensation runs underneath
num_envs: 32              # B envs stepped together in MuJoCo's C threads
steps_per_env: 500        # frames per env and update: one whole 10 s episode at 50 Hz; every update
                          # starts fresh episodes (the batch end is a truncation GAE bootstraps)
num_threads: null         # C threads (null: every CPU this process may use)
# --- PPO (TorchRL: Collector, GAE, ClipPPOLoss, ProbabilisticActor + TanhNormal, ValueOperator)
gamma: 0.995              # per 20 ms step: a 200-step (4 s) horizon; TorchRL's MuJoCo 0.99 would see 0.4 s
lmbda: 0.95               # GAE lambda
epochs: 4                 # passes over each batch of 16000 frames
minibatch_size: 2000      # frames per gradient step (8 per epoch)
lr: 3.0e-4
clip_epsilon: 0.2
entropy_coeff: 0.0        # no entropy bonus: wider per-step noise only drops the balls sooner
critic_coeff: 0.5
max_grad_norm: 0.5
hidden: [64, 64]          # tanh MLPs for actor and critic, on observations normalised by the first batch
init_std: 0.1             # initial action std (x residual_scale = 5 mrad per 20 ms in residual mode)
min_std: 1.0e-3
