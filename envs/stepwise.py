"""The step-based juggling environment: joint targets at a control rate, the binary step reward.

The same simulation as the episodic env (`envs.simulate`): the same MuJoCo model with its 500 Hz
controller inside, the same initial state for the same rollout seed, the same drop test. Instead
of one parameter vector per episode, a policy sends one action (4 numbers in [-1, 1], absolute
joint targets or a residual on a reference theta's spline) every 1 / control_hz seconds, held for
that control step's physics steps; the reward of a control step is its juggling seconds, so an
episode's return is the episodic env's reward. Episode k of the env's life gets seed `seed + k`,
as rollout k of the episodic env does. Between Python calls the control step of all B envs runs
in MuJoCo's C threads (`mujoco.rollout.Rollout`, a persistent thread pool, states in and out).
The action modes, the reward, the observation and the model noise: see JugglingStepEnv.
"""

from __future__ import annotations

import math

import gymnasium as gym
import mujoco
import numpy as np
import torch
from tensordict import TensorDict, TensorDictBase
from torchrl.data import Bounded, Categorical, Composite, Unbounded
from torchrl.envs import EnvBase

from envs.config import DEFAULT_PHYSICS, ModelConfig, TaskConfig, env_configs, physics_version, resolve_task_config
from envs.model import N_JOINTS
from envs.model_noise import RECORD_WIDTHS, stack_records
from envs.physics_loop import ChunkRunner, control_times, first_drop, noise_seed
from envs.policy import PolicyConfig, to_viapoints, validate
from envs.policy import reference as spline_reference
from envs.simulate import Simulator, default_num_threads

MODES = ("residual", "absolute")
REFERENCES = ("hand_tuned", "expert_init")
OBS_LAYOUT = {"joint_pos": slice(0, 4), "joint_vel": slice(4, 8), "ball_pos": slice(8, 14),
              "ball_vel": slice(14, 20), "time": slice(20, 21), "phase": slice(21, 23)}
OBS_DIM = 23
OBS_BOUND = 1e3  # the Gymnasium observation box (the time and phase entries are tighter)
ACTION_DIM = N_JOINTS


class StepActionError(ValueError):
    """An action is not finite or outside [-1, 1]: the message names the batch index and joint."""


def _reference_theta(reference_policy, policy_cfg: PolicyConfig, physics: str | None = None) -> np.ndarray:
    if isinstance(reference_policy, str):
        if reference_policy not in REFERENCES:
            raise ValueError(f"reference must be one of {list(REFERENCES)} or a 21-vector, got '{reference_policy}'")
        from envs.policies import named

        theta = named(reference_policy, physics).numpy()
    else:
        theta = reference_policy.detach().cpu().numpy() if torch.is_tensor(reference_policy) else reference_policy
    return validate(theta, policy_cfg)


class StepCore:
    """B juggling simulations advanced one control step at a time (numpy in, numpy out).

    The machinery shared by the TorchRL env and the Gymnasium env; see the module docstring.
    """

    def __init__(self, batch: int = 1, *, control_hz: int = 50, mode: str = "residual",
                 reference: str | np.ndarray | torch.Tensor = "hand_tuned", residual_scale: float = 0.05,
                 noise: str | dict | None = "default", time_limit: float | None = None,
                 reward_threshold: float | None = None, num_threads: int | None = None,
                 model_cfg: ModelConfig | None = None, task_cfg: TaskConfig | None = None,
                 policy_cfg: PolicyConfig | None = None, seed: int = 0, physics: str | None = None,
                 model: dict | None = None, task: dict | None = None, model_noise=None):
        if not isinstance(batch, (int, np.integer)) or isinstance(batch, bool) or batch < 1:
            raise ValueError(f"batch_size must be an integer >= 1, got {batch!r}")
        if mode not in MODES:
            raise ValueError(f"mode must be one of {list(MODES)}, got '{mode}'")
        if not (isinstance(residual_scale, (int, float)) and 0 < residual_scale <= 1.0):
            raise ValueError(f"residual_scale must be in (0, 1] rad, got {residual_scale!r}")
        self.physics_base = None if (model_cfg or task_cfg) else (physics or DEFAULT_PHYSICS)
        model_cfg, task_cfg = env_configs(physics, model, task, model_cfg, task_cfg)
        base = resolve_task_config(task_cfg, noise, time_limit, reward_threshold)
        # the simulator gives the model, the initial states and the configs; stepping is ours
        self.sim = Simulator(model_cfg, base, policy_cfg, num_threads=1, model_noise=model_noise)
        self.model = self.sim.model
        if self.sim.model_cfg.physics.warmstart:
            # the batch runs in C threads that share MjData, so no rollout's warm start can be carried
            raise ValueError("model_cfg.physics.warmstart must be false for the step-based env: its batch "
                             "runs in shared C threads, which cannot carry each rollout's solver warm start")
        self.dt = self.sim.dt
        physics_hz = 1.0 / self.dt
        if (not isinstance(control_hz, (int, np.integer)) or isinstance(control_hz, bool) or control_hz < 1
                or abs(physics_hz / control_hz - round(physics_hz / control_hz)) > 1e-9):
            raise ValueError(f"control_hz must be a positive integer that divides the physics rate "
                             f"{physics_hz:g} Hz (e.g. 10, 25, 50, 100, 250, 500), got {control_hz!r}")
        self.control_hz = int(control_hz)
        self.nstep = int(round(physics_hz / control_hz))
        n_phys = int(round(base.time_limit / self.dt))
        if n_phys % self.nstep:
            raise ValueError(f"time_limit must be a multiple of the control period 1/control_hz = "
                             f"{1 / control_hz:g} s, got {base.time_limit}")
        self.n_phys = n_phys
        self.max_steps = n_phys // self.nstep
        self.batch = int(batch)
        self.mode = mode
        self.residual_scale = float(residual_scale)
        pc = self.sim.policy_cfg
        rng = np.asarray(pc.joint_range, dtype=np.float64)
        self.q_low = rng[:, 0] + pc.safety_margin
        self.q_high = rng[:, 1] - pc.safety_margin
        self.q_centre = 0.5 * (self.q_low + self.q_high)
        self.q_half = 0.5 * (self.q_high - self.q_low)
        self.reference_theta = _reference_theta(reference, pc, physics)
        vp = to_viapoints(self.reference_theta, pc, warn=False, checked=True)  # validated by _reference_theta
        # the reference at every physics step of an episode (and one past the end), as the episodic env
        q, qd = spline_reference(vp, control_times(0, n_phys, self.dt, self.sim.substeps))
        self.ref_q, self.ref_qd = np.ascontiguousarray(q), np.ascontiguousarray(qd)
        self.period = pc.period
        self.threshold = base.reward_threshold
        if num_threads is None:
            num_threads = min(default_num_threads(), self.batch)
        if not isinstance(num_threads, (int, np.integer)) or isinstance(num_threads, bool) or num_threads < 1:
            raise ValueError(f"num_threads must be an integer >= 1, got {num_threads!r}")
        self.num_threads = int(num_threads)
        nthread = self.num_threads if self.num_threads > 1 else 0  # 0: on the calling thread
        self._runner = ChunkRunner(self.model, self.nstep, nthread=nthread)
        self._datas = [mujoco.MjData(self.model) for _ in range(max(self.num_threads, 1))]
        self._models = [self.model] * self.batch
        self.layout = lay = self.sim.ix.state
        self._obs_idx = np.concatenate([lay.arm_q, lay.arm_qd, lay.ball_pos.ravel(), lay.ball_vel.ravel()])
        nstate = self.sim.nstate
        self.states = np.zeros((self.batch, nstate))
        self.k = np.zeros(self.batch, dtype=np.int64)  # control steps taken in the episode
        self.juggled = np.zeros(self.batch, dtype=np.int64)  # physics steps juggled in the episode
        self.seeds = np.full(self.batch, -1, dtype=np.int64)
        self.finished = np.ones(self.batch, dtype=bool)  # needs a reset before stepping
        self.next_seed = int(seed)
        self._ctrl = np.empty((self.batch, self.nstep, 2 * N_JOINTS))
        self._out_state = np.empty((self.batch, self.nstep, nstate))
        self._out_sens = np.empty((self.batch, self.nstep, self.model.nsensordata))
        # model noise: each sub-env's episode model (a pooled copy) and its command delay in physics
        # steps, with the last `hist` set-points sent (the delay line)
        self.randomised = self.sim.randomised
        self.draws = [None] * self.batch
        if self.randomised:
            self.delay = np.zeros(self.batch, dtype=np.int64)
            self.hist_len = max(1, int(round(2e-3 / self.dt)))  # the largest latency, 2 ms
            self._start_setpoint = np.concatenate([self.ref_q[0], self.ref_qd[0]])
            self._hist = np.tile(self._start_setpoint, (self.batch, self.hist_len, 1))

    # ------------------------------------------------------------------ api
    def close(self) -> None:
        if self._runner is not None:
            self._runner.close()
            self._runner = None
        self.sim.close()

    def reset(self, mask: np.ndarray | None = None) -> None:
        """Start a new episode in each sub-env of `mask` (all if None), in batch order."""
        rows = np.arange(self.batch) if mask is None else np.flatnonzero(mask)
        for i in rows:
            seed = self.next_seed
            self.next_seed += 1
            if self.randomised:
                d = self.draws[i] = self.sim.draw_model(seed)
                self._models[i] = self.sim._model_pool.apply(i, d)
                self.delay[i] = d.latency_steps
                self._hist[i] = self._start_setpoint
                self.states[i] = self.sim._drawn_initial_state(noise_seed(self.sim.task_cfg, seed), d)
            else:
                self.states[i] = self.sim.initial_state(noise_seed(self.sim.task_cfg, seed))
            self.seeds[i] = seed
            self.k[i] = 0
            self.juggled[i] = 0
            self.finished[i] = False

    def check_action(self, action: np.ndarray) -> np.ndarray:
        a = np.asarray(action, dtype=np.float64)
        if a.shape != (self.batch, ACTION_DIM):
            raise StepActionError(f"action must have shape [{self.batch}, {ACTION_DIM}] (batch, joint), "
                                  f"got {list(a.shape)}")
        bad = ~np.isfinite(a) | (np.abs(a) > 1.0 + 1e-6)
        if bad.any():
            b, j = map(int, np.argwhere(bad)[0])
            raise StepActionError(
                f"action of batch element {b}, joint J{j} is {a[b, j]}; allowed range [-1, 1] "
                f"({self.mode} mode: {self._action_meaning(j)})")
        return np.clip(a, -1.0, 1.0)

    def _action_meaning(self, j: int) -> str:
        if self.mode == "absolute":
            return f"q_ref = {self.q_centre[j]:.4g} + a * {self.q_half[j]:.4g} rad"
        return f"q_ref = reference + a * {self.residual_scale:g} rad"

    def step(self, action) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """One control step of every sub-env. Returns (reward [B], terminated [B], truncated [B])."""
        a = self.check_action(action)
        if self.finished.any():
            b = int(np.flatnonzero(self.finished)[0])
            raise RuntimeError(f"sub-env {b} has finished its episode (or was never reset): reset it before stepping")
        n = self.nstep
        ctrl = self._ctrl
        if self.mode == "residual":
            idx = self.k[:, None] * n + np.arange(n)[None, :]  # [B, n] physics step indices
            np.clip(self.ref_q[idx] + self.residual_scale * a[:, None, :], self.q_low, self.q_high,
                    out=ctrl[:, :, :N_JOINTS])
            ctrl[:, :, N_JOINTS:] = self.ref_qd[idx]
        else:
            ctrl[:, :, :N_JOINTS] = (self.q_centre + self.q_half * a)[:, None, :]
            ctrl[:, :, N_JOINTS:] = 0.0
        if self.randomised:  # the command transport delay: step k applies the set-point of step k - delay
            full = np.concatenate([self._hist, ctrl], axis=1)  # [B, hist + n, 8]
            h = self.hist_len
            idx = (h - self.delay)[:, None] + np.arange(n)[None, :]
            ctrl = np.take_along_axis(full, idx[:, :, None], axis=1)
            self._hist = full[:, -h:].copy()
        self._runner.step_batch(self._models, self._datas, self.states, ctrl, self._out_state, self._out_sens)
        st = self._out_state
        first = first_drop(self.layout.ball_heights(st), self.threshold)
        failed = first >= 0
        counted = np.where(failed, first, n)  # physics steps before the first drop
        self.states[:] = st[:, -1]
        self.k += 1
        self.juggled += counted
        truncated = ~failed & (self.k >= self.max_steps)
        self.finished |= failed | truncated
        return counted * self.dt, failed, truncated

    def observation(self) -> np.ndarray:
        """[B, 23] float64, the layout of the module docstring."""
        t = self.k * (self.nstep * self.dt)
        obs = np.empty((self.batch, OBS_DIM))
        obs[:, :20] = self.states[:, self._obs_idx]
        obs[:, 20] = t / (self.n_phys * self.dt)
        w = 2 * math.pi * t / self.period
        obs[:, 21] = np.sin(w)
        obs[:, 22] = np.cos(w)
        return obs

    def model_records(self) -> dict[str, np.ndarray]:
        """[B, width] per envs.model_noise record key: each sub-env's current episode's model."""
        return stack_records(self.draws, self.sim.model_cfg, self.sim.task_cfg)

    def duration(self) -> np.ndarray:
        """Juggling seconds so far in each sub-env's episode (steps * dt, as the episodic env)."""
        return self.juggled * self.dt


class JugglingStepEnv(EnvBase):
    """TorchRL env: B juggling simulations, one action [B, 4] in [-1, 1] per control step.

    Args:
        batch_size: B, the number of sub-envs (an int, or a torch.Size of one dim).
        control_hz: control rate (Hz); must divide the 500 Hz physics rate. Default 50.
        mode: 'residual' (around the reference's via-point spline) or 'absolute' (joint targets).
        reference: 'hand_tuned', 'expert_init' or a 21-vector theta (residual mode's reference).
        residual_scale: rad of joint target per unit of action in residual mode. Default 0.05.
        noise: 'none', 'default', a dict of NoiseConfig fields, or None (= task_cfg's noise).
        time_limit: episode length (s), a multiple of 1 / control_hz. Default 10 (thesis).
        reward_threshold: ball height (m) below which a ball has dropped (thesis: 0.6).
        num_threads: C threads that share the batch (default: min(CPUs, B)).
        physics: the physics version ('v0', 'v1', ...), default the newest; model, task: field
            overrides on top of it (e.g. model={"ball": {"mass": 0.057}}).
        model_cfg, task_cfg, policy_cfg: the full configs (instead of the version's).
        seed: the first episode seed; episode k of the env's life gets seed + k.
        action_dtype: torch.float32 (default) or torch.float64.
        model_noise: per-episode model draws (envs.model_noise; default none: the nominal model).

    Keys: action float [B, 4]; observation float32 [B, 23], duration float64 [B, 1], seed int64
    [B, 1]; reward float32 [B, 1]; done, terminated, truncated bool [B, 1]. Partial resets via
    the "_reset" key reset only the marked sub-envs (the others keep running).

    Action (4 numbers in [-1, 1], one per joint J0..J3), in one of two modes:
      absolute   q_ref = centre + a * half_width of each joint's range shrunk by the policy safety
                 margin ([thesis] 4.1: joint limits minus a margin), i.e. a = -1 / +1 is limit + / -
                 margin; qd_ref = 0 (the PD then damps towards the target).
      residual   q_ref(t) = q_ref_theta(t) + residual_scale * a, where q_ref_theta is the via-point
                 spline of the reference theta (`hand_tuned()`, `expert_init()` or any 21-vector),
                 evaluated at every physics step exactly as the episodic env does; qd_ref stays the
                 reference's. The sum is clipped to the joint limits minus the margin. A zero residual
                 gives the control sequence of the episodic env, so the rollout is the same, bit for bit.

    Reward ([thesis] 5.3, the binary step reward r = 1 while both balls are above the threshold),
    counted at the 500 Hz physics rate and scaled by the physics time step: the reward of a control
    step is dt * (physics steps of it before the first one with a ball below the threshold), i.e.
    1 / control_hz while juggling. An episode's return is its juggling duration in seconds, the
    episodic env's reward (the "duration" observation carries the exact value, steps * dt).
    Terminated on a drop; truncated at the time limit (10 s).

    Observation ("observation", float32 [B, 23]; `OBS_LAYOUT` names the slices):
        0- 3  joint positions J0..J3 (rad)        4- 7  joint velocities (rad/s)
        8-13  ball 1 and ball 2 positions (m)     14-19  ball 1 and ball 2 linear velocities (m/s)
        20    t / time_limit                      21-22  sin, cos of 2 pi t / period (cyclic phase)
    Also "duration" (float64 [B, 1], juggling seconds so far) and "seed" (int64 [B, 1], the set-up
    noise seed of the episode). With model noise (`model_noise`, envs.model_noise) each episode runs
    on the model drawn from its seed, as the episodic env's rollout with that seed does (the
    command latency delays the whole set-point, reference and residual or absolute target, by whole
    physics steps; before the episode's start the start set-point of the reference is held), and
    ("model", <name>) (float64 [B, width]) carries the episode's draw. Episode k of the env's life (counting every reset of every sub-env,
    in batch order) gets seed `seed + k`, as rollout k of the episodic env does: so sub-env i of the
    first reset has seed `seed + i`, like rollout i of the episodic env's first step.
    """

    def __init__(self, batch_size: int | torch.Size = 32, *, control_hz: int = 50, mode: str = "residual",
                 reference="hand_tuned", residual_scale: float = 0.05, noise: str | dict | None = "default",
                 time_limit: float | None = None, reward_threshold: float | None = None,
                 num_threads: int | None = None, model_cfg: ModelConfig | None = None,
                 task_cfg: TaskConfig | None = None, policy_cfg: PolicyConfig | None = None,
                 seed: int = 0, action_dtype: torch.dtype = torch.float32, device: str = "cpu",
                 physics: str | None = None, model: dict | None = None, task: dict | None = None,
                 model_noise=None):
        if isinstance(batch_size, (torch.Size, tuple, list)):
            if len(batch_size) != 1:
                raise ValueError(f"batch_size must have one dimension, got {tuple(batch_size)}")
            batch_size = int(batch_size[0])
        if action_dtype not in (torch.float32, torch.float64):
            raise ValueError(f"action_dtype must be torch.float32 or torch.float64, got {action_dtype}")
        self.core = StepCore(batch_size, control_hz=control_hz, mode=mode, reference=reference,
                             residual_scale=residual_scale, noise=noise, time_limit=time_limit,
                             reward_threshold=reward_threshold, num_threads=num_threads, model_cfg=model_cfg,
                             task_cfg=task_cfg, policy_cfg=policy_cfg, seed=seed, physics=physics, model=model,
                             task=task, model_noise=model_noise)
        super().__init__(device=device, batch_size=torch.Size([batch_size]))
        n = batch_size
        self.action_spec = Bounded(low=-1.0, high=1.0, shape=(n, ACTION_DIM), dtype=action_dtype)
        self.observation_spec = Composite(
            observation=Unbounded(shape=(n, OBS_DIM), dtype=torch.float32),
            duration=Unbounded(shape=(n, 1), dtype=torch.float64),
            seed=Unbounded(shape=(n, 1), dtype=torch.int64),
            shape=(n,))
        if self.core.randomised:
            self.observation_spec["model"] = Composite(
                {k: Unbounded(shape=(n, w), dtype=torch.float64) for k, w in RECORD_WIDTHS.items()}, shape=(n,))
        self.reward_spec = Unbounded(shape=(n, 1), dtype=torch.float32)
        self.done_spec = Composite(
            done=Categorical(2, shape=(n, 1), dtype=torch.bool),
            terminated=Categorical(2, shape=(n, 1), dtype=torch.bool),
            truncated=Categorical(2, shape=(n, 1), dtype=torch.bool),
            shape=(n,))

    # the configs, for users and loggers
    @property
    def task_cfg(self) -> TaskConfig:
        return self.core.sim.task_cfg

    @property
    def physics(self) -> str:
        """The physics version this env runs ('custom' when a field differs from every version)."""
        return physics_version(self.core.sim.model_cfg, self.core.sim.task_cfg, self.core.physics_base)

    @property
    def model_noise(self):
        """The envs.model_noise.ModelNoiseConfig episodes draw their models from."""
        return self.core.sim.model_noise

    @property
    def control_hz(self) -> int:
        return self.core.control_hz

    @property
    def max_steps(self) -> int:
        return self.core.max_steps

    def _obs(self) -> dict:
        c = self.core
        n = c.batch
        out = {"observation": torch.from_numpy(c.observation().astype(np.float32)),
               "duration": torch.from_numpy(c.duration()).reshape(n, 1),
               "seed": torch.from_numpy(c.seeds.copy()).reshape(n, 1)}
        if c.randomised:
            out["model"] = TensorDict({k: torch.from_numpy(v) for k, v in c.model_records().items()}, batch_size=[n])
        return out

    def _reset(self, tensordict: TensorDictBase | None = None, **kwargs) -> TensorDictBase:
        mask = None
        if tensordict is not None and "_reset" in tensordict.keys():
            mask = tensordict.get("_reset").reshape(self.core.batch).cpu().numpy()
        self.core.reset(mask)
        out = self._obs()
        n = self.core.batch
        fin = torch.from_numpy(self.core.finished.copy()).reshape(n, 1)
        out["done"] = fin.clone()
        out["terminated"] = fin.clone()
        out["truncated"] = torch.zeros(n, 1, dtype=torch.bool)
        return TensorDict(out, batch_size=self.batch_size, device=self.device)

    def _step(self, tensordict: TensorDictBase) -> TensorDictBase:
        action = tensordict.get("action").detach().cpu().numpy()
        reward, terminated, truncated = self.core.step(action)
        out = self._obs()
        n = self.core.batch
        out["reward"] = torch.from_numpy(reward.astype(np.float32)).reshape(n, 1)
        term = torch.from_numpy(terminated).reshape(n, 1)
        trunc = torch.from_numpy(truncated).reshape(n, 1)
        out["terminated"] = term
        out["truncated"] = trunc
        out["done"] = term | trunc
        return TensorDict(out, batch_size=self.batch_size, device=self.device)

    def _set_seed(self, seed: int | None) -> None:
        self.core.next_seed = 0 if seed is None else int(seed)

    def close(self, *, raise_if_closed: bool = True):
        self.core.close()
        return super().close(raise_if_closed=raise_if_closed)


class JugglingStepGymEnv(gym.Env):
    """Gymnasium `Juggling-v0`: one sub-env of `JugglingStepEnv` (B = 1), same keyword arguments.

    `reset(seed=s)` makes this episode's set-up seed s and the following episodes' s + 1, s + 2, ...
    info carries "duration" (juggling seconds so far, exact) and "seed".
    """

    metadata = {"render_modes": []}

    def __init__(self, **kwargs):
        kwargs.pop("render_mode", None)
        kwargs.setdefault("num_threads", 1)
        self.core = StepCore(1, **kwargs)
        # finite, generous bounds (rad, rad/s, m, m/s): nothing in the task comes near 1e3
        low = np.full(OBS_DIM, -OBS_BOUND, dtype=np.float32)
        high = np.full(OBS_DIM, OBS_BOUND, dtype=np.float32)
        low[OBS_LAYOUT["time"]], high[OBS_LAYOUT["time"]] = 0.0, 1.0
        low[OBS_LAYOUT["phase"]], high[OBS_LAYOUT["phase"]] = -1.0, 1.0
        self.observation_space = gym.spaces.Box(low, high, dtype=np.float32)
        self.action_space = gym.spaces.Box(-1.0, 1.0, shape=(ACTION_DIM,), dtype=np.float32)

    def _info(self) -> dict:
        info = {"duration": float(self.core.duration()[0]), "seed": int(self.core.seeds[0])}
        if self.core.randomised:
            info["model"] = {k: (v[0].tolist() if v.shape[1] > 1 else float(v[0, 0]))
                             for k, v in self.core.model_records().items()}
        return info

    def reset(self, *, seed: int | None = None, options: dict | None = None):
        super().reset(seed=seed)
        if seed is not None:
            self.core.next_seed = int(seed)
        self.core.reset()
        return self.core.observation()[0].astype(np.float32), self._info()

    def step(self, action):
        reward, terminated, truncated = self.core.step(np.asarray(action, dtype=np.float64).reshape(1, ACTION_DIM))
        obs = self.core.observation()[0].astype(np.float32)
        return obs, float(reward[0]), bool(terminated[0]), bool(truncated[0]), self._info()

    def close(self):
        self.core.close()
