"""The thesis's via-point juggling policy: 21 parameters, via-points, zero-velocity cubic splines.

[thesis] 4.1, 4.2 and Appendix A; [facts] 'Via-point policy'. Joints are indexed 0..3;
joint 2 stays at 0; every via-point has zero velocity. The movement is a stroke (start-up)
movement of 5 via-points followed by a cyclic movement of 4 via-points repeated with period T.

Parameter layout (Appendix A order; `PARAMS` is the one table of names, units and bounds):

    0- 8  stroke via-points 1, 2, 3, joints 0, 1, 3        rad
    9-11  stroke times t1, t2, t3                          s
   12-17  cyclic via-points 0 and 1, joints 0, 1, 3        rad
   18-19  cyclic via-points 2 and 3, joint 0               rad
   20     cyclic time t1                                   s
"""

from __future__ import annotations

import warnings
from dataclasses import dataclass, field

import numpy as np

from envs.config import ArmConfig

N_PARAMS = 21
LEARNED_JOINTS = (0, 1, 3)


@dataclass(frozen=True)
class Param:
    name: str
    unit: str
    lower: float
    upper: float
    description: str


def _joint_bounds(j: int) -> tuple[float, float]:
    return ArmConfig().joint_range[j]


def _build_params() -> tuple[Param, ...]:
    rows: list[Param] = []
    for vp in (1, 2, 3):
        for j in LEARNED_JOINTS:
            lo, hi = _joint_bounds(j)
            rows.append(Param(f"stroke_q{vp}_j{j}", "rad", lo, hi, f"stroke via-point {vp}, joint {j}"))
    # time bounds are disjoint and 10 ms apart, split halfway between the thesis values, so that
    # every vector inside the box is a valid policy (random search and Box samplers stay valid)
    for k, (lo, hi) in zip((1, 2, 3), ((0.01, 0.28), (0.29, 0.52), (0.53, 0.94))):
        rows.append(Param(f"stroke_t{k}", "s", lo, hi, f"stroke time of via-point {k} (0 < t1 < t2 < t3 < t4)"))
    for vp in (0, 1):
        for j in LEARNED_JOINTS:
            lo, hi = _joint_bounds(j)
            rows.append(Param(f"cyclic_q{vp}_j{j}", "rad", lo, hi, f"cyclic via-point {vp}, joint {j}"))
    for vp in (2, 3):
        lo, hi = _joint_bounds(0)
        rows.append(Param(f"cyclic_q{vp}_j0", "rad", lo, hi, f"cyclic via-point {vp}, joint 0"))
    rows.append(Param("cyclic_t1", "s", 0.01, 0.465, "cyclic time of via-point 1 (0 < t1 < T/2)"))
    return tuple(rows)


PARAMS: tuple[Param, ...] = _build_params()
PARAM_NAMES: tuple[str, ...] = tuple(p.name for p in PARAMS)
LOWER = np.array([p.lower for p in PARAMS])
UPPER = np.array([p.upper for p in PARAMS])
TIME_IDX = (9, 10, 11, 20)
JOINT_IDX = tuple(i for i in range(N_PARAMS) if i not in TIME_IDX)
assert len(PARAMS) == N_PARAMS


@dataclass(frozen=True)
class PolicyConfig:
    """The fixed (not learned) parts of the policy, and its safety margin."""

    # [facts] stroke via-point 0 (the start pose, holding ball 1) and the stroke's end time t4
    stroke_q0: tuple[float, float, float, float] = (-0.10, 1.20, 0.0, 1.25)
    stroke_t4: float = 0.95
    # [facts] cyclic period T = 0.95 s (1.0 s in a 2023 port); cyclic t2 = T/2 (Appendix A symmetry)
    period: float = 0.95
    # [thesis] 4.1: via-points clipped to the joint limits with an additional safety margin (rad)
    safety_margin: float = 0.05
    # [ours] shortest allowed spline segment: shorter ones demand accelerations no controller
    # tracks; 10 ms is below every segment of the thesis movement (95 ms at the least)
    min_segment: float = 0.01
    joint_range: tuple[tuple[float, float], ...] = field(default_factory=lambda: ArmConfig().joint_range)


class PolicyParameterError(ValueError):
    """A parameter vector is not a valid policy: the message names the parameter and its range."""


@dataclass
class ViaPoints:
    """Via-points of one movement. q: [K, 4] joint positions, t: [K] times (s), velocities zero."""

    stroke_q: np.ndarray  # [5, 4]
    stroke_t: np.ndarray  # [5]
    cyclic_q: np.ndarray  # [4, 4]
    cyclic_t: np.ndarray  # [4] (then back to via-point 0 at T)
    period: float
    clipped: list[str] = field(default_factory=list)


def box(cfg: PolicyConfig = PolicyConfig()) -> tuple[np.ndarray, np.ndarray]:
    """(lower, upper) [21] of the parameter box `validate` enforces under `cfg`: the joint values
    within cfg.joint_range, the times within their PARAMS bounds (LOWER, UPPER for the default)."""
    lower, upper = LOWER.copy(), UPPER.copy()
    for i in JOINT_IDX:
        lower[i], upper[i] = cfg.joint_range[int(PARAMS[i].name[-1])]
    return lower, upper


def validate(theta, cfg: PolicyConfig = PolicyConfig(), index: int | None = None) -> np.ndarray:
    """Check one 21-vector; returns it as float64. Raises PolicyParameterError naming the field."""
    where = "" if index is None else f"batch element {index}: "
    arr = np.asarray(theta, dtype=np.float64)
    if arr.shape != (N_PARAMS,):
        raise PolicyParameterError(f"{where}theta must have shape ({N_PARAMS},), got {tuple(arr.shape)}")
    for i in range(N_PARAMS):
        p = PARAMS[i]
        if not np.isfinite(arr[i]):
            raise PolicyParameterError(
                f"{where}parameter {i} '{p.name}' is {arr[i]}; allowed range [{p.lower}, {p.upper}] {p.unit}")
    for i in JOINT_IDX:
        p = PARAMS[i]
        j = int(p.name[-1])
        lo, hi = cfg.joint_range[j]
        if not lo <= arr[i] <= hi:
            raise PolicyParameterError(
                f"{where}parameter {i} '{p.name}' = {arr[i]:.6g} rad is outside the joint range "
                f"[{lo}, {hi}] rad (values within {cfg.safety_margin} rad of a limit are clipped)")
    for i in TIME_IDX:
        p = PARAMS[i]
        if not p.lower <= arr[i] <= p.upper:
            raise PolicyParameterError(
                f"{where}parameter {i} '{p.name}' = {arr[i]:.6g} s is outside its range [{p.lower}, {p.upper}] s")
    g = cfg.min_segment
    ts = [0.0, arr[9], arr[10], arr[11], cfg.stroke_t4]
    for k in (1, 2, 3):
        lo, hi = ts[k - 1] + g, ts[k + 1] - g
        if not lo <= ts[k] <= hi:
            raise PolicyParameterError(
                f"{where}parameter {8 + k} 'stroke_t{k}' = {ts[k]:.6g} s must lie in [{lo:.6g}, {hi:.6g}] s: "
                f"stroke times must increase, at least {g} s apart, between 0 and t4 = {cfg.stroke_t4} s")
    lo, hi = g, cfg.period / 2 - g
    if not lo <= arr[20] <= hi:
        raise PolicyParameterError(
            f"{where}parameter 20 'cyclic_t1' = {arr[20]:.6g} s must lie in [{lo:.6g}, {hi:.6g}] s "
            f"(0 < t1 < T/2 = {cfg.period / 2} s, at least {g} s from either)")
    return arr


def validate_batch(thetas, cfg: PolicyConfig = PolicyConfig()) -> np.ndarray:
    """validate() for every row of a [N, 21] batch; the error names the batch index."""
    arr = np.asarray(thetas, dtype=np.float64)
    if arr.ndim != 2 or arr.shape[1] != N_PARAMS:
        raise PolicyParameterError(f"theta batch must have shape [N, {N_PARAMS}], got {tuple(arr.shape)}")
    for n in range(arr.shape[0]):
        validate(arr[n], cfg, index=n)
    return arr


def to_viapoints(theta, cfg: PolicyConfig = PolicyConfig(), warn: bool = True, checked: bool = False) -> ViaPoints:
    """The full stroke and cyclic via-point sets of a 21-vector (Appendix A constraints).

    Joint values within `safety_margin` of a limit are clipped to limit -+ margin; each clip is
    listed in `ViaPoints.clipped` and, with warn=True, reported as a warning. checked: theta is
    validate()'s result already (envs.simulate.Simulator checks its batch once).

    Constraints: stroke via-point 4 = cyclic via-point 0 (joints 0, 1, 3); cyclic via-point 2 equals
    via-point 0 and via-point 3 equals via-point 1 in joints 1 and 3 ([facts]' correction:
    q2,0(c) is learned, so the thesis's q2,j(c) = q0,j(c) holds for j in {1, 3} only); cyclic
    t3 = t1 + T/2; cyclic t2 = T/2; joint 2 = 0 everywhere; all velocities 0.
    Fixed (not learned): the stroke's start via-point 0 (where the robot holds ball 1), its
    end time t4, and the period T.
    """
    th = theta if checked else validate(theta, cfg)
    sq = np.zeros((5, 4))
    sq[0] = cfg.stroke_q0
    for k, vp in enumerate((1, 2, 3)):
        sq[vp, LEARNED_JOINTS] = th[3 * k:3 * k + 3]
    cq = np.zeros((4, 4))
    cq[0, LEARNED_JOINTS] = th[12:15]
    cq[1, LEARNED_JOINTS] = th[15:18]
    cq[2, (1, 3)] = cq[0, (1, 3)]
    cq[3, (1, 3)] = cq[1, (1, 3)]
    cq[2, 0] = th[18]
    cq[3, 0] = th[19]
    sq[4] = cq[0]
    st = np.array([0.0, th[9], th[10], th[11], cfg.stroke_t4])
    T = cfg.period
    ct = np.array([0.0, th[20], T / 2, th[20] + T / 2])
    clipped: list[str] = []
    for name, q in (("stroke", sq), ("cyclic", cq)):
        for i in range(q.shape[0]):
            for j in range(4):
                lo, hi = cfg.joint_range[j]
                lo, hi = lo + cfg.safety_margin, hi - cfg.safety_margin
                v = np.clip(q[i, j], lo, hi)
                if v != q[i, j]:
                    clipped.append(f"{name} via-point {i} joint {j}: {q[i, j]:.6g} -> {v:.6g} rad")
                    q[i, j] = v
    if clipped and warn:
        warnings.warn("via-points clipped to the joint limits minus the safety margin: " + "; ".join(clipped),
                      stacklevel=2)
    return ViaPoints(sq, st, cq, ct, T, clipped)


def from_viapoints(vp: ViaPoints) -> np.ndarray:
    """The 21-vector of a via-point set (inverse of `to_viapoints` for unclipped vectors)."""
    th = np.empty(N_PARAMS)
    for k, i in enumerate((1, 2, 3)):
        th[3 * k:3 * k + 3] = vp.stroke_q[i, LEARNED_JOINTS]
    th[9:12] = vp.stroke_t[1:4]
    th[12:15] = vp.cyclic_q[0, LEARNED_JOINTS]
    th[15:18] = vp.cyclic_q[1, LEARNED_JOINTS]
    th[18] = vp.cyclic_q[2, 0]
    th[19] = vp.cyclic_q[3, 0]
    th[20] = vp.cyclic_t[1]
    return th


def knots(vp: ViaPoints, duration: float) -> tuple[np.ndarray, np.ndarray]:
    """All via-points (times [K], positions [K, 4]) from t = 0 until past `duration`."""
    ts = list(vp.stroke_t)
    qs = list(vp.stroke_q)
    start = vp.stroke_t[-1]
    n_cycles = int(np.ceil(max(duration - start, 0.0) / vp.period)) + 1
    for c in range(n_cycles):
        for k in range(4):
            if c == 0 and k == 0:
                continue  # stroke via-point 4 is cyclic via-point 0
            ts.append(start + c * vp.period + vp.cyclic_t[k])
            qs.append(vp.cyclic_q[k])
        ts.append(start + (c + 1) * vp.period)
        qs.append(vp.cyclic_q[0])
    return np.asarray(ts), np.asarray(qs)


def hermite_coefficients(q0, q1, qd0, qd1, h):
    """Cubic Hermite coefficients a0..a3 of a segment of length h ([facts]: the thesis
    typesetting lost the divisions; a2 = 3 (q1 - q0) / h^2 - (qd1 + 2 qd0) / h,
    a3 = 2 (q0 - q1) / h^3 + (qd1 + qd0) / h^2)."""
    a2 = 3 * (q1 - q0) / h**2 - (qd1 + 2 * qd0) / h
    a3 = 2 * (q0 - q1) / h**3 + (qd1 + qd0) / h**2
    return q0, qd0, a2, a3


def reference(vp: ViaPoints, t: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """q_ref(t), qd_ref(t) [len(t), 4] of the spline through the via-points (zero velocities).

    Before t = 0 and after the last knot the reference holds still.
    """
    t = np.asarray(t, dtype=np.float64)
    kt, kq = knots(vp, float(t.max(initial=0.0)))
    seg = np.clip(np.searchsorted(kt, t, side="right") - 1, 0, len(kt) - 2)
    t0, h = kt[seg], kt[seg + 1] - kt[seg]
    q0, q1 = kq[seg], kq[seg + 1]
    zero = np.zeros_like(q0)
    a0, a1, a2, a3 = hermite_coefficients(q0, q1, zero, zero, h[:, None])
    s = np.clip(t - t0, 0.0, h)[:, None]
    q = a0 + a1 * s + a2 * s**2 + a3 * s**3
    qd = a1 + 2 * a2 * s + 3 * a3 * s**2
    return q, qd


def control_sequence(theta, n_steps: int, dt: float, cfg: PolicyConfig = PolicyConfig(),
                     warn: bool = True, substeps: int = 1) -> tuple[np.ndarray, list[str]]:
    """The MuJoCo control sequence [n_steps, 8] = (q_ref, qd_ref) of physics steps of `dt`, and the clips.

    The control applied during step k (from t_k to t_k + dt) is the reference at the start of
    its control tick, (k // substeps) * (dt * substeps) (substeps 1: at t_k).
    """
    vp = to_viapoints(theta, cfg, warn=warn)
    k = np.arange(n_steps)
    q, qd = reference(vp, (k // substeps) * (dt * substeps))
    return np.concatenate([q, qd], axis=1), vp.clipped
