"""benchmark.analysis.controller_model: the WAM's held 500 Hz torque against the PD in the step, outcomes and cost."""

import dataclasses
import json
import subprocess
import sys
from pathlib import Path

import mujoco
import numpy as np

from benchmark.analysis.controller_model import pd_torque, zoh_model, zoh_rollouts
from envs.config import physics_configs, resolve_task_config
from envs.policies import hand_tuned
from envs.simulate import Simulator

REPO = Path(__file__).resolve().parents[1]


def _sim(substeps: int, seconds: float = 2.0) -> Simulator:
    m, t = physics_configs("v1")
    m = dataclasses.replace(m, physics=dataclasses.replace(m.physics, substeps=substeps))
    return Simulator(m, resolve_task_config(t, "default", seconds), num_threads=1)


def test_zoh_model_applies_the_given_torque_whatever_the_state():
    sim = _sim(2)
    model = zoh_model(sim.model)
    data = mujoco.MjData(model)
    rng = np.random.default_rng(0)
    for _ in range(5):  # sampled states: the actuator force is ctrl (p0..p3) and 0 (v0..v3)
        data.qpos[:] = sim.model.qpos0 + 0.1 * rng.standard_normal(model.nq)
        data.qvel[:] = rng.standard_normal(model.nv)
        tau = rng.uniform(-5, 5, 4)
        data.ctrl[:] = np.concatenate([tau, rng.uniform(-1, 1, 4)])
        mujoco.mj_forward(model, data)
        np.testing.assert_allclose(data.actuator_force, np.concatenate([tau, np.zeros(4)]), atol=1e-12)
    sim.close()


def test_pd_law_is_the_actuators_law():
    kp, kd = np.array([200.0, 300, 100, 100]), np.array([7.0, 15, 5, 2.5])
    ref, q, qd = np.arange(8.0) / 10, np.full(4, 0.05), np.full(4, -0.2)
    np.testing.assert_allclose(pd_torque(ref, q, qd, kp, kd), kp * (ref[:4] - q) + kd * (ref[4:] - qd))


def test_torque_zoh_with_one_substep_is_the_simulator():
    # with the tick equal to the physics step, holding the torque computed at the step's start is
    # what MuJoCo's Euler step does with the PD actuators: the same outcomes, rollout for rollout
    sim = _sim(1)
    theta = hand_tuned().numpy()
    a = sim.rollout(theta[None].repeat(4, 0), seeds=[0, 1, 2, 3])
    b = zoh_rollouts(sim, theta, [0, 1, 2, 3], 2.0)
    np.testing.assert_array_equal(a.duration, b["duration"])
    np.testing.assert_array_equal(a.catches, b["catches"])
    sim.close()


def test_command_line_writes_both_models_with_intervals(tmp_path):
    out = tmp_path / "c.json"
    p = subprocess.run([sys.executable, "-m", "benchmark.analysis.controller_model", "--policies", "expert_init",
                        "--rollouts", "3", "--duration", "0.5", "--out", str(out)], cwd=REPO,
                       capture_output=True, text=True, timeout=300)
    assert p.returncode == 0, p.stderr[-2000:]
    r = json.loads(out.read_text())
    row = r["policies"][0]
    for model in ("pd_in_step", "torque_hold"):
        lo, hi = row[model]["duration_ci95"]
        assert lo <= row[model]["mean_duration"] <= hi and len(row[model]["durations"]) == 3
    assert r["physics"] == "v3" and r["substeps"] == 1 and isinstance(row["agree_within_ci95"], bool)
    bad = subprocess.run([sys.executable, "-m", "benchmark.analysis.controller_model", "--rollouts", "1"], cwd=REPO,
                         capture_output=True, text=True, timeout=300)
    assert bad.returncode != 0 and "--rollouts must be >= 2" in bad.stderr


def test_the_python_reference_hold_is_the_native_hold_up_to_its_gravity_compensation():
    # zoh_rollouts holds the PD from each tick but takes MuJoCo's gravity compensation from every
    # step; without gravity compensation the two holds are the same law: the same outcomes
    m, t = physics_configs("v1")
    m = dataclasses.replace(m, controller=dataclasses.replace(m.controller, gravity_compensation=False))
    task = resolve_task_config(t, "default", 1.0)
    theta = hand_tuned().numpy()
    ref_sim = Simulator(m, task, num_threads=1)
    hold = Simulator(dataclasses.replace(m, controller=dataclasses.replace(m.controller, loop="torque_hold")), task,
                     num_threads=1)
    try:
        a = zoh_rollouts(ref_sim, theta, [0, 1], 1.0)
        b = hold.rollout(theta[None].repeat(2, 0), seeds=[0, 1])
    finally:
        ref_sim.close()
        hold.close()
    np.testing.assert_array_equal(a["duration"], b.duration)
    np.testing.assert_allclose(a["peak_acc_g"], b.peak_acc_g, rtol=1e-9)


def test_cost_mode_times_configurations_side_by_side(tmp_path):
    from benchmark.analysis.controller_model import main

    out = tmp_path / "cost.json"
    r = main(["--cost", "--configs", "v1", "v1,controller.loop=torque_hold,funnel.n_panels=18", "--rollouts", "1",
              "--rounds", "1", "--duration", "0.2", "--profile-seconds", "0.05", "--out", str(out)])
    assert json.loads(out.read_text())["configs"][1]["config"] == "v1,controller.loop=torque_hold,funnel.n_panels=18"
    first, second = r["configs"]
    assert first["ratio_to_first"] == 1.0 and second["controller"] == "torque_hold" and second["n_panels"] == 18
    prof = second["profile"]
    assert prof["steps"] == 50 and prof["us_per_step"]["step"] > 0 and prof["contacts_per_step"] > 0
    assert "machine" in r
