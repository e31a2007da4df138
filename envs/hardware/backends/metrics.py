"""The env's metrics of a rollout on the robot, from what was measured (WamBackend)."""

from __future__ import annotations

import mujoco
import numpy as np

from envs.config import ModelConfig, TaskConfig
from envs.hardware.tracking import Track
from envs.model import Indices
from envs.physics_loop import count_catches, initial_in_funnel


def metrics_from_logs(logs: dict, track: Track, model, ix: Indices, data, model_cfg: ModelConfig,
                      task_cfg: TaskConfig) -> dict:
    """The env's metrics from measurements: funnel acceleration from the forward kinematics of
    the measured q (second differences), torque-limit fraction from tau, catches from the ball
    tracks relative to the funnel (the simulator's hysteresis, envs.config.TaskConfig)."""
    q, tau, t = logs["q"], logs["tau"], logs["t"]
    n = q.shape[0]
    funnel = np.zeros((n, 3))
    for k in range(n):
        data.qpos[ix.arm_qpos] = q[k]
        mujoco.mj_kinematics(model, data)
        funnel[k] = data.site_xpos[ix.funnel_site]
    dt = float(np.median(np.diff(t))) if n > 1 else float(model.opt.timestep)
    g = abs(model_cfg.physics.gravity)
    acc = np.zeros(1) if n < 3 else np.linalg.norm(np.diff(funnel, 2, axis=0), axis=1) / dt**2 / g
    lim = np.asarray(model_cfg.controller.torque_limit)
    at_lim = (np.abs(tau) >= lim * (1 - 1e-9)).any(axis=1) if n else np.zeros(0, bool)
    catches = 0
    if n and track.t.size:
        idx = np.clip(np.searchsorted(t, track.t), 0, n - 1)
        # the simulator's catch counter over the mocap frames (untracked frames change nothing)
        dist = np.linalg.norm(track.pos - funnel[idx][:, None, :], axis=2).T  # [balls, frames]
        caught, _ = count_catches(dist, track.valid.T, initial_in_funnel(1)[0],
                                  task_cfg.catch_distance, task_cfg.catch_leave_distance)
        catches = int(caught.sum())
    return {"catches": int(catches), "peak_acc_g": float(acc.max()),
            "torque_limit_fraction": float(at_lim.mean()) if n else 0.0}
