"""The juggling task as a dm_control suite domain: Physics, Task and a `load()` factory.

Simulation state lives in `Physics` (named accessors), the decision problem in `JugglingTask`
([thesis] 5.3: reward 1 per control step while both balls are at least 0.6 m above the floor,
termination when one falls below), timing in `control.Environment` (500 Hz control, 10 s limit).

The action of one control step is the controller's reference: 8 numbers, q_ref (4 joints, rad)
and qd_ref (rad/s). `reference_actions(theta)` turns a 21-vector into that action sequence, so
stepping this environment with it is the episodic rollout of theta, one Python call per step.
"""

from __future__ import annotations

import collections
import copy

import numpy as np
from dm_control import mujoco as dm_mujoco
from dm_control.rl import control
from dm_control.suite import base
from dm_env import specs

from envs.config import ModelConfig, TaskConfig
from envs.model import BALL_NAMES, FUNNEL_SITE, JOINT_NAMES, Indices, build_model
from envs.policy import PolicyConfig, control_sequence
from envs.physics_loop import STATE_SPEC, MetricAccumulator, dropped, initial_state, juggling_reward, noise_seed

import mujoco

# [ours] bound on the velocity reference of an action: above every spline of a valid theta
# (max |qd_ref| is 1.5 |dq| / h; 5.6 rad over 10 ms would be 840 rad/s — the action spec is a
# sanity bound for RL agents, not a safety limit; the hardware adapter has those)
QD_REF_BOUND = 50.0


class Physics(dm_mujoco.Physics):
    """MuJoCo physics of the juggling WAM with the quantities the task cares about."""

    _ix: Indices | None = None

    @property
    def ix(self) -> Indices:
        if self._ix is None:
            self._ix = Indices(self.model.ptr)
        return self._ix

    def arm_qpos(self) -> np.ndarray:
        return self.data.qpos[self.ix.arm_qpos].copy()

    def arm_qvel(self) -> np.ndarray:
        return self.data.qvel[self.ix.arm_qvel].copy()

    def ball_positions(self) -> np.ndarray:
        """[2, 3] world positions of the ball centres (from qpos: current after every step)."""
        return np.stack([self.data.qpos[a:a + 3] for a in self.ix.ball_qpos]).copy()

    def ball_velocities(self) -> np.ndarray:
        return np.stack([self.data.qvel[a:a + 3] for a in self.ix.ball_qvel]).copy()

    def ball_heights(self) -> np.ndarray:
        """[2] heights of the ball centres above the floor (m)."""
        return self.ball_positions()[:, 2]

    def funnel_pose(self) -> tuple[np.ndarray, np.ndarray]:
        """Position and rotation matrix [3, 3] of the funnel's ball site (its axis is column 2)."""
        site = self.named.data.site_xpos[FUNNEL_SITE].copy()
        return site, self.named.data.site_xmat[FUNNEL_SITE].reshape(3, 3).copy()

    def ball_to_funnel_distance(self) -> np.ndarray:
        """[2] distance of each ball centre from the funnel's resting spot (m)."""
        site, _ = self.funnel_pose()
        return np.linalg.norm(self.ball_positions() - site, axis=1)

    def joint_torques(self) -> np.ndarray:
        """Applied actuator torques (after the joint-level clip) of the last step."""
        return np.array([self.named.data.sensordata[f"tau_{n}"][0] for n in JOINT_NAMES])


class JugglingTask(base.Task):
    """Keep both balls above the threshold ([thesis] 5.3); episode metrics as in envs.simulate."""

    def __init__(self, model_cfg: ModelConfig, task_cfg: TaskConfig, policy_cfg: PolicyConfig,
                 random=None):
        super().__init__(random=random)
        self.model_cfg, self.task_cfg, self.policy_cfg = model_cfg, task_cfg, policy_cfg
        self.episode_seed: int | None = None  # set before reset() to reproduce a noisy set-up
        self._metrics: MetricAccumulator | None = None
        self._pos_row: np.ndarray | None = None
        self._failed = False

    def action_spec(self, physics: Physics) -> specs.BoundedArray:
        lo = [r[0] for r in self.model_cfg.arm.joint_range] + [-QD_REF_BOUND] * 4
        hi = [r[1] for r in self.model_cfg.arm.joint_range] + [QD_REF_BOUND] * 4
        return specs.BoundedArray((8,), np.float64, np.array(lo), np.array(hi), name="q_ref_qd_ref")

    def initialize_episode(self, physics: Physics) -> None:
        seed = self.episode_seed
        if seed is None and not self.task_cfg.noise.is_zero:
            seed = int(self.random.randint(2**31 - 1))
        state = initial_state(physics.model.ptr, physics.data.ptr, self.model_cfg, self.task_cfg,
                              self.policy_cfg, noise_seed(self.task_cfg, seed))
        mujoco.mj_setState(physics.model.ptr, physics.data.ptr, state, STATE_SPEC)
        self._metrics = MetricAccumulator(1, physics.ix, self.model_cfg, self.task_cfg)
        self._failed = False

    def before_step(self, action, physics: Physics) -> None:
        physics.set_control(np.asarray(action, dtype=np.float64))
        # position-stage sensors now describe t_k, as mj_step sees them
        self._pos_row = physics.data.sensordata.copy()

    def after_step(self, physics: Physics) -> None:
        row = physics.data.sensordata.copy()  # acceleration-stage sensors of t_k
        ix = physics.ix
        # dm_control's step ends with mj_step1, so position- and velocity-stage sensors now
        # describe t_(k+1): take those of t_k, as mujoco.rollout records them
        for s in (*ix.s_ball_rel, ix.s_funnel_vel):
            row[s] = self._pos_row[s]
        self._metrics.update(np.array([0]), row[None, None, :], np.array([[True]]))
        self._failed = bool(dropped(physics.ball_heights(), self.task_cfg.reward_threshold))

    def get_observation(self, physics: Physics) -> collections.OrderedDict:
        obs = collections.OrderedDict()
        obs["arm_qpos"] = physics.arm_qpos()
        obs["arm_qvel"] = physics.arm_qvel()
        obs["ball_pos"] = physics.ball_positions().ravel()
        obs["ball_vel"] = physics.ball_velocities().ravel()
        obs["time"] = np.array([physics.data.time])
        return obs

    def get_reward(self, physics: Physics) -> float:
        return float(juggling_reward(physics.ball_heights(), self.task_cfg.reward_threshold))

    def get_termination(self, physics: Physics):
        return 0.0 if self._failed else None

    def episode_metrics(self) -> dict[str, float]:
        """Catches, peak acceleration (g), fraction at a torque limit, so far in this episode."""
        r = self._metrics.result()
        return {k: float(v[0]) for k, v in r.items()}


def load(model_cfg: ModelConfig | None = None, task_cfg: TaskConfig | None = None,
         policy_cfg: PolicyConfig | None = None, random=None,
         environment_kwargs: dict | None = None) -> control.Environment:
    """The juggling environment, dm_control suite style (one control step = one physics step)."""
    model_cfg = model_cfg or ModelConfig()
    task_cfg = task_cfg or TaskConfig()
    # from the compiled model, not the MJCF: build_model loads the torque-hold plugin and sets
    # the gains it reads (a copy, since build_model's models are shared)
    physics = Physics.from_model(dm_mujoco.wrapper.MjModel(copy.copy(build_model(model_cfg))))
    task = JugglingTask(model_cfg, task_cfg, policy_cfg or PolicyConfig(), random=random)
    dt = float(physics.model.opt.timestep)
    return control.Environment(physics, task, time_limit=task_cfg.time_limit, control_timestep=dt,
                               **(environment_kwargs or {}))


def reference_actions(theta, duration: float, model_cfg: ModelConfig | None = None,
                      policy_cfg: PolicyConfig | None = None) -> np.ndarray:
    """The action sequence [n_steps, 8] that executes theta's spline for `duration` s."""
    model_cfg = model_cfg or ModelConfig()
    dt = float(build_model(model_cfg).opt.timestep)
    ctrl, _ = control_sequence(theta, int(round(duration / dt)), dt, policy_cfg or PolicyConfig(),
                               substeps=model_cfg.physics.substeps)
    return ctrl


__all__ = ["Physics", "JugglingTask", "load", "reference_actions", "BALL_NAMES"]
