"""The one physics loop of the juggling task: every way of running it goes through this module.

The simulator (envs.simulate), the step-based env (envs.stepwise), the dm_control task
(envs.juggling) and the robot twin (envs.hardware.backends.sim.SimBackend) share:

  initial_state     the set-up at t = 0 for a rollout seed (noise drawn in a fixed order)
  noise_seed        the seed a rollout's set-up is drawn with: None when the task has no noise
  dropped / first_drop / juggling_reward
                    the drop test of [thesis] 5.3: a ball below the reward threshold
  count_catches     the catch counter (hysteresis on the ball-to-funnel distance)
  MetricAccumulator per-rollout metrics over chunks of steps
  ChunkRunner       MuJoCo's C rollout on chunks of steps, the solver's warm start carried
  RolloutCursor     one rollout advanced chunk by chunk: where it is, whether it has dropped,
                    which steps count; the caller does what it needs between chunks (threads
                    scheduling a batch, the twin pacing to wall-clock time, abort, logs)

A change to the controller, the reward or the physics happens here (or in envs.model) once.
"""

from __future__ import annotations

import functools
from dataclasses import dataclass

import mujoco
import numpy as np
from mujoco import rollout as mj_rollout

from envs.config import ModelConfig, TaskConfig
from envs.model import Indices, StateLayout, build_model
from envs.policy import PolicyConfig

STATE_SPEC = mujoco.mjtState.mjSTATE_FULLPHYSICS


# ----------------------------------------------------------------------------- set-up
def noise_seed(task_cfg: TaskConfig, seed: int | None) -> int | None:
    """The seed a rollout's set-up noise is drawn with: None (the noise-free set-up) when the
    task has no noise or no seed is given, else the seed as an int."""
    if seed is None or task_cfg.noise.is_zero:
        return None
    return int(seed)


@functools.lru_cache(maxsize=16)
def _ball_rest_offset(model_cfg: ModelConfig, stroke_q0: tuple) -> tuple[np.ndarray, np.ndarray]:
    """Where ball 1 settles in the still funnel at the start pose, in the funnel site frame
    (position, orientation quaternion); computed once per model by a 1.5 s settling simulation."""
    model = build_model(model_cfg)
    ix = Indices(model)
    data = mujoco.MjData(model)
    data.qpos[ix.arm_qpos] = stroke_q0
    data.ctrl[:4] = stroke_q0
    mujoco.mj_forward(model, data)
    b = ix.ball_qpos[0]
    site_pos = data.site_xpos[ix.funnel_site].copy()
    axis = data.site_xmat[ix.funnel_site].reshape(3, 3)[:, 2]
    data.qpos[b:b + 3] = site_pos + 0.005 * axis
    data.qpos[b + 3:b + 7] = (1, 0, 0, 0)
    b2 = ix.ball_qpos[1]
    data.qpos[b2:b2 + 3] = (0.0, 2.0, 0.2)  # out of the way
    for _ in range(int(1.5 / model.opt.timestep)):
        mujoco.mj_step(model, data)
    mat = data.site_xmat[ix.funnel_site].reshape(3, 3)
    rel = mat.T @ (data.qpos[b:b + 3] - data.site_xpos[ix.funnel_site])
    site_quat = np.empty(4)
    mujoco.mju_mat2Quat(site_quat, data.site_xmat[ix.funnel_site])
    neg = np.empty(4)
    mujoco.mju_negQuat(neg, site_quat)
    rel_quat = np.empty(4)
    mujoco.mju_mulQuat(rel_quat, neg, data.qpos[b + 3:b + 7])
    return rel, rel_quat


#: the set-up noise's standard-normal draws, in the order they are drawn: (name, size); a
#: component's value is its draw times its std (NoiseConfig.<name>_std)
SETUP_DRAWS = (("init_qpos", 4), ("release_pos", 3), ("release_vel", 3), ("release_time", 1))


def setup_draws(seed: int | None) -> dict[str, np.ndarray]:
    """The standard-normal draws of rollout `seed`'s set-up noise (initial_state scales them by
    the stds): all drawn in one fixed order, so that one field's std does not shift another's
    draws, and a std set to 0 leaves every other component's values as they were."""
    rng = np.random.default_rng(seed)
    return {name: rng.standard_normal(n) for name, n in SETUP_DRAWS}


def initial_state(model: mujoco.MjModel, data: mujoco.MjData, model_cfg: ModelConfig, task_cfg: TaskConfig,
                  policy_cfg: PolicyConfig, seed: int | None, ix: Indices | None = None,
                  ball_radius_delta: float = 0.0) -> np.ndarray:
    """The full physics state at t = 0 (mjSTATE_FULLPHYSICS); `seed` draws the set-up noise
    (None: the noise-free set-up; see `noise_seed`).

    ball_radius_delta: a model drawn with a ball radius that differs from model_cfg's by this
    (envs.model_noise): ball 1 starts where such a ball touches the funnel wall, its rest spot
    moved along the funnel's axis by ball_radius_delta / sin(half angle).

    The arm stands at stroke via-point 0 (plus joint noise) holding ball 1 where it settles in
    the funnel; ball 2 was released from the launcher at `release.time` <= 0 (plus noise) and is
    in free fall. `data` is scratch space. The same seed gives the same state, bit for bit.
    """
    noise = task_cfg.noise
    z = setup_draws(seed)
    dq = z["init_qpos"] * noise.init_qpos_std
    dpos = z["release_pos"] * noise.release_pos_std
    dvel = z["release_vel"] * noise.release_vel_std
    dtime = float(z["release_time"][0]) * noise.release_time_std
    if seed is None:
        dq[:], dpos[:], dvel[:], dtime = 0.0, 0.0, 0.0, 0.0
    ix = Indices(model) if ix is None else ix
    mujoco.mj_resetData(model, data)
    data.qpos[ix.arm_qpos] = np.asarray(policy_cfg.stroke_q0) + dq
    mujoco.mj_kinematics(model, data)
    rel, rel_quat = _ball_rest_offset(model_cfg, tuple(policy_cfg.stroke_q0))
    if ball_radius_delta != 0.0:
        import math

        rel = rel + np.array([0.0, 0.0, ball_radius_delta / math.sin(math.radians(model_cfg.funnel.half_angle_deg))])
    site_mat = data.site_xmat[ix.funnel_site].reshape(3, 3)
    b1 = ix.ball_qpos[0]
    data.qpos[b1:b1 + 3] = data.site_xpos[ix.funnel_site] + site_mat @ rel
    site_quat = np.empty(4)
    mujoco.mju_mat2Quat(site_quat, data.site_xmat[ix.funnel_site])
    mujoco.mju_mulQuat(data.qpos[b1 + 3:b1 + 7], site_quat, rel_quat)
    release = task_cfg.release
    t_fall = -min(release.time + dtime, 0.0)
    p = np.array([release.x, release.y, release.height]) + dpos
    v = np.asarray(release.velocity) + dvel
    g = np.array([0.0, 0.0, model_cfg.physics.gravity])
    b2, v2 = ix.ball_qpos[1], ix.ball_qvel[1]
    data.qpos[b2:b2 + 3] = p + v * t_fall + 0.5 * g * t_fall**2
    data.qpos[b2 + 3:b2 + 7] = (1, 0, 0, 0)
    data.qvel[v2:v2 + 3] = v + g * t_fall
    state = np.empty(mujoco.mj_stateSize(model, STATE_SPEC))
    mujoco.mj_getState(model, data, state, STATE_SPEC)
    return state


def control_times(first_step: int, n: int, dt: float, substeps: int, delay_steps: int = 0) -> np.ndarray:
    """The times (s) at which the reference is sampled for physics steps first_step ..
    first_step + n - 1: the start of each step's control tick (a zero-order hold of the
    set-point over the `substeps` physics steps of a control step; substeps 1: t = k dt).

    delay_steps: a command transport delay (envs.model_noise latency): step k receives the
    set-point of step k - delay_steps (before the start, step 0's: the start set-point)."""
    k = first_step + np.arange(n)
    if delay_steps:
        k = np.maximum(k - delay_steps, 0)
    return (k // substeps) * (dt * substeps)  # tick index x control period (substeps 1: k dt)


# ----------------------------------------------------------------------------- the reward
def dropped(heights: np.ndarray, threshold: float) -> np.ndarray:
    """[thesis] 5.3: a ball has dropped when its centre is below the threshold. heights [..., 2]."""
    return (np.asarray(heights) < threshold).any(axis=-1)


def juggling_reward(heights: np.ndarray, threshold: float) -> np.ndarray:
    """The binary step reward: 1 while both balls are at or above the threshold, else 0."""
    return 1.0 - dropped(heights, threshold)


def first_drop(heights: np.ndarray, threshold: float) -> np.ndarray:
    """Index of the first step with a ball below the threshold, per row; -1 where none.
    heights [B, m, 2] -> [B] int64."""
    low = dropped(heights, threshold)
    return np.where(low.any(axis=1), low.argmax(axis=1), -1).astype(np.int64)


# ----------------------------------------------------------------------------- metrics
def count_catches(dist: np.ndarray, valid: np.ndarray, in_funnel: np.ndarray, catch_distance: float,
                  leave_distance: float) -> tuple[np.ndarray, np.ndarray]:
    """The catch counter: a ball is caught when it comes within `catch_distance` of the funnel's
    resting spot after it had been farther than `leave_distance` (hysteresis; steps that are not
    `valid` change nothing).

    dist, valid [R, m] (distance in m per step); in_funnel [R] int (1: in the funnel, -1: in the
    air, the state before these steps). Returns (catches [R] in these steps, in_funnel after them).
    """
    event = np.where(dist < catch_distance, 1, np.where(dist > leave_distance, -1, 0))
    event = np.concatenate([np.asarray(in_funnel)[:, None], np.where(valid, event, 0)], axis=1)
    # forward-fill the last nonzero event: hysteresis without a Python loop over time
    steps_idx = np.arange(event.shape[1])[None, :]
    last = np.maximum.accumulate(np.where(event != 0, steps_idx, 0), axis=1)
    filled = np.take_along_axis(event, last, axis=1)
    catches = ((filled[:, 1:] == 1) & (filled[:, :-1] == -1)).sum(axis=1)
    return catches, filled[:, -1]


def initial_in_funnel(n: int) -> np.ndarray:
    """The catch counter's state at t = 0: ball 1 starts in the funnel, ball 2 in the air."""
    state = np.empty((n, 2), dtype=np.int8)
    state[:, 0], state[:, 1] = 1, -1
    return state


class MetricAccumulator:
    """Per-rollout metrics over chunks of steps, shared by every way of running the task.

    update(rows, sensordata [len(rows), m, nsensordata], valid [len(rows), m]) adds the steps that
    count (those up to and including the failing one) for the rollouts `rows` of the batch.
    """

    def __init__(self, n: int, ix: Indices, model_cfg: ModelConfig, task_cfg: TaskConfig):
        self.ix, self.task_cfg = ix, task_cfg
        self.dt = model_cfg.physics.timestep
        self.g = abs(model_cfg.physics.gravity)
        self.prev_vel = np.full((n, 3), np.nan)  # the funnel's velocity at the last step seen
        self.torque_limit = np.asarray(model_cfg.controller.torque_limit)
        self.catches = np.zeros(n, dtype=np.int64)
        self.in_funnel = initial_in_funnel(n)
        self.peak = np.zeros(n)
        self.at_limit = np.zeros(n, dtype=np.int64)
        self.steps = np.zeros(n, dtype=np.int64)

    def update(self, rows: np.ndarray, sd: np.ndarray, valid: np.ndarray) -> None:
        ix, tc = self.ix, self.task_cfg
        vel = sd[:, :, ix.s_funnel_vel]
        prev = self.prev_vel[rows]
        first = np.isnan(prev[:, 0])
        prev[first] = vel[first, 0]  # the first step of a rollout: no difference yet
        dv = np.diff(np.concatenate([prev[:, None, :], vel], axis=1), axis=1)
        acc_g = np.sqrt((dv * dv).sum(axis=2)) / (self.dt * self.g)
        self.prev_vel[rows] = vel[:, -1]
        self.peak[rows] = np.maximum(self.peak[rows], np.where(valid, acc_g, 0.0).max(axis=1))
        tau = np.abs(sd[:, :, ix.s_tau])
        at_lim = (tau >= self.torque_limit * (1 - 1e-9)).any(axis=2)
        self.at_limit[rows] += (at_lim & valid).sum(axis=1)
        self.steps[rows] += valid.sum(axis=1)
        for b in range(2):
            rel = sd[:, :, ix.s_ball_rel[b]]
            dist = np.sqrt((rel * rel).sum(axis=2))
            caught, self.in_funnel[rows, b] = count_catches(dist, valid, self.in_funnel[rows, b],
                                                            tc.catch_distance, tc.catch_leave_distance)
            self.catches[rows] += caught

    def result(self) -> dict[str, np.ndarray]:
        return {"catches": self.catches.copy(), "peak_acc_g": self.peak.copy(),
                "torque_limit_fraction": self.at_limit / np.maximum(self.steps, 1), "steps": self.steps.copy()}


# ----------------------------------------------------------------------------- stepping
class ChunkRunner:
    """MuJoCo's C rollout (`mujoco.rollout.Rollout`) on chunks of steps, GIL released.

    `step` advances ONE rollout on one MjData on the calling thread and carries the solver's warm
    start from chunk to chunk, so a rollout split into chunks is bit-identical to one stepped
    without a break. `step_batch` advances a batch in `nthread` C threads, one chunk for all
    rows; the warm start is not carried there (each row may run on any thread's MjData), so a
    model with the warm start on is refused by its users (envs.stepwise).
    """

    def __init__(self, model: mujoco.MjModel, max_steps: int, nthread: int = 0):
        self.model = model
        self.nstate = mujoco.mj_stateSize(model, STATE_SPEC)
        self._runner = mj_rollout.Rollout(nthread=nthread)
        self._st = np.empty((1, max_steps, self.nstate))
        self._sd = np.empty((1, max_steps, model.nsensordata))

    def close(self) -> None:
        if self._runner is not None:
            self._runner.close()
            self._runner = None

    def step(self, data: mujoco.MjData, state: np.ndarray, warm: np.ndarray,
             ctrl: np.ndarray, model: mujoco.MjModel | None = None) -> tuple[np.ndarray, np.ndarray]:
        """Simulate len(ctrl) steps from `state` [1, nstate] with warm start `warm` [1, nv];
        both are updated in place to the chunk's end. ctrl [1, m, nu]. Returns views (valid
        until the next call) of the states [m, nstate] and sensor data [m, nsensordata] after
        each step. `model`: this rollout's model (envs.model_noise: a copy of the runner's
        with other parameters, the same sizes); None: the runner's."""
        m = ctrl.shape[1]
        st, sd = self._st[:, :m], self._sd[:, :m]
        self._runner.rollout([self.model if model is None else model], [data], state, ctrl, skip_checks=True, nstep=m,
                             initial_warmstart=warm, state=st, sensordata=sd)
        warm[0] = data.qacc_warmstart
        state[0] = st[0, m - 1]
        return st[0], sd[0]

    def step_batch(self, models, datas, states: np.ndarray, ctrl: np.ndarray, st_out: np.ndarray,
                   sd_out: np.ndarray) -> None:
        """Simulate ctrl.shape[1] steps of every row of `states` [B, nstate] (not updated) into
        st_out [B, m, nstate] and sd_out [B, m, nsensordata]."""
        self._runner.rollout(models, datas, states, ctrl, nstep=ctrl.shape[1], skip_checks=True,
                             state=st_out, sensordata=sd_out)


@dataclass
class Chunk:
    """What one chunk of a rollout produced: steps start .. start + len(states) - 1."""

    start: int
    states: np.ndarray  # [m, nstate] after each step (a view: copy what you keep)
    sensordata: np.ndarray  # [m, nsensordata]
    counted: int  # leading steps that count for the metrics (up to and including the drop)


class RolloutCursor:
    """One rollout advanced chunk by chunk through a ChunkRunner, with the drop test.

    `end` is the first failing step (-1: none yet); the steps that count are those up to and
    including it. With early stop the rollout ends after the chunk in which a ball dropped.
    """

    def __init__(self, state: np.ndarray, nv: int, n_steps: int, threshold: float, layout: StateLayout,
                 early_stop: bool = True):
        self.state = np.array(state, dtype=np.float64, copy=True).reshape(1, -1)
        self.warm = np.zeros((1, nv))  # qacc_warmstart at the next chunk's start (MuJoCo's reset value)
        self.n_steps, self.threshold, self.layout, self.early_stop = n_steps, threshold, layout, early_stop
        self.start = 0  # the next step to simulate
        self.end = -1

    @property
    def going_on(self) -> bool:
        return self.start < self.n_steps and (self.end < 0 or not self.early_stop)

    def advance(self, runner: ChunkRunner, data: mujoco.MjData, ctrl: np.ndarray,
                model: mujoco.MjModel | None = None) -> Chunk:
        """Simulate the next len(ctrl) steps (ctrl [1, m, nu], m <= the steps left) on `model`
        (None: the runner's)."""
        start = self.start
        st, sd = runner.step(data, self.state, self.warm, ctrl, model)
        m = st.shape[0]
        self.start += m
        counted = 0
        if self.end < 0:  # not ended in an earlier chunk (that happens only without early stop)
            first = int(first_drop(self.layout.ball_heights(st)[None], self.threshold)[0])
            if first >= 0:
                self.end = start + first
                counted = first + 1  # the failing step counts for the metrics
            else:
                counted = m
        return Chunk(start, st, sd, counted)

    def steps_juggled(self) -> int:
        """Steps before the drop (all simulated steps up to the limit if none): duration / dt."""
        return self.end if self.end >= 0 else self.n_steps
