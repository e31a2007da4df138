"""The simulation juggles: hand_tuned for 10 s, expert_init 1-3 catches; noise; centring; reproducibility."""

import mujoco
import numpy as np
import pytest

from envs.centring import drop_test
from envs.config import task_config
from envs.juggling import load
from envs.policies import expert_init, hand_tuned, named
from envs.simulate import Simulator


def test_named_policies_are_float64_tensors():
    for name in ("hand_tuned", "expert_init"):
        t = named(name)
        assert t.shape == (21,) and str(t.dtype) == "torch.float64"
    with pytest.raises(ValueError, match="policy must be one of"):
        named("nope")


def test_hand_tuned_juggles_10s_noise_free_with_18_catches():
    sim = Simulator(task_cfg=task_config(noise="none"))
    r = sim.rollout(hand_tuned().numpy()[None])
    assert r.duration[0] == pytest.approx(10.0)
    assert r.catches[0] >= 18
    assert r.clips[0] == 0


def test_expert_init_makes_1_to_3_catches_on_average():
    sim = Simulator(task_cfg=task_config(noise="default"))
    r = sim.rollout(np.tile(expert_init().numpy(), (25, 1)), seeds=list(range(25)))
    assert 1.0 <= r.catches.mean() <= 3.0
    assert r.duration.max() < 10.0  # it is a rudimentary initialisation, not a solution


def test_same_seed_same_rollout_bit_for_bit_and_noise_changes_it():
    sim = Simulator(task_cfg=task_config(noise="default", time_limit=1.5), num_threads=2)
    th = np.tile(expert_init().numpy(), (3, 1))
    a = sim.rollout(th, seeds=[5, 5, 6], record=True, early_stop=False)
    b = sim.rollout(th, seeds=[5, 5, 6], record=True, early_stop=False)
    np.testing.assert_array_equal(a.state, b.state)
    np.testing.assert_array_equal(a.state[0], a.state[1])
    assert not np.array_equal(a.state[0], a.state[2])
    s0, s1 = sim.initial_state(5), Simulator(task_cfg=task_config(noise="none")).initial_state(None)
    assert np.abs(s0 - s1).max() > 1e-4  # the noise moves the set-up


def test_noise_free_mode_ignores_seeds():
    sim = Simulator(task_cfg=task_config(noise="none", time_limit=1.0))
    np.testing.assert_array_equal(sim.initial_state(1), sim.initial_state(2))


def test_dm_control_task_accessors_reward_and_termination():
    env = load(task_cfg=task_config(noise="none", time_limit=3.0))
    ts = env.reset()
    p = env.physics
    assert p.ball_heights().shape == (2,) and (p.ball_heights() > 0.6).all()
    pos, mat = p.funnel_pose()
    assert pos.shape == (3,) and np.asarray(mat).size == 9
    assert p.ball_to_funnel_distance()[0] < 0.05  # ball 1 starts in the funnel
    from envs.juggling import reference_actions

    acts = reference_actions(expert_init().numpy(), 3.0)
    total = 0.0
    for a in acts:
        ts = env.step(a)
        total += ts.reward
        if ts.last():
            break
    assert ts.discount == 0.0  # terminated by a drop, not by the time limit
    assert total * p.model.opt.timestep == pytest.approx(Simulator(task_cfg=task_config(noise="none")).rollout(
        expert_init().numpy()[None]).duration[0])
    m = env.task.episode_metrics()
    assert m["catches"] >= 1 and m["peak_acc_g"] > 1


def test_funnel_centres_dropped_balls():
    """Balls dropped from 0.3 m at 0-30 mm from the axis of the still funnel settle at one spot."""
    r = drop_test(offsets_mm=(0.0, 15.0, 30.0), directions=3, height=0.3, settle_s=1.5)
    assert len(r["rest_mm_funnel_frame"]) == 7
    assert r["spread_mm"] < 0.5, r
    # on the axis (x, y ~ 0), at the cone's ball site
    assert np.abs(np.array(r["mean_rest_mm"])[:2]).max() < 0.5
    assert abs(r["mean_rest_mm"][2]) < 2.0


def test_funnel_has_no_gap_a_ball_passes_through():
    """Drops at 35 and 45 mm from the axis, every 10 degrees, on and between the 36 panels' seams
    (the rim's radius is 83.8 mm, a ball's 37.5 mm: at 46 mm a ball lands on the rim): every
    ball ends at the funnel's ball site."""
    r = drop_test(offsets_mm=(35.0, 45.0), directions=36, height=0.3, settle_s=1.5)
    rest = np.array(r["rest_mm_funnel_frame"])
    assert len(rest) == 72
    assert np.abs(rest).max() < 2.0, rest[np.abs(rest).max(axis=1).argmax()]


@pytest.mark.parametrize("onto, limit", [("floor", 0.002), ("funnel", 0.02)])
def test_balls_do_not_bounce(onto, limit):
    """Sand-filled balls ([thesis] 5.2; calibration target (b)): after a 1 m drop the centre of a
    ball rises less than 2 mm above where it comes to rest on the floor, less than 2 cm in the
    funnel (a dead impact on the 30 degree wall keeps the velocity along the wall, so the ball
    slides across the bottom and a little up the far side). v0's 4 ms contacts rebound 4.3 cm
    from the floor (the recovery of the contact's compression, not measured by v0's own test)."""
    from envs.centring import rebound_test
    from envs.config import physics_configs

    r = rebound_test(None, onto)
    assert 0.0 <= r["rebound_m"] < limit and r["impact_s"] == pytest.approx(0.45, abs=0.01)
    if onto == "floor":
        assert rebound_test(physics_configs("v0")[0], onto)["rebound_m"] > 0.02  # the test can fail
