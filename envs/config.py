"""Every physical number of the juggling simulation, as a config field with its source.

Sources, cited in the field comments:
  [thesis]  K. Ploeger, "High Acceleration Reinforcement Learning for Real-World Juggling with
            Binary Rewards", master thesis, TU Darmstadt, 2020; section given where it applies.
  [mr]      github.com/kploeger/mujoco_robots, the thesis's simulator (robot_description/wam4,
            the two-ball file at commit 65b8596).
  [facts]   the public record beyond those two, as gathered for this benchmark (outside this
            repository): the Barrett WAM manual, the lab's public code and later papers; the
            comment gives the item and the value.
  [calibration], [convergence]  results/calibration.json, results/convergence.json.
  [ours]    chosen here; the comment says why and which test or measurement backs it.

The dataclasses are plain and frozen so that they hash (the compiled MjModel is cached on them)
and Hydra can build them from YAML (configs/env/*.yaml mirror these defaults).
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass, field
from typing import Any

Vec3 = tuple[float, float, float]
Vec4 = tuple[float, float, float, float]
Inertia = tuple[float, float, float, float, float, float]  # Ixx Iyy Izz Ixy Ixz Iyz


@dataclass(frozen=True)
class LinkConfig:
    """One rigid link of the arm: its frame relative to its parent and its inertia."""

    pos: Vec3
    quat: Vec4  # (w, x, y, z)
    mass: float
    com: Vec3
    inertia: Inertia


_SQ = math.sqrt(0.5)


def _yaw(angle: float) -> Vec4:
    return (math.cos(angle / 2), 0.0, 0.0, math.sin(angle / 2))


def _roll(angle: float) -> Vec4:
    return (math.cos(angle / 2), math.sin(angle / 2), 0.0, 0.0)


@dataclass(frozen=True)
class ArmConfig:
    """The 4-DoF Barrett WAM: kinematic chain, inertias, joints ([facts] 'Robot' table, from [mr])."""

    # [facts] base: (0, 0, 0.84) in world, yaw +pi/2
    base_pos: Vec3 = (0.0, 0.0, 0.84)
    base_quat: Vec4 = _yaw(math.pi / 2)
    # [facts] inertial table and chain table; [mr] juggling_wam_4dof_2balls.xml at 65b8596
    shoulder_yaw: LinkConfig = LinkConfig(
        pos=(0.0, 0.0, 0.160), quat=_yaw(-math.pi / 2), mass=10.76768767,
        com=(-0.00443422, -0.00066489, 0.03810961),
        inertia=(0.13488033, 0.11328369, 0.11328369, 0.00012485, -0.00213041, 0.00068555))
    # [facts] 0.184 in the two-ball file, 0.186 in the newer one-ball file; the two-ball file is the thesis set-up
    shoulder_pitch: LinkConfig = LinkConfig(
        pos=(0.0, 0.0, 0.184), quat=(_SQ, -_SQ, 0.0, 0.0), mass=3.87493756,
        com=(-0.00236983, -0.01542114, 0.03105614),
        inertia=(0.02140958, 0.01558906, 0.01377875, 0.00002461, -0.00027172, -0.00181920))
    upper_arm: LinkConfig = LinkConfig(
        pos=(0.0, -0.505, 0.0), quat=(_SQ, _SQ, 0.0, 0.0), mass=1.80228141,
        com=(0.03825858, 0.00003309, -0.20750770),
        inertia=(0.06276039, 0.06656967, 0.00689512, -0.00000738, -0.00614574, -0.00001767))
    forearm: LinkConfig = LinkConfig(
        pos=(0.045, 0.0, 0.045), quat=(_SQ, -_SQ, 0.0, 0.0), mass=1.06513649,
        com=(-0.03404529, -0.14053900, -0.00022942),
        inertia=(0.01848577, 0.0045, 0.01968956, -0.00150604, -0.00001741, -0.00002109))
    # [facts] tool base (-0.045, -0.35, 0), +90 deg about x; tool plate (0, 0, 0.008), yaw +pi/2;
    # funnel (0, 0.002, 0.108), -2.092 rad about x
    tool_base_pos: Vec3 = (-0.045, -0.35, 0.0)
    tool_base_quat: Vec4 = (_SQ, _SQ, 0.0, 0.0)
    tool_plate_pos: Vec3 = (0.0, 0.0, 0.008)
    tool_plate_quat: Vec4 = _yaw(math.pi / 2)
    funnel_pos: Vec3 = (0.0, 0.002, 0.108)
    funnel_quat: Vec4 = _roll(-2.092)
    # [facts] funnel tool 0.315 kg, centre of mass (0, 0.01, 0.07) in the funnel frame; its
    # inertia is not given: [ours] a thin cone shell of that mass, rim 84 mm, height 118 mm
    tool_mass: float = 0.315
    tool_com: Vec3 = (0.0, 0.01, 0.07)
    tool_inertia: Inertia = (1.1e-3, 1.1e-3, 1.1e-3, 0.0, 0.0, 0.0)
    # [facts] joint ranges (rad) J0..J3 from [mr]; the manual's are J1 +-2.0, J3 -0.9..3.1
    joint_range: tuple[tuple[float, float], ...] = (
        (-2.6, 2.6), (-1.985, 1.985), (-2.8, 2.8), (-0.9, 3.14159))
    # [facts] frictionloss 0.1 N m on every joint, no damping or armature in [mr]
    frictionloss: float = 0.1
    damping: float = 0.0
    armature: float = 0.0
    # [facts] home position (0, -1.986, 0, 3.146) of [mr] MjWam4 (resting pose; not used by the task)
    home: Vec4 = (0.0, -1.986, 0.0, 3.146)


@dataclass(frozen=True)
class ControllerConfig:
    """PD + gravity compensation at 500 Hz ([thesis] 4.1; gains and limits [facts] from [mr] MjWam4)."""

    kp: Vec4 = (200.0, 300.0, 100.0, 100.0)
    kd: Vec4 = (7.0, 15.0, 5.0, 2.5)
    torque_limit: Vec4 = (150.0, 125.0, 40.0, 60.0)
    # [facts] gravity compensation includes the 0.315 kg tool; [ours] switchable for ablations
    gravity_compensation: bool = True
    # where the torque law is evaluated:
    #   pd_in_step   MuJoCo's position + velocity actuators and actuatorgravcomp compute the torque
    #                from the state of every physics step; the set-point is held over the tick
    #   torque_hold  [thesis] 5.1's 500 Hz torque loop: the torque (PD + gravity compensation,
    #                clipped) is computed from the state at the start of each control tick and held
    #                over the tick's physics steps (envs.torque_hold, a MuJoCo actuator plugin)
    loop: str = "torque_hold"


# [thesis] 5.2: the balls are sand-filled and do not bounce. [ours] The source model's direct
# contact parameters (ball (-160000, -200), funnel (-16000, -300), floor (-16000, -200)) are
# underdamped (damping ratio 0.34-0.42): a ball dropped 1 m onto the floor rebounds 0.145 m.
# So every ball contact uses MuJoCo's (time constant, damping ratio) form at critical damping.
# Physics v1 ([calibration] results/calibration.json, `python -m benchmark.analysis.calibrate`: the
# candidate of 24 whose scores meet the thesis's observations (a)-(d) with expert_init's mean
# catches nearest 2): a 15 ms time constant; a 1 m drop then rebounds 0.8 mm from the floor and
# 2 mm in the funnel, and outcomes converge at 1 ms steps ([convergence] results/convergence.json).
# v0 used 4 ms, the least a 2 ms step allows, and juggled only at that step.
NON_BOUNCING_SOLREF: tuple[float, float] = (0.015, 1.0)


@dataclass(frozen=True)
class FunnelConfig:
    """Funnel end effector ([thesis] 5.2, geometry [facts] 'End effector and balls')."""

    # [facts] wall 30 deg from the axis; inner radius 16.9 mm at 2 mm height; rim 83.8 mm at 117.9 mm
    half_angle_deg: float = 30.0
    bottom_radius: float = 0.0169
    bottom_height: float = 0.002
    rim_height: float = 0.1179
    # [facts] the source builds the cone from 36 convex pieces at 10 deg steps; [ours] 36 box
    # panels, each wider than its share of the rim circumference (overlap factor), so no gap
    # exists anywhere between neighbours (tests/test_simulation.py drops balls on every seam)
    n_panels: int = 36
    panel_overlap: float = 1.25
    # [ours] collision panels are thick and grow outwards from the cone surface, so a ball
    # arriving at 8 m/s (about 16 mm per 2 ms step) cannot tunnel through a wall
    panel_thickness: float = 0.03
    # contact (time constant s, damping ratio): see NON_BOUNCING_SOLREF. [facts] the source's
    # direct (stiffness, damping) is (-16000, -300)
    solref: tuple[float, float] = NON_BOUNCING_SOLREF
    # [mr] sets no friction on the funnel, so MuJoCo's default (1, 0.005, 0.0001) applies; a
    # contact takes the larger of its two geoms' coefficients, so against the funnel the ball
    # slides with friction 1 and rolls with the ball's rolling coefficient ([calibration] kept
    # sliding 1.0 against 0.7). With the ball's 1e-4 instead, a ball dropped
    # into the tilted funnel slides up the far wall and out (measured while building the model,
    # with the settling of envs.simulate._ball_rest_offset at the start pose)
    friction: tuple[float, float, float] = (1.0, 0.005, 0.0001)
    # [facts] a ball resting in the funnel has its centre 0.048035 m along the axis
    ball_site_height: float = 0.048035


@dataclass(frozen=True)
class BallConfig:
    """Russian-style juggling balls ([thesis] 5.2; contact [facts] from [mr])."""

    radius: float = 0.0375  # [thesis] 5.2: 75 mm
    mass: float = 0.05  # [thesis] 5.2: 50 g (37 g of sand); [facts] later models 0.057 / 0.067 kg
    # [facts] source ball condim 6, friction (1e-4, 1e-4, 0.05); its direct solref
    # (-160000, -200) bounces (see NON_BOUNCING_SOLREF), so [ours] the non-bouncing contact
    solref: tuple[float, float] = NON_BOUNCING_SOLREF
    condim: int = 6
    # [calibration] rolling 0.005 (v0 and the source: 0.05; with 0.05 expert_init makes 1.67
    # catches, with 0.005 2.00, both within the thesis's 1-3; chosen as nearest 2)
    friction: tuple[float, float, float] = (1e-4, 1e-4, 0.005)


@dataclass(frozen=True)
class FloorConfig:
    # [ours] NON_BOUNCING_SOLREF; [facts] the source's floor solref is (-16000, -200)
    solref: tuple[float, float] = NON_BOUNCING_SOLREF


@dataclass(frozen=True)
class ReleaseConfig:
    """The second ball's launcher ([thesis] 5.4: mounted 3 m above the floor).

    The rollout starts (t = 0) when the robot starts its stroke movement. On the real robot the
    detected release starts the episode ([thesis] 5.4), so the release happens at or before
    t = 0: `time` is the release time relative to the start, <= 0, and the ball's state at t = 0
    is the ballistic state after -time seconds of free fall.
    """

    # [thesis] 5.4: 3 m above the floor. [ours] lateral position: above the funnel's ball at
    # the stroke movement's catch of ball 2 (stroke via-point 2); found by the search in
    # envs/policies.py's docstring together with `time`
    height: float = 3.0
    x: float = 0.90
    y: float = 0.07
    # [ours] release 0.17 s before the robot starts so that the ball, falling from 3 m, meets
    # the funnel at stroke via-point 2 (t2 = 0.475 s) — detection latency of the launcher
    time: float = -0.17
    velocity: Vec3 = (0.0, 0.0, 0.0)


@dataclass(frozen=True)
class NoiseConfig:
    """Per-rollout randomness of the set-up ([thesis] 5.4: the release is the main source).

    All standard deviations; zero everywhere is the noise-free simulation. Defaults are small,
    of the size the thesis's launcher and the WAM's homing repeatability suggest ([ours]).
    """

    release_pos_std: float = 0.002  # m, per axis x, y, z
    release_vel_std: float = 0.01  # m/s, per axis
    release_time_std: float = 0.002  # s (detection jitter; the release stays at t <= 0)
    init_qpos_std: float = 0.002  # rad, per arm joint

    @property
    def is_zero(self) -> bool:
        return all(v == 0.0 for v in dataclasses.astuple(self))


NOISE_PRESETS: dict[str, NoiseConfig] = {
    "none": NoiseConfig(0.0, 0.0, 0.0, 0.0),
    "default": NoiseConfig(),
}


@dataclass(frozen=True)
class PhysicsConfig:
    # [convergence] v3 (the WAM's held torque, RK4): 2 ms, one step per control tick; the
    # outcome statistics of the named and the v3-learned policies agree with 1 ms, and 1 ms with
    # 0.5 ms (results/physics_v3). v2 (held torque, Euler): 0.5 ms, converged for the named and
    # v1-learned policies but not for v2-learned ones. v1 (the PD inside the step, Euler): 1 ms.
    # v0 and the source model: Euler at 2 ms.
    timestep: float = 0.002
    integrator: str = "RK4"  # [facts] the source model uses Euler; [ours] v3: RK4 (PHYSICS_VERSIONS)
    gravity: float = -9.81  # [facts]
    # [ours] the constraint solver's warm start. Off: every committed result was taken with it
    # off. On, a juggling step is cheaper (fewer Newton iterations; `python -m benchmark.analysis.speed
    # warmstart=true`) and trajectories differ within the solver's tolerance, which over seconds
    # of contact changes outcomes. Either way a rollout split into chunks is bit-identical to one
    # stepped without a break (envs/simulate.py carries the warm start from chunk to chunk).
    warmstart: bool = False
    # [thesis] 5.1: the WAM's controller is a 500 Hz loop. `substeps` physics steps make one
    # control step: the reference (q_ref, qd_ref) is held over them (a zero-order hold of the
    # set-point); the torque is held too (controller.loop=torque_hold) or recomputed by the PD
    # inside every physics step (pd_in_step). The control period is timestep x substeps
    # (v3: 2 ms x 1; v2: 0.5 ms x 4; v1: 1 ms x 2; v0: 2 ms x 1).
    substeps: int = 1
    # the contact solver (MuJoCo's <option> defaults; v0 and v1 use them): friction cone
    # (pyramidal | elliptic), algorithm (Newton | CG | PGS), its iteration cap and tolerance
    cone: str = "pyramidal"
    solver: str = "Newton"
    iterations: int = 100
    tolerance: float = 1e-8

    @property
    def control_timestep(self) -> float:
        return self.timestep * self.substeps


INTEGRATORS = ("Euler", "RK4", "implicit", "implicitfast")
CONTROLLER_LOOPS = ("pd_in_step", "torque_hold")
CONES = ("pyramidal", "elliptic")
SOLVERS = ("Newton", "CG", "PGS")


@dataclass(frozen=True)
class ModelConfig:
    """All that goes into the MJCF model."""

    arm: ArmConfig = field(default_factory=ArmConfig)
    controller: ControllerConfig = field(default_factory=ControllerConfig)
    funnel: FunnelConfig = field(default_factory=FunnelConfig)
    ball: BallConfig = field(default_factory=BallConfig)
    floor: FloorConfig = field(default_factory=FloorConfig)
    physics: PhysicsConfig = field(default_factory=PhysicsConfig)

    def __post_init__(self):
        check_model_config(self)


class ModelConfigError(ValueError):
    """A model field is out of its physical range: the message names the field (from the
    ModelConfig; `model.` before it where the config comes from overrides), its value and the
    allowed range."""

    def under(self, path: str) -> "ModelConfigError":
        """The same error with `path` (e.g. 'model', 'env.model') before the field it names."""
        return ModelConfigError(f"{path}.{self}")


def _check_range(name: str, value: Any, lo: float, hi: float, lo_open: bool = False, unit: str = "",
                 why: str = "") -> None:
    ok = isinstance(value, (int, float)) and not isinstance(value, bool) and math.isfinite(value)
    ok = ok and (value > lo if lo_open else value >= lo) and value <= hi
    if not ok:
        raise ModelConfigError(f"{name} = {value!r} is out of range: allowed {'(' if lo_open else '['}{lo:g}, {hi:g}]"
                               + (f" {unit}" if unit else "") + (f" ({why})" if why else ""))


def _check_int(name: str, value: Any, lo: int, hi: int) -> None:
    if isinstance(value, bool) or not isinstance(value, int) or not lo <= value <= hi:
        raise ModelConfigError(f"{name} = {value!r} is out of range: allowed an integer in [{lo}, {hi}]")


def _check_choice(name: str, value: Any, choices: tuple) -> None:
    if value not in choices:
        raise ModelConfigError(f"{name} = {value!r} is not allowed: allowed one of {list(choices)}")


def _check_solref(name: str, solref: tuple, timestep: float) -> None:
    if len(solref) != 2:
        raise ModelConfigError(f"{name} = {solref!r} is not allowed: allowed (time constant s, damping ratio)")
    tc, ratio = solref
    if isinstance(tc, (int, float)) and tc < 0:  # MuJoCo's direct (-stiffness, -damping) form
        _check_range(f"{name}[1]", ratio, -1e9, 0.0, why="a direct solref's -damping")
        return
    # MuJoCo silently raises a time constant below 2 timesteps to 2 timesteps: refuse instead
    _check_range(f"{name}[0]", tc, 2 * timestep - 1e-12, 1.0, unit="s",
                 why=f"a time constant >= 2 x physics.timestep = {2 * timestep:g} s")
    _check_range(f"{name}[1]", ratio, 0.0, 100.0, lo_open=True, why="a damping ratio")


def check_model_config(cfg: "ModelConfig") -> None:
    """Refuse physically meaningless values before any model is built (names the field)."""
    ph = cfg.physics
    _check_range("physics.timestep", ph.timestep, 0.0, 0.01, lo_open=True, unit="s")
    _check_int("physics.substeps", ph.substeps, 1, 64)
    _check_choice("controller.loop", cfg.controller.loop, CONTROLLER_LOOPS)
    _check_choice("physics.integrator", ph.integrator, INTEGRATORS)
    _check_choice("physics.cone", ph.cone, CONES)
    _check_choice("physics.solver", ph.solver, SOLVERS)
    _check_int("physics.iterations", ph.iterations, 1, 1000)
    _check_range("physics.tolerance", ph.tolerance, 0.0, 1e-2)
    _check_range("physics.gravity", ph.gravity, -20.0, 0.0, unit="m/s^2")
    b = cfg.ball
    _check_range("ball.mass", b.mass, 0.0, 1.0, lo_open=True, unit="kg")
    _check_range("ball.radius", b.radius, 0.0, 0.1, lo_open=True, unit="m")
    _check_choice("ball.condim", b.condim, (1, 3, 4, 6))
    for name, fr in (("ball.friction", b.friction), ("funnel.friction", cfg.funnel.friction)):
        if len(fr) != 3:
            raise ModelConfigError(f"{name} = {fr!r} is not allowed: allowed (sliding, torsional, rolling)")
        for k, v in enumerate(fr):
            _check_range(f"{name}[{k}]", v, 0.0, 10.0)
    for name, sr in (("ball.solref", b.solref), ("funnel.solref", cfg.funnel.solref),
                     ("floor.solref", cfg.floor.solref)):
        _check_solref(name, sr, ph.timestep)
    c = cfg.controller
    for name, vec in (("controller.kp", c.kp), ("controller.kd", c.kd)):
        for k, v in enumerate(vec):
            _check_range(f"{name}[{k}]", v, 0.0, 1e5)
    for k, v in enumerate(c.torque_limit):
        _check_range(f"controller.torque_limit[{k}]", v, 0.0, 1e4, lo_open=True, unit="N m")
    _check_range("arm.frictionloss", cfg.arm.frictionloss, 0.0, 100.0, unit="N m")


@dataclass(frozen=True)
class TaskConfig:
    """The decision problem ([thesis] 5.3, 6.2)."""

    reward_threshold: float = 0.6  # [thesis] 5.3: both balls at least 0.6 m above the floor
    time_limit: float = 10.0  # [thesis] 6.2: a rollout stops after 10 s of juggling
    release: ReleaseConfig = field(default_factory=ReleaseConfig)
    noise: NoiseConfig = field(default_factory=lambda: NOISE_PRESETS["none"])
    # [ours] a ball counts as caught when its centre comes within this distance of the funnel's
    # resting spot after it had been farther than `catch_leave_distance` (hysteresis)
    catch_distance: float = 0.05
    catch_leave_distance: float = 0.12


# --- perturbable parameters ---------------------------------------------------------------
@dataclass(frozen=True)
class Perturbable:
    """A parameter that robustness shifts (envs.model_shift) and model noise (envs.model_noise)
    scale, named by its dotted config field: `ball.mass` is ModelConfig().ball.mass and
    `task.release.height` TaskConfig().release.height. A shift or a draw changes the fields
    through `scaled`, the field overrides of env.model.* / env.task.*; a drawn model gets the
    values in the arrays envs.model.Perturbation writes."""

    name: str
    what: str
    unit: str
    fields: tuple[str, ...] = ()  # the fields it scales together (default: the one its name names)
    component: int | None = None  # of a tuple field, the one component it scales (None: all)
    per_component: bool = False  # one factor per component (the per-joint gains) instead of one

    @property
    def paths(self) -> tuple[str, ...]:
        return self.fields or (self.name,)


#: the perturbable parameters, in the order a model draw takes its uniforms (a new one goes last,
#: so that the draws of the others stay what they are)
PERTURBABLE: tuple[Perturbable, ...] = (
    Perturbable("controller.kp", "the PD gains of the 500 Hz joint controller, one factor per joint", "N m/rad",
                per_component=True),
    Perturbable("controller.kd", "the D gains, one factor per joint", "N m s/rad", per_component=True),
    Perturbable("funnel.friction", "the funnel's sliding friction coefficient (it sets the ball-funnel contact's: "
                "a contact takes the larger of its two geoms' coefficients)", "", component=0),
    Perturbable("ball.friction", "the ball's rolling friction coefficient (likewise the contact's)", "", component=2),
    Perturbable("ball.mass", "both balls' mass (their inertia scales with it)", "kg"),
    Perturbable("ball.radius", "both balls' radius (inertia and collision bounds too)", "m"),
    Perturbable("contact.timeconst", "the time constant of every ball, funnel and floor contact (solref[0]; a "
                "direct (-stiffness, -damping) solref has none and is kept)", "s",
                fields=("ball.solref", "funnel.solref", "floor.solref"), component=0),
    Perturbable("task.release.height", "the launcher's height (the second ball's release)", "m"),
)
PERTURBABLE_BY_NAME: dict[str, Perturbable] = {p.name: p for p in PERTURBABLE}


def perturbable(name: str) -> Perturbable:
    """The parameter of this name; ValueError listing the allowed names."""
    if name not in PERTURBABLE_BY_NAME:
        raise ValueError(f"unknown parameter {name!r}; allowed: {list(PERTURBABLE_BY_NAME)}")
    return PERTURBABLE_BY_NAME[name]


def _field(model_cfg: "ModelConfig", task_cfg: "TaskConfig", path: str) -> Any:
    obj: Any = task_cfg if path.startswith("task.") else model_cfg
    for key in path.removeprefix("task.").split("."):
        obj = getattr(obj, key)
    return obj


def nominal_value(model_cfg: "ModelConfig", task_cfg: "TaskConfig", name: str) -> float | tuple[float, ...]:
    """The value of parameter `name` that a draw scales and records: its first field's (its
    component, if it has one; every component, per_component)."""
    p = perturbable(name)
    value = _field(model_cfg, task_cfg, p.paths[0])
    return value[p.component] if p.component is not None else value


def scaled(model_cfg: "ModelConfig", task_cfg: "TaskConfig", name: str,
           factor: float | tuple[float, ...]) -> tuple["ModelConfig", "TaskConfig"]:
    """(ModelConfig, TaskConfig) with parameter `name` scaled by `factor` (one per component for
    a per_component parameter, or one for all), through the field overrides of env.model.* /
    env.task.*; a component <= 0 (a direct solref's) is kept."""
    p = perturbable(name)
    overrides: dict[str, dict[str, Any]] = {"model": {}, "task": {}}
    for path in p.paths:
        value = _field(model_cfg, task_cfg, path)
        if isinstance(value, tuple):
            fs = tuple(factor) if isinstance(factor, (tuple, list)) else (factor,) * len(value)
            new = tuple(v * f if (p.component is None or k == p.component) and v > 0 else v
                        for k, (v, f) in enumerate(zip(value, fs)))
        else:
            new = value * factor
        root, *keys = (["task"] + path.removeprefix("task.").split(".")) if path.startswith("task.") \
            else (["model"] + path.split("."))
        node = overrides[root]
        for key in keys[:-1]:
            node = node.setdefault(key, {})
        node[keys[-1]] = new
    mcfg = _replace_nested(model_cfg, overrides["model"], "model") if overrides["model"] else model_cfg
    tcfg = _replace_nested(task_cfg, overrides["task"], "task") if overrides["task"] else task_cfg
    return mcfg, tcfg


# --- physics versions ----------------------------------------------------------------------
# Each version is the full set of the fields that any version changes, as overrides of the
# dataclass defaults: so a version reproduces its results bit for bit whatever the defaults
# become. The dataclass defaults are the newest version. Every result names its version.
# the launcher of v0, unchanged in v1 (calibration kept its release time)
_RELEASE_V0 = {"height": 3.0, "x": 0.90, "y": 0.07, "time": -0.17, "velocity": (0.0, 0.0, 0.0)}
PHYSICS_VERSIONS: dict[str, dict[str, dict[str, Any]]] = {
    # the first model: contacts at the 2 ms step's limit (4 ms time constant), the reference
    # and the PD both at 2 ms; juggles only at this step (benchmark.analysis.convergence)
    "v0": {
        "model": {
            "ball": {"mass": 0.05, "radius": 0.0375, "solref": (0.004, 1.0), "condim": 6,
                     "friction": (1e-4, 1e-4, 0.05)},
            "funnel": {"solref": (0.004, 1.0), "friction": (1.0, 0.005, 0.0001)},
            "floor": {"solref": (0.004, 1.0)},
            "physics": {"timestep": 0.002, "substeps": 1, "integrator": "Euler", "warmstart": False,
                        "cone": "pyramidal", "solver": "Newton", "iterations": 100, "tolerance": 1e-8},
            "controller": {"loop": "pd_in_step"},
        },
        "task": {"release": _RELEASE_V0},
    },
    # converged and calibrated: contacts of 15 ms time constant at critical damping, rolling
    # friction 0.005 (results/calibration.json's chosen candidate, scored against [thesis]
    # observations); 1 ms physics steps, 2 per 2 ms control tick (results/convergence.json: the
    # outcome statistics of every policy agree with 0.5 ms and 0.5 ms with 0.25 ms)
    "v1": {
        "model": {
            "ball": {"mass": 0.05, "radius": 0.0375, "solref": (0.015, 1.0), "condim": 6,
                     "friction": (1e-4, 1e-4, 0.005)},
            "funnel": {"solref": (0.015, 1.0), "friction": (1.0, 0.005, 0.0001)},
            "floor": {"solref": (0.015, 1.0)},
            "physics": {"timestep": 0.001, "substeps": 2, "integrator": "Euler", "warmstart": False,
                        "cone": "pyramidal", "solver": "Newton", "iterations": 100, "tolerance": 1e-8},
            "controller": {"loop": "pd_in_step"},
        },
        "task": {"release": _RELEASE_V0},
    },
    # the WAM's own 500 Hz torque loop ([thesis] 5.1): PD + gravity compensation computed from
    # the state at each 2 ms tick and held over it (envs.torque_hold); v1's contacts (18 funnel
    # panels, condim 3 and condim 4 each moved the outcome statistics: family_agreement in
    # results/physics_v2/convergence.json); 0.5 ms physics steps, 4 per tick: the coarsest step
    # whose outcome statistics agree with the next finer step for every policy, and that one's
    # with the one after (chosen_step there; on two more seed sets too, convergence_seed100.json
    # and convergence_v2_seed200.json, where v2's hand_tuned gives 8.83 s at 0.5 ms and 8.61 s at
    # 0.25 ms; v1's hand_tuned, marginal on v2, falls by about 0.5 s per halving, within the
    # intervals of each pair); the thesis observations (a)-(d) hold
    # (results/physics_v2/calibration_v2.json)
    "v2": {
        "model": {
            "ball": {"mass": 0.05, "radius": 0.0375, "solref": (0.015, 1.0), "condim": 6,
                     "friction": (1e-4, 1e-4, 0.005)},
            "funnel": {"solref": (0.015, 1.0), "friction": (1.0, 0.005, 0.0001)},
            "floor": {"solref": (0.015, 1.0)},
            "physics": {"timestep": 0.0005, "substeps": 4, "integrator": "Euler", "warmstart": False,
                        "cone": "pyramidal", "solver": "Newton", "iterations": 100, "tolerance": 1e-8},
            "controller": {"loop": "torque_hold"},
        },
        "task": {"release": _RELEASE_V0},
    },
    # v2's model and controller, integrated by RK4 at the 2 ms control tick (one physics step per
    # tick): every RK4 stage sees the torque computed at the tick's start (envs.torque_hold counts
    # the steps). The arm's trajectory is 2.8e-8 rad from RK4 at 0.0625 ms over the first 50 ms,
    # where v2's Euler at 0.5 ms is 5.0e-4 rad off (results/physics_v3/step_trajectory_cmaes_seed5_v2.json);
    # the outcome statistics of the named and of v3-learned policies at 2 ms agree with 1 ms, and
    # 1 ms's with 0.5 ms's (convergence_v3_named.json, convergence_v3_learned.json there); the
    # thesis observations (a)-(d) hold (calibration_v3.json); a simulated second costs 0.89 x v2's
    # and 1.27 x v1's (cost.json)
    "v3": {
        "model": {
            "ball": {"mass": 0.05, "radius": 0.0375, "solref": (0.015, 1.0), "condim": 6,
                     "friction": (1e-4, 1e-4, 0.005)},
            "funnel": {"solref": (0.015, 1.0), "friction": (1.0, 0.005, 0.0001)},
            "floor": {"solref": (0.015, 1.0)},
            "physics": {"timestep": 0.002, "substeps": 1, "integrator": "RK4", "warmstart": False,
                        "cone": "pyramidal", "solver": "Newton", "iterations": 100, "tolerance": 1e-8},
            "controller": {"loop": "torque_hold"},
        },
        "task": {"release": _RELEASE_V0},
    },
}
DEFAULT_PHYSICS = "v3"  # the dataclass defaults above are this version's values


def physics_configs(version: str = DEFAULT_PHYSICS, model: dict | None = None,
                    task: dict | None = None) -> tuple["ModelConfig", "TaskConfig"]:
    """(ModelConfig, TaskConfig) of a physics version with field overrides on top, e.g.
    physics_configs("v1", model={"ball": {"mass": 0.057}}). Errors name the field."""
    if version not in PHYSICS_VERSIONS:
        raise ValueError(f"physics must be one of {sorted(PHYSICS_VERSIONS)} (got {version!r})")
    preset = PHYSICS_VERSIONS[version]
    mcfg = _replace_nested(ModelConfig(), preset.get("model", {}), "model")
    tcfg = _replace_nested(TaskConfig(), preset.get("task", {}), "task")
    if model:
        mcfg = _replace_nested(mcfg, dict(model), "model")
    if task:
        tcfg = _replace_nested(tcfg, dict(task), "task")
    return mcfg, tcfg


def env_configs(physics: str | None = None, model: dict | None = None, task: dict | None = None,
                model_cfg: "ModelConfig | None" = None,
                task_cfg: "TaskConfig | None" = None) -> tuple["ModelConfig", "TaskConfig"]:
    """The configs an env runs: `model_cfg` / `task_cfg` where given, else those of the physics
    version (default DEFAULT_PHYSICS); then the `model` / `task` field overrides on top (fields
    that are None, as a command line's sparse schema leaves them, keep their values)."""
    model, task = _prune(model), _prune(task)
    mcfg, tcfg = physics_configs(physics or DEFAULT_PHYSICS)
    mcfg, tcfg = model_cfg or mcfg, task_cfg or tcfg
    if model:
        mcfg = _replace_nested(mcfg, dict(model), "model")
    if task:
        tcfg = _replace_nested(tcfg, dict(task), "task")
    return mcfg, tcfg


def _prune(tree: dict | None) -> dict | None:
    """A nested dict without its None leaves and the groups they leave empty."""
    if not tree:
        return None
    out = {}
    for k, v in dict(tree).items():
        if isinstance(v, dict):
            v = _prune(v)
        if v is not None:
            out[k] = v
    return out or None


def physics_version(model_cfg: "ModelConfig", task_cfg: "TaskConfig | None" = None,
                    base: str | None = None) -> str:
    """The name of the version these configs are (noise, time limit and threshold aside), or
    '<base>+custom' ('custom' without a base) when a field differs from every version."""
    for name in PHYSICS_VERSIONS:
        m, t = physics_configs(name)
        if m == model_cfg and (task_cfg is None or t.release == task_cfg.release):
            return name
    return f"{base}+custom" if base else "custom"


def _replace_nested(obj: Any, overrides: dict[str, Any], path: str = "") -> Any:
    """dataclasses.replace for nested frozen dataclasses from a nested dict (YAML, Hydra); an
    error names the field by its dotted path from `path` (e.g. model.ball.mass), its value and
    what it allows."""
    fields = {f.name: f for f in dataclasses.fields(obj)}
    changes = {}
    for key, value in overrides.items():
        name = f"{path}.{key}" if path else key
        if key not in fields:
            allowed = ", ".join(f"{path}.{k}" if path else k for k in fields)
            raise ValueError(f"unknown key {name!r} (= {value!r}); allowed: {allowed}")
        current = getattr(obj, key)
        if dataclasses.is_dataclass(current) and isinstance(value, dict):
            changes[key] = _replace_nested(current, value, name)
        elif dataclasses.is_dataclass(current) and dataclasses.is_dataclass(value):
            changes[key] = value
        elif dataclasses.is_dataclass(current):
            raise ValueError(f"{name} = {value!r} is not allowed: {name} is a group of fields "
                             f"{sorted(f.name for f in dataclasses.fields(current))}")
        elif isinstance(current, tuple):
            if not isinstance(value, (list, tuple)) or len(value) != len(current):
                raise ValueError(f"{name} must be a list of {len(current)} values (got {value!r})")
            changes[key] = _to_tuple(value)
        elif isinstance(current, bool):
            if not isinstance(value, bool):
                raise ValueError(f"{name} must be true or false (got {value!r})")
            changes[key] = value
        elif isinstance(current, int):
            if isinstance(value, bool) or not isinstance(value, (int, float)) or value != int(value):
                raise ValueError(f"{name} must be an int (got {value!r})")
            changes[key] = int(value)
        elif isinstance(current, float):
            if isinstance(value, bool) or not isinstance(value, (int, float)):
                raise ValueError(f"{name} must be a number (got {value!r})")
            changes[key] = float(value)
        else:
            changes[key] = type(current)(value) if isinstance(current, str) else value
    try:
        return dataclasses.replace(obj, **changes)
    except ModelConfigError as exc:  # ModelConfig's checks name the field from its root: from `path`
        if path and not str(exc).startswith(f"{path}."):
            raise exc.under(path) from None
        raise


def _to_tuple(value: Any) -> Any:
    if isinstance(value, (list, tuple)):
        return tuple(_to_tuple(v) for v in value)
    return float(value) if isinstance(value, int) else value


def model_config(**overrides: Any) -> ModelConfig:
    """ModelConfig() with nested overrides, e.g. model_config(ball={'mass': 0.057})."""
    return _replace_nested(ModelConfig(), overrides)


def task_config(noise: str | dict | NoiseConfig | None = None, **overrides: Any) -> TaskConfig:
    """TaskConfig with a noise preset name ('none', 'default') or explicit noise fields."""
    cfg = _replace_nested(TaskConfig(), overrides)
    if noise is None:
        return cfg
    if isinstance(noise, str):
        if noise not in NOISE_PRESETS:
            raise ValueError(f"noise must be one of {sorted(NOISE_PRESETS)} (got {noise!r})")
        noise = NOISE_PRESETS[noise]
    elif isinstance(noise, dict):
        noise = _replace_nested(NOISE_PRESETS["default"], noise)
    return dataclasses.replace(cfg, noise=noise)


def resolve_task_config(task_cfg: TaskConfig | None = None, noise: str | dict | NoiseConfig | None = None,
                        time_limit: float | None = None, reward_threshold: float | None = None) -> TaskConfig:
    """The TaskConfig an env runs: `task_cfg` (default TaskConfig()) with the env's own arguments
    on top (None keeps the field). Errors name the argument and its allowed range."""
    overrides: dict[str, Any] = {}
    if time_limit is not None:
        if not (isinstance(time_limit, (int, float)) and time_limit > 0):
            raise ValueError(f"time_limit must be a number of seconds > 0 (got {time_limit!r})")
        overrides["time_limit"] = float(time_limit)
    if reward_threshold is not None:
        if not (isinstance(reward_threshold, (int, float)) and reward_threshold > 0):
            raise ValueError(f"reward_threshold must be a height in m > 0 (got {reward_threshold!r})")
        overrides["reward_threshold"] = float(reward_threshold)
    cfg = dataclasses.replace(task_cfg or TaskConfig(), **overrides)
    if noise is not None:
        cfg = dataclasses.replace(cfg, noise=task_config(noise=noise).noise)
    return cfg
