"""The step-based env: specs, Gymnasium checker, zero residual == episodic rollout, resets, bad actions."""

from __future__ import annotations

import warnings

import gymnasium as gym
import numpy as np
import pytest
import torch
from torchrl.envs.utils import check_env_specs

import envs  # noqa: F401  (registers Juggling-v0)
from envs.episodic import JugglingEpisodicEnv
from envs.policies import expert_init, hand_tuned
from envs.stepwise import OBS_DIM, JugglingStepEnv, StepActionError


def run_until_done(env: JugglingStepEnv, action_fn=None) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Step every sub-env until its first episode ends (restarting finished ones, whose new
    episodes are ignored). Returns (duration obs, return, control steps) of the first episodes."""
    b = env.batch_size[0]
    td = env.reset()
    first_seeds = td["seed"][:, 0].clone()
    ended = np.zeros(b, dtype=bool)
    duration, ret, steps = np.zeros(b), np.zeros(b), np.zeros(b, dtype=np.int64)
    for k in range(env.max_steps):
        td["action"] = torch.zeros(b, 4) if action_fn is None else action_fn(k)
        out = env.step(td)
        nxt = out["next"]
        live = ~ended
        ret[live] += nxt["reward"][live, 0].double().numpy()
        steps[live] += 1
        done = nxt["done"][:, 0].numpy()
        newly = done & live
        duration[newly] = nxt["duration"][newly, 0].numpy()
        ended |= done
        if ended.all():
            break
        td = env.reset(nxt.clone().set("_reset", nxt["done"].clone())) if done.any() else nxt
    assert ended.all()
    return duration, ret, steps, first_seeds


@pytest.mark.parametrize("mode", ["residual", "absolute"])
def test_specs(mode):
    env = JugglingStepEnv(3, mode=mode, time_limit=0.2, num_threads=1)
    check_env_specs(env)
    td = env.reset()
    assert td["observation"].shape == (3, OBS_DIM) and td["observation"].dtype == torch.float32
    env.close()


def test_gymnasium_env_checker():
    from gymnasium.utils.env_checker import check_env

    env = gym.make("Juggling-v0", time_limit=1.0)
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # the checker's warnings count as failures here
        check_env(env.unwrapped)
    obs, info = env.reset(seed=7)
    assert env.observation_space.contains(obs) and info["seed"] == 7
    total, terminated, truncated = 0.0, False, False
    while not (terminated or truncated):
        obs, r, terminated, truncated, info = env.step(np.zeros(4, dtype=np.float32))
        total += r
    assert total == pytest.approx(info["duration"], abs=1e-9)
    env.close()


@pytest.mark.parametrize("policy", ["hand_tuned", "expert_init"])
def test_zero_residual_reproduces_the_episodic_rollout(policy):
    """Same theta, same seeds: the same juggling durations, exactly; the return is the duration."""
    b, seed = 4, 1234
    env = JugglingStepEnv(b, reference=policy, noise="default", seed=seed, num_threads=2)
    duration, ret, steps, seeds = run_until_done(env)
    assert seeds.tolist() == list(range(seed, seed + b))
    theta = (hand_tuned() if policy == "hand_tuned" else expert_init()).expand(b, 21).clone()
    epi = JugglingEpisodicEnv(b, noise="default", seed=seed)
    ref = epi.step(epi.reset().set("action", theta))["next", "duration"][:, 0].numpy()
    np.testing.assert_array_equal(duration, ref)
    np.testing.assert_allclose(ret, ref, atol=1e-5)  # float32 rewards of 1/control_hz
    # an episode lasts until the control step in which the drop happened (or the time limit)
    np.testing.assert_array_equal(steps, np.minimum(np.floor(ref * 50 + 1e-9).astype(int) + 1, 500))
    env.close()
    epi.close()


def test_a_residual_changes_the_rollout_and_stays_bounded():
    env = JugglingStepEnv(2, reference="hand_tuned", noise="none", time_limit=0.4, num_threads=1)
    env.reset()
    core = env.core
    td = env.reset()
    td["action"] = torch.tensor([[1.0, -1.0, 0.5, 0.0], [0.0, 0.0, 0.0, 0.0]])
    env.step(td)
    q = core._ctrl[:, :, :4]
    n = core.nstep  # physics steps of one 20 ms control step
    np.testing.assert_allclose(q[1], core.ref_q[:n], atol=0)
    np.testing.assert_allclose(q[0] - core.ref_q[:n], np.tile([0.05, -0.05, 0.025, 0.0], (n, 1)), atol=1e-12)
    np.testing.assert_array_equal(core._ctrl[:, :, 4:], np.stack([core.ref_qd[:n]] * 2))
    env.close()


def test_absolute_actions_span_the_joint_limits_minus_the_margin():
    env = JugglingStepEnv(2, mode="absolute", noise="none", time_limit=0.2, num_threads=1)
    td = env.reset()
    td["action"] = torch.tensor([[1.0, 1.0, 1.0, 1.0], [-1.0, -1.0, -1.0, -1.0]])
    env.step(td)
    lim = np.array([(-2.6, 2.6), (-1.985, 1.985), (-2.8, 2.8), (-0.9, 3.14159)])
    np.testing.assert_allclose(env.core._ctrl[0, 0, :4], lim[:, 1] - 0.05)
    np.testing.assert_allclose(env.core._ctrl[1, 0, :4], lim[:, 0] + 0.05)
    assert (env.core._ctrl[:, :, 4:] == 0).all()
    env.close()


def test_partial_reset_restarts_only_the_marked_envs_with_the_next_seeds():
    env = JugglingStepEnv(3, noise="default", seed=50, time_limit=1.0, num_threads=1)
    td = env.reset()
    assert td["seed"][:, 0].tolist() == [50, 51, 52]
    for _ in range(3):
        td["action"] = torch.zeros(3, 4)
        td = env.step(td)["next"]
    t_before = td["observation"][:, 20].clone()
    assert (t_before > 0).all()
    td.set("_reset", torch.tensor([[False], [True], [False]]))
    out = env.reset(td)
    assert out["seed"][:, 0].tolist() == [50, 53, 52]
    assert out["observation"][1, 20] == 0 and out["duration"][1, 0] == 0
    torch.testing.assert_close(out["observation"][[0, 2]], td["observation"][[0, 2]])
    # the episodic env's initial state for seed 53
    epi_state = env.core.sim.initial_state(53)
    np.testing.assert_array_equal(env.core.states[1], epi_state)
    env.close()


def test_truncated_at_the_time_limit_terminated_on_a_drop():
    env = JugglingStepEnv(1, reference="hand_tuned", noise="none", time_limit=0.6, num_threads=1)
    td = env.reset()
    for k in range(30):
        td["action"] = torch.zeros(1, 4)
        out = env.step(td)
        td = out["next"]
        assert bool(td["done"]) == (k == 29)
    assert bool(td["truncated"]) and not bool(td["terminated"])
    assert td["duration"].item() == pytest.approx(0.6)
    with pytest.raises(RuntimeError, match="reset it before stepping"):
        env.step(td.set("action", torch.zeros(1, 4)))
    # absolute zero action: the arm swings to mid-range, the balls fall: terminated
    env = JugglingStepEnv(1, mode="absolute", noise="none", num_threads=1)
    duration, ret, steps, _ = run_until_done(env)
    assert 0 < duration[0] < 2.0 and ret[0] == pytest.approx(duration[0], abs=1e-5)


@pytest.mark.parametrize("bad,message", [
    (float("nan"), r"batch element 2, joint J1 is nan; allowed range \[-1, 1\]"),
    (1.5, r"batch element 2, joint J1 is 1.5; allowed range \[-1, 1\]"),
    (-1.01, r"batch element 2, joint J1 is -1.01"),
])
def test_bad_actions_name_the_batch_index_and_joint(bad, message):
    env = JugglingStepEnv(3, time_limit=0.2, num_threads=1)
    td = env.reset()
    a = torch.zeros(3, 4, dtype=torch.float64)
    a[2, 1] = bad
    td["action"] = a
    with pytest.raises(StepActionError, match=message):
        env.step(td)
    gym_env = gym.make("Juggling-v0", time_limit=0.2)
    gym_env.reset(seed=0)
    with pytest.raises(StepActionError, match=r"batch element 0, joint J3"):
        gym_env.step(np.array([0, 0, 0, bad], dtype=np.float32))
    env.close()


@pytest.mark.parametrize("kwargs,message", [
    ({"control_hz": 30}, "control_hz must be a positive integer that divides"),
    ({"control_hz": 50, "time_limit": 0.51}, "time_limit must be a multiple of the control period"),
    ({"mode": "torque"}, "mode must be one of"),
    ({"reference": "nope"}, "reference must be one of"),
    ({"residual_scale": 0.0}, r"residual_scale must be in \(0, 1\]"),
    ({"batch_size": 0}, "batch_size must be an integer >= 1"),
])
def test_bad_config_fails_with_a_clear_message(kwargs, message):
    kwargs = {"batch_size": 2, **kwargs}
    with pytest.raises(ValueError, match=message):
        JugglingStepEnv(**kwargs)


def test_seed_sequence_continues_across_resets_and_set_seed():
    env = JugglingStepEnv(2, noise="default", seed=10, time_limit=0.2, num_threads=1)
    assert env.reset()["seed"][:, 0].tolist() == [10, 11]
    assert env.reset()["seed"][:, 0].tolist() == [12, 13]
    env.set_seed(100)
    td = env.reset()
    assert td["seed"][:, 0].tolist() == [100, 101]
    td.set("_reset", torch.tensor([[True], [False]]))  # TorchRL keeps the others' entries from td
    assert env.reset(td)["seed"][:, 0].tolist() == [102, 101]
    assert env.core.seeds.tolist() == [102, 101]
    env.close()
