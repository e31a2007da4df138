"""The via-point policy: the 21-vector, the Appendix A constraints, the spline, bad input."""

import warnings

import numpy as np
import pytest

from envs.config import task_config
from envs.policies import expert_init, hand_tuned
from envs.policy import (JOINT_IDX, LOWER, N_PARAMS, PARAMS, UPPER, PolicyConfig, PolicyParameterError,
                         control_sequence, from_viapoints, knots, reference, to_viapoints, validate,
                         validate_batch)
from envs.simulate import Simulator


def _box_samples(n, seed=0):
    """Vectors inside the bounds and away from the clipping margin."""
    rng = np.random.default_rng(seed)
    lo, hi = LOWER.copy(), UPPER.copy()
    m = PolicyConfig().safety_margin + 1e-3
    lo[list(JOINT_IDX)] += m
    hi[list(JOINT_IDX)] -= m
    x = rng.uniform(lo, hi, (n, N_PARAMS))
    # stroke times must also be min_segment apart from t4 and each other: the box guarantees it
    return x


def test_parameter_table_is_complete():
    assert len(PARAMS) == N_PARAMS == 21
    assert len({p.name for p in PARAMS}) == 21
    assert all(p.lower < p.upper and p.unit in ("rad", "s") for p in PARAMS)
    np.testing.assert_array_equal(LOWER, [p.lower for p in PARAMS])


@pytest.mark.parametrize("theta", [expert_init().numpy(), hand_tuned().numpy(), *_box_samples(20)])
def test_vector_to_viapoints_to_vector_is_identity(theta):
    vp = to_viapoints(theta)
    assert vp.clipped == []
    np.testing.assert_array_equal(from_viapoints(vp), theta)


def test_appendix_a_constraints():
    vp = to_viapoints(expert_init().numpy())
    np.testing.assert_array_equal(vp.stroke_q[4], vp.cyclic_q[0])  # stroke end = cyclic start
    np.testing.assert_array_equal(vp.cyclic_q[2, [1, 3]], vp.cyclic_q[0, [1, 3]])
    np.testing.assert_array_equal(vp.cyclic_q[3, [1, 3]], vp.cyclic_q[1, [1, 3]])
    assert vp.cyclic_q[2, 0] != vp.cyclic_q[0, 0]  # the facts-sheet correction: q(c)_{2,0} is learned
    assert (vp.stroke_q[:, 2] == 0).all() and (vp.cyclic_q[:, 2] == 0).all()
    T = PolicyConfig().period
    assert vp.cyclic_t[2] == pytest.approx(T / 2)
    assert vp.cyclic_t[3] == pytest.approx(vp.cyclic_t[1] + T / 2)


@pytest.mark.parametrize("theta", [expert_init().numpy(), *_box_samples(3, seed=1)])
def test_spline_hits_viapoints_with_zero_velocity_and_is_continuous(theta):
    vp = to_viapoints(theta)
    kt, kq = knots(vp, 5.0)
    q, qd = reference(vp, kt)
    np.testing.assert_allclose(q, kq, atol=1e-12)
    np.testing.assert_allclose(qd, 0.0, atol=1e-12)
    eps = 1e-9  # accelerations reach ~1e4 rad/s^2 on 10 ms segments: a jump of 2 eps qdd
    inner = kt[1:-1]
    ql, qdl = reference(vp, inner - eps)
    qr, qdr = reference(vp, inner + eps)
    # continuous positions and velocities at every inner via-point (|jump| ~ slope * 2 eps)
    assert np.abs(ql - qr).max() < 1e-10
    assert np.abs(qdl - qdr).max() < 1e-4
    # and periodic: the cyclic movement repeats with period T
    t = np.linspace(vp.stroke_t[-1], vp.stroke_t[-1] + vp.period, 50)
    np.testing.assert_allclose(reference(vp, t)[0], reference(vp, t + 2 * vp.period)[0], atol=1e-12)


def test_reference_any_duration_and_control_sequence():
    th = expert_init().numpy()
    ctrl, clips = control_sequence(th, 60_000, 0.002)  # 120 s, the thesis evaluation
    assert ctrl.shape == (60_000, 8) and np.isfinite(ctrl).all() and clips == []
    q, qd = reference(to_viapoints(th), np.arange(60_000) * 0.002)
    np.testing.assert_array_equal(ctrl[:, :4], q)
    np.testing.assert_array_equal(ctrl[:, 4:], qd)


def _bad(i, value):
    th = expert_init().numpy().copy()
    th[i] = value
    return th


@pytest.mark.parametrize("theta, words", [
    (_bad(0, np.nan), ["parameter 0", "stroke_q1_j0", "allowed range"]),
    (_bad(20, np.inf), ["parameter 20", "cyclic_t1", "allowed range"]),
    (np.zeros(20), ["shape [N, 21]", "(1, 20)"]),
    (_bad(9, -0.1), ["stroke_t1", "[0.01, 0.28]"]),
    (_bad(10, 0.05), ["stroke_t2", "[0.29, 0.52]"]),  # non-increasing: t2 < t1 = 0.095
    (_bad(1, 3.5), ["stroke_q1_j1", "joint range"]),
])
def test_bad_vectors_get_clear_errors_and_simulator_survives(theta, words):
    sim = Simulator(task_cfg=task_config(noise="none", time_limit=0.2), num_threads=1)
    with pytest.raises(PolicyParameterError) as err:
        sim.rollout(np.asarray(theta)[None] if np.ndim(theta) == 1 else theta)
    for w in words:
        assert w in str(err.value), str(err.value)
    assert sim.rollout(expert_init().numpy()[None]).duration[0] == pytest.approx(0.2)


def test_time_boxes_make_every_vector_in_the_bounds_increasing():
    """The stroke times' boxes are disjoint and min_segment apart: inside the bounds, never out of order."""
    for th in _box_samples(200, seed=3):
        validate(th)
    assert UPPER[9] + PolicyConfig().min_segment <= LOWER[10] + 1e-12
    assert UPPER[10] + PolicyConfig().min_segment <= LOWER[11] + 1e-12


def test_batch_error_names_index():
    good = expert_init().numpy()
    batch = np.stack([good, good, _bad(4, np.nan)])
    with pytest.raises(PolicyParameterError, match="batch element 2: parameter 4 'stroke_q2_j1'"):
        validate_batch(batch)


def test_joint_values_inside_the_margin_are_clipped_and_reported():
    lo, hi = PolicyConfig().joint_range[1]
    th = _bad(1, hi - 0.01)  # within 0.05 rad of the limit
    with warnings.catch_warnings(record=True) as w:
        warnings.simplefilter("always")
        vp = to_viapoints(th)
    assert len(vp.clipped) == 1 and "joint 1" in vp.clipped[0]
    assert vp.stroke_q[1, 1] == pytest.approx(hi - PolicyConfig().safety_margin)
    assert any("clipped" in str(x.message) for x in w)
    sim = Simulator(task_cfg=task_config(noise="none", time_limit=0.1), num_threads=1)
    assert sim.rollout(th[None]).clips[0] == 1
