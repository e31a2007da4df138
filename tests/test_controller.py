"""The controller inside MuJoCo's step equals the thesis control law ([thesis] 5.1)."""

import mujoco
import numpy as np
import pytest

from envs.config import ModelConfig
from envs.model import Indices, build_model


def _gravity(model, data, q):
    """g(q): the joint torques of gravity at rest, from MuJoCo's recursive Newton-Euler."""
    d = mujoco.MjData(model)
    d.qpos[:] = data.qpos
    d.qvel[:] = 0.0
    mujoco.mj_forward(model, d)
    out = np.zeros(model.nv)
    mujoco.mj_rne(model, d, 0, out)  # bias c(q, 0) = gravity only
    return out


def test_model_timestep_and_friction_from_facts():
    cfg = ModelConfig()
    model = build_model(cfg)
    ix = Indices(model)
    # [thesis] 5.1: a 500 Hz controller; v1 steps the physics twice per 2 ms tick, v0 once
    assert model.opt.timestep * cfg.physics.substeps == pytest.approx(0.002)
    from envs.config import physics_configs

    assert build_model(physics_configs("v0")[0]).opt.timestep == pytest.approx(0.002)
    np.testing.assert_allclose(model.dof_frictionloss[ix.arm_qvel], cfg.arm.frictionloss)
    np.testing.assert_allclose(model.jnt_range[[model.joint(f"J{j}").id for j in range(4)]],
                               np.asarray(cfg.arm.joint_range))


def test_controller_equals_thesis_pd_gravity_law():
    """tau = clip(Kp (q_ref - q) + Kd (qd_ref - qd) + g(q), -limit, limit) on sampled states."""
    cfg = ModelConfig()
    model = build_model(cfg)
    ix = Indices(model)
    data = mujoco.MjData(model)
    kp = np.asarray(cfg.controller.kp)
    kd = np.asarray(cfg.controller.kd)
    lim = np.asarray(cfg.controller.torque_limit)
    lo, hi = np.asarray(cfg.arm.joint_range).T
    rng = np.random.default_rng(0)
    n_clipped, worst = 0, 0.0
    for k in range(300):
        mujoco.mj_resetData(model, data)
        q = rng.uniform(lo, hi)
        qd = rng.normal(0, 2.0, 4)
        scale = 0.02 if k % 2 else 0.5  # half the samples inside the limits, half saturating
        q_ref = np.clip(q + rng.normal(0, scale, 4), lo, hi)
        qd_ref = rng.normal(0, 2.0, 4) * (scale / 0.5)
        data.qpos[ix.arm_qpos] = q
        data.qvel[ix.arm_qvel] = qd
        data.ctrl[:4] = q_ref
        data.ctrl[4:] = qd_ref
        mujoco.mj_forward(model, data)
        g = _gravity(model, data, q)[ix.arm_qvel]
        raw = kp * (q_ref - q) + kd * (qd_ref - qd) + g
        expected = np.clip(raw, -lim, lim)
        got = data.qfrc_actuator[ix.arm_qvel]
        sensed = data.sensordata[ix.s_tau]
        rel = np.abs(got - expected) / np.maximum(np.abs(expected), 1e-3)
        worst = max(worst, float(rel.max()))
        np.testing.assert_allclose(sensed, got, rtol=0, atol=1e-12)
        n_clipped += int((np.abs(raw) > lim).any())
    assert worst < 1e-6, f"max relative error {worst:.3g}"
    assert 20 < n_clipped < 280, "the samples must exercise both the linear law and the torque limits"
