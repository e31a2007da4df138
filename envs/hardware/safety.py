"""Safety checks of a rollout request, failing closed; used by BOTH the server and the client.

[thesis] 5.1 (the WAM's limits), 4.1 (via-points kept inside the joint limits with a margin).
Nothing here clips: a request that fails any check is rejected with a `Rejection` naming the
check, the joint and the time (s into the trajectory) where it failed. The checks (`CHECKS`,
in the order SafetyChecker runs them): schema, shape, finite, bounds, joint_position,
joint_velocity, joint_acceleration, torque, workspace, start_state.

A `CheckedTrajectory` is the only thing a backend executes: its arrays are read-only and carry
a SHA-256 digest taken at check time, and the backend verifies the digest before it moves, so
the executed array is exactly the checked one (never re-derived from the parameters).
"""

from __future__ import annotations

import dataclasses
import hashlib
import math
from dataclasses import dataclass, field

import mujoco
import numpy as np

from envs.config import ControllerConfig, ModelConfig
from envs.model import Indices, build_model
from envs.policy import (
    LOWER, N_PARAMS, PARAMS, UPPER, PolicyConfig, PolicyParameterError, control_sequence,
    hermite_coefficients, knots, to_viapoints, validate,
)

CHECKS = ("schema", "shape", "finite", "bounds", "joint_position", "joint_velocity",
          "joint_acceleration", "torque", "workspace", "start_state")


class Rejection(Exception):
    """A failed safety check: `check` (one of CHECKS), `joint` (0..3 or None), `time` (s or None)."""

    def __init__(self, check: str, message: str, joint: int | None = None, time: float | None = None):
        assert check in CHECKS, check
        super().__init__(f"rejected by the '{check}' check: {message}")
        self.check, self.joint, self.time, self.detail = check, joint, time, message

    def to_dict(self) -> dict:
        return {"check": self.check, "joint": self.joint, "time": self.time, "message": self.detail}


@dataclass(frozen=True)
class SafetyConfig:
    """Limits of the checks. Every field is a number a lab sets for its robot ([ours] defaults).

    Measured on the thesis movement (sampled at 500 Hz, `python -m envs.hardware.safety`):
    the expert initialisation peaks at |qd| 4.3 rad/s, |qdd| 180 rad/s^2 and an inverse-dynamics
    torque of 1.4x the controller's clip limit on J1; exploration around it with std 0.005
    ([facts]: CMA-ES's step there) reaches 5.0 rad/s, 260 rad/s^2 and 2.0x. The zero-velocity
    spline demands its peak acceleration at every via-point; the PD controller (Kp 300 on J1)
    does not follow it there but lags, and never reaches its torque limit in these rollouts
    (the simulator's torque_limit_fraction is 0). So the inverse dynamics of the *reference*
    overstate the torque actually applied, and the torque check bounds them at
    `torque_fraction` times the clip limit: 1.0 would reject the thesis's own expert
    initialisation. A lab that knows its motors' peak torques puts them in `torque_limit` and
    chooses `torque_fraction` for its controller.
    """

    joint_margin: float = 0.05  # rad inside each joint limit ([thesis] 4.1; PolicyConfig.safety_margin)
    velocity_limit: tuple[float, float, float, float] = (10.0, 10.0, 10.0, 10.0)  # rad/s
    acceleration_limit: tuple[float, float, float, float] = (600.0, 600.0, 600.0, 600.0)  # rad/s^2
    # None: the controller's torque limits (envs.config.ControllerConfig), times torque_fraction
    torque_limit: tuple[float, float, float, float] | None = None
    torque_fraction: float = 3.0
    # the funnel's ball site must stay inside this box (world frame, m) during a rollout
    workspace_low: tuple[float, float, float] = (0.55, -0.45, 0.85)
    workspace_high: tuple[float, float, float] = (1.25, 0.45, 1.75)
    # any motion (also a move to the start) keeps the funnel inside the robot cell (m)
    cell_low: tuple[float, float, float] = (-1.2, -1.2, 0.25)
    cell_high: tuple[float, float, float] = (1.4, 1.2, 2.2)
    start_tolerance: float = 0.02  # rad, measured joints vs the first sample, per joint
    move_velocity: float = 0.3  # rad/s peak joint speed of the move to the start
    move_min_duration: float = 1.0  # s
    auto_move_to_start: bool = True  # False: a start mismatch is rejected instead of moved
    max_duration: float = 130.0  # s, longest trajectory (thesis evaluation: 120 s)

    def __post_init__(self):
        def positive(name, value):
            if not (isinstance(value, (int, float)) and math.isfinite(value) and value > 0):
                raise ValueError(f"SafetyConfig.{name} must be a finite number > 0, got {value!r}")
        for name in ("joint_margin", "torque_fraction", "start_tolerance", "move_velocity",
                     "move_min_duration", "max_duration"):
            positive(name, getattr(self, name))
        for name in ("velocity_limit", "acceleration_limit", "torque_limit"):
            v = getattr(self, name)
            if v is None and name == "torque_limit":
                continue
            if len(v) != 4:
                raise ValueError(f"SafetyConfig.{name} must have 4 entries (one per joint), got {len(v)}")
            for x in v:
                positive(name, x)
        for lo_name, hi_name in (("workspace_low", "workspace_high"), ("cell_low", "cell_high")):
            lo, hi = getattr(self, lo_name), getattr(self, hi_name)
            if len(lo) != 3 or len(hi) != 3 or not all(a < b for a, b in zip(lo, hi)):
                raise ValueError(f"SafetyConfig.{lo_name} < {hi_name} must hold per axis (3 each), got {lo}, {hi}")


def safety_config(**overrides) -> SafetyConfig:
    """SafetyConfig with overrides from YAML (lists become tuples); unknown keys are an error."""
    names = {f.name for f in dataclasses.fields(SafetyConfig)}
    for k in overrides:
        if k not in names:
            raise ValueError(f"unknown safety field '{k}'; allowed: {sorted(names)}")
    fixed = {k: (tuple(float(x) for x in v) if isinstance(v, (list, tuple)) else v) for k, v in overrides.items()}
    return SafetyConfig(**fixed)


@dataclass
class CheckedTrajectory:
    """A sampled trajectory that passed every check: the only input a backend executes.

    ctrl [n, 8] = (q_ref, qd_ref) at t = k dt, exactly the MuJoCo control sequence of the policy
    (envs.policy.control_sequence); qdd [n, 4] the reference acceleration. Read-only arrays.
    """

    kind: str  # "rollout" or "move"
    dt: float
    ctrl: np.ndarray
    qdd: np.ndarray
    digest: str
    params: tuple[float, ...] | None = None
    report: dict = field(default_factory=dict)  # peak values of each check, for the logs

    @property
    def q(self) -> np.ndarray:
        return self.ctrl[:, :4]

    @property
    def qd(self) -> np.ndarray:
        return self.ctrl[:, 4:]

    @property
    def n_steps(self) -> int:
        return self.ctrl.shape[0]

    def verify(self) -> None:
        """Raise if the arrays changed since they were checked (the backend calls this first)."""
        if _digest(self.ctrl, self.qdd) != self.digest:
            raise RuntimeError("trajectory changed after its safety check: refusing to execute it")


def _digest(ctrl: np.ndarray, qdd: np.ndarray) -> str:
    h = hashlib.sha256()
    h.update(np.ascontiguousarray(ctrl, dtype=np.float64).tobytes())
    h.update(np.ascontiguousarray(qdd, dtype=np.float64).tobytes())
    return h.hexdigest()


# ----------------------------------------------------------------------------- parameters
def check_params(params, policy_cfg: PolicyConfig = PolicyConfig()) -> np.ndarray:
    """shape, finite and bounds checks of one parameter vector; returns it as float64 [21]."""
    if isinstance(params, np.ndarray):
        flat = params
    else:
        if not isinstance(params, (list, tuple)):
            raise Rejection("shape", f"params must be a list of {N_PARAMS} numbers, got {type(params).__name__}")
        if any(isinstance(x, (list, tuple, dict)) for x in params):
            raise Rejection("shape", f"params must be a flat list of {N_PARAMS} numbers")
        if not all(isinstance(x, (int, float)) and not isinstance(x, bool) for x in params):
            bad = next(i for i, x in enumerate(params) if not isinstance(x, (int, float)) or isinstance(x, bool))
            raise Rejection("schema", f"params[{bad}] must be a number, got {type(params[bad]).__name__}")
        flat = np.asarray(params, dtype=np.float64)
    if flat.shape != (N_PARAMS,):
        raise Rejection("shape", f"params must have shape ({N_PARAMS},), got {tuple(flat.shape)}")
    flat = flat.astype(np.float64)
    for i in range(N_PARAMS):
        if not np.isfinite(flat[i]):
            raise Rejection("finite", f"parameter {i} '{PARAMS[i].name}' is {flat[i]}")
    for i in range(N_PARAMS):
        p = PARAMS[i]
        if not LOWER[i] <= flat[i] <= UPPER[i]:
            raise Rejection("bounds", f"parameter {i} '{p.name}' = {flat[i]:.6g} {p.unit} is outside "
                            f"[{p.lower}, {p.upper}] {p.unit}", joint=_joint_of(i))
    try:
        validate(flat, policy_cfg)
    except PolicyParameterError as e:
        raise Rejection("bounds", str(e)) from None
    return flat


def _joint_of(i: int) -> int | None:
    name = PARAMS[i].name
    return int(name[-1]) if "_j" in name else None


# ----------------------------------------------------------------------------- sampling
def reference_acceleration(vp, t: np.ndarray) -> np.ndarray:
    """qdd_ref(t) [len(t), 4] of the zero-velocity cubic spline (same segments as policy.reference)."""
    kt, kq = knots(vp, float(t.max(initial=0.0)))
    seg = np.clip(np.searchsorted(kt, t, side="right") - 1, 0, len(kt) - 2)
    h = kt[seg + 1] - kt[seg]
    q0, q1 = kq[seg], kq[seg + 1]
    zero = np.zeros_like(q0)
    _, _, a2, a3 = hermite_coefficients(q0, q1, zero, zero, h[:, None])
    s = np.clip(t - kt[seg], 0.0, h)[:, None]
    inside = (t >= 0) & (t <= kt[-1])
    return np.where(inside[:, None], 2 * a2 + 6 * a3 * s, 0.0)


def sample_rollout(params: np.ndarray, duration: float, dt: float,
                   policy_cfg: PolicyConfig = PolicyConfig()) -> tuple[np.ndarray, np.ndarray, list[str]]:
    """(ctrl [n, 8], qdd [n, 4], clipped) of the policy at 500 Hz for `duration` seconds."""
    n_steps = int(round(duration / dt))
    ctrl, clipped = control_sequence(params, n_steps, dt, policy_cfg, warn=False)
    vp = to_viapoints(params, policy_cfg, warn=False)
    qdd = reference_acceleration(vp, np.arange(n_steps) * dt)
    return ctrl, qdd, clipped


def plan_move(q_from, q_to, dt: float, cfg: SafetyConfig) -> tuple[np.ndarray, np.ndarray]:
    """A slow cubic move (zero end velocities) from q_from to q_to: (ctrl [n, 8], qdd [n, 4]).

    Its duration makes the peak joint speed (1.5 |dq| / T for a cubic) equal `move_velocity`,
    and at least `move_min_duration`; the last sample is q_to at rest.
    """
    q_from, q_to = np.asarray(q_from, dtype=np.float64), np.asarray(q_to, dtype=np.float64)
    dq = q_to - q_from
    T = max(cfg.move_min_duration, 1.5 * float(np.abs(dq).max()) / cfg.move_velocity)
    n = int(math.ceil(T / dt)) + 1
    s = np.minimum(np.arange(n) * dt, T)[:, None]
    a2, a3 = 3 * dq / T**2, -2 * dq / T**3
    q = q_from + a2 * s**2 + a3 * s**3
    qd = 2 * a2 * s + 3 * a3 * s**2
    qdd = 2 * a2 + 6 * a3 * s
    q[-1], qd[-1], qdd[-1] = q_to, 0.0, 0.0
    return np.concatenate([q, qd], axis=1), qdd


# ----------------------------------------------------------------------------- checks
class SafetyChecker:
    """Samples and checks trajectories against one robot model and SafetyConfig.

    The checks, in the order they run (`CHECKS`):

        schema          the request is a dict with the right fields and types (protocol.py)
        shape           params is a flat list of 21 numbers
        finite          every parameter is finite
        bounds          every parameter inside envs.policy LOWER/UPPER and the policy's own
                        ordering constraints (envs.policy.validate)
        joint_position  the spline sampled at 500 Hz stays within the joint limits minus `joint_margin`
                        (and no via-point needed clipping: what is checked is what the learner asked)
        joint_velocity  |qd| <= velocity_limit per joint
        joint_acceleration  |qdd| <= acceleration_limit per joint
        torque          inverse-dynamics torques (mujoco.mj_inverse on envs.model.build_model) of
                        the sampled (q, qd, qdd) within the controller's torque limits
        workspace       the funnel (site "funnel_ball") inside the workspace box at every sample
        start_state     the trajectory's first sample matches the measured joints within
                        `start_tolerance`; otherwise a slow move to it is planned (`plan_move`) and
                        checked by all of the above (its own, lower velocity limit; the cell box)
    """

    def __init__(self, cfg: SafetyConfig | None = None, model_cfg: ModelConfig | None = None,
                 policy_cfg: PolicyConfig | None = None):
        self.cfg = cfg or SafetyConfig()
        self.model_cfg = model_cfg or ModelConfig()
        self.policy_cfg = policy_cfg or PolicyConfig()
        self.model = build_model(self.model_cfg)
        self.ix = Indices(self.model)
        # trajectories are sampled at the controller's tick (the WAM's 500 Hz), not at the
        # physics step: the twin holds each tick over physics.substeps steps, as the simulator
        self.dt = float(self.model_cfg.physics.control_timestep)
        self._data = mujoco.MjData(self.model)
        limit = self.cfg.torque_limit or ControllerConfig().torque_limit
        if self.cfg.torque_limit is None:
            limit = self.model_cfg.controller.torque_limit
        self.torque_limit = np.asarray(limit, dtype=np.float64) * self.cfg.torque_fraction
        self.joint_range = np.asarray(self.model_cfg.arm.joint_range, dtype=np.float64)

    # one rollout request: params -> CheckedTrajectory (raises Rejection)
    def check_rollout(self, params, duration: float) -> CheckedTrajectory:
        theta = check_params(params, self.policy_cfg)
        if not (isinstance(duration, (int, float)) and math.isfinite(duration)
                and 0 < duration <= self.cfg.max_duration):
            raise Rejection("schema", f"time_limit must be in (0, {self.cfg.max_duration}] s, got {duration!r}")
        if duration < self.dt * (1 - 1e-9):
            raise Rejection("schema", f"time_limit {duration!r} s is shorter than one control tick ({self.dt} s)")
        ctrl, qdd, clipped = sample_rollout(theta, float(duration), self.dt, self.policy_cfg)
        if len(ctrl) == 0:
            raise Rejection("schema", f"time_limit {duration!r} s gives no control tick")
        if clipped:
            raise Rejection("joint_position", "via-points within the joint margin of a limit would be "
                            "clipped (rejected, never clipped): " + "; ".join(clipped),
                            joint=int(clipped[0].split("joint ")[1][0]))
        report = self.check_samples(ctrl, qdd, self.cfg.velocity_limit, self.cfg.workspace_low,
                                    self.cfg.workspace_high, "workspace")
        return _freeze("rollout", self.dt, ctrl, qdd, tuple(float(x) for x in theta), report)

    def check_move(self, q_from, q_to) -> CheckedTrajectory:
        """The move to the start: planned slow, then checked like a rollout (cell box)."""
        q_from = np.asarray(q_from, dtype=np.float64)
        if q_from.shape != (4,) or not np.all(np.isfinite(q_from)):
            raise Rejection("start_state", f"measured joints must be 4 finite numbers, got {q_from!r}")
        for j in range(4):
            lo, hi = self.joint_range[j]
            if not lo <= q_from[j] <= hi:
                raise Rejection("start_state", f"measured joint {j} = {q_from[j]:.4f} rad is outside its "
                                f"range [{lo}, {hi}]: the robot is in an unknown state", joint=j, time=0.0)
        ctrl, qdd = plan_move(q_from, q_to, self.dt, self.cfg)
        vel = tuple(min(v, 1.5 * self.cfg.move_velocity) for v in self.cfg.velocity_limit)
        report = self.check_samples(ctrl, qdd, vel, self.cfg.cell_low, self.cfg.cell_high, "workspace",
                                    margin_from_start=True)
        return _freeze("move", self.dt, ctrl, qdd, None, report)

    def start_mismatch(self, q_measured, traj: CheckedTrajectory) -> int | None:
        """The first joint whose measured value differs from the trajectory start, or None."""
        d = np.abs(np.asarray(q_measured, dtype=np.float64) - traj.q[0])
        bad = np.nonzero(~(d <= self.cfg.start_tolerance))[0]
        return int(bad[0]) if bad.size else None

    def check_samples(self, ctrl: np.ndarray, qdd: np.ndarray, velocity_limit, box_low, box_high,
                      box_check: str, margin_from_start: bool = False) -> dict:
        """joint_position, joint_velocity, joint_acceleration, torque and workspace on samples."""
        dt = self.dt
        q, qd = ctrl[:, :4], ctrl[:, 4:]
        if not (np.all(np.isfinite(ctrl)) and np.all(np.isfinite(qdd))):
            raise Rejection("finite", "the sampled trajectory has non-finite values")
        m = self.cfg.joint_margin
        lo, hi = self.joint_range[:, 0] + m, self.joint_range[:, 1] - m
        if margin_from_start:
            # a move starting inside the margin (e.g. from the resting pose) may stay there, never go further out
            lo = np.minimum(lo, q[0])
            hi = np.maximum(hi, q[0])
        bad = (q < lo - 1e-12) | (q > hi + 1e-12)
        if bad.any():
            k, j = _first(bad)
            raise Rejection("joint_position", f"joint {j} at {q[k, j]:.4f} rad leaves [{lo[j]:.4f}, {hi[j]:.4f}] "
                            f"(limits minus {m} rad)", joint=j, time=k * dt)
        vl = np.asarray(velocity_limit)
        bad = np.abs(qd) > vl
        if bad.any():
            k, j = _first(bad)
            raise Rejection("joint_velocity", f"joint {j} speed {abs(qd[k, j]):.3f} rad/s exceeds {vl[j]} rad/s",
                            joint=j, time=k * dt)
        al = np.asarray(self.cfg.acceleration_limit)
        bad = np.abs(qdd) > al
        if bad.any():
            k, j = _first(bad)
            raise Rejection("joint_acceleration", f"joint {j} acceleration {abs(qdd[k, j]):.1f} rad/s^2 exceeds "
                            f"{al[j]} rad/s^2", joint=j, time=k * dt)
        tau, funnel = self.inverse_dynamics(q, qd, qdd)
        bad = np.abs(tau) > self.torque_limit
        if bad.any():
            k, j = _first(bad)
            raise Rejection("torque", f"joint {j} needs {tau[k, j]:.2f} N m by inverse dynamics, limit "
                            f"{self.torque_limit[j]:.2f} N m", joint=j, time=k * dt)
        blo, bhi = np.asarray(box_low), np.asarray(box_high)
        bad = (funnel < blo) | (funnel > bhi)
        if bad.any():
            k, axis = _first(bad)
            raise Rejection(box_check, f"funnel at {np.round(funnel[k], 4).tolist()} m leaves the box "
                            f"{list(blo)}..{list(bhi)} along {'xyz'[axis]}", time=k * dt)
        return {"peak_velocity": np.abs(qd).max(axis=0).tolist(), "peak_acceleration": np.abs(qdd).max(axis=0).tolist(),
                "peak_torque_fraction": (np.abs(tau).max(axis=0) / self.torque_limit).tolist(),
                "funnel_low": funnel.min(axis=0).tolist(), "funnel_high": funnel.max(axis=0).tolist()}

    def inverse_dynamics(self, q, qd, qdd) -> tuple[np.ndarray, np.ndarray]:
        """Joint torques [n, 4] for the arm to follow (q, qd, qdd) exactly, and the funnel site
        position [n, 3]. Uses mj_inverse on the robot model; the balls are parked out of contact
        (their 50 g is neglected, as the controller's gravity compensation does)."""
        model, d, ix = self.model, self._data, self.ix
        mujoco.mj_resetData(model, d)
        for b, adr in enumerate(ix.ball_qpos):
            d.qpos[adr:adr + 3] = (3.0 + b, 3.0, 3.0)
            d.qpos[adr + 3:adr + 7] = (1, 0, 0, 0)
        n = q.shape[0]
        tau = np.empty((n, 4))
        funnel = np.empty((n, 3))
        aq, av = ix.arm_qpos, ix.arm_qvel
        site = ix.funnel_site
        for k in range(n):
            d.qpos[aq] = q[k]
            d.qvel[av] = qd[k]
            d.qacc[av] = qdd[k]
            mujoco.mj_inverse(model, d)
            tau[k] = d.qfrc_inverse[av]
            funnel[k] = d.site_xpos[site]
        return tau, funnel


def _first(mask: np.ndarray) -> tuple[int, int]:
    k = int(np.nonzero(mask.any(axis=1))[0][0])
    return k, int(np.nonzero(mask[k])[0][0])


def _freeze(kind, dt, ctrl, qdd, params, report) -> CheckedTrajectory:
    ctrl = np.array(ctrl, dtype=np.float64, copy=True)
    qdd = np.array(qdd, dtype=np.float64, copy=True)
    ctrl.setflags(write=False)
    qdd.setflags(write=False)
    return CheckedTrajectory(kind, dt, ctrl, qdd, _digest(ctrl, qdd), params, report)


def measure_peaks(samples: int = 150, std: float = 0.005, duration: float = 2.0, seed: int = 0) -> dict:
    """Peak |qd|, |qdd| and inverse-dynamics torque fraction of the named policies and of
    Gaussian exploration around expert_init (how the SafetyConfig defaults were chosen)."""
    from envs.policies import expert_init, hand_tuned

    loose = SafetyConfig(velocity_limit=(1e6,) * 4, acceleration_limit=(1e9,) * 4, torque_fraction=1e6,
                         workspace_low=(-9.0, -9.0, -9.0), workspace_high=(9.0, 9.0, 9.0))
    c = SafetyChecker(loose)
    c.torque_limit = c.torque_limit / 1e6  # report fractions of the real clip limit
    def peaks(theta):
        ctrl, qdd, _ = sample_rollout(theta, duration, c.dt, c.policy_cfg)
        tau, funnel = c.inverse_dynamics(ctrl[:, :4], ctrl[:, 4:], qdd)
        return (np.abs(ctrl[:, 4:]).max(0), np.abs(qdd).max(0), (np.abs(tau) / c.torque_limit).max(0),
                funnel.min(0), funnel.max(0))
    out = {}
    rng = np.random.default_rng(seed)
    for name, x0 in (("expert_init", expert_init().numpy()), ("hand_tuned", hand_tuned().numpy())):
        v, a, t, lo, hi = peaks(x0)
        out[name] = {"velocity": v.round(3).tolist(), "acceleration": a.round(1).tolist(),
                     "torque_fraction": t.round(3).tolist(), "funnel_low": lo.round(3).tolist(),
                     "funnel_high": hi.round(3).tolist()}
        rows = [peaks(np.clip(x0 + std * rng.standard_normal(N_PARAMS), LOWER, UPPER)) for _ in range(samples)]
        out[f"{name}+N(0,{std}^2) max over {samples}"] = {
            "velocity": np.max([r[0] for r in rows], 0).round(3).tolist(),
            "acceleration": np.max([r[1] for r in rows], 0).round(1).tolist(),
            "torque_fraction": np.max([r[2] for r in rows], 0).round(3).tolist(),
            "funnel_low": np.min([r[3] for r in rows], 0).round(3).tolist(),
            "funnel_high": np.max([r[4] for r in rows], 0).round(3).tolist()}
    return out


if __name__ == "__main__":
    import json
    import os
    import platform
    import sys

    n = int(sys.argv[1]) if len(sys.argv) > 1 else 150
    machine = {"platform": platform.platform(), "cpu_count": os.cpu_count(), "mujoco": mujoco.__version__}
    print(json.dumps({"command": f"python -m envs.hardware.safety {n}", "machine": machine,
                      "defaults": dataclasses.asdict(SafetyConfig()), "peaks": measure_peaks(n)}, indent=1))
