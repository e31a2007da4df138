"""The episodic env: TorchRL specs, Gymnasium, determinism across threads, bad batches, equality with stepping."""

import gymnasium as gym
import numpy as np
import pytest
import torch
from gymnasium.utils.env_checker import check_env
from tensordict import TensorDict
from torchrl.envs.libs.dm_control import DMControlWrapper
from torchrl.envs.utils import check_env_specs, step_mdp

import envs  # noqa: F401  (registers the Gymnasium ids)
from envs import JugglingEpisodicEnv
from envs.config import task_config
from envs.juggling import load, reference_actions
from envs.policies import expert_init, hand_tuned
from envs.policy import PolicyParameterError


def _batch(n, seed=0, scale=0.003):
    rng = np.random.default_rng(seed)
    return torch.as_tensor(hand_tuned().numpy()[None] + scale * rng.standard_normal((n, 21)))


def test_check_env_specs_and_keys():
    env = JugglingEpisodicEnv(population=3, time_limit=0.5, num_threads=1)
    check_env_specs(env)
    td = env.reset()
    td["action"] = _batch(3)
    out = env.step(td)["next"]
    for k in ("reward", "duration", "catches", "peak_acc_g", "torque_limit_fraction", "clips", "seed"):
        assert out[k].shape == (3, 1), k
    assert out["reward"].dtype == torch.float64 and out["seed"].dtype == torch.int64
    assert out["done"].all() and out["terminated"].all()
    torch.testing.assert_close(out["reward"], out["duration"])
    assert (out["reward"] <= 0.5).all()


def test_gymnasium_env_checker_and_make():
    env = gym.make("JugglingEpisodic-v0", time_limit=0.3, noise="default")
    check_env(env.unwrapped, skip_render_check=True)
    obs, _ = env.reset(seed=4)
    obs, reward, terminated, truncated, info = env.step(hand_tuned().numpy())
    assert terminated and not truncated and reward == pytest.approx(0.3) and info["seed"] == 4
    assert env.action_space.shape == (21,)


def test_same_seed_identical_with_one_and_two_threads():
    a = JugglingEpisodicEnv(population=6, noise="default", time_limit=3.0, num_threads=1)
    b = JugglingEpisodicEnv(population=6, noise="default", time_limit=3.0, num_threads=2)
    theta = _batch(6, seed=1)
    outs = []
    for env in (a, b):
        env.set_seed(123)
        td = env.reset()
        td["action"] = theta
        outs.append(env.step(td)["next"])
    for k in ("duration", "catches", "peak_acc_g", "torque_limit_fraction", "seed"):
        assert torch.equal(outs[0][k], outs[1][k]), k
    assert outs[0]["seed"][:, 0].tolist() == list(range(123, 129))
    assert len(set(outs[0]["duration"][:, 0].tolist())) > 1  # noise makes rollouts differ


def test_bad_theta_in_a_batch_is_rejected_before_simulation_and_env_survives():
    env = JugglingEpisodicEnv(population=4, time_limit=0.3, num_threads=2)
    env.set_seed(0)
    theta = _batch(4)
    theta[1, 5] = float("nan")
    td = env.reset()
    td["action"] = theta
    with pytest.raises(PolicyParameterError, match=r"batch element 1: parameter 5 'stroke_q2_j3'.*allowed range"):
        env.step(td)
    theta = _batch(4)
    theta[2, 10] = 0.9  # stroke t2 beyond its range
    td["action"] = theta
    with pytest.raises(PolicyParameterError, match=r"batch element 2: parameter 10 'stroke_t2'.*\[0.29, 0.52\]"):
        env.step(td)
    assert env._next_seed == 0  # nothing was simulated, no seed consumed
    td["action"] = _batch(4)
    out = env.step(td)["next"]
    assert torch.isfinite(out["reward"]).all() and out["seed"][0, 0] == 0


def test_duration_equals_dm_control_task_stepped_through_torchrl():
    theta = expert_init().numpy()
    dm = load(task_cfg=task_config(noise="default", time_limit=3.0))  # one env, episode after episode
    for seed in (7, 11):
        env = JugglingEpisodicEnv(population=1, noise="default", time_limit=3.0, num_threads=1)
        env.set_seed(seed)
        td = env.reset()
        td["action"] = torch.as_tensor(theta)[None]
        out = env.step(td)["next"]
        dm.task.episode_seed = seed
        wrapped = DMControlWrapper(dm)
        acts = torch.as_tensor(reference_actions(theta, 3.0), dtype=wrapped.action_spec.dtype)
        t = wrapped.reset()
        total, steps = 0.0, 0
        for a in acts:
            t["action"] = a
            t = wrapped.step(t)
            total += float(t["next", "reward"])
            steps += 1
            if bool(t["next", "done"]):
                break
            t = step_mdp(t)
        assert total * env.sim.dt == pytest.approx(float(out["duration"]), abs=1e-12)  # reward per physics step
        m = dm.task.episode_metrics()
        assert m["catches"] == float(out["catches"])
        assert m["peak_acc_g"] == pytest.approx(float(out["peak_acc_g"]), rel=1e-12)


def test_thesis_evaluation_in_one_call_and_config_arguments():
    env = JugglingEpisodicEnv(population=1, noise="default", time_limit=120.0, reward_threshold=0.6, num_threads=2)
    m = env.evaluate(hand_tuned(), rollouts=4, seed=0, duration=2.0)
    assert m["duration"].shape == (4,) and (m["duration"] <= 2.0).all() and (m["duration"] > 0.5).all()
    assert m["seeds"].tolist() == [0, 1, 2, 3]
    with pytest.raises(ValueError, match="population"):
        JugglingEpisodicEnv(population=0)
    with pytest.raises(ValueError, match="num_threads"):
        JugglingEpisodicEnv(population=1, num_threads=0)
    high = JugglingEpisodicEnv(population=1, noise="none", time_limit=2.0, reward_threshold=1.2)
    low = JugglingEpisodicEnv(population=1, noise="none", time_limit=2.0)
    assert high.evaluate(hand_tuned(), 1)["duration"][0] < low.evaluate(hand_tuned(), 1)["duration"][0]


def test_early_drops_cost_less_than_full_length():
    """A batch whose rollouts drop early simulates only up to the drops (plus one chunk)."""
    env = JugglingEpisodicEnv(population=4, noise="default", time_limit=10.0, num_threads=1)
    res = env.sim.rollout(np.tile(expert_init().numpy(), (4, 1)), seeds=[0, 1, 2, 3])
    assert res.duration.max() < 3.0
    chunk = env.sim.chunk_steps
    assert ((res.simulated_steps - res.steps) < chunk).all()  # at most one chunk past the drop
    assert res.simulated_steps.max() * env.sim.dt < 5.0  # never the full 10 s


def test_theta_is_validated_once_on_its_way_to_the_simulator(monkeypatch):
    """A step checks each row once, an evaluation its one vector once (envs.simulate.Simulator)."""
    import envs.policy
    import envs.simulate

    calls = []
    real = envs.policy.validate

    def counting(theta, cfg=envs.policy.PolicyConfig(), index=None):
        calls.append(index)
        return real(theta, cfg, index)

    monkeypatch.setattr(envs.policy, "validate", counting)
    monkeypatch.setattr(envs.simulate, "validate", counting)
    env = JugglingEpisodicEnv(population=3, time_limit=0.1, num_threads=1)
    try:
        td = env.reset()
        td["action"] = _batch(3)
        env.step(td)
        assert calls == [0, 1, 2]
        calls.clear()
        env.evaluate(hand_tuned(), rollouts=4, seed=0)
        assert calls == [None]
    finally:
        env.close()


def test_the_trainers_clip_and_seed_through_the_env_alone():
    """benchmark/trainers.py and ppo_trainer.py take the box from the env's action spec and seed
    the env through set_seed: no import of envs.policy's bounds, no write to an env's counter."""
    import ast
    from pathlib import Path

    root = Path(__file__).resolve().parents[1] / "benchmark"
    for name in ("trainers.py", "ppo_trainer.py"):
        tree = ast.parse((root / name).read_text())
        imported = {a.name for n in ast.walk(tree) if isinstance(n, ast.ImportFrom) for a in n.names}
        assert not imported & {"LOWER", "UPPER", "box", "validate", "validate_batch"}, (name, imported)
        written = {t.attr for n in ast.walk(tree) if isinstance(n, (ast.Assign, ast.AugAssign))
                   for t in (n.targets if isinstance(n, ast.Assign) else [n.target]) if isinstance(t, ast.Attribute)}
        assert not written & {"next_seed", "_next_seed"}, (name, written)
