"""Model uncertainty: a randomised model per rollout (`env.model_noise`), drawn from its seed.

The set-up noise (envs.config.NoiseConfig) moves where a rollout starts; model noise moves the
physics it runs on. Each rollout with a seed draws, from its own random stream, one value of
every parameter below, and runs on a copy of the nominal MjModel with those values set (no
Python call per physics step: the copies run in MuJoCo's C threads like the nominal model).

Parameters (each a factor on the physics version's nominal value, except the latency):

  kp, kd             the PD gains of the 500 Hz joint controller, one factor per joint
  funnel_friction    the funnel's sliding friction coefficient (it sets the ball-funnel contact's
                     sliding friction: a contact takes the larger of its two geoms' coefficients)
  rolling_friction   the ball's rolling friction coefficient (likewise the contact's)
  ball_mass          both balls' mass (their inertia scales with it)
  ball_radius        both balls' radius (inertia, collision bounds; ball 1 starts where a ball of
                     that radius touches the funnel wall: its rest spot moves along the funnel's
                     axis by d_radius / sin(half angle), and it settles the rest in the first steps)
  contact_timeconst  the time constant of every ball, funnel and floor contact (solref[0])
  release_height     the launcher's height (the second ball's release)
  latency_ms         a command transport delay: the joint controller receives the set-point
                     (q_ref, qd_ref) `latency_ms` late, i.e. the reference schedule is shifted by
                     that many physics steps (before t = 0 the start set-point, where the robot
                     stands, is held). The measured state is not delayed (the PD acts on the
                     current joint state inside MuJoCo's step).

Distributions, one per parameter (`Dist`):
  normal   factor = 1 + std * z, z a standard normal truncated to [-2, 2] (drawn by its inverse
           CDF from one uniform, so a field's draws never shift another's); support 1 +- 2 std
  uniform  factor uniform on [low, high]
  latency_ms is uniform over the multiples of the physics step in [low, high] ms (v1: 1 ms steps)
A factor's support must lie in [0.5, 2] (a model parameter is uncertain, not unknown); the contact
time constant's must also stay >= 2 physics steps (MuJoCo would silently raise it); the latency
must lie in [0, 2] ms on multiples of the physics step. Specs outside are refused (ValueError
naming the field and the allowed range) before any model is built.

Presets: "none" (the nominal model, bit for bit: no copy is made), "small", "large" (README:
"Model uncertainty"). The draw of rollout seed s uses numpy's SeedSequence(s).spawn(1)[0] (spawn
key (0,)), a stream independent of the set-up noise's default_rng(s): adding model noise does
not change any set-up draw, and a rollout's model is a function of its seed only (not of the
batch, its position in it or the thread count).
"""

from __future__ import annotations

import copy
import dataclasses
import math
from collections.abc import Mapping
from dataclasses import dataclass, field
from statistics import NormalDist
from typing import Any

import mujoco
import numpy as np

TRUNCATE = 2.0  # the normal factor's truncation, in standard deviations
FACTOR_RANGE = (0.5, 2.0)  # where a factor's support must lie
LATENCY_RANGE_MS = (0.0, 2.0)
_PHI_LO = NormalDist().cdf(-TRUNCATE)
_PHI_SPAN = NormalDist().cdf(TRUNCATE) - _PHI_LO
_INV = NormalDist().inv_cdf
KINDS = ("normal", "uniform")


@dataclass(frozen=True)
class Dist:
    """One parameter's distribution: kind 'normal' (factor 1 + std z, z truncated to +-2) or
    'uniform' (on [low, high]; for latency_ms in ms). normal with std 0: the nominal value."""

    kind: str = "normal"
    std: float = 0.0
    low: float = 1.0
    high: float = 1.0

    @property
    def support(self) -> tuple[float, float]:
        if self.kind == "normal":
            return 1.0 - TRUNCATE * self.std, 1.0 + TRUNCATE * self.std
        return self.low, self.high

    @property
    def is_fixed_nominal(self) -> bool:
        return self.support == (1.0, 1.0)

    def value(self, u: float) -> float:
        """The factor for one uniform u in [0, 1)."""
        if self.kind == "normal":
            if self.std == 0.0:
                return 1.0
            p = min(max(_PHI_LO + u * _PHI_SPAN, 1e-300), 1.0 - 1e-16)
            return 1.0 + self.std * min(max(_INV(p), -TRUNCATE), TRUNCATE)
        return self.low + (self.high - self.low) * u

    def describe(self, unit: str = "x nominal") -> str:
        if self.kind == "normal":
            return f"normal std {self.std:g} truncated at +-{TRUNCATE:g} std ({unit})"
        return f"uniform [{self.low:g}, {self.high:g}] ({unit})"


def _n(std: float) -> Dist:
    return Dist("normal", std=std)


def _u(low: float, high: float) -> Dist:
    return Dist("uniform", low=low, high=high)


@dataclass(frozen=True)
class ModelNoiseConfig:
    """Per-rollout model draws (module docstring); the defaults are the nominal model."""

    kp: Dist = field(default_factory=Dist)
    kd: Dist = field(default_factory=Dist)
    funnel_friction: Dist = field(default_factory=Dist)
    rolling_friction: Dist = field(default_factory=Dist)
    ball_mass: Dist = field(default_factory=Dist)
    ball_radius: Dist = field(default_factory=Dist)
    contact_timeconst: Dist = field(default_factory=Dist)
    release_height: Dist = field(default_factory=Dist)
    latency_ms: Dist = field(default_factory=lambda: _u(0.0, 0.0))

    @property
    def is_none(self) -> bool:
        """True when every draw is the nominal model (the simulator then runs the nominal model)."""
        return all(getattr(self, f).is_fixed_nominal for f in FACTOR_FIELDS) and self.latency_ms.support == (0.0, 0.0)


FACTOR_FIELDS = ("kp", "kd", "funnel_friction", "rolling_friction", "ball_mass", "ball_radius",
                 "contact_timeconst", "release_height")
FIELDS = FACTOR_FIELDS + ("latency_ms",)
_COUNT = {"kp": 4, "kd": 4}  # scalars drawn per field (one uniform each, in this order)
N_UNIFORMS = sum(_COUNT.get(f, 1) for f in FIELDS)

# The presets. [facts] = ../shared/facts/wam-juggling-facts.md, [thesis] = Ploeger 2020,
# [ours] = chosen here (no source gives a range; the widths follow benchmark.analysis.robustness's
# +-2 / +-5 / +-10 % shifts, under which the nominal policies lose most of their juggling).
MODEL_NOISE_PRESETS: dict[str, ModelNoiseConfig] = {
    "none": ModelNoiseConfig(),
    "small": ModelNoiseConfig(
        kp=_n(0.02), kd=_n(0.05),  # [ours] gains as set in [facts] (MjWam4); +-4 % / +-10 %
        funnel_friction=_n(0.05),  # [ours] +-10 %; [calibration] kept 1.0 against 0.7
        rolling_friction=_n(0.1),  # [ours] +-20 %; [calibration] chose 0.005 over 0.05
        ball_mass=_n(0.02),  # [thesis] 5.2: 50 g; +-4 % (48-52 g): one ball's sand
        ball_radius=_n(0.01),  # [thesis] 5.2: 75 mm balls; +-2 % (+-0.75 mm): the shell's tolerance
        contact_timeconst=_n(0.05),  # [ours] +-10 % of the calibrated 15 ms
        release_height=_n(0.005),  # [thesis] 5.4: about 3 m; +-1 % (+-3 cm)
        latency_ms=_u(0.0, 1.0)),  # [ours] 0 or 1 ms of the 2 ms control period ([thesis] 5.1: 500 Hz)
    "large": ModelNoiseConfig(
        kp=_n(0.05), kd=_n(0.1),
        funnel_friction=_n(0.15),
        rolling_friction=_n(0.25),  # the most a normal factor allows (support 0.5-1.5)
        ball_mass=_u(1.0, 1.34),  # [facts] 50 g, later models 57 and 67 g: 50-67 g
        ball_radius=_n(0.02),
        contact_timeconst=_n(0.15),
        release_height=_n(0.01),  # [facts] later simulations release from 2.0 and 2.7 m: +-2 % here
        latency_ms=_u(0.0, 2.0)),  # the 0-2 ms
}


class ModelNoiseError(ValueError):
    """A model_noise spec is out of range: the message names the field and the allowed range."""


def _number(name: str, v: Any) -> float:
    if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v):
        raise ModelNoiseError(f"{name} = {v!r} must be a finite number")
    return float(v)


def _dist(name: str, base: Dist, spec: Any) -> Dist:
    """A field's Dist from its spec: None keeps `base`; {std} a normal; {low, high} a uniform
    (with kind given, the other kind's keys are refused); None entries are unset."""
    if spec is None:
        return base
    if isinstance(spec, Dist):
        return spec
    if isinstance(spec, Mapping):
        spec = dict(spec)
    if not isinstance(spec, dict):
        raise ModelNoiseError(f"model_noise.{name} must be a mapping with std (normal) or low and high "
                              f"(uniform), got {spec!r}")
    spec = {k: v for k, v in spec.items() if v is not None}
    unknown = sorted(set(spec) - {"kind", "std", "low", "high"})
    if unknown:
        raise ModelNoiseError(f"unknown key(s) {[f'model_noise.{name}.{k}' for k in unknown]}; allowed: "
                              f"{[f'model_noise.{name}.{k}' for k in ('kind', 'std', 'low', 'high')]}")
    if not spec:
        return base
    kind = spec.get("kind", "normal" if "std" in spec else "uniform" if {"low", "high"} & set(spec) else base.kind)
    if kind not in KINDS:
        raise ModelNoiseError(f"model_noise.{name}.kind = {kind!r}: allowed one of {list(KINDS)}")
    if name == "latency_ms" and kind != "uniform":
        raise ModelNoiseError(f"model_noise.latency_ms is uniform over multiples of the physics step: give "
                              f"low and high (ms) in [0, 2], not std")
    if kind == "normal":
        if "low" in spec or "high" in spec:
            raise ModelNoiseError(f"model_noise.{name}: give either std (normal) or low and high (uniform), not both")
        return Dist("normal", std=_number(f"model_noise.{name}.std", spec.get("std", base.std if base.kind == "normal" else 0.0)))
    if "std" in spec:
        raise ModelNoiseError(f"model_noise.{name}: give either std (normal) or low and high (uniform), not both")
    low = _number(f"model_noise.{name}.low", spec.get("low", base.low if base.kind == "uniform" else 1.0))
    high = _number(f"model_noise.{name}.high", spec.get("high", base.high if base.kind == "uniform" else 1.0))
    return Dist("uniform", low=low, high=high)


def _check_low_high(name: str, d: "Dist", lo: float, hi: float, unit: str) -> None:
    """A uniform spec's bounds: finite, in [lo, hi] and ordered (ModelNoiseError naming the field)."""
    for key in ("low", "high"):
        v = getattr(d, key)
        if not (math.isfinite(v) and lo <= v <= hi):
            raise ModelNoiseError(f"model_noise.{name}.{key} = {v!r} is out of range: allowed [{lo:g}, {hi:g}]{unit}")
    if d.low > d.high:
        raise ModelNoiseError(f"model_noise.{name}: low = {d.low!r} must be <= high = {d.high!r}")


def check_model_noise(cfg: ModelNoiseConfig) -> ModelNoiseConfig:
    """Refuse distributions whose support includes non-physical values (names the field)."""
    lo_f, hi_f = FACTOR_RANGE
    for name in FACTOR_FIELDS:
        d = getattr(cfg, name)
        if not isinstance(d, Dist) or d.kind not in KINDS:
            raise ModelNoiseError(f"model_noise.{name} must be a Dist of kind {list(KINDS)}, got {d!r}")
        if d.kind == "normal":
            hi_std = min(1.0 - lo_f, hi_f - 1.0) / TRUNCATE
            if not (math.isfinite(d.std) and 0.0 <= d.std <= hi_std):
                raise ModelNoiseError(
                    f"model_noise.{name}.std = {d.std!r} is out of range: allowed [0, {hi_std:g}] (the factor "
                    f"1 + std z, z truncated to +-{TRUNCATE:g}, must stay in [{lo_f:g}, {hi_f:g}] x nominal)")
        else:
            _check_low_high(name, d, lo_f, hi_f, " (a factor on the nominal value)")
    d = cfg.latency_ms
    if not isinstance(d, Dist) or d.kind != "uniform":
        raise ModelNoiseError(f"model_noise.latency_ms must be uniform (low, high in ms), got {d!r}")
    _check_low_high("latency_ms", d, *LATENCY_RANGE_MS, " ms")
    return cfg


def resolve_model_noise(spec: Any) -> ModelNoiseConfig:
    """A ModelNoiseConfig from a preset name, a dict {preset: name, <field>: {std | low, high}}
    (fields left out or None keep the preset's) or a ModelNoiseConfig; None is 'none'. Checked."""
    if spec is None:
        return MODEL_NOISE_PRESETS["none"]
    if isinstance(spec, ModelNoiseConfig):
        return check_model_noise(spec)
    if isinstance(spec, str):
        spec = {"preset": spec}
    if isinstance(spec, Mapping):  # e.g. an OmegaConf DictConfig
        spec = dict(spec)
    if not isinstance(spec, dict):
        raise ModelNoiseError(f"model_noise must be a preset name {sorted(MODEL_NOISE_PRESETS)} or a mapping "
                              f"{{preset, <field>: {{std | low, high}}}}, got {spec!r}")
    spec = dict(spec)
    preset = spec.pop("preset", None)
    preset = "none" if preset is None else preset
    if not isinstance(preset, str) or preset not in MODEL_NOISE_PRESETS:  # e.g. {} (Hypothesis found it)
        raise ModelNoiseError(f"model_noise.preset = {preset!r}: allowed one of {sorted(MODEL_NOISE_PRESETS)}")
    unknown = sorted(str(k) for k in spec if k not in FIELDS)
    if unknown:
        raise ModelNoiseError(f"unknown key(s) {['model_noise.' + k for k in unknown]}; allowed: "
                              f"{['model_noise.' + k for k in ('preset',) + FIELDS]}")
    base = MODEL_NOISE_PRESETS[preset]
    changes = {name: _dist(name, getattr(base, name), spec[name]) for name in spec}
    return check_model_noise(dataclasses.replace(base, **changes))


def check_against_model(cfg: ModelNoiseConfig, model_cfg) -> None:
    """The checks that need the model: the contact time constant stays >= 2 physics steps over
    its support (MuJoCo would silently raise it), and the latency's ends are whole physics steps."""
    dt = model_cfg.physics.timestep
    lo, _ = cfg.contact_timeconst.support
    for name, sr in (("ball", model_cfg.ball.solref), ("funnel", model_cfg.funnel.solref),
                     ("floor", model_cfg.floor.solref)):
        if sr[0] > 0 and sr[0] * lo < 2 * dt - 1e-12:
            need = 2 * dt / sr[0]
            raise ModelNoiseError(
                f"model_noise.contact_timeconst reaches a factor {lo:g}, which takes the {name} contacts' time "
                f"constant {sr[0]:g} s below 2 physics steps ({2 * dt:g} s): allowed a support >= {need:g}")
    step_ms = dt * 1e3
    for key in ("low", "high"):
        v = getattr(cfg.latency_ms, key)
        if abs(v / step_ms - round(v / step_ms)) > 1e-9:
            raise ModelNoiseError(f"model_noise.latency_ms.{key} = {v:g} ms is not a multiple of the physics "
                                  f"step {step_ms:g} ms: allowed multiples of {step_ms:g} in [0, 2] ms")


# ----------------------------------------------------------------------------- draws
@dataclass(frozen=True)
class ModelDraw:
    """One rollout's drawn parameters (absolute values, as recorded)."""

    kp: tuple[float, ...]
    kd: tuple[float, ...]
    funnel_friction: float
    rolling_friction: float
    ball_mass: float
    ball_radius: float
    contact_timeconst: float  # the ball's (all contacts scale by the same factor)
    release_height: float
    latency_ms: float
    factors: dict = field(compare=False, repr=False, default_factory=dict)

    def record(self) -> dict[str, Any]:
        """The draw as plain JSON values (rollouts.jsonl's "model")."""
        return {k: (list(v) if isinstance(v, tuple) else v) for k, v in dataclasses.asdict(self).items()
                if k != "factors"}


#: the record's keys and their widths (the env's ("model", name) outputs are [N, width])
RECORD_WIDTHS = {"kp": 4, "kd": 4, "funnel_friction": 1, "rolling_friction": 1, "ball_mass": 1, "ball_radius": 1,
                 "contact_timeconst": 1, "release_height": 1, "latency_ms": 1}


def model_rng(seed: int) -> np.random.Generator:
    """The model draw's stream of rollout `seed`: SeedSequence(seed).spawn(1)[0], independent of
    the set-up noise's np.random.default_rng(seed)."""
    return np.random.default_rng(np.random.SeedSequence(int(seed), spawn_key=(0,)))


def draw(cfg: ModelNoiseConfig, seed: int, model_cfg, task_cfg) -> ModelDraw:
    """The model of rollout `seed`: N_UNIFORMS uniforms in a fixed order, one per scalar."""
    u = iter(model_rng(seed).random(N_UNIFORMS).tolist())
    f = {name: [getattr(cfg, name).value(next(u)) for _ in range(_COUNT.get(name, 1))] for name in FACTOR_FIELDS}
    step_ms = model_cfg.physics.timestep * 1e3
    lat = cfg.latency_ms
    lo, hi = round(lat.low / step_ms), round(lat.high / step_ms)
    steps = min(lo + int(next(u) * (hi - lo + 1)), hi)
    ctl, ball = model_cfg.controller, model_cfg.ball
    return ModelDraw(
        kp=tuple(k * x for k, x in zip(ctl.kp, f["kp"])), kd=tuple(k * x for k, x in zip(ctl.kd, f["kd"])),
        funnel_friction=model_cfg.funnel.friction[0] * f["funnel_friction"][0],
        rolling_friction=ball.friction[2] * f["rolling_friction"][0], ball_mass=ball.mass * f["ball_mass"][0],
        ball_radius=ball.radius * f["ball_radius"][0], contact_timeconst=ball.solref[0] * f["contact_timeconst"][0],
        release_height=task_cfg.release.height * f["release_height"][0], latency_ms=steps * step_ms,
        factors={**{k: v[0] for k, v in f.items() if k not in _COUNT}, "latency_steps": steps})


class ModelPool:
    """Per-rollout copies of one nominal MjModel, reused across batches: `apply(i, draw)` resets
    copy i's randomised arrays to the nominal values and sets the draw's (then mj_setConst
    recomputes the derived constants: subtree masses, inverse weights, mean inertia)."""

    def __init__(self, model: mujoco.MjModel):
        self.base = model
        self.copies: list[mujoco.MjModel] = []
        self._data = mujoco.MjData(model)
        g = lambda n: model.geom(n).id  # noqa: E731
        self.ball_geoms = np.array([g("ball1"), g("ball2")])
        self.ball_bodies = np.array([model.body("ball1").id, model.body("ball2").id])
        names = [model.geom(i).name for i in range(model.ngeom)]
        self.funnel_geoms = np.array([i for i, n in enumerate(names) if n.startswith("funnel_panel") or n == "funnel_bottom"])
        self.contact_geoms = np.concatenate([self.ball_geoms, self.funnel_geoms, [g("floor")]])
        self.pos_act = np.arange(4)  # actuators p0..p3, then v0..v3 (envs.model)
        self.vel_act = np.arange(4, 8)

    def get(self, i: int) -> mujoco.MjModel:
        while len(self.copies) <= i:
            self.copies.append(copy.copy(self.base))
        return self.copies[i]

    def apply(self, i: int, d: ModelDraw) -> mujoco.MjModel:
        m, b = self.get(i), self.base
        for name in ("actuator_gainprm", "actuator_biasprm", "geom_friction", "geom_size", "geom_rbound", "geom_aabb",
                     "geom_solref", "body_mass", "body_inertia"):
            getattr(m, name)[:] = getattr(b, name)
        kp, kd = np.asarray(d.kp), np.asarray(d.kd)
        m.actuator_gainprm[self.pos_act, 0] = kp
        m.actuator_biasprm[self.pos_act, 1] = -kp
        m.actuator_gainprm[self.vel_act, 0] = kd
        m.actuator_biasprm[self.vel_act, 2] = -kd
        m.geom_friction[self.funnel_geoms, 0] = d.funnel_friction
        m.geom_friction[self.ball_geoms, 2] = d.rolling_friction
        fr = d.ball_radius / float(b.geom_size[self.ball_geoms[0], 0])
        fm = d.ball_mass / float(b.body_mass[self.ball_bodies[0]])
        m.geom_size[self.ball_geoms, 0] = d.ball_radius
        m.geom_rbound[self.ball_geoms] = d.ball_radius
        m.geom_aabb[self.ball_geoms, 3:6] = d.ball_radius
        m.body_mass[self.ball_bodies] = d.ball_mass
        m.body_inertia[self.ball_bodies] = b.body_inertia[self.ball_bodies] * (fm * fr * fr)
        direct = b.geom_solref[self.contact_geoms, 0] <= 0  # MuJoCo's direct (-k, -b): no time constant
        m.geom_solref[self.contact_geoms, 0] = np.where(
            direct, b.geom_solref[self.contact_geoms, 0],
            b.geom_solref[self.contact_geoms, 0] * d.factors["contact_timeconst"])
        mujoco.mj_setConst(m, self._data)
        return m


def stack_records(draws: list[ModelDraw | None], model_cfg, task_cfg) -> dict[str, np.ndarray]:
    """[N, width] float64 per record key; a rollout without a draw (no seed) has the nominal values."""
    nominal = nominal_draw(model_cfg, task_cfg)
    out = {k: np.empty((len(draws), w)) for k, w in RECORD_WIDTHS.items()}
    for i, d in enumerate(draws):
        rec = (d or nominal).record()
        for k in RECORD_WIDTHS:
            out[k][i] = rec[k]
    return out


def nominal_draw(model_cfg, task_cfg) -> ModelDraw:
    return draw(MODEL_NOISE_PRESETS["none"], 0, model_cfg, task_cfg)
