"""PPO, the step-based baseline, from TorchRL's parts (CleanRL-style: reads top to bottom).

    cfg = PPOConfig(...)
    agent = PPOAgent(observation_spec, action_spec, cfg)   # specs of any TorchRL env
    collector = Collector(env, agent.policy, frames_per_batch=..., ...)
    for batch in collector:                                # [B, T] tensordict
        agent.fit_normalizer(batch)                        # once: observation mean / std
        losses = agent.update(batch)                       # GAE + epochs of ClipPPOLoss

Parts: ProbabilisticActor with a TanhNormal head (actions in the spec's bounds), ValueOperator,
GAE (torchrl.objectives.value) and ClipPPOLoss. No env or MuJoCo import: the networks are built
from the specs passed in (observation key "observation", action key "action").
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field

import torch
from tensordict import TensorDictBase
from tensordict.nn import NormalParamExtractor, TensorDictModule
from torch import nn
from torchrl.modules import MLP, ProbabilisticActor, TanhNormal, ValueOperator
from torchrl.objectives import ClipPPOLoss
from torchrl.objectives.value import GAE

from algos.registry import register_stepwise
from algos.validation import ConfigError

MODES = ("residual", "absolute")


def _check(cond: bool, name: str, value, allowed: str) -> None:
    if not cond:
        raise ConfigError(f"PPOConfig.{name} = {value!r}; allowed: {allowed}")


@dataclass
class PPOConfig:
    """PPO on the step-based juggling env. Budget: `benchmark.train`'s `updates` iterations of
    `num_envs * steps_per_env` frames, i.e. updates * num_envs * steps_per_env / control_hz
    seconds of simulated experience.

    Hyperparameters for a 10 s horizon at 50 Hz (500 steps; TorchRL's MuJoCo
    defaults, gamma 0.99, see only 0.2 s ahead at 500 Hz): gamma 0.995 (a 200-step, 4 s horizon:
    a bad throw drops a ball about one or two 0.95 s cycles later, [thesis] 5.3 on credit
    assignment), GAE lambda 0.95, batches of whole episodes (num_envs x 500 steps, every batch
    begins with fresh episodes), 4 epochs, minibatches of 2000 steps, lr 3e-4, clip 0.2.
    The initial action std (`init_std`, in action units) is small because a random residual of
    0.05 rad per 20 ms already drops the balls within about a second (measured in
    benchmark.analysis.speed_stepwise: 261 episodes in 500 steps of 32 envs with uniform actions).
    """

    # --- the env (read by benchmark.ppo_trainer; the learner itself sees specs only)
    mode: str = "residual"
    """'residual' around `reference`, or 'absolute' joint targets."""
    reference: str = "expert_init"
    """Residual mode's reference: 'expert_init' (the episodic learners' start) or 'hand_tuned'."""
    residual_scale: float = 0.05
    """Rad of joint target per unit action (residual mode)."""
    control_hz: int = 50
    """Control rate (Hz), divides 500."""
    num_envs: int = 32
    """B sub-envs stepped together in C."""
    steps_per_env: int = 500
    """Frames per env and iteration: 500 = one whole 10 s episode at 50 Hz."""
    num_threads: int | None = None
    """C threads of the env (None: all CPUs this process may use)."""
    # --- PPO
    gamma: float = 0.995
    """Discount per 20 ms step: a 4 s horizon."""
    lmbda: float = 0.95
    """GAE lambda."""
    epochs: int = 4
    """Passes over each batch."""
    minibatch_size: int = 2000
    """Frames per gradient step."""
    lr: float = 3e-4
    """Adam learning rate."""
    clip_epsilon: float = 0.2
    """PPO clip range of the probability ratio."""
    entropy_coeff: float = 0.0
    """Binary reward, tiny std: an entropy bonus only widens the noise that drops balls."""
    critic_coeff: float = 0.5
    """Weight of the critic's loss in the total loss."""
    max_grad_norm: float = 0.5
    """Gradients are clipped to this global norm."""
    hidden: list[int] = field(default_factory=lambda: [64, 64])
    """Widths of the tanh MLPs of actor and critic."""
    init_std: float = 0.1
    """Initial action std (action units; x residual_scale rad in residual mode)."""
    min_std: float = 1e-3
    """Lower bound of the action std (action units)."""
    seed: int = 0
    """Seed of the networks' initialisation and the action noise (set by the runner to the run seed)."""

    def __post_init__(self):
        _check(self.mode in MODES, "mode", self.mode, f"one of {list(MODES)}")
        _check(isinstance(self.reference, str) and self.reference in ("hand_tuned", "expert_init"),
               "reference", self.reference, "'hand_tuned' or 'expert_init'")
        _check(isinstance(self.residual_scale, (int, float)) and 0 < self.residual_scale <= 1,
               "residual_scale", self.residual_scale, "(0, 1] rad")
        _check(isinstance(self.control_hz, int) and self.control_hz >= 1 and 500 % self.control_hz == 0,
               "control_hz", self.control_hz, "a positive integer dividing 500")
        for name in ("num_envs", "steps_per_env", "epochs", "minibatch_size"):
            v = getattr(self, name)
            _check(isinstance(v, int) and not isinstance(v, bool) and v >= 1, name, v, "an integer >= 1")
        _check(isinstance(self.seed, int) and not isinstance(self.seed, bool) and self.seed >= 0, "seed", self.seed,
               "an integer >= 0")
        _check(self.num_threads is None or (isinstance(self.num_threads, int) and self.num_threads >= 1),
               "num_threads", self.num_threads, "None or an integer >= 1")
        _check(0 < self.gamma <= 1, "gamma", self.gamma, "(0, 1]")
        _check(0 <= self.lmbda <= 1, "lmbda", self.lmbda, "[0, 1]")
        _check(self.lr > 0, "lr", self.lr, "> 0")
        _check(0 < self.clip_epsilon < 1, "clip_epsilon", self.clip_epsilon, "(0, 1)")
        _check(self.entropy_coeff >= 0, "entropy_coeff", self.entropy_coeff, ">= 0")
        _check(self.critic_coeff > 0, "critic_coeff", self.critic_coeff, "> 0")
        _check(self.max_grad_norm > 0, "max_grad_norm", self.max_grad_norm, "> 0")
        self.hidden = [int(h) for h in self.hidden]
        _check(len(self.hidden) >= 1 and all(h >= 1 for h in self.hidden), "hidden", self.hidden,
               "a non-empty list of layer widths >= 1")
        _check(0 < self.min_std < self.init_std, "init_std", self.init_std, f"> min_std = {self.min_std} > 0")

    @property
    def frames_per_batch(self) -> int:
        return self.num_envs * self.steps_per_env

    def experience_per_update(self) -> float:
        """Simulated seconds of robot motion per iteration."""
        return self.frames_per_batch / self.control_hz


class ObservationNorm(nn.Module):
    """Fixed affine normalisation (x - loc) / scale, fitted once on the first batch; a buffer, so
    it is saved with the networks."""

    def __init__(self, dim: int):
        super().__init__()
        self.register_buffer("loc", torch.zeros(dim))
        self.register_buffer("scale", torch.ones(dim))
        self.register_buffer("fitted", torch.zeros((), dtype=torch.bool))

    def fit(self, obs: torch.Tensor) -> None:
        x = obs.reshape(-1, obs.shape[-1]).to(self.loc.dtype)
        self.loc.copy_(x.mean(0))
        self.scale.copy_(x.std(0).clamp_min(1e-3))
        self.fitted.fill_(True)

    def forward(self, obs: torch.Tensor) -> torch.Tensor:
        return (obs - self.loc) / self.scale


class PPOAgent:
    """Actor, critic, GAE, ClipPPOLoss and the optimiser for the given specs."""

    def __init__(self, observation_spec, action_spec, cfg: PPOConfig):
        self.cfg = cfg
        obs_dim = observation_spec["observation"].shape[-1]
        act_dim = action_spec.shape[-1]
        low = action_spec.space.low.reshape(-1, act_dim)[0].float()
        high = action_spec.space.high.reshape(-1, act_dim)[0].float()
        self.norm = ObservationNorm(obs_dim)
        actor_mlp = MLP(in_features=obs_dim, out_features=2 * act_dim, num_cells=cfg.hidden, activation_class=nn.Tanh)
        critic_mlp = MLP(in_features=obs_dim, out_features=1, num_cells=cfg.hidden, activation_class=nn.Tanh)
        with torch.no_grad():  # start at the mean action 0 (the reference in residual mode)
            actor_mlp[-1].weight.mul_(0.01)
            actor_mlp[-1].bias.zero_()
        actor_net = nn.Sequential(
            self.norm, actor_mlp,
            NormalParamExtractor(scale_mapping=f"biased_softplus_{cfg.init_std}", scale_lb=cfg.min_std))
        actor_module = TensorDictModule(actor_net, in_keys=["observation"], out_keys=["loc", "scale"])
        self.actor = ProbabilisticActor(
            actor_module, in_keys=["loc", "scale"], spec=action_spec, distribution_class=TanhNormal,
            distribution_kwargs={"low": low, "high": high}, return_log_prob=True)
        self.critic = ValueOperator(nn.Sequential(self.norm, critic_mlp), in_keys=["observation"])
        self.advantage = GAE(gamma=cfg.gamma, lmbda=cfg.lmbda, value_network=self.critic, average_gae=False)
        self.loss = ClipPPOLoss(self.actor, self.critic, clip_epsilon=cfg.clip_epsilon,
                                entropy_bonus=cfg.entropy_coeff > 0, entropy_coeff=cfg.entropy_coeff,
                                critic_coeff=cfg.critic_coeff, loss_critic_type="smooth_l1",
                                normalize_advantage=True)
        self.optim = torch.optim.Adam(self.loss.parameters(), lr=cfg.lr)

    @property
    def policy(self) -> ProbabilisticActor:
        return self.actor

    def fit_normalizer(self, batch: TensorDictBase) -> None:
        """Fit the observation normalisation on the first batch, then recompute that batch's
        behaviour log-probabilities under it (so the first PPO ratio starts at 1)."""
        if bool(self.norm.fitted):
            return
        self.norm.fit(batch.get("observation"))
        with torch.no_grad():
            dist = self.actor.get_dist(batch)
            batch.set(self.loss.tensor_keys.sample_log_prob, dist.log_prob(batch.get("action")))

    def update(self, batch: TensorDictBase) -> dict[str, float]:
        """GAE on the [B, T] batch, then `epochs` passes of minibatch ClipPPOLoss steps."""
        cfg = self.cfg
        with torch.no_grad():
            self.advantage(batch)
        flat = batch.reshape(-1)
        n = flat.shape[0]
        sums: dict[str, float] = {}
        steps = 0
        for _ in range(cfg.epochs):
            perm = torch.randperm(n)
            for start in range(0, n, cfg.minibatch_size):
                mb = flat[perm[start:start + cfg.minibatch_size]]
                out = self.loss(mb)
                total = out["loss_objective"] + out["loss_critic"]
                if "loss_entropy" in out.keys():
                    total = total + out["loss_entropy"]
                self.optim.zero_grad()
                total.backward()
                gn = nn.utils.clip_grad_norm_(self.loss.parameters(), cfg.max_grad_norm)
                self.optim.step()
                vals = {"loss_objective": out["loss_objective"], "loss_critic": out["loss_critic"],
                        "kl_approx": out.get("kl_approx", torch.tensor(float("nan"))),
                        "clip_fraction": out.get("clip_fraction", torch.tensor(float("nan"))),
                        "grad_norm": gn}
                if "entropy" in out.keys():
                    vals["entropy"] = out["entropy"]
                for k, v in vals.items():
                    sums[k] = sums.get(k, 0.0) + float(v.detach().mean())
                steps += 1
        diag = {k: v / steps for k, v in sums.items()}
        diag["advantage_std"] = float(batch.get("advantage").std())
        diag["value_mean"] = float(batch.get("state_value").mean())
        with torch.no_grad():
            diag["action_std_mean"] = float(batch.get("scale").mean()) if "scale" in batch.keys() else float("nan")
        return diag

    def state_dict(self) -> dict:
        return {"loss": self.loss.state_dict(), "optim": self.optim.state_dict(),
                "config": dataclasses.asdict(self.cfg)}

    def load_state_dict(self, state: dict) -> None:
        self.loss.load_state_dict(state["loss"])
        self.optim.load_state_dict(state["optim"])


register_stepwise("ppo", PPOConfig, trainer="benchmark.ppo_trainer:PPOTrainer")
