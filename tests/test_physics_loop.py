"""The one physics loop (envs.physics_loop): state layout, drop test, catch counter, cursor."""

import mujoco
import numpy as np
import pytest

from envs.config import ModelConfig, model_config, task_config
from envs.model import Indices, build_model
from envs.physics_loop import (STATE_SPEC, ChunkRunner, RolloutCursor, count_catches, dropped, first_drop,
                               initial_state, juggling_reward, noise_seed)
from envs.policies import hand_tuned
from envs.policy import PolicyConfig, control_sequence


def test_state_layout_names_the_same_numbers_as_mjdata():
    model = build_model(ModelConfig())
    ix = Indices(model)
    data = mujoco.MjData(model)
    rng = np.random.default_rng(0)
    data.qpos[:] = rng.standard_normal(model.nq)
    data.qvel[:] = rng.standard_normal(model.nv)
    data.time = 1.25
    state = np.empty(mujoco.mj_stateSize(model, STATE_SPEC))
    mujoco.mj_getState(model, data, state, STATE_SPEC)
    lay = ix.state
    assert state[lay.time] == 1.25
    np.testing.assert_array_equal(lay.arm_positions(state), data.qpos[ix.arm_qpos])
    np.testing.assert_array_equal(lay.arm_velocities(state), data.qvel[ix.arm_qvel])
    for b in range(2):
        a, v = ix.ball_qpos[b], ix.ball_qvel[b]
        np.testing.assert_array_equal(lay.ball_positions(state)[b], data.qpos[a:a + 3])
        np.testing.assert_array_equal(lay.ball_velocities(state)[b], data.qvel[v:v + 3])
        assert lay.ball_heights(state)[b] == data.qpos[a + 2]
    # batch dims pass through
    assert lay.ball_heights(np.stack([state, state])[None]).shape == (1, 2, 2)


def test_drop_test_and_reward_at_the_threshold():
    h = np.array([[0.7, 0.6], [0.59999, 0.9], [0.6, 0.6]])
    assert dropped(h, 0.6).tolist() == [False, True, False]
    assert juggling_reward(h, 0.6).tolist() == [1.0, 0.0, 1.0]
    seq = np.array([[[1, 1], [1, 1], [0.5, 1], [0.4, 1]], [[1, 1]] * 4])
    assert first_drop(seq, 0.6).tolist() == [2, -1]


def _catches_by_loop(dist, valid, state, catch, leave):
    caught = 0
    for d, ok in zip(dist, valid):
        if not ok:
            continue
        if d < catch and state == -1:
            caught, state = caught + 1, 1
        elif d > leave:
            state = -1
    return caught, state


@pytest.mark.parametrize("seed", range(5))
def test_catch_counter_equals_the_plain_loop(seed):
    rng = np.random.default_rng(seed)
    dist = rng.uniform(0.0, 0.2, size=(6, 40))
    valid = rng.random((6, 40)) > 0.2
    state0 = rng.choice([-1, 1], size=6)
    caught, state = count_catches(dist, valid, state0, 0.05, 0.12)
    for r in range(6):
        assert (caught[r], state[r]) == _catches_by_loop(dist[r], valid[r], state0[r], 0.05, 0.12)


def test_noise_seed():
    noisy, quiet = task_config(noise="default"), task_config(noise="none")
    assert noise_seed(noisy, 7) == 7 and noise_seed(noisy, None) is None and noise_seed(quiet, 7) is None


def test_a_cursor_in_chunks_equals_one_unbroken_rollout():
    """Any chunking of a rollout (warm start on) gives the states of one call over all steps."""
    cfg = model_config(physics={"warmstart": True})
    model, tc, pc = build_model(cfg), task_config(noise="default"), PolicyConfig()
    ix = Indices(model)
    s0 = initial_state(model, mujoco.MjData(model), cfg, tc, pc, 3, ix)
    n = 300
    ctrl, _ = control_sequence(hand_tuned().numpy(), n, model.opt.timestep, pc)
    runner = ChunkRunner(model, n)
    whole = RolloutCursor(s0, model.nv, n, tc.reward_threshold, ix.state)
    ref = whole.advance(runner, mujoco.MjData(model), ctrl[None]).states.copy()
    cur = RolloutCursor(s0, model.nv, n, tc.reward_threshold, ix.state)
    data = mujoco.MjData(model)
    parts = []
    for m in (7, 50, 1, 142, 100):
        parts.append(cur.advance(runner, data, ctrl[None, cur.start:cur.start + m]).states.copy())
    np.testing.assert_array_equal(np.concatenate(parts), ref)
    assert cur.start == n and not cur.going_on


def test_step_env_refuses_the_warm_start():
    from envs.stepwise import JugglingStepEnv

    with pytest.raises(ValueError, match="warmstart"):
        JugglingStepEnv(2, model_cfg=model_config(physics={"warmstart": True}))


def test_substeps_hold_the_reference_over_a_control_tick():
    """physics.substeps = 4 at 0.5 ms: the simulator equals a plain mj_step loop that sets the
    reference at each 2 ms control tick and holds it for 4 physics steps."""
    from envs.policy import reference, to_viapoints
    from envs.simulate import Simulator

    cfg = model_config(physics={"timestep": 0.0005, "substeps": 4},
                       ball={"solref": (0.004, 1.0)}, funnel={"solref": (0.004, 1.0)})
    tc = task_config(noise="default", time_limit=0.3)
    sim = Simulator(cfg, tc, num_threads=1, chunk_seconds=0.05)
    th = hand_tuned().numpy()
    res = sim.rollout(th[None], seeds=[4], record=True, early_stop=False)
    model = sim.model
    data = mujoco.MjData(model)
    mujoco.mj_setState(model, data, sim.initial_state(4), STATE_SPEC)
    vp = to_viapoints(th, sim.policy_cfg, warn=False)
    out = np.empty(sim.nstate)
    for k in range(res.state.shape[1]):
        if k % 4 == 0:
            q, qd = reference(vp, np.array([k * 0.0005]))
            data.ctrl[:4], data.ctrl[4:] = q[0], qd[0]
        mujoco.mj_step(model, data)
        mujoco.mj_getState(model, data, out, STATE_SPEC)
        np.testing.assert_array_equal(out, res.state[0, k])


@pytest.mark.parametrize("overrides, field", [
    ({"ball": {"mass": -0.05}}, "ball.mass"),
    ({"ball": {"radius": 0.0}}, "ball.radius"),
    ({"ball": {"solref": (0.0, 1.0)}}, "ball.solref[0]"),
    ({"funnel": {"solref": (0.0009, 1.0)}}, "funnel.solref[0]"),  # below 2 x the 0.5 ms step
    ({"ball": {"solref": (0.01, -1.0)}}, "ball.solref[1]"),
    ({"physics": {"substeps": 0}}, "physics.substeps"),
    ({"physics": {"integrator": "euler"}}, "physics.integrator"),
    ({"controller": {"torque_limit": (150.0, 125.0, 0.0, 60.0)}}, "controller.torque_limit[2]"),
    ({"funnel": {"friction": (1.0, -0.1, 0.0)}}, "funnel.friction[1]"),
])
def test_bad_physics_values_are_refused_naming_the_field(overrides, field):
    from envs.config import ModelConfigError

    with pytest.raises(ModelConfigError) as err:
        model_config(**overrides)
    assert str(err.value).startswith(field) and "allowed" in str(err.value)


def test_physics_v0_reproduces_the_committed_results_bit_for_bit():
    """results/evaluate/*.json were measured before physics versions existed: physics=v0 (and
    v0's hand_tuned) gives their per-rollout durations, catches and accelerations exactly (on
    the CPU kind that made them; up to v0's rounding-sensitive rollouts on another)."""
    import json
    from pathlib import Path

    from envs import JugglingEpisodicEnv
    from machine_rounding import machine_kind, pinned_rounding

    root = Path(__file__).resolve().parents[1] / "results" / "evaluate"
    for name, policy in (("hand_tuned_10s", "hand_tuned"), ("expert_init_10s", "expert_init")):
        ref = json.loads((root / f"{name}.json").read_text())
        from envs.policies import named

        theta = named(policy, "v0")
        assert theta.tolist() == ref["theta"]
        env = JugglingEpisodicEnv(1, physics="v0", noise="default", time_limit=10.0)
        assert env.physics == "v0"
        m = env.evaluate(theta, rollouts=ref["rollouts"], seed=ref["seed"], duration=10.0)
        env.close()
        got = {"durations": m["duration"].tolist(), "catches": m["catches"].astype(int).tolist(),
               "peak_acc_g": m["peak_acc_g"].tolist()}
        if pinned_rounding():  # the CPU kind that made them (tests/machine_rounding.py)
            assert got == {k: ref[k] for k in got}
            continue
        # another CPU kind: v0 (which juggles only at its tuned step) turns the last-bit rounding
        # into another outcome in a few rollouts (4 of hand_tuned's 30 on an AMD EPYC; v1: 0 of
        # 200, results/cross_machine_v1.json); the others keep duration and catches exactly
        same = [i for i, (a, b) in enumerate(zip(got["durations"], ref["durations"])) if a == b]
        assert len(same) >= 0.8 * len(ref["durations"]), (name, machine_kind(), len(same))
        assert [got["catches"][i] for i in same] == [ref["catches"][i] for i in same]
        assert abs(sum(got["durations"]) - sum(ref["durations"])) / len(ref["durations"]) < 0.5


def test_gymnasium_ids_name_the_physics_version():
    import gymnasium as gym

    for version in ("v0", "v1"):
        e = gym.make(f"envs:JugglingEpisodic-{version}", noise="none")
        assert e.unwrapped.sim.model_cfg == __import__("envs.config").config.physics_configs(version)[0]
        e.close()
        s = gym.make(f"envs:Juggling-{version}", noise="none")
        assert s.unwrapped.core.sim.model_cfg.physics.substeps == (1 if version == "v0" else 2)
        s.close()
