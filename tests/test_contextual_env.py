"""The contextual episodic env (envs.contextual): its context is the set-up draw plus the measurement
noise, and its rollouts are the plain env's bit for bit."""

from __future__ import annotations

import gymnasium as gym
import mujoco
import numpy as np
import pytest
import torch
from tensordict import TensorDict

from envs import JugglingEpisodicEnv
from envs.contextual import (CONTEXT_DIM, ContextNoiseConfig, JugglingContextualEpisodicEnv, context_scale,
                             measured_context, measurement_draws, resolve_context_noise, setup_release)
from envs.model import Indices
from envs.physics_loop import STATE_SPEC, setup_draws
from envs.policies import expert_init

N = 4
KW = dict(time_limit=1.5, num_threads=1)


def thetas(n: int = N, seed: int = 0) -> torch.Tensor:
    g = torch.Generator().manual_seed(seed)
    return expert_init() + 0.005 * torch.randn(n, 21, generator=g, dtype=torch.float64)


@pytest.fixture(scope="module")
def envs_pair():
    plain = JugglingEpisodicEnv(N, seed=100, **KW)
    ctx = JugglingContextualEpisodicEnv(N, seed=100, **KW)
    yield plain, ctx
    plain.close()
    ctx.close()


def test_context_is_the_setup_draw_plus_the_measurement_noise(envs_pair):
    _, env = envs_pair
    task, noise = env.task_cfg, env.task_cfg.noise
    meas = ContextNoiseConfig()
    seeds = [3, 17, 123456]
    got = env.contexts(seeds)
    for row, s in zip(got, seeds):
        z = setup_draws(s)  # by hand: the release of initial_state, then the measurement's own stream
        rel = task.release
        pos = np.array([rel.x, rel.y, rel.height]) + z["release_pos"] * noise.release_pos_std
        vel = np.asarray(rel.velocity) + z["release_vel"] * noise.release_vel_std
        t = rel.time + z["release_time"][0] * noise.release_time_std
        m = np.random.default_rng(np.random.SeedSequence(s, spawn_key=(1,))).standard_normal(7)
        expected = np.concatenate([pos, vel, [t]]) + m * np.array([meas.release_pos_std] * 3
                                                                 + [meas.release_vel_std] * 3 + [meas.release_time_std])
        np.testing.assert_array_equal(row, expected)
    assert got.shape == (3, CONTEXT_DIM) and not np.array_equal(got[0], got[1])
    # the measurement noise is there, of its size: contexts minus the exact release, over many seeds
    many = list(range(2000))
    err = env.contexts(many) - np.stack([setup_release(task, s) for s in many])
    np.testing.assert_allclose(err.std(axis=0), meas.stds, rtol=0.1)


def test_exact_context_is_the_release_the_simulator_starts_from(envs_pair):
    # the ball-2 state initial_state builds at t = 0 is the ballistic continuation of the context
    _, env = envs_pair
    sim = env.sim
    ix = Indices(sim.model)
    data = mujoco.MjData(sim.model)
    g = np.array([0.0, 0.0, sim.model_cfg.physics.gravity])
    for s in (5, 6):
        c = measured_context(env.task_cfg, resolve_context_noise("none"), s)
        np.testing.assert_array_equal(c, setup_release(env.task_cfg, s))
        mujoco.mj_setState(sim.model, data, sim.initial_state(s), STATE_SPEC)
        p, v, t_fall = c[:3], c[3:6], -c[6]
        b2, v2 = ix.ball_qpos[1], ix.ball_qvel[1]
        np.testing.assert_allclose(data.qpos[b2:b2 + 3], p + v * t_fall + 0.5 * g * t_fall**2, rtol=0, atol=1e-12)
        np.testing.assert_allclose(data.qvel[v2:v2 + 3], v + g * t_fall, rtol=0, atol=1e-12)


def test_reset_reports_the_next_batch_and_the_rollouts_are_the_plain_envs_bit_for_bit(envs_pair):
    plain, env = envs_pair
    for e in (plain, env):
        e.set_seed(40)
    td = env.reset()
    np.testing.assert_array_equal(td["context"].numpy(), env.contexts(range(40, 40 + N)))
    action = thetas()
    a = plain.step(TensorDict({"action": action.clone()}, batch_size=[N]))["next"]
    b = env.step(TensorDict({"action": action.clone()}, batch_size=[N]))["next"]
    assert "context" not in a.keys() and "context" not in plain.observation_spec.keys()
    for key in a.keys():  # every key of the plain env: the same bits
        assert torch.equal(a[key], b[key]), key
    assert len({float(x) for x in a["duration"].flatten()}) > 1  # rollouts that differ
    np.testing.assert_array_equal(b["context"].numpy(), td["context"].numpy())  # the contexts they ran with
    assert env.reset()["context"].shape == (N, CONTEXT_DIM)
    np.testing.assert_array_equal(env.reset()["context"].numpy(), env.contexts(range(40 + N, 40 + 2 * N)))


def test_evaluate_takes_one_theta_per_rollout(envs_pair):
    plain, env = envs_pair
    one = thetas(1)[0]
    ref = plain.evaluate(one, 3, seed=7)
    same = env.evaluate(one, 3, seed=7)
    np.testing.assert_array_equal(same["duration"], ref["duration"])
    np.testing.assert_array_equal(same["context"], env.contexts([7, 8, 9]))
    per = thetas(3, seed=1)
    out = env.evaluate(per, 3, seed=7)
    direct = env.sim.rollout(per.numpy(), seeds=[7, 8, 9])
    np.testing.assert_array_equal(out["duration"], direct.duration)
    with pytest.raises(ValueError, match=r"theta must be \[21\] or \[rollouts=3, 21\]"):
        env.evaluate(thetas(2), 3, seed=7)


def test_model_noise_context_reports_the_drawn_release_height():
    env = JugglingContextualEpisodicEnv(2, model_noise="small", context_noise="none", **KW)
    try:
        for s in (11, 12):
            d = env.sim.draw_model(s)
            dz = setup_draws(s)["release_pos"][2] * env.task_cfg.noise.release_pos_std
            assert env.contexts([s])[0, 2] == d["task.release.height"] + dz
            assert env.contexts([s], nominal_model=True)[0, 2] == env.task_cfg.release.height + dz
    finally:
        env.close()


def test_gymnasium_variant_has_its_own_id_and_the_plain_ids_rollouts():
    plain = gym.make("envs:JugglingEpisodic-v1", **KW)
    env = gym.make("envs:JugglingContextualEpisodic-v1", context_noise={"release_vel_std": 0.02}, **KW)
    try:
        assert env.observation_space.shape == (CONTEXT_DIM,)
        obs, _ = env.reset(seed=21)
        plain.reset(seed=21)
        meas = ContextNoiseConfig(release_vel_std=0.02)
        np.testing.assert_array_equal(obs, measured_context(env.unwrapped.sim.task_cfg, meas, 21))
        theta = thetas(1)[0].numpy()
        m_plain, r_plain, *_ = plain.step(theta)
        ran, r, terminated, truncated, info = env.step(theta)
        assert r == r_plain and info["duration"] == r and info["seed"] == 21 and terminated and not truncated
        np.testing.assert_array_equal(ran, obs)
        np.testing.assert_array_equal(env.reset()[0], measured_context(env.unwrapped.sim.task_cfg, meas, 22))
    finally:
        plain.close()
        env.close()


@pytest.mark.parametrize("spec,message", [
    ({"release_vel_std": -0.1}, r"context_noise.release_vel_std must be a finite float >= 0 \(got -0.1\)"),
    ({"release_pos_std": float("nan")}, r"context_noise.release_pos_std must be a finite float >= 0"),
    ({"release_vel": 0.1}, r"unknown context_noise key\(s\) \['release_vel'\]; allowed: \['release_pos_std'"),
    ("loud", r"context_noise must be 'default', 'none', a dict of"),
])
def test_bad_measurement_noise_names_the_field(spec, message):
    with pytest.raises(ValueError, match=message):
        resolve_context_noise(spec)


def test_context_scale_combines_setup_and_measurement_spreads(envs_pair):
    _, env = envs_pair
    n = env.task_cfg.noise
    s = context_scale(env.task_cfg, ContextNoiseConfig())
    assert s[3] == pytest.approx(np.hypot(n.release_vel_std, 0.005))
    assert np.all(context_scale(env.task_cfg.__class__(noise=type(n)(0.0, 0.0, 0.0, 0.0)),
                                ContextNoiseConfig(0.0, 0.0, 0.0)) == 1.0)  # nothing varies: unit scale
    assert measurement_draws(3).shape == (CONTEXT_DIM,)
