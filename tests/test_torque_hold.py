"""controller.loop = torque_hold: the WAM's 500 Hz loop (envs.torque_hold) is the PD +
gravity-compensation law on the state at the start of each control tick, held over the tick;
a rollout with it does not depend on threads or chunking; physics v1 (the PD in the step) is
untouched."""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path

import mujoco
import numpy as np
import pytest

from envs.config import ModelConfig, TaskConfig, physics_configs, resolve_task_config, _replace_nested
from envs.model import Indices, build_model
from envs.policies import named
from envs.policy import control_sequence
from envs.simulate import Simulator

REPO = Path(__file__).resolve().parents[1]


def hold_config(physics="v1", **controller):
    mc, tc = physics_configs(physics)
    return _replace_nested(mc, {"controller": {"loop": "torque_hold", **controller}}), tc


def law(mc, q, qd, ref, g):
    """The WAM's law: clip(kp (q_ref - q) + kd (qd_ref - qd) + g(q), -limit, limit)."""
    c = mc.controller
    lim = np.asarray(c.torque_limit)
    return np.clip(np.asarray(c.kp) * (ref[:4] - q) + np.asarray(c.kd) * (ref[4:] - qd) + g, -lim, lim)


def gravcomp(q_full, ix_pd, model_pd, data_pd):
    """MuJoCo's own gravity compensation (the PD-in-step model's qfrc_gravcomp) at a configuration."""
    data_pd.qpos[:] = q_full
    data_pd.qvel[:] = 0.0
    mujoco.mj_forward(model_pd, data_pd)
    return data_pd.qfrc_gravcomp[ix_pd.arm_qvel].copy()


def test_held_torque_is_the_pd_law_on_the_ticks_state_and_constant_within_the_tick():
    mc, _ = hold_config()
    model = build_model(mc)
    ix = Indices(model)
    pd_model = build_model(physics_configs("v1")[0])
    pd_data = mujoco.MjData(pd_model)
    data = mujoco.MjData(model)
    rng = np.random.default_rng(0)
    sub = mc.physics.substeps
    worst, clipped = 0.0, 0
    for trial in range(200):
        mujoco.mj_resetData(model, data)
        lo, hi = model.jnt_range[:4, 0], model.jnt_range[:4, 1]
        data.qpos[ix.arm_qpos] = rng.uniform(lo, hi)
        data.qvel[ix.arm_qvel] = rng.normal(0.0, 3.0, 4)
        data.qpos[ix.ball_qpos[0]:ix.ball_qpos[0] + 3] = (0.0, 2.0, 0.2)  # the balls out of reach
        data.qpos[ix.ball_qpos[1]:ix.ball_qpos[1] + 3] = (0.0, -2.0, 0.2)
        tick = int(rng.integers(0, 5000))
        data.plugin_state[model.plugin_stateadr] = tick * sub  # any tick of a rollout: its first step
        ref = np.concatenate([rng.uniform(lo, hi), rng.normal(0.0, 3.0, 4)])
        data.ctrl[:] = ref
        q, qd = data.qpos[ix.arm_qpos].copy(), data.qvel[ix.arm_qvel].copy()
        expected = law(mc, q, qd, ref, gravcomp(data.qpos, ix, pd_model, pd_data))
        held = []
        for k in range(sub):
            mujoco.mj_step(model, data)
            held.append(data.qfrc_actuator[ix.arm_qvel].copy())
            data.ctrl[:] = rng.normal(size=8)  # a changed reference within the tick changes nothing
        worst = max(worst, float(np.abs(held[0] - expected).max()))
        clipped += int(np.any(np.abs(expected) >= np.asarray(mc.controller.torque_limit)))
        for h in held[1:]:
            assert np.array_equal(h, held[0])  # constant within the tick, bit for bit
        # the next tick computes again, from its own state
        assert not np.array_equal(data.qpos[ix.arm_qpos], q)
    assert worst <= 1e-12, worst
    assert clipped > 10  # the sample reaches the torque limits


@pytest.mark.parametrize("integrator,timestep,substeps", [
    ("Euler", 0.001, 2), ("Euler", 0.0005, 4), ("Euler", 0.000125, 16), ("implicitfast", 0.0005, 4),
    # RK4 evaluates at t, t + h/2 (twice) and t + h: every stage of a tick's steps, the last one at
    # the next tick's time included, sees the torque computed at the tick's start
    ("RK4", 0.002, 1), ("RK4", 0.001, 2), ("RK4", 0.0005, 4)])
def test_the_hold_in_a_rollout_is_the_law_on_each_ticks_first_state(integrator, timestep, substeps):
    mc, tc = hold_config()
    mc = _replace_nested(mc, {"physics": {"timestep": timestep, "substeps": substeps, "integrator": integrator}})
    task = resolve_task_config(tc, "default", 0.5)
    sim = Simulator(mc, task, num_threads=1)
    pd_model = build_model(physics_configs("v1")[0])
    pd_data = mujoco.MjData(pd_model)
    theta = named("hand_tuned", "v1").numpy()
    try:
        res = sim.rollout(theta[None], seeds=[3], record=True, early_stop=False)
        s0 = sim.initial_state(3)
    finally:
        sim.close()
    lay, ix = sim.ix.state, sim.ix
    sub, dt = sim.substeps, sim.dt
    n = res.state.shape[1]
    ctrl, _ = control_sequence(theta, n, dt, substeps=sub, warn=False)
    before = np.concatenate([s0[None], res.state[0, :-1]])  # the state each step starts from
    tau = res.sensordata[0][:, ix.s_tau]
    nq = sim.model.nq
    worst = 0.0
    for k in range(0, n, sub):
        q_full = before[k, 1:1 + nq]
        g = gravcomp(q_full, ix, pd_model, pd_data)
        expected = law(mc, lay.arm_positions(before[k]), lay.arm_velocities(before[k]), ctrl[k], g)
        worst = max(worst, float(np.abs(tau[k] - expected).max()))
        for j in range(1, sub):
            assert np.array_equal(tau[k + j], tau[k])
    assert worst <= 1e-12, worst


def _run(mc, task, threads, chunk_seconds, seeds, thetas, record=False):
    sim = Simulator(mc, task, num_threads=threads, chunk_seconds=chunk_seconds)
    try:
        return sim.rollout(thetas, seeds=seeds, record=record)
    finally:
        sim.close()


def test_a_rollout_with_the_hold_is_bit_identical_whatever_threads_and_chunks():
    mc, tc = hold_config()
    task = resolve_task_config(tc, "default", 1.5)
    seeds = [0, 1, 2, 5]
    thetas = np.stack([named("hand_tuned", "v1").numpy(), named("expert_init").numpy()] * 2)
    # 0.2 s chunks (whole ticks), and 37 ms chunks that end in the middle of a tick
    ref = _run(mc, task, 1, 0.2, seeds, thetas, record=True)
    for threads, chunk in ((2, 0.2), (1, 0.037), (2, 0.037)):
        got = _run(mc, task, threads, chunk, seeds, thetas, record=True)
        for k in ("duration", "catches", "peak_acc_g", "torque_limit_fraction", "steps"):
            assert np.array_equal(getattr(got, k), getattr(ref, k)), (threads, chunk, k)
        assert np.array_equal(got.state, ref.state), (threads, chunk)
        assert np.array_equal(got.sensordata, ref.sensordata), (threads, chunk)


def test_the_hold_differs_from_the_pd_in_the_step_and_v1_is_unchanged():
    mc_pd, tc = physics_configs("v1")
    assert mc_pd.controller.loop == "pd_in_step"
    mc_hold, _ = hold_config()
    task = resolve_task_config(tc, "none", 0.5)
    th = named("hand_tuned", "v1").numpy()[None]
    a = _run(mc_pd, task, 1, 0.2, [None], th, record=True)
    b = _run(mc_hold, task, 1, 0.2, [None], th, record=True)
    nq = build_model(mc_pd).nq
    assert not np.array_equal(a.state[0, :, 1:1 + nq], b.state[0, :, 1:1 + nq])
    # the same law, other sampling: the arm's paths stay within a small fraction of a degree
    assert np.abs(a.state[0, :, 1:5] - b.state[0, :, 1:5]).max() < 0.01


def test_physics_v1_reproduces_its_committed_durations():
    """results/convergence.json's v1 cells at 1 ms x 2 (physics v1 as committed, noise default,
    10 s): the same per-rollout durations and catches from the env's evaluation path (v1 keeps
    its outcomes across the two CPU kinds, results/cross_machine_v1.json)."""
    from envs import JugglingEpisodicEnv

    cells = json.loads((REPO / "results" / "convergence.json").read_text())["cells"]
    env = JugglingEpisodicEnv(1, physics="v1", noise="default", time_limit=10.0, num_threads=1)
    try:
        for policy, seeds in (("expert_init", range(8)), ("hand_tuned@v1", (14, 32, 0))):
            cell = cells[f"v1|Euler|0.001|2|{policy}"]
            assert cell["seed"] == 0
            theta = named("expert_init") if policy == "expert_init" else named("hand_tuned", "v1")
            for s in seeds:
                m = env.evaluate(theta, rollouts=1, seed=s, duration=10.0)
                assert round(float(m["duration"][0]), 6) == cell["durations"][s], (policy, s)
                assert int(m["catches"][0]) == cell["catches"][s], (policy, s)
    finally:
        env.close()


def test_the_controller_loop_is_a_checked_field():
    from envs.config import ModelConfigError, model_config

    with pytest.raises(ModelConfigError, match="controller.loop"):
        model_config(controller={"loop": "pid"})
    for version in ("v0", "v1"):
        assert physics_configs(version)[0].controller.loop == "pd_in_step"


def test_the_hold_counts_steps_whatever_the_integrator():
    """The tick comes from the plugin's step count (its state), not from the time: a state set
    mid-tick continues the tick, every integrator takes the hold, and the count is the steps taken."""
    from envs.config import INTEGRATORS
    from envs.physics_loop import STATE_SPEC

    for integ in INTEGRATORS:
        mc = physics_configs("v2", model={"physics": {"integrator": integ}})[0]
        assert (mc.controller.loop, mc.physics.integrator) == ("torque_hold", integ)
        model = build_model(mc)
        data = mujoco.MjData(model)
        mujoco.mj_resetData(model, data)
        for _ in range(7):
            mujoco.mj_step(model, data)
        counts = data.plugin_state[model.plugin_stateadr]
        assert np.array_equal(counts, np.full(4, 7.0)), (integ, counts)
        assert np.array_equal(data.plugin_state[model.plugin_stateadr + 1], np.full(4, 1.0))  # tick 7 // 4
        # a copy of the state mid-tick (step 7 of ticks of 4: the tick's last step) goes on as the original
        state = np.empty(mujoco.mj_stateSize(model, STATE_SPEC))
        mujoco.mj_getState(model, data, state, STATE_SPEC)
        other = mujoco.MjData(model)
        mujoco.mj_setState(model, other, state, STATE_SPEC)
        for d in (data, other):
            d.ctrl[:] = 0.3  # a new reference mid-tick: the held torque stays until step 8
            mujoco.mj_step(model, d)
        assert np.array_equal(other.qfrc_actuator, data.qfrc_actuator)
        assert np.array_equal(data.plugin_state, other.plugin_state)


def test_model_noise_gains_reach_the_hold():
    """envs.model_noise sets kp and kd on a copy of the model; the plugin reads them there."""
    from envs.model_noise import ModelPool

    mc, _ = hold_config()
    model = build_model(mc)
    ix = Indices(model)
    pool = ModelPool(model)
    from envs.model_noise import draw, resolve_model_noise

    noise = resolve_model_noise({"preset": "none", "controller.kp": {"std": 0.1}, "controller.kd": {"std": 0.1}})
    d = draw(noise, 7, mc, physics_configs("v1")[1])
    m2 = pool.apply(0, d)
    data = mujoco.MjData(m2)
    data.qpos[ix.arm_qpos] = (0.1, 1.0, 0.0, 1.0)
    data.qvel[ix.arm_qvel] = (0.5, -0.5, 0.2, 0.3)
    ref = np.array([0.0, 1.1, 0.0, 1.1, 0.0, 0.0, 0.0, 0.0])
    data.ctrl[:] = ref
    pd_model = build_model(physics_configs("v1")[0])
    g = gravcomp(data.qpos.copy(), ix, pd_model, mujoco.MjData(pd_model))
    mujoco.mj_forward(m2, data)
    noisy = _replace_nested(mc, {"controller": {"kp": tuple(d["controller.kp"]), "kd": tuple(d["controller.kd"])}})
    expected = law(noisy, data.qpos[ix.arm_qpos], data.qvel[ix.arm_qvel], ref, g)
    assert np.abs(data.qfrc_actuator[ix.arm_qvel] - expected).max() <= 1e-12
    assert not np.allclose(d["controller.kp"], mc.controller.kp)


def test_physics_v2_is_the_hold_at_its_converged_step_on_v1s_contacts():
    v1, t1 = physics_configs("v1")
    v2, t2 = physics_configs("v2")
    assert v2.controller.loop == "torque_hold" and v2.physics.control_timestep == v1.physics.control_timestep
    assert (v2.ball, v2.funnel, v2.floor, t2.release) == (v1.ball, v1.funnel, v1.floor, t1.release)
    from envs.config import DEFAULT_PHYSICS, physics_version

    assert physics_version(v2, t2) == "v2"
    # v3 is v2 integrated by RK4 at the tick; it is the default, and the dataclass defaults are its
    # values, so ModelConfig() is v3's model
    v3, t3 = physics_configs("v3")
    assert dataclasses.replace(v3, physics=v2.physics) == v2 and t3 == t2
    assert (v3.physics.integrator, v3.physics.timestep, v3.physics.substeps) == ("RK4", 0.002, 1)
    assert physics_version(v3, t3) == "v3" and DEFAULT_PHYSICS == "v3"
    assert ModelConfig() == v3 and TaskConfig() == t3


def _command(*args, cwd):
    import subprocess
    import sys

    p = subprocess.run([sys.executable, "-m", *args], cwd=cwd, capture_output=True, text=True, timeout=600)
    assert p.returncode == 0, p.stderr[-3000:]
    return p


def test_physics_v2_runs_through_evaluate_and_train(tmp_path):
    out = tmp_path / "ev.json"
    _command("benchmark.evaluate", "physics=v2", "policy=hand_tuned", "rollouts=2", "duration=0.5", "seed=0",
             "num_threads=1", f"out={out}", cwd=REPO)
    ev = json.loads(out.read_text())
    assert ev["physics"] == "v2" and ev["theta"] == named("hand_tuned", "v2").tolist() and len(ev["durations"]) == 2
    run = tmp_path / "run"
    _command("benchmark.train", "algo=random", "seed=0", "rollouts_per_update=2", "updates=1", "eval_rollouts=2",
             "env.time_limit=0.5", "env.num_threads=1", "env.physics=v2", "progress=false", f"hydra.run.dir={run}",
             cwd=REPO)
    summary = json.loads((run / "summary.json").read_text())
    assert summary["rollouts_used"] == 2 and "v2" in json.dumps(summary)


@pytest.mark.parametrize("version", ["v2", "v3"])
def test_the_robot_twin_equals_the_simulator_under_the_hold(version):
    """envs.hardware's SimBackend runs the same chunk runner, so the hold inside MuJoCo's step
    reaches the twin: under v2 (Euler) and v3 (RK4) its rollout is the simulator's, state for state."""
    import dataclasses

    from envs.config import task_config
    from envs.hardware.backends.sim import SimBackend
    from envs.hardware.safety import SafetyChecker

    model, task = physics_configs(version)
    task = dataclasses.replace(task, noise=task_config(noise="default").noise, time_limit=1.2)
    theta = named("expert_init").numpy().copy()
    traj = SafetyChecker(model_cfg=model).check_rollout(theta, 1.2)
    assert traj.dt == 0.002 and traj.n_steps == 600
    out = SimBackend(model, task, chunk_seconds=0.05).execute(traj, 5, 1.2, early_stop=False)
    sim = Simulator(model, task, num_threads=1)
    try:
        ref = sim.rollout(theta[None], seeds=[5], record=True, early_stop=False)
    finally:
        sim.close()
    np.testing.assert_array_equal(np.asarray(out["logs"]["q"]), sim.ix.state.arm_positions(ref.state[0]))
    assert out["metrics"]["sim_duration"] == ref.duration[0] and out["metrics"]["catches"] == ref.catches[0]
