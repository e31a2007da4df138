"""The episodic (parameter-space) juggling environment for TorchRL.

One decision per episode ([thesis] 4.3): the action is a batch of parameter vectors theta
[N, 21] (float64, radians and seconds, layout and bounds in `envs.policy.PARAMS`), one `step`
runs one whole rollout per batch element in MuJoCo's C threads, and the reward is the juggling
duration in seconds [N, 1]. `done` and `terminated` are true after that step. The output's
keys: JugglingEpisodicEnv.
"""

from __future__ import annotations


import numpy as np
import torch
from tensordict import TensorDict, TensorDictBase
from torchrl.data import Bounded, Composite, Unbounded
from torchrl.envs import EnvBase

from envs.config import DEFAULT_PHYSICS, ModelConfig, TaskConfig, env_configs, physics_version, resolve_task_config
from envs.policy import N_PARAMS, PolicyConfig, box
from envs.physics_loop import noise_seed
from envs.model_noise import RECORD_WIDTHS
from envs.simulate import DEFAULT_CHUNK_SECONDS, METRIC_KEYS, Simulator

OBS_KEYS = METRIC_KEYS  # duration, catches, peak_acc_g, torque_limit_fraction, clips


def check_evaluate_args(rollouts, seed=0, duration=None) -> None:
    """The arguments of JugglingEpisodicEnv.evaluate, checked with the messages benchmark.evaluate
    prints for the same keys (one checker for the Python API and the command line)."""
    import math

    if isinstance(rollouts, bool) or not isinstance(rollouts, (int, np.integer)) or rollouts < 1:
        raise ValueError(f"rollouts must be an int >= 1 (got {rollouts!r})")
    if isinstance(seed, bool) or not isinstance(seed, (int, np.integer)) or seed < 0:
        raise ValueError(f"seed must be an int >= 0 (got {seed!r})")
    if duration is not None and (isinstance(duration, bool) or not isinstance(duration, (int, float, np.floating))
                                 or not math.isfinite(duration) or duration <= 0):
        raise ValueError(f"duration must be a finite number of seconds > 0 (got {duration!r})")


def set_episodic_specs(env: EnvBase, n: int, model_keys: bool = False,
                       policy_cfg: PolicyConfig | None = None) -> None:
    """The specs of every episodic juggling env (simulated or real): theta [n, 21] float64 in the
    parameter box the env enforces (envs.policy.box of its policy config; a learner's sample
    outside is projected with `env.action_spec_unbatched.project`); observations OBS_KEYS [n, 1]
    float64 and seed [n, 1] int64; reward [n, 1]; with `model_keys` (model noise) the
    ("model", name) draws [n, width] float64."""
    f64 = torch.float64
    lower, upper = box(policy_cfg or PolicyConfig())
    env.action_spec = Bounded(low=torch.as_tensor(lower).expand(n, N_PARAMS).clone(),
                              high=torch.as_tensor(upper).expand(n, N_PARAMS).clone(),
                              shape=(n, N_PARAMS), dtype=f64)
    obs = {k: Unbounded(shape=(n, 1), dtype=f64) for k in OBS_KEYS}
    obs["seed"] = Unbounded(shape=(n, 1), dtype=torch.int64)
    if model_keys:
        obs["model"] = Composite({k: Unbounded(shape=(n, w), dtype=f64) for k, w in RECORD_WIDTHS.items()},
                                 shape=(n,))
    env.observation_spec = Composite(obs, shape=(n,))
    env.reward_spec = Unbounded(shape=(n, 1), dtype=f64)


def episodic_step_output(env: EnvBase, metrics: dict, seeds: np.ndarray, model: dict | None = None) -> TensorDict:
    """The "next" of one episodic step: OBS_KEYS [n, 1] float64 from `metrics` (per-rollout
    sequences), seed [n, 1], reward = duration, and done = terminated = true; `model` (the
    drawn models, record key -> [n, width]) as ("model", key)."""
    n = len(seeds)
    out = {k: torch.as_tensor(np.asarray(metrics[k], dtype=np.float64)).reshape(n, 1) for k in OBS_KEYS}
    out["seed"] = torch.as_tensor(np.asarray(seeds, dtype=np.int64)).reshape(n, 1)
    if model is not None:
        out["model"] = TensorDict({k: torch.as_tensor(np.asarray(v, dtype=np.float64)).reshape(n, -1)
                                   for k, v in model.items()}, batch_size=[n])
    out["reward"] = out["duration"].clone()
    out["done"] = torch.ones(n, 1, dtype=torch.bool)
    out["terminated"] = torch.ones(n, 1, dtype=torch.bool)
    return TensorDict(out, batch_size=env.batch_size, device=env.device)


def episodic_reset_output(env: EnvBase, model_keys: bool = False) -> TensorDict:
    """The reset of an episodic env: OBS_KEYS zero, seed -1, done = terminated = false (and the
    ("model", name) keys zero with `model_keys`)."""
    n = env.batch_size[0]
    out = {k: torch.zeros(n, 1, dtype=torch.float64) for k in OBS_KEYS}
    out["seed"] = torch.full((n, 1), -1, dtype=torch.int64)
    if model_keys:
        out["model"] = TensorDict({k: torch.zeros(n, w, dtype=torch.float64) for k, w in RECORD_WIDTHS.items()},
                                  batch_size=[n])
    out["done"] = torch.zeros(n, 1, dtype=torch.bool)
    out["terminated"] = torch.zeros(n, 1, dtype=torch.bool)
    return TensorDict(out, batch_size=env.batch_size, device=env.device)


class JugglingEpisodicEnv(EnvBase):
    """TorchRL env: action theta [N, 21] -> reward = juggling duration (s) [N, 1], one step.

    Args:
        population: the batch size N (rollouts per step).
        noise: 'none', 'default', a dict of NoiseConfig fields, or None (= task_cfg's noise).
        time_limit: seconds a rollout may juggle (thesis: 10 for learning, 120 for evaluation).
        reward_threshold: ball height (m) below which a ball has dropped (thesis: 0.6).
        num_threads: threads that run MuJoCo (GIL released) and share a batch (default: the
            CPUs this process may use).
        physics: the physics version ('v0', 'v1', ...; envs.config.PHYSICS_VERSIONS), default
            the newest; model, task: field overrides on top (e.g. model={"ball": {"mass": 0.057}}).
        model_cfg, task_cfg, policy_cfg: the full configs (instead of the version's), for everything else.
        seed: the first rollout seed; rollout k of the env's life gets seed + k.
        model_noise: per-rollout model draws (envs.model_noise): 'none' (default: the nominal
            model), 'small', 'large', a dict {preset, <field>: {std | low, high}} or a
            ModelNoiseConfig. Rollout k's model is drawn from its seed; the output carries it.

    Keys of the step's output ("next"), each [N, 1] float64 unless said otherwise:
        reward                   juggling duration (s): steps with both balls above the threshold
        duration                 the same as an observation (for loggers that read observations)
        catches                  catches of either ball during the rollout
        peak_acc_g               peak funnel acceleration (g)
        torque_limit_fraction    fraction of control steps with a joint at its torque limit
        clips                    via-point values clipped to the joint limits minus the margin
        seed                     the seed of the rollout's set-up noise (int64)
        ("model", <name>)        with model noise (envs.model_noise) only: the rollout's drawn model,
                                 [N, width] float64 by the fields' dotted names (controller.kp and
                                 controller.kd [N, 4]; funnel.friction, ball.friction (rolling),
                                 ball.mass (kg), ball.radius (m), contact.timeconst (s),
                                 task.release.height (m), controller.latency_ms [N, 1])
        done, terminated         bool, true
    """

    def __init__(self, population: int = 25, *, noise: str | dict | None = "default",
                 time_limit: float | None = None, reward_threshold: float | None = None,
                 num_threads: int | None = None, model_cfg: ModelConfig | None = None,
                 task_cfg: TaskConfig | None = None, policy_cfg: PolicyConfig | None = None,
                 seed: int = 0, chunk_seconds: float = DEFAULT_CHUNK_SECONDS, device: str = "cpu",
                 physics: str | None = None, model: dict | None = None, task: dict | None = None,
                 model_noise: str | dict | None = None):
        if not isinstance(population, int) or isinstance(population, bool) or population < 1:
            raise ValueError(f"population must be an integer >= 1, got {population!r}")
        super().__init__(device=device, batch_size=torch.Size([population]))
        self._physics_base = None if (model_cfg or task_cfg) else (physics or DEFAULT_PHYSICS)
        model_cfg, task_cfg = env_configs(physics, model, task, model_cfg, task_cfg)
        base = resolve_task_config(task_cfg, noise, time_limit, reward_threshold)
        self.sim = Simulator(model_cfg, base, policy_cfg, num_threads=num_threads, chunk_seconds=chunk_seconds,
                             model_noise=model_noise)
        self.population = population
        self._next_seed = int(seed)
        set_episodic_specs(self, population, model_keys=self.sim.randomised, policy_cfg=self.sim.policy_cfg)

    # the simulator's configs, for users and loggers
    @property
    def task_cfg(self) -> TaskConfig:
        return self.sim.task_cfg

    @property
    def model_cfg(self) -> ModelConfig:
        return self.sim.model_cfg

    @property
    def physics(self) -> str:
        """The physics version this env runs ('custom' when a field differs from every version)."""
        return physics_version(self.sim.model_cfg, self.sim.task_cfg, self._physics_base)

    @property
    def num_threads(self) -> int:
        return self.sim.num_threads

    @property
    def model_noise(self):
        """The envs.model_noise.ModelNoiseConfig rollouts draw their models from."""
        return self.sim.model_noise

    @property
    def randomised(self) -> bool:
        """True when rollouts run on drawn models (model noise other than none)."""
        return self.sim.randomised

    def _reset(self, tensordict: TensorDictBase | None = None, **kwargs) -> TensorDictBase:
        return episodic_reset_output(self, model_keys=self.sim.randomised)

    def _step(self, tensordict: TensorDictBase) -> TensorDictBase:
        theta = tensordict.get("action")
        arr = theta.detach().cpu().numpy().astype(np.float64)
        n = arr.shape[0]
        seeds = np.arange(self._next_seed, self._next_seed + n, dtype=np.int64)
        # the simulator checks every vector before any simulation (the error names the batch
        # index); a noise-free task ignores the seeds for the set-up. The seeds advance once the
        # batch has run, so a refused batch leaves them where they were.
        res = self.sim.rollout(arr, seeds=seeds.tolist())
        self._next_seed += n
        return episodic_step_output(self, res.metrics(), seeds, res.model)

    def _set_seed(self, seed: int | None) -> None:
        self._next_seed = 0 if seed is None else int(seed)

    def evaluate(self, theta, rollouts: int, seed: int = 0, duration: float | None = None,
                 nominal_model: bool = False) -> dict:
        """Rollouts of one theta (the thesis evaluation: 30 rollouts of up to 120 s), any number.

        Returns numpy arrays of the per-rollout metrics (and "model", the drawn models, with
        model noise). Does not advance the env's seed. nominal_model: every rollout on the
        nominal model, whatever the env's model noise. Bad arguments raise ValueError with
        benchmark.evaluate's messages (check_evaluate_args).
        """
        check_evaluate_args(rollouts, seed, duration)
        th = np.asarray(theta.detach().cpu() if torch.is_tensor(theta) else theta, dtype=np.float64)
        raw = list(range(seed, seed + rollouts))
        seeds = [noise_seed(self.sim.task_cfg, s) for s in raw]
        # the raw seeds: the simulator applies noise_seed for the set-up and draws the models from them
        res = self.sim.rollout_repeated(th.reshape(-1), seeds=raw, duration=duration, nominal_model=nominal_model)
        out = {**res.metrics(), "seeds": np.asarray([-1 if s is None else s for s in seeds])}
        if res.model is not None:
            out["model"] = res.model
        return out

    def close(self, *, raise_if_closed: bool = True):
        self.sim.close()
        return super().close(raise_if_closed=raise_if_closed)

