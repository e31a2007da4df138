"""The MJCF model of the juggling WAM, generated from `envs.config.ModelConfig`.

Built from MuJoCo primitives only: capsules for the links (visual), a ring of box panels for the
funnel, spheres for the balls. The controller lives inside the model ([facts] 'Controller'):
per joint a position actuator (kp) and a velocity actuator (kd), gravity compensation routed
through the actuators (`actuatorgravcomp`) and the joint's `actuatorfrcrange` clipping the sum,
which is exactly tau = clip(Kp (q_ref - q) + Kd (qd_ref - qd) + g(q), -limit, limit) computed
in MuJoCo's own C step from the state of every physics step (controller.loop = pd_in_step).
With controller.loop = torque_hold the same law is computed from the state at the start of each
control tick and held over the tick (envs.torque_hold: p<j> are plugin actuators, v<j> carry
qd_ref and kd with zero gear). Controls either way: ctrl[0:4] = q_ref, ctrl[4:8] = qd_ref.
"""

from __future__ import annotations

import functools
import math

import mujoco
import numpy as np

from envs.config import LinkConfig, ModelConfig

N_JOINTS = 4
JOINT_NAMES = ("J0", "J1", "J2", "J3")
BALL_NAMES = ("ball1", "ball2")
FUNNEL_SITE = "funnel_ball"
HOLD_PLUGIN = "juggling.torque_hold"  # envs.torque_hold.PLUGIN_NAME


def _f(values) -> str:
    return " ".join(f"{float(v):.10g}" for v in np.atleast_1d(values))


def _gravcomp(cfg: ModelConfig) -> int:
    """The bodies' gravcomp attribute: MuJoCo compensates gravity in every step for the PD in the
    step; the torque hold compensates it itself, from the tick's configuration."""
    return int(cfg.controller.gravity_compensation and cfg.controller.loop == "pd_in_step")


def _link(name: str, link: LinkConfig, joint: int, cfg: ModelConfig, inner: str, visual: str) -> str:
    arm = cfg.arm
    lo, hi = arm.joint_range[joint]
    lim = cfg.controller.torque_limit[joint]
    gc = "true" if cfg.controller.loop == "pd_in_step" else "false"
    return f"""
<body name="{name}" pos="{_f(link.pos)}" quat="{_f(link.quat)}" gravcomp="{_gravcomp(cfg)}">
  <inertial pos="{_f(link.com)}" mass="{link.mass:.10g}" fullinertia="{_f(link.inertia)}"/>
  <joint name="{JOINT_NAMES[joint]}" axis="0 0 1" range="{lo:.10g} {hi:.10g}" frictionloss="{arm.frictionloss:.10g}"
         damping="{arm.damping:.10g}" armature="{arm.armature:.10g}" actuatorgravcomp="{gc}"
         actuatorfrclimited="true" actuatorfrcrange="{-lim:.10g} {lim:.10g}"/>
  {visual}
  {inner}
</body>"""


def funnel_panels(cfg: ModelConfig) -> list[tuple[np.ndarray, np.ndarray, np.ndarray]]:
    """(pos, quat, half-size) of each collision panel, in the funnel frame (cone axis = local z).

    Each panel is a box whose inner face is tangent to the cone along one generatrix; the panels
    grow outwards by `panel_thickness`, so the inner surface is a 36-sided pyramid inscribed
    in no gap: neighbouring panels overlap by `panel_overlap` of their share of the rim.
    """
    fc = cfg.funnel
    alpha = math.radians(fc.half_angle_deg)
    length = (fc.rim_height - fc.bottom_height) / math.cos(alpha)  # along the generatrix
    r_mid = fc.bottom_radius + 0.5 * (fc.rim_height - fc.bottom_height) * math.tan(alpha)
    z_mid = 0.5 * (fc.rim_height + fc.bottom_height)
    half_width = fc.panel_overlap * math.pi * (fc.bottom_radius + length * math.sin(alpha)) / fc.n_panels
    half_thick = 0.5 * fc.panel_thickness
    panels = []
    for k in range(fc.n_panels):
        phi = 2 * math.pi * k / fc.n_panels
        radial = np.array([math.cos(phi), math.sin(phi), 0.0])
        tangent = np.array([-math.sin(phi), math.cos(phi), 0.0])
        # generatrix direction (up the wall) and the wall's outward normal
        along = math.sin(alpha) * radial + math.cos(alpha) * np.array([0.0, 0.0, 1.0])
        normal = math.cos(alpha) * radial - math.sin(alpha) * np.array([0.0, 0.0, 1.0])
        centre = r_mid * radial + np.array([0.0, 0.0, z_mid]) + half_thick * normal
        rot = np.stack([tangent, along, normal], axis=1)  # box axes x, y, z in the funnel frame
        quat = np.empty(4)
        mujoco.mju_mat2Quat(quat, rot.flatten())
        panels.append((centre, quat, np.array([half_width, 0.5 * length, half_thick])))
    return panels


def _funnel(cfg: ModelConfig) -> str:
    fc, arm = cfg.funnel, cfg.arm
    geoms = []
    for k, (pos, quat, size) in enumerate(funnel_panels(cfg)):
        geoms.append(f'<geom name="funnel_panel{k}" class="funnel" type="box" pos="{_f(pos)}" '
                     f'quat="{_f(quat)}" size="{_f(size)}"/>')
    # a plate closing the bottom (the ball cannot reach it, but nothing may pass through)
    geoms.append(f'<geom name="funnel_bottom" class="funnel" type="cylinder" '
                 f'pos="0 0 {fc.bottom_height - 0.004:.10g}" size="{fc.bottom_radius + 0.01:.10g} 0.004"/>')
    # a visual cone: thin panels in the visual class
    alpha = math.radians(fc.half_angle_deg)
    vis = []
    for k, (pos, quat, size) in enumerate(funnel_panels(cfg)):
        normal = np.zeros(3)
        mat = np.zeros(9)
        mujoco.mju_quat2Mat(mat, quat)
        normal = mat.reshape(3, 3)[:, 2]
        vpos = pos - (size[2] - 0.001) * normal
        vis.append(f'<geom class="visual_funnel" type="box" pos="{_f(vpos)}" quat="{_f(quat)}" '
                   f'size="{size[0]:.6g} {size[1]:.6g} 0.001"/>')
    del alpha
    return f"""
<body name="funnel" pos="{_f(arm.funnel_pos)}" quat="{_f(arm.funnel_quat)}" gravcomp="{_gravcomp(cfg)}">
  <inertial pos="{_f(arm.tool_com)}" mass="{arm.tool_mass:.10g}" fullinertia="{_f(arm.tool_inertia)}"/>
  {''.join(geoms)}
  {''.join(vis)}
  <site name="{FUNNEL_SITE}" pos="0 0 {fc.ball_site_height:.10g}" size="0.005"/>
  <site name="funnel_rim" pos="0 0 {fc.rim_height:.10g}" size="0.004"/>
</body>"""


def _solver(ph) -> str:
    """The solver attributes of <option> that differ from MuJoCo's defaults (none for v0 and v1,
    whose MJCF stays as it was)."""
    attrs = []
    for name, default in (("cone", "pyramidal"), ("solver", "Newton"), ("iterations", 100), ("tolerance", 1e-8)):
        value = getattr(ph, name)
        if value != default:
            attrs.append(f' {name}="{value:.10g}"' if isinstance(value, float) else f' {name}="{value}"')
    return "".join(attrs)


def build_mjcf(cfg: ModelConfig) -> str:
    """The MJCF text of the whole scene for `cfg`."""
    arm, ctl, ball, ph = cfg.arm, cfg.controller, cfg.ball, cfg.physics
    tool = f"""
<body name="tool_base" pos="{_f(arm.tool_base_pos)}" quat="{_f(arm.tool_base_quat)}">
  <geom class="visual" type="cylinder" size="0.045 0.004"/>
  <body name="tool_plate" pos="{_f(arm.tool_plate_pos)}" quat="{_f(arm.tool_plate_quat)}">
    <geom class="visual" type="cylinder" pos="0 0 0.04" size="0.012 0.04"/>
    {_funnel(cfg)}
  </body>
</body>"""
    forearm = _link("forearm", arm.forearm, 3, cfg, tool,
                    '<geom class="visual" type="capsule" fromto="-0.045 0 0 -0.045 -0.35 0" size="0.03"/>')
    upper = _link("upper_arm", arm.upper_arm, 2, cfg, forearm,
                  '<geom class="visual" type="capsule" fromto="0 0 0 0.045 0 -0.55" size="0.045"/>')
    pitch = _link("shoulder_pitch", arm.shoulder_pitch, 1, cfg, upper,
                  '<geom class="visual" type="capsule" fromto="0 0 0 0 -0.45 0" size="0.06"/>')
    yaw = _link("shoulder_yaw", arm.shoulder_yaw, 0, cfg, pitch,
                '<geom class="visual" type="cylinder" pos="0 0 0.09" size="0.08 0.09"/>')
    balls = "".join(f"""
<body name="{name}" pos="{1.0 + i:.3f} 1 0.2">
  <freejoint name="{name}"/>
  <geom name="{name}" class="ball" rgba="{'0.9 0.2 0.1 1' if i == 0 else '0.1 0.4 0.9 1'}"/>
</body>""" for i, name in enumerate(BALL_NAMES))
    acts, extension = [], ""
    if ctl.loop == "pd_in_step":
        for j, name in enumerate(JOINT_NAMES):
            acts.append(f'<position name="p{j}" joint="{name}" kp="{ctl.kp[j]:.10g}"/>')
        for j, name in enumerate(JOINT_NAMES):
            acts.append(f'<velocity name="v{j}" joint="{name}" kv="{ctl.kd[j]:.10g}"/>')
    else:  # envs.torque_hold: p<j> hold the tick's torque; v<j> carry qd_ref and kd (zero gear)
        inst = "".join(
            f'<instance name="hold{j}"><config key="substeps" value="{ph.substeps}"/>'
            f'<config key="gravcomp" value="{int(ctl.gravity_compensation)}"/></instance>'
            for j in range(len(JOINT_NAMES)))
        extension = f'<extension><plugin plugin="{HOLD_PLUGIN}">{inst}</plugin></extension>'
        for j, name in enumerate(JOINT_NAMES):
            acts.append(f'<plugin name="p{j}" joint="{name}" instance="hold{j}"/>')
        for j, name in enumerate(JOINT_NAMES):
            acts.append(f'<velocity name="v{j}" joint="{name}" kv="{ctl.kd[j]:.10g}" gear="0"/>')
    sensors = []
    for name in BALL_NAMES:
        sensors.append(f'<framepos name="{name}_pos" objtype="body" objname="{name}"/>')
        sensors.append(f'<framepos name="{name}_rel" objtype="body" objname="{name}" '
                       f'reftype="site" refname="{FUNNEL_SITE}"/>')
    # the funnel's velocity; its peak acceleration is the finite difference over one 2 ms step
    # (a framelinacc sensor would cost an extra RNE pass, 20 % of every step)
    sensors.append(f'<framelinvel name="funnel_vel" objtype="site" objname="{FUNNEL_SITE}"/>')
    for name in JOINT_NAMES:
        sensors.append(f'<jointactuatorfrc name="tau_{name}" joint="{name}"/>')
    flags = '<flag warmstart="disable"/>' if not ph.warmstart else ""
    return f"""<mujoco model="wam4_juggling">
<compiler angle="radian" autolimits="true"/>{extension}
<option timestep="{ph.timestep:.10g}" integrator="{ph.integrator}" gravity="0 0 {ph.gravity:.10g}"{_solver(ph)}>{flags}</option>
<visual><global offwidth="1280" offheight="720"/><quality shadowsize="2048"/></visual>
<default>
  <default class="visual"><geom contype="0" conaffinity="0" group="1" rgba="0.75 0.75 0.78 1" mass="0"/></default>
  <default class="visual_funnel"><geom contype="0" conaffinity="0" group="1" rgba="0.95 0.75 0.2 0.55" mass="0"/></default>
  <default class="funnel"><geom contype="1" conaffinity="1" group="3" rgba="0.9 0.7 0.1 0.3" mass="0"
      solref="{_f(cfg.funnel.solref)}" friction="{_f(cfg.funnel.friction)}" condim="{ball.condim}"/></default>
  <default class="ball"><geom type="sphere" size="{ball.radius:.10g}" mass="{ball.mass:.10g}" contype="1" conaffinity="1"
      solref="{_f(ball.solref)}" friction="{_f(ball.friction)}" condim="{ball.condim}"/></default>
</default>
<asset>
  <texture name="grid" type="2d" builtin="checker" width="512" height="512" rgb1="0.25 0.27 0.3" rgb2="0.3 0.32 0.35"/>
  <material name="grid" texture="grid" texrepeat="8 8" reflectance="0.1"/>
</asset>
<worldbody>
  <light pos="1 -1 4" dir="-0.2 0.2 -1" directional="true"/>
  <geom name="floor" type="plane" size="4 4 0.1" material="grid" solref="{_f(cfg.floor.solref)}" contype="1" conaffinity="1"/>
  <site name="launcher" pos="0 0 -1" size="0.01"/>
  <body name="base" pos="{_f(arm.base_pos)}" quat="{_f(arm.base_quat)}">
    <geom class="visual" type="box" pos="0 0 -0.42" size="0.12 0.12 0.42" rgba="0.3 0.3 0.32 1"/>
    <geom class="visual" type="cylinder" pos="0 0 0.16" size="0.09 0.16"/>
    {yaw}
  </body>
  {balls}
</worldbody>
<actuator>{''.join(acts)}</actuator>
<sensor>{''.join(sensors)}</sensor>
</mujoco>"""


@functools.lru_cache(maxsize=16)
def build_model(cfg: ModelConfig | None = None) -> mujoco.MjModel:
    """The compiled model for `cfg` (cached: the same config gives the same MjModel object)."""
    cfg = cfg or ModelConfig()
    if cfg.controller.loop == "pd_in_step":
        return mujoco.MjModel.from_xml_string(build_mjcf(cfg))
    from envs import torque_hold

    torque_hold.ensure_loaded()
    model = mujoco.MjModel.from_xml_string(build_mjcf(cfg))
    # the plugin reads kp where a position actuator keeps it (MJCF gives a plugin actuator no
    # gains), so Perturbation sets the gains of both controller loops alike
    p = np.arange(N_JOINTS)
    model.actuator_gainprm[p, 0] = cfg.controller.kp
    model.actuator_biasprm[p, 1] = -np.asarray(cfg.controller.kp)
    return model


class Perturbation:
    """Writes the values of envs.config.PERTURBABLE parameters into a copy of a model built by
    `build_model` (envs.model_noise's per-rollout models): the arrays build_mjcf sets from each
    field, from the nominal model's (`base`) every time, then mj_setConst for the derived
    constants (subtree masses, inverse weights, mean inertia). `values` and `factors` map each
    parameter's name to its value(s) and to the factor(s) on the nominal value."""

    #: the arrays `apply` writes, reset to the nominal model's before every draw
    ARRAYS = ("actuator_gainprm", "actuator_biasprm", "geom_friction", "geom_size", "geom_rbound", "geom_aabb",
              "geom_solref", "body_mass", "body_inertia")

    def __init__(self, base: mujoco.MjModel):
        self.base = base
        self._data = mujoco.MjData(base)
        geom = lambda n: base.geom(n).id  # noqa: E731
        self.ball_geoms = np.array([geom(n) for n in BALL_NAMES])
        self.ball_bodies = np.array([base.body(n).id for n in BALL_NAMES])
        names = [base.geom(i).name for i in range(base.ngeom)]
        self.funnel_geoms = np.array([i for i, n in enumerate(names) if n.startswith("funnel_panel") or n == "funnel_bottom"])
        self.contact_geoms = np.concatenate([self.ball_geoms, self.funnel_geoms, [geom("floor")]])
        self.pos_act = np.arange(N_JOINTS)  # actuators p0..p3, then v0..v3
        self.vel_act = np.arange(N_JOINTS, 2 * N_JOINTS)

    def apply(self, m: mujoco.MjModel, values, factors) -> mujoco.MjModel:
        b = self.base
        for name in self.ARRAYS:
            getattr(m, name)[:] = getattr(b, name)
        kp, kd = np.asarray(values["controller.kp"]), np.asarray(values["controller.kd"])
        m.actuator_gainprm[self.pos_act, 0] = kp
        m.actuator_biasprm[self.pos_act, 1] = -kp
        m.actuator_gainprm[self.vel_act, 0] = kd
        m.actuator_biasprm[self.vel_act, 2] = -kd
        m.geom_friction[self.funnel_geoms, 0] = values["funnel.friction"]
        m.geom_friction[self.ball_geoms, 2] = values["ball.friction"]
        radius, mass = values["ball.radius"], values["ball.mass"]
        fr = radius / float(b.geom_size[self.ball_geoms[0], 0])
        fm = mass / float(b.body_mass[self.ball_bodies[0]])
        m.geom_size[self.ball_geoms, 0] = radius
        m.geom_rbound[self.ball_geoms] = radius
        m.geom_aabb[self.ball_geoms, 3:6] = radius
        m.body_mass[self.ball_bodies] = mass
        m.body_inertia[self.ball_bodies] = b.body_inertia[self.ball_bodies] * (fm * fr * fr)
        direct = b.geom_solref[self.contact_geoms, 0] <= 0  # MuJoCo's direct (-k, -b): no time constant
        m.geom_solref[self.contact_geoms, 0] = np.where(
            direct, b.geom_solref[self.contact_geoms, 0],
            b.geom_solref[self.contact_geoms, 0] * factors["contact.timeconst"])
        # task.release.height is the set-up's (envs.simulate), not the model's
        mujoco.mj_setConst(m, self._data)
        return m


class Indices:
    """Addresses into qpos, qvel, ctrl and sensordata of a model built by `build_model`."""

    def __init__(self, model: mujoco.MjModel):
        self.arm_qpos = np.array([model.jnt_qposadr[model.joint(n).id] for n in JOINT_NAMES])
        self.arm_qvel = np.array([model.jnt_dofadr[model.joint(n).id] for n in JOINT_NAMES])
        self.ball_qpos = [int(model.jnt_qposadr[model.joint(n).id]) for n in BALL_NAMES]
        self.ball_qvel = [int(model.jnt_dofadr[model.joint(n).id]) for n in BALL_NAMES]
        self.ball_body = [model.body(n).id for n in BALL_NAMES]
        self.funnel_site = model.site(FUNNEL_SITE).id

        def sens(name: str) -> slice:
            s = model.sensor(name)
            return slice(int(s.adr[0]), int(s.adr[0] + s.dim[0]))

        self.s_ball_pos = [sens(f"{n}_pos") for n in BALL_NAMES]
        self.s_ball_rel = [sens(f"{n}_rel") for n in BALL_NAMES]
        self.s_funnel_vel = sens("funnel_vel")
        self.s_tau = slice(sens("tau_J0").start, sens("tau_J3").stop)
        self.state = StateLayout(model, self)


class StateLayout:
    """Named views into a mjSTATE_FULLPHYSICS state vector: [time, qpos, qvel, act, ...].

    Every index into a recorded or initial state goes through these (dm_control's named views
    are the model), so no file indexes the state by hand. Works on any leading batch dims.
    """

    def __init__(self, model: mujoco.MjModel, ix: "Indices"):
        nq = model.nq
        self.time = 0
        self.arm_q = 1 + ix.arm_qpos  # [4]
        self.arm_qd = 1 + nq + ix.arm_qvel  # [4]
        self.ball_pos = np.array([1 + a + np.arange(3) for a in ix.ball_qpos])  # [2, 3]
        self.ball_quat = np.array([1 + a + 3 + np.arange(4) for a in ix.ball_qpos])  # [2, 4]
        self.ball_vel = np.array([1 + nq + v + np.arange(3) for v in ix.ball_qvel])  # [2, 3] linear
        self.ball_z = self.ball_pos[:, 2].copy()  # [2]

    def arm_positions(self, states: np.ndarray) -> np.ndarray:
        return states[..., self.arm_q]

    def arm_velocities(self, states: np.ndarray) -> np.ndarray:
        return states[..., self.arm_qd]

    def ball_positions(self, states: np.ndarray) -> np.ndarray:
        """[..., 2, 3] ball centres (m)."""
        return states[..., self.ball_pos]

    def ball_velocities(self, states: np.ndarray) -> np.ndarray:
        """[..., 2, 3] ball linear velocities (m/s)."""
        return states[..., self.ball_vel]

    def ball_heights(self, states: np.ndarray) -> np.ndarray:
        """[..., 2] heights of the ball centres above the floor (m)."""
        return states[..., self.ball_z]
