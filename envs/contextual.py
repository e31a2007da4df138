"""The contextual episodic task: at reset the env reports the set-up as the robot could measure it.

On the real robot the detected release of ball 2 starts the episode ([thesis] 5.4), so before
the stroke begins the robot can know where, how fast and when ball 2 was released. Here the
context of a rollout is that release, measured:

    context = (x, y, z, vx, vy, vz, t) + measurement noise      [7] float64

each the value the rollout's set-up noise drew (with model noise, z is the drawn release height
plus the set-up draw), plus Gaussian noise (ContextNoiseConfig) from its own stream of the
rollout seed, SeedSequence(seed, spawn_key=(1,)): a contextual rollout is the plain task's rollout
of the same seed, bit for bit. The action is theta for that set-up. JugglingContextualEpisodicEnv
(TorchRL) reports the next batch's contexts at reset and with every step's output;
`contexts(seeds)` gives them for any seeds. The Gymnasium view is
JugglingContextualEpisodicGymEnv, id "JugglingContextualEpisodic-v2" (v1, v0 for the other physics).
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass

import numpy as np
import torch
from torchrl.data import Unbounded

from envs.config import TaskConfig
from envs.episodic import JugglingEpisodicEnv
from envs.gym_episodic import JugglingEpisodicGymEnv
from envs.physics_loop import noise_seed, setup_draws

CONTEXT_KEYS = ("release_x", "release_y", "release_z", "release_vx", "release_vy", "release_vz", "release_time")
CONTEXT_DIM = len(CONTEXT_KEYS)
MEASUREMENT_SPAWN_KEY = (1,)  # envs.model_noise draws with (0,)


@dataclass(frozen=True)
class ContextNoiseConfig:
    """Measurement noise of the reported release (stds, each >= 0; zero: the exact set-up).

    Default measurement noise ([ours], an assumption: no figure for it is known): the robot fits the
    ball's free flight between release and start (0.17 s, about 20 frames of a 120 Hz motion-capture
    system with about 1 mm noise per frame). A least-squares ballistic fit over that window gives
    the velocity to about 1 mm * sqrt(12 / (20 * 0.17^2)) = 5 mm/s per axis; the position and the
    release time are taken as 1 mm per axis and 1 ms (two control ticks of the 500 Hz loop).
    """

    release_pos_std: float = 0.001  # m, per axis
    release_vel_std: float = 0.005  # m/s, per axis
    release_time_std: float = 0.001  # s

    def __post_init__(self) -> None:
        for f in dataclasses.fields(self):
            v = getattr(self, f.name)
            if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v) or v < 0:
                raise ValueError(f"context_noise.{f.name} must be a finite float >= 0 (got {v!r})")
            object.__setattr__(self, f.name, float(v))

    @property
    def stds(self) -> np.ndarray:
        """[7] the std of each context component."""
        return np.array([self.release_pos_std] * 3 + [self.release_vel_std] * 3 + [self.release_time_std])


def resolve_context_noise(spec: ContextNoiseConfig | dict | str | None) -> ContextNoiseConfig:
    """None or 'default': the defaults; 'none': exact contexts; a dict of ContextNoiseConfig fields."""
    if isinstance(spec, ContextNoiseConfig):
        return spec
    if spec is None or spec == "default":
        return ContextNoiseConfig()
    if spec == "none":
        return ContextNoiseConfig(0.0, 0.0, 0.0)
    if isinstance(spec, dict):
        allowed = [f.name for f in dataclasses.fields(ContextNoiseConfig)]
        unknown = sorted(k for k in spec if k not in allowed)
        if unknown:
            raise ValueError(f"unknown context_noise key(s) {unknown}; allowed: {allowed}")
        return ContextNoiseConfig(**spec)
    raise ValueError(f"context_noise must be 'default', 'none', a dict of {[f.name for f in dataclasses.fields(ContextNoiseConfig)]} "
                     f"or None (got {spec!r})")


def setup_release(task_cfg: TaskConfig, seed: int | None, release_height: float | None = None) -> np.ndarray:
    """[7] ball 2's release in the set-up of rollout `seed` (None: the noise-free set-up), as
    envs.physics_loop.initial_state draws it: position, velocity and time (clipped at 0 like
    there); `release_height`: a drawn model's launcher height instead of the task's."""
    noise, release = task_cfg.noise, task_cfg.release
    s = noise_seed(task_cfg, seed)
    if s is None:
        dpos, dvel, dtime = np.zeros(3), np.zeros(3), 0.0
    else:
        z = setup_draws(s)
        dpos = z["release_pos"] * noise.release_pos_std
        dvel = z["release_vel"] * noise.release_vel_std
        dtime = float(z["release_time"][0]) * noise.release_time_std
    height = release.height if release_height is None else float(release_height)
    p = np.array([release.x, release.y, height]) + dpos
    v = np.asarray(release.velocity, dtype=np.float64) + dvel
    return np.concatenate([p, v, [min(release.time + dtime, 0.0)]])


def measurement_draws(seed: int) -> np.ndarray:
    """[7] the standard-normal draws of rollout `seed`'s measurement noise (its own stream)."""
    return np.random.default_rng(np.random.SeedSequence(int(seed), spawn_key=MEASUREMENT_SPAWN_KEY)).standard_normal(
        CONTEXT_DIM)


def measured_context(task_cfg: TaskConfig, context_noise: ContextNoiseConfig, seed: int | None,
                     release_height: float | None = None) -> np.ndarray:
    """[7] the context of rollout `seed`: its set-up's release plus measurement noise (none
    without a seed: the noise-free set-up, measured exactly)."""
    ctx = setup_release(task_cfg, seed, release_height)
    if seed is not None:
        ctx = ctx + measurement_draws(seed) * context_noise.stds
    return ctx


def context_scale(task_cfg: TaskConfig, context_noise: ContextNoiseConfig) -> np.ndarray:
    """[7] the spread of each context component around the nominal release: sqrt(set-up std^2 +
    measurement std^2) (1 where both are 0), e.g. to standardise contexts for a learner."""
    n = task_cfg.noise
    setup = np.array([n.release_pos_std] * 3 + [n.release_vel_std] * 3 + [n.release_time_std])
    s = np.sqrt(setup**2 + context_noise.stds**2)
    return np.where(s > 0, s, 1.0)


class JugglingContextualEpisodicEnv(JugglingEpisodicEnv):
    """JugglingEpisodicEnv whose reset and step report each rollout's measured release ("context"
    [N, 7] float64, CONTEXT_KEYS). Arguments: those of JugglingEpisodicEnv, and context_noise
    (ContextNoiseConfig, a dict of its fields, 'default' or 'none')."""

    def __init__(self, population: int = 25, *, context_noise: ContextNoiseConfig | dict | str | None = None,
                 **kwargs):
        self.context_noise = resolve_context_noise(context_noise)
        super().__init__(population, **kwargs)
        spec = self.observation_spec.clone()
        spec["context"] = Unbounded(shape=(population, CONTEXT_DIM), dtype=torch.float64)
        self.observation_spec = spec

    @property
    def context_nominal(self) -> np.ndarray:
        """[7] the noise-free set-up's context (the task's nominal release)."""
        return setup_release(self.sim.task_cfg, None)

    @property
    def context_scale(self) -> np.ndarray:
        """[7] the spread of each component around context_nominal (see context_scale())."""
        return context_scale(self.sim.task_cfg, self.context_noise)

    def contexts(self, seeds, nominal_model: bool = False) -> np.ndarray:
        """[len(seeds), 7] the contexts of the rollouts with these seeds (nominal_model: as run on
        the nominal model, whatever the env's model noise)."""
        rows = []
        for s in seeds:
            d = None if nominal_model else self.sim.draw_model(int(s))  # None without model noise
            rows.append(measured_context(self.sim.task_cfg, self.context_noise, int(s),
                                         None if d is None else d["task.release.height"]))
        return np.stack(rows).reshape(len(rows), CONTEXT_DIM)

    def next_seeds(self) -> np.ndarray:
        """The seeds the next step's rollouts get."""
        return np.arange(self._next_seed, self._next_seed + self.population, dtype=np.int64)

    def _reset(self, tensordict=None, **kwargs):
        out = super()._reset(tensordict, **kwargs)
        out["context"] = torch.as_tensor(self.contexts(self.next_seeds()))
        return out

    def _step(self, tensordict):
        seeds = self.next_seeds()
        out = super()._step(tensordict)
        out["context"] = torch.as_tensor(self.contexts(seeds))
        return out

    def evaluate(self, theta, rollouts: int, seed: int = 0, duration: float | None = None,
                 nominal_model: bool = False) -> dict:
        """JugglingEpisodicEnv.evaluate, where theta may also be [rollouts, 21] (one per rollout,
        e.g. a contextual policy's answers to `contexts(range(seed, seed + rollouts))`); the
        output adds "context" [rollouts, 7]. With nominal_model the contexts are the nominal
        model's (its release height)."""
        th = np.asarray(theta.detach().cpu() if torch.is_tensor(theta) else theta, dtype=np.float64)
        seeds = list(range(seed, seed + rollouts)) if isinstance(rollouts, int) and rollouts > 0 else []
        if th.ndim == 2 and th.shape[0] != 1:
            from envs.episodic import check_evaluate_args

            check_evaluate_args(rollouts, seed, duration)
            if th.shape[0] != rollouts:
                raise ValueError(f"theta must be [21] or [rollouts={rollouts}, 21] (got shape {list(th.shape)})")
            res = self.sim.rollout(th, seeds=seeds, duration=duration, nominal_model=nominal_model)
            out = {**res.metrics(), "seeds": np.asarray([-1 if noise_seed(self.sim.task_cfg, s) is None else s
                                                         for s in seeds])}
            if res.model is not None:
                out["model"] = res.model
        else:
            out = super().evaluate(th.reshape(-1), rollouts, seed, duration, nominal_model)
        out["context"] = self.contexts(seeds, nominal_model=nominal_model)
        return out


class JugglingContextualEpisodicGymEnv(JugglingEpisodicGymEnv):
    """Gymnasium view: reset's observation is the next rollout's context [7] (CONTEXT_KEYS), the
    action theta, the reward the juggling duration; step's observation is the context the rollout
    ran with, and its info adds the metrics and "context". kwargs: JugglingEpisodicGymEnv's and
    context_noise."""

    def __init__(self, context_noise: ContextNoiseConfig | dict | str | None = None, **kwargs):
        import gymnasium as gym

        self.context_noise = resolve_context_noise(context_noise)
        super().__init__(**kwargs)
        self.observation_space = gym.spaces.Box(low=-np.inf, high=np.inf, shape=(CONTEXT_DIM,), dtype=np.float64)

    def _context(self) -> np.ndarray:
        return measured_context(self.sim.task_cfg, self.context_noise, self._next_seed)

    def reset(self, *, seed: int | None = None, options: dict | None = None):
        super().reset(seed=seed, options=options)
        return self._context(), {}

    def step(self, action):
        ctx = self._context()
        metrics, reward, terminated, truncated, info = super().step(action)
        return ctx, reward, terminated, truncated, {**info, "context": ctx.copy()}
