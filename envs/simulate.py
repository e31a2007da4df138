"""Batched juggling rollouts in MuJoCo's C threads, with early stopping and per-rollout metrics.

One rollout: the robot starts at stroke via-point 0 holding ball 1 in the funnel, ball 2 falls
from the launcher, the PD + gravity-compensation controller inside the model tracks the spline
of theta, and the rollout ends when a ball falls below the reward threshold or at the time
limit. Each rollout is simulated by `mujoco.rollout` in chunks of `chunk_seconds`, and a rollout
that has ended is not simulated further, so a batch of early drops costs little; `num_threads`
worker threads share the chunks of a batch (see `_Batch`).
"""

from __future__ import annotations

import concurrent.futures
import dataclasses
import functools
import os
import queue
import threading
from dataclasses import dataclass

import mujoco
import numpy as np
from mujoco import rollout as mj_rollout

from envs.config import ModelConfig, TaskConfig
from envs.model import Indices, build_model
from envs.policy import PolicyConfig, reference, to_viapoints, validate_batch

STATE_SPEC = mujoco.mjtState.mjSTATE_FULLPHYSICS
G = 9.81

# 0.2 s: early stopping wastes half a chunk per rollout on average, and a chunk's Python work
# (~50 us) is 1 % of its simulation; 0.1-0.5 s measured alike within the noise (benchmark.speed)
DEFAULT_CHUNK_SECONDS = 0.2
_CONTROL_BLOCK_STEPS = 1250  # 2.5 s at 500 Hz: controls are not computed far past a likely drop

METRIC_KEYS = ("duration", "catches", "peak_acc_g", "torque_limit_fraction", "clips")


@dataclass
class RolloutResult:
    """Per-rollout metrics, each an array of length N (and optional full trajectories)."""

    duration: np.ndarray  # s of juggling: steps while both balls >= threshold, times dt
    catches: np.ndarray  # number of catches (either ball) before the end
    peak_acc_g: np.ndarray  # peak end-effector (funnel) acceleration, in g
    torque_limit_fraction: np.ndarray  # fraction of steps with a joint at its torque limit
    clips: np.ndarray  # via-point values clipped to the joint limits minus the margin
    steps: np.ndarray  # control steps that count (up to and including the failing one)
    simulated_steps: np.ndarray | None = None  # steps MuJoCo simulated (early stop: up to a chunk more)
    state: np.ndarray | None = None  # [N, n_steps, nstate] when record=True (after each step)
    sensordata: np.ndarray | None = None

    def metrics(self) -> dict[str, np.ndarray]:
        return {k: getattr(self, k) for k in METRIC_KEYS}


def default_num_threads() -> int:
    return len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else (os.cpu_count() or 1)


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


class Simulator:
    """Rollouts of the juggling task for batches of parameter vectors.

    One caller at a time. `num_threads` worker threads share a batch, each running MuJoCo's C
    step on its own MjData with the GIL released; results do not depend on their number.
    """

    def __init__(self, model_cfg: ModelConfig | None = None, task_cfg: TaskConfig | None = None,
                 policy_cfg: PolicyConfig | None = None, num_threads: int | None = None,
                 chunk_seconds: float = DEFAULT_CHUNK_SECONDS):
        self.model_cfg = model_cfg or ModelConfig()
        self.task_cfg = task_cfg or TaskConfig()
        self.policy_cfg = policy_cfg or PolicyConfig()
        if num_threads is None:
            num_threads = default_num_threads()
        if not isinstance(num_threads, int) or num_threads < 1:
            raise ValueError(f"num_threads must be an integer >= 1, got {num_threads!r}")
        if not chunk_seconds > 0:
            raise ValueError(f"chunk_seconds must be > 0, got {chunk_seconds}")
        if self.task_cfg.release.time > 0:
            raise ValueError(f"release.time must be <= 0 (released at or before the start), "
                             f"got {self.task_cfg.release.time}")
        self.num_threads = num_threads
        self.model = build_model(self.model_cfg)
        self.ix = Indices(self.model)
        self.dt = float(self.model.opt.timestep)
        self.chunk_steps = max(1, int(round(chunk_seconds / self.dt)))
        self.nstate = mujoco.mj_stateSize(self.model, STATE_SPEC)
        self._datas = [mujoco.MjData(self.model) for _ in range(num_threads)]
        self.control_block_steps = self.chunk_steps * max(1, _CONTROL_BLOCK_STEPS // self.chunk_steps)
        # one worker thread per MjData; each runs MuJoCo with the GIL released (see _Batch)
        self._pool = concurrent.futures.ThreadPoolExecutor(max_workers=num_threads, thread_name_prefix="mujoco-rollout")
        self._scratch = mujoco.MjData(self.model)

    def close(self, wait: bool = True) -> None:
        """Stop the worker threads (`wait`: and join them)."""
        pool = getattr(self, "_pool", None)
        if pool is not None:
            pool.shutdown(wait=wait)
            self._pool = None

    def __del__(self):
        # never join threads here: the garbage collector may run this inside threading's own
        # bookkeeping while another thread starts, and a join there deadlocks (seen in CI)
        try:
            self.close(wait=False)
        except Exception:
            pass

    def initial_state(self, seed: int | None) -> np.ndarray:
        """The state at t = 0 for one rollout; `seed` draws the set-up noise (None: noise-free)."""
        return initial_state(self.model, self._scratch, self.model_cfg, self.task_cfg, self.policy_cfg, seed,
                             self.ix)

    # ----------------------------------------------------------------- rollouts
    def rollout(self, thetas, seeds=None, duration: float | None = None, record: bool = False,
                initial_states: np.ndarray | None = None, early_stop: bool = True) -> RolloutResult:
        """Simulate each row of `thetas` [N, 21] for up to `duration` s (default: the time limit).

        seeds: one int per rollout (noise draws), or None for the noise-free set-up.
        record: keep the full state and sensor trajectories (for rendering and tests).
        """
        thetas = validate_batch(thetas, self.policy_cfg)
        n = thetas.shape[0]
        duration = self.task_cfg.time_limit if duration is None else float(duration)
        if not duration > 0:
            raise ValueError(f"duration must be > 0 s, got {duration}")
        n_steps = int(round(duration / self.dt))
        if seeds is None:
            seeds = [None] * n
        elif len(seeds) != n:
            raise ValueError(f"seeds must have one entry per rollout ({n}), got {len(seeds)}")
        vps = [to_viapoints(th, self.policy_cfg, warn=False) for th in thetas]
        if initial_states is None:
            states = np.stack([self.initial_state(None if s is None else int(s)) for s in seeds])
        else:
            states = np.array(initial_states, dtype=np.float64, copy=True)
        batch = _Batch(self, vps, states, n_steps, early_stop, record)
        metrics = MetricAccumulator(n, self.ix, self.model_cfg, self.task_cfg)
        chunks = batch.run(self._pool, self._datas)
        try:
            for i, sd in chunks:
                metrics.update(np.array([i]), sd[None], np.ones((1, len(sd)), dtype=bool))
        finally:
            chunks.close()  # stops and joins the workers now, also when the loop above raises
        k_end = np.where(batch.end >= 0, batch.end, n_steps)
        clips = np.array([len(vp.clipped) for vp in vps])
        return RolloutResult(duration=k_end * self.dt, clips=clips, state=batch.rec_state,
                             sensordata=batch.rec_sens, simulated_steps=batch.simulated, **metrics.result())


class _Batch:
    """One batch of rollouts, simulated chunk by chunk by `num_threads` worker threads.

    Each task is one chunk of one rollout: a `mujoco.rollout` call on the worker's own MjData
    with the GIL released. A rollout that goes on is queued again behind the others, so the
    rollouts still alive share the threads evenly (no barrier between chunks: three rollouts
    left on two threads keep both busy). The solver's warm start is carried from chunk to chunk,
    so a rollout is bit-identical to one stepped without a break, whichever thread runs a chunk.
    The workers hand the sensor data of the steps that count to the caller's thread, which adds
    it to the metrics while the workers simulate.
    """

    _DONE = object()

    def __init__(self, sim: Simulator, vps, states: np.ndarray, n_steps: int, early_stop: bool, record: bool):
        self.sim, self.vps, self.n_steps, self.early_stop = sim, vps, n_steps, early_stop
        n = len(vps)
        self.n = n
        self.states = states  # row i: the state of rollout i at the start of its next chunk
        self.warm = np.zeros((n, sim.model.nv))  # qacc_warmstart at that point (MuJoCo's reset value)
        self.end = np.full(n, -1, dtype=np.int64)  # the first failing step, -1: none yet
        self.simulated = np.zeros(n, dtype=np.int64)
        self.rec_state = np.zeros((n, n_steps, sim.nstate)) if record else None
        self.rec_sens = np.zeros((n, n_steps, sim.model.nsensordata)) if record else None
        self.thr = sim.task_cfg.reward_threshold
        self.qz = [1 + adr + 2 for adr in sim.ix.ball_qpos]  # z of each ball in the state vector
        self.ctrl = [None] * n  # per rollout: (first step, controls [1, L, 8]) of its current block
        self.pending = [[] for _ in range(n)]  # sensor data of counted steps not yet handed over
        self.pending_steps = np.zeros(n, dtype=np.int64)
        self.tasks: queue.SimpleQueue = queue.SimpleQueue()
        self.results: queue.SimpleQueue = queue.SimpleQueue()
        self.lock = threading.Lock()
        self.alive = n
        self.stop = False

    def run(self, pool: concurrent.futures.ThreadPoolExecutor, datas):
        """Yields (rollout index, sensordata [k, nsensordata]) of counted steps, in step order per rollout."""
        if self.n == 0 or self.n_steps == 0:
            return
        for i in range(self.n):
            self.tasks.put((i, 0))
        workers = [pool.submit(self._work, d) for d in datas]
        try:
            while True:
                item = self.results.get()
                if item is self._DONE:
                    break
                if isinstance(item, BaseException):
                    raise item
                yield item
        finally:
            self.stop = True
            for _ in workers:
                self.tasks.put(None)
            for w in workers:
                w.result()

    def _controls(self, i: int, start: int, m: int) -> np.ndarray:
        blk = self.ctrl[i]
        if blk is None or start + m > blk[0] + blk[1].shape[1]:
            sim = self.sim
            length = min(sim.control_block_steps, self.n_steps - start)
            q, qd = reference(self.vps[i], (start + np.arange(length)) * sim.dt)
            blk = self.ctrl[i] = (start, np.concatenate([q, qd], axis=1)[None])
        return blk[1][:, start - blk[0]:start - blk[0] + m]

    def _work(self, data: mujoco.MjData) -> None:
        sim = self.sim
        model, chunk = sim.model, sim.chunk_steps
        runner = mj_rollout.Rollout(nthread=0)  # on this thread
        st_buf = np.empty((1, chunk, sim.nstate))
        sd_buf = np.empty((1, chunk, model.nsensordata))
        try:
            while not self.stop:
                task = self.tasks.get()
                if task is None:
                    return
                self._chunk(runner, model, data, *task, st_buf, sd_buf)
        except BaseException as e:  # handed to the caller's thread, which raises it
            self.stop = True
            self.results.put(e)
        finally:
            runner.close()

    def _chunk(self, runner, model, data, i: int, start: int, st_buf, sd_buf) -> None:
        m = min(self.sim.chunk_steps, self.n_steps - start)
        st, sd = st_buf[:, :m], sd_buf[:, :m]
        runner.rollout([model], [data], self.states[i:i + 1], self._controls(i, start, m), skip_checks=True,
                       nstep=m, initial_warmstart=self.warm[i:i + 1], state=st, sensordata=sd)
        self.warm[i] = data.qacc_warmstart
        st, sd = st[0], sd[0]
        self.states[i] = st[m - 1]
        self.simulated[i] += m
        if self.rec_state is not None:
            self.rec_state[i, start:start + m] = st
            self.rec_sens[i, start:start + m] = sd
        low = (st[:, self.qz[0]] < self.thr) | (st[:, self.qz[1]] < self.thr)
        counted = 0
        if self.end[i] < 0:  # not ended in an earlier chunk (that happens only without early stop)
            if low.any():
                first = int(low.argmax())
                self.end[i] = start + first
                counted = first + 1  # the failing step counts for the metrics
            else:
                counted = m
        if counted:
            self.pending[i].append(sd[:counted].copy())
            self.pending_steps[i] += counted
        nxt = start + m
        go_on = nxt < self.n_steps and (self.end[i] < 0 or not self.early_stop)
        if self.pending_steps[i] and (not go_on or self.pending_steps[i] >= self.sim.control_block_steps):
            self.results.put((i, np.concatenate(self.pending[i]) if len(self.pending[i]) > 1 else self.pending[i][0]))
            self.pending[i], self.pending_steps[i] = [], 0
        if go_on:
            self.tasks.put((i, nxt))
            return
        with self.lock:
            self.alive -= 1
            last = self.alive == 0
        if last:
            self.results.put(self._DONE)


def initial_state(model: mujoco.MjModel, data: mujoco.MjData, model_cfg: ModelConfig, task_cfg: TaskConfig,
                  policy_cfg: PolicyConfig, seed: int | None, ix: Indices | None = None) -> np.ndarray:
    """The full physics state at t = 0 (mjSTATE_FULLPHYSICS); `seed` draws the set-up noise.

    The arm stands at stroke via-point 0 (plus joint noise) holding ball 1 where it settles in
    the funnel; ball 2 was released from the launcher at `release.time` <= 0 (plus noise) and is
    in free fall. `data` is scratch space. The same seed gives the same state, bit for bit.
    """
    noise = task_cfg.noise
    rng = np.random.default_rng(seed)
    # draw all noise in a fixed order so that one field's std does not shift another's draws
    dq = rng.standard_normal(4) * noise.init_qpos_std
    dpos = rng.standard_normal(3) * noise.release_pos_std
    dvel = rng.standard_normal(3) * noise.release_vel_std
    dtime = rng.standard_normal() * noise.release_time_std
    if seed is None:
        dq[:], dpos[:], dvel[:], dtime = 0.0, 0.0, 0.0, 0.0
    ix = Indices(model) if ix is None else ix
    mujoco.mj_resetData(model, data)
    data.qpos[ix.arm_qpos] = np.asarray(policy_cfg.stroke_q0) + dq
    mujoco.mj_kinematics(model, data)
    rel, rel_quat = _ball_rest_offset(model_cfg, tuple(policy_cfg.stroke_q0))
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


class MetricAccumulator:
    """Per-rollout metrics over chunks of steps, shared by every way of running the task.

    update(rows, sensordata [len(rows), m, nsensordata], valid [len(rows), m]) adds the steps that
    count (those up to and including the failing one) for the rollouts `rows` of the batch.
    """

    def __init__(self, n: int, ix: Indices, model_cfg: ModelConfig, task_cfg: TaskConfig):
        self.ix, self.task_cfg = ix, task_cfg
        self.dt = model_cfg.physics.timestep
        self.prev_vel = np.full((n, 3), np.nan)  # the funnel's velocity at the last step seen
        self.torque_limit = np.asarray(model_cfg.controller.torque_limit)
        self.catches = np.zeros(n, dtype=np.int64)
        self.in_funnel = np.zeros((n, 2), dtype=np.int8)
        self.in_funnel[:, 0] = 1  # ball 1 starts in the funnel
        self.in_funnel[:, 1] = -1  # ball 2 starts in the air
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
        acc_g = np.sqrt((dv * dv).sum(axis=2)) / (self.dt * G)
        self.prev_vel[rows] = vel[:, -1]
        self.peak[rows] = np.maximum(self.peak[rows], np.where(valid, acc_g, 0.0).max(axis=1))
        tau = np.abs(sd[:, :, ix.s_tau])
        at_lim = (tau >= self.torque_limit * (1 - 1e-9)).any(axis=2)
        self.at_limit[rows] += (at_lim & valid).sum(axis=1)
        self.steps[rows] += valid.sum(axis=1)
        steps_idx = np.arange(sd.shape[1] + 1)[None, :]
        for b in range(2):
            rel = sd[:, :, ix.s_ball_rel[b]]
            dist = np.sqrt((rel * rel).sum(axis=2))
            event = np.where(dist < tc.catch_distance, 1, np.where(dist > tc.catch_leave_distance, -1, 0))
            event = np.concatenate([self.in_funnel[rows, b][:, None], np.where(valid, event, 0)], axis=1)
            # forward-fill the last nonzero event: hysteresis without a Python loop over time
            last = np.maximum.accumulate(np.where(event != 0, steps_idx, 0), axis=1)
            filled = np.take_along_axis(event, last, axis=1)
            self.catches[rows] += ((filled[:, 1:] == 1) & (filled[:, :-1] == -1)).sum(axis=1)
            self.in_funnel[rows, b] = filled[:, -1]

    def result(self) -> dict[str, np.ndarray]:
        return {"catches": self.catches.copy(), "peak_acc_g": self.peak.copy(),
                "torque_limit_fraction": self.at_limit / np.maximum(self.steps, 1), "steps": self.steps.copy()}
