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
import os
import queue
import threading
from dataclasses import dataclass

import mujoco
import numpy as np

from envs.config import ModelConfig, TaskConfig
from envs.model import Indices, build_model
from envs.model_noise import ModelDraw, ModelNoiseConfig, ModelPool, check_against_model, draw, resolve_model_noise, stack_records
from envs.physics_loop import (STATE_SPEC, ChunkRunner, MetricAccumulator, RolloutCursor, control_times,
                               initial_state, noise_seed)
from envs.policy import PolicyConfig, reference, to_viapoints, validate, validate_batch

# STATE_SPEC, MetricAccumulator and initial_state live in envs.physics_loop; re-exported here so that
# `from envs.simulate import ...` reaches the whole rollout API in one place
__all__ = ["Simulator", "RolloutResult", "METRIC_KEYS", "STATE_SPEC", "MetricAccumulator", "initial_state",
           "default_num_threads", "DEFAULT_CHUNK_SECONDS"]

# 0.2 s: early stopping wastes half a chunk per rollout on average, and a chunk's Python work
# (~50 us) is 1 % of its simulation; 0.1-0.5 s measured alike within the noise (benchmark.analysis.speed)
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
    # envs.model_noise: each rollout's drawn model (None: every rollout ran the nominal model)
    model: dict[str, np.ndarray] | None = None  # record key -> [N, width] (envs.model_noise.RECORD_WIDTHS)
    draws: list[ModelDraw | None] | None = None

    def metrics(self) -> dict[str, np.ndarray]:
        return {k: getattr(self, k) for k in METRIC_KEYS}


def default_num_threads() -> int:
    return len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else (os.cpu_count() or 1)


class Simulator:
    """Rollouts of the juggling task for batches of parameter vectors.

    One caller at a time. `num_threads` worker threads share a batch, each running MuJoCo's C
    step on its own MjData with the GIL released; results do not depend on their number.
    """

    def __init__(self, model_cfg: ModelConfig | None = None, task_cfg: TaskConfig | None = None,
                 policy_cfg: PolicyConfig | None = None, num_threads: int | None = None,
                 chunk_seconds: float = DEFAULT_CHUNK_SECONDS, model_noise=None):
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
        # envs.model_noise: a preset name, a dict or a ModelNoiseConfig (None / 'none': nominal)
        self.model_noise: ModelNoiseConfig = resolve_model_noise(model_noise)
        check_against_model(self.model_noise, self.model_cfg)
        self.model = build_model(self.model_cfg)
        self.ix = Indices(self.model)
        self.dt = float(self.model.opt.timestep)  # the physics step
        self.substeps = self.model_cfg.physics.substeps  # physics steps per control step
        self.chunk_steps = max(1, int(round(chunk_seconds / self.dt)))
        self.nstate = mujoco.mj_stateSize(self.model, STATE_SPEC)
        self._datas = [mujoco.MjData(self.model) for _ in range(num_threads)]
        self.control_block_steps = self.chunk_steps * max(1, _CONTROL_BLOCK_STEPS // self.chunk_steps)
        # one worker thread per MjData; each runs MuJoCo with the GIL released (see _Batch)
        self._threads = concurrent.futures.ThreadPoolExecutor(max_workers=num_threads, thread_name_prefix="mujoco-rollout")
        self._scratch = mujoco.MjData(self.model)
        self._model_pool = None if self.model_noise.is_none else ModelPool(self.model)

    @property
    def randomised(self) -> bool:
        """True when rollouts with a seed run on drawn models (envs.model_noise)."""
        return self._model_pool is not None

    def draw_model(self, seed: int | None) -> ModelDraw | None:
        """The model of the rollout with this seed (None: no seed or no model noise: nominal)."""
        if self._model_pool is None or seed is None:
            return None
        return draw(self.model_noise, int(seed), self.model_cfg, self.task_cfg)

    def close(self, wait: bool = True) -> None:
        """Stop the worker threads (`wait`: and join them)."""
        pool = getattr(self, "_threads", None)
        if pool is not None:
            pool.shutdown(wait=wait)
            self._threads = None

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
                initial_states: np.ndarray | None = None, early_stop: bool = True,
                nominal_model: bool = False) -> RolloutResult:
        """Simulate each row of `thetas` [N, 21] for up to `duration` s (default: the time limit).

        The batch is validated here (envs.policy.validate_batch: the error names the row), before
        anything is simulated; the envs pass theta on unchecked, so a vector is checked once.
        seeds: one int per rollout (noise draws), or None for the noise-free set-up; a task
            without noise ignores them for the set-up (`envs.physics_loop.noise_seed`). With
            model noise each rollout with a seed runs on the model drawn from it (`draw_model`),
            whether or not the task has set-up noise.
        record: keep the full state and sensor trajectories (for rendering and tests).
        nominal_model: run every rollout on the nominal model, model noise or not (evaluations).
        """
        return self._rollout(validate_batch(thetas, self.policy_cfg), seeds, duration, record, initial_states,
                             early_stop, nominal_model)

    def rollout_repeated(self, theta, seeds, duration: float | None = None,
                         nominal_model: bool = False) -> RolloutResult:
        """`rollout` of one 21-vector once per seed (an evaluation); theta is validated once, and
        an error names the parameter (no batch row)."""
        th = validate(theta, self.policy_cfg)
        return self._rollout(np.tile(th, (len(seeds), 1)), list(seeds), duration, nominal_model=nominal_model)

    def _rollout(self, thetas: np.ndarray, seeds=None, duration: float | None = None, record: bool = False,
                 initial_states: np.ndarray | None = None, early_stop: bool = True,
                 nominal_model: bool = False) -> RolloutResult:
        n = thetas.shape[0]
        duration = self.task_cfg.time_limit if duration is None else float(duration)
        if not duration > 0:
            raise ValueError(f"duration must be > 0 s, got {duration}")
        n_steps = int(round(duration / self.dt))
        if seeds is None:
            seeds = [None] * n
        elif len(seeds) != n:
            raise ValueError(f"seeds must have one entry per rollout ({n}), got {len(seeds)}")
        vps = [to_viapoints(th, self.policy_cfg, warn=False, checked=True) for th in thetas]
        draws = models = delays = None
        if self._model_pool is not None and not nominal_model:
            draws = [self.draw_model(s) for s in seeds]
            models = [self.model if d is None else self._model_pool.apply(i, d) for i, d in enumerate(draws)]
            delays = [0 if d is None else d.latency_steps for d in draws]
        if initial_states is not None:
            states = np.array(initial_states, dtype=np.float64, copy=True)
        elif draws is None:
            states = np.stack([self.initial_state(noise_seed(self.task_cfg, s)) for s in seeds])
        else:
            states = np.stack([self._drawn_initial_state(noise_seed(self.task_cfg, s), d) for s, d in zip(seeds, draws)])
        batch = _Batch(self, vps, states, n_steps, early_stop, record, models, delays)
        metrics = MetricAccumulator(n, self.ix, self.model_cfg, self.task_cfg)
        chunks = batch.run(self._threads, self._datas)
        try:
            for i, sd in chunks:
                metrics.update(np.array([i]), sd[None], np.ones((1, len(sd)), dtype=bool))
        finally:
            chunks.close()  # stops and joins the workers now, also when the loop above raises
        k_end = np.where(batch.end >= 0, batch.end, n_steps)
        clips = np.array([len(vp.clipped) for vp in vps])
        model = None if draws is None else stack_records(draws, self.model_cfg, self.task_cfg)
        return RolloutResult(duration=k_end * self.dt, clips=clips, state=batch.rec_state,
                             sensordata=batch.rec_sens, simulated_steps=batch.simulated, model=model, draws=draws,
                             **metrics.result())

    def _drawn_initial_state(self, seed: int | None, d: ModelDraw | None) -> np.ndarray:
        """The set-up of a rollout on a drawn model: the same set-up noise, the drawn release
        height, ball 1 where a ball of the drawn radius rests."""
        if d is None:
            return self.initial_state(seed)
        import dataclasses

        tc = self.task_cfg
        tc = dataclasses.replace(tc, release=dataclasses.replace(tc.release, height=d["task.release.height"]))
        return initial_state(self.model, self._scratch, self.model_cfg, tc, self.policy_cfg, seed, self.ix,
                             ball_radius_delta=d["ball.radius"] - self.model_cfg.ball.radius)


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

    def __init__(self, sim: Simulator, vps, states: np.ndarray, n_steps: int, early_stop: bool, record: bool,
                 models=None, delays=None):
        self.sim, self.vps, self.n_steps, self.early_stop = sim, vps, n_steps, early_stop
        n = len(vps)
        # per rollout: its model (None: the simulator's) and its command delay in physics steps
        self.models = models if models is not None else [None] * n
        self.delays = delays if delays is not None else [0] * n
        self.n = n
        thr = sim.task_cfg.reward_threshold
        self.cursors = [RolloutCursor(states[i], sim.model.nv, n_steps, thr, sim.ix.state, early_stop)
                        for i in range(n)]
        self.rec_state = np.zeros((n, n_steps, sim.nstate)) if record else None
        self.rec_sens = np.zeros((n, n_steps, sim.model.nsensordata)) if record else None
        self.ctrl = [None] * n  # per rollout: (first step, controls [1, L, 8]) of its current block
        self.pending = [[] for _ in range(n)]  # sensor data of counted steps not yet handed over
        self.pending_steps = np.zeros(n, dtype=np.int64)
        self.tasks: queue.SimpleQueue = queue.SimpleQueue()
        self.results: queue.SimpleQueue = queue.SimpleQueue()
        self.lock = threading.Lock()
        self.alive = n
        self.stop = False

    @property
    def end(self) -> np.ndarray:
        """[N] the first failing step of each rollout, -1: none."""
        return np.array([c.end for c in self.cursors], dtype=np.int64)

    @property
    def simulated(self) -> np.ndarray:
        """[N] steps MuJoCo simulated per rollout."""
        return np.array([c.start for c in self.cursors], dtype=np.int64)

    def run(self, pool: concurrent.futures.ThreadPoolExecutor, datas):
        """Yields (rollout index, sensordata [k, nsensordata]) of counted steps, in step order per rollout."""
        if self.n == 0 or self.n_steps == 0:
            return
        for i in range(self.n):
            self.tasks.put(i)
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
            q, qd = reference(self.vps[i], control_times(start, length, sim.dt, sim.substeps, self.delays[i]))
            blk = self.ctrl[i] = (start, np.concatenate([q, qd], axis=1)[None])
        return blk[1][:, start - blk[0]:start - blk[0] + m]

    def _work(self, data: mujoco.MjData) -> None:
        runner = ChunkRunner(self.sim.model, self.sim.chunk_steps)  # on this thread
        try:
            while not self.stop:
                task = self.tasks.get()
                if task is None:
                    return
                self._chunk(runner, data, task)
        except BaseException as e:  # handed to the caller's thread, which raises it
            self.stop = True
            self.results.put(e)
        finally:
            runner.close()

    def _chunk(self, runner: ChunkRunner, data, i: int) -> None:
        cur = self.cursors[i]
        start = cur.start
        m = min(self.sim.chunk_steps, self.n_steps - start)
        ch = cur.advance(runner, data, self._controls(i, start, m), self.models[i])
        if self.rec_state is not None:
            self.rec_state[i, start:start + m] = ch.states
            self.rec_sens[i, start:start + m] = ch.sensordata
        if ch.counted:
            self.pending[i].append(ch.sensordata[:ch.counted].copy())
            self.pending_steps[i] += ch.counted
        go_on = cur.going_on
        if self.pending_steps[i] and (not go_on or self.pending_steps[i] >= self.sim.control_block_steps):
            self.results.put((i, np.concatenate(self.pending[i]) if len(self.pending[i]) > 1 else self.pending[i][0]))
            self.pending[i], self.pending_steps[i] = [], 0
        if go_on:
            self.tasks.put(i)
            return
        with self.lock:
            self.alive -= 1
            last = self.alive == 0
        if last:
            self.results.put(self._DONE)
