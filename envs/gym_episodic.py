"""Gymnasium view of the episodic task: `gymnasium.make("JugglingEpisodic-v0")`.

One step per episode: the action is theta (a Box with the parameter bounds of
`envs.policy.PARAMS`, float64), the reward is the juggling duration in seconds, and the episode
terminates after that step. The observation is the set-up seed's metrics vector
[duration, catches, peak_acc_g, torque_limit_fraction, clips] of the last rollout (zeros after
reset); the same metrics are in `info`.

`reset(seed=s)` fixes the noise of the next rollouts: rollout k after that reset gets seed s + k.
"""

from __future__ import annotations

import gymnasium as gym
import numpy as np

from envs.config import TaskConfig, env_configs, resolve_task_config
from envs.policy import N_PARAMS, PolicyConfig, box
from envs.physics_loop import noise_seed
from envs.simulate import METRIC_KEYS, Simulator


class JugglingEpisodicGymEnv(gym.Env):
    """One rollout per episode. kwargs: noise ('none' | 'default' | dict), time_limit (s),
    reward_threshold (m), num_threads, physics ('v0', 'v1', ...), model / task (field overrides),
    task_cfg, model_cfg, policy_cfg."""

    metadata = {"render_modes": []}

    def __init__(self, noise: str | dict = "default", time_limit: float | None = None,
                 reward_threshold: float | None = None, num_threads: int | None = 1,
                 model_cfg=None, task_cfg: TaskConfig | None = None, policy_cfg: PolicyConfig | None = None,
                 physics: str | None = None, model: dict | None = None, task: dict | None = None):
        noise = noise if task_cfg is None else None  # a given task_cfg brings its own noise
        model_cfg, task_cfg = env_configs(physics, model, task, model_cfg, task_cfg)
        cfg = resolve_task_config(task_cfg, noise, time_limit, reward_threshold)
        self.sim = Simulator(model_cfg, cfg, policy_cfg, num_threads=num_threads)
        lower, upper = box(self.sim.policy_cfg)  # the box the simulator enforces
        self.action_space = gym.spaces.Box(low=lower, high=upper, shape=(N_PARAMS,), dtype=np.float64)
        hi = np.array([cfg.time_limit, np.inf, np.inf, 1.0, N_PARAMS], dtype=np.float64)
        self.observation_space = gym.spaces.Box(low=np.zeros(len(METRIC_KEYS)), high=hi, dtype=np.float64)
        self._next_seed = 0

    def reset(self, *, seed: int | None = None, options: dict | None = None):
        super().reset(seed=seed)
        if seed is not None:
            self._next_seed = int(seed)
        return np.zeros(len(METRIC_KEYS), dtype=np.float64), {}

    def step(self, action):
        seed = noise_seed(self.sim.task_cfg, self._next_seed)
        res = self.sim.rollout_repeated(np.asarray(action, dtype=np.float64), seeds=[seed])  # checks theta
        self._next_seed += 1
        obs = np.array([float(getattr(res, k)[0]) for k in METRIC_KEYS], dtype=np.float64)
        info = {k: float(v) for k, v in zip(METRIC_KEYS, obs)}
        info["seed"] = seed  # None: the noise-free set-up
        return obs, float(res.duration[0]), True, False, info

    def close(self):
        self.sim.close()
