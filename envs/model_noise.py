"""Model uncertainty: a randomised model per rollout (`env.model_noise`), drawn from its seed.

The set-up noise (envs.config.NoiseConfig) moves where a rollout starts; model noise moves the
physics it runs on. Each rollout with a seed draws, from its own random stream, a factor on each
perturbable parameter's nominal value (envs.config.PERTURBABLE, by their dotted config names:
controller.kp, ball.mass, task.release.height, ...) and a command latency, and runs on a copy of
the nominal MjModel with those values set (envs.model.Perturbation): the copies run in MuJoCo's C
threads like the nominal model. A spec names each parameter's distribution (`Dist`); specs
outside the ranges below are refused, naming the field, before any model is built.

The draw of rollout seed s uses numpy's SeedSequence(s).spawn(1)[0] (spawn key (0,)), a stream
independent of the set-up noise's default_rng(s): adding model noise changes no set-up draw, and
a rollout's model is a function of its seed only (not of its batch, place in it or thread count).
Presets: "none" (the nominal model, bit for bit: no copy is made), "small", "large".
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

from envs.config import PERTURBABLE, ModelConfig, TaskConfig, nominal_value
from envs.model import Perturbation

# Distributions, one per parameter:
#   normal   factor = 1 + std * z, z a standard normal truncated to [-2, 2] (drawn by its inverse
#            CDF from one uniform, so a field's draws never shift another's); support 1 +- 2 std
#   uniform  factor uniform on [low, high]
# A factor's support must lie in [0.5, 2] (a model parameter is uncertain, not unknown); the
# contact time constant's must keep it >= 2 physics steps (MuJoCo would silently raise it).
# controller.latency_ms is a command transport delay within [0, 2] ms: the joint controller
# receives the set-point (q_ref, qd_ref) that late, the reference schedule shifted by whole physics
# steps (before t = 0 the start set-point, where the robot stands, is held); the measured state is
# not delayed. The controller reads the set-point only at a physics step, so a set-point arriving
# between two steps takes effect at the next one: `low` and `high` become ceil(ms / step) steps,
# and a draw is uniform over the whole steps between them (exactly the multiples of the step in
# [low, high] where the ends are multiples). Under the torque hold only a tick's first step reads
# the set-point, so any latency in (0, 2] ms delays it by one tick; on v3's 2 ms step the small
# preset's 0-1 ms is 0 or 1 step.
TRUNCATE = 2.0  # the normal factor's truncation, in standard deviations
FACTOR_RANGE = (0.5, 2.0)  # where a factor's support must lie
LATENCY_RANGE_MS = (0.0, 2.0)
_PHI_LO = NormalDist().cdf(-TRUNCATE)
_PHI_SPAN = NormalDist().cdf(TRUNCATE) - _PHI_LO
_INV = NormalDist().inv_cdf
KINDS = ("normal", "uniform")
LATENCY = "controller.latency_ms"
FACTOR_FIELDS = tuple(p.name for p in PERTURBABLE)
FIELDS = FACTOR_FIELDS + (LATENCY,)
_PER_COMPONENT = {p.name for p in PERTURBABLE if p.per_component}
#: scalars a draw takes per field (one uniform each, in FIELDS order)
_COUNT = {name: (len(nominal_value(ModelConfig(), TaskConfig(), name)) if name in _PER_COMPONENT else 1)
          for name in FACTOR_FIELDS}
N_UNIFORMS = sum(_COUNT.values()) + 1


@dataclass(frozen=True)
class Dist:
    """One parameter's distribution: kind 'normal' (factor 1 + std z, z truncated to +-2) or
    'uniform' (on [low, high]; for controller.latency_ms in ms). normal with std 0: the nominal value."""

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


_NOMINAL = {**{name: Dist() for name in FACTOR_FIELDS}, LATENCY: _u(0.0, 0.0)}


@dataclass(frozen=True)
class ModelNoiseConfig:
    """Per-rollout model draws: one Dist per FIELDS name (the ones not given: the nominal value).
    `cfg["ball.mass"]` is a field's Dist, `as_dict()` the spec as plain values."""

    dists: tuple[tuple[str, Dist], ...] = ()

    def __post_init__(self) -> None:
        given = dict(self.dists)
        unknown = sorted(set(given) - set(FIELDS))
        if unknown:
            raise ModelNoiseError(f"unknown key(s) {['model_noise.' + k for k in unknown]}; allowed: "
                                  f"{['model_noise.' + k for k in FIELDS]}")
        object.__setattr__(self, "dists", tuple((name, given.get(name, _NOMINAL[name])) for name in FIELDS))

    @classmethod
    def of(cls, dists: Mapping[str, Dist]) -> "ModelNoiseConfig":
        return cls(tuple(dists.items()))

    def __getitem__(self, name: str) -> Dist:
        return dict(self.dists)[name]

    def replace(self, changes: Mapping[str, Dist]) -> "ModelNoiseConfig":
        return ModelNoiseConfig.of({**dict(self.dists), **changes})

    def as_dict(self) -> dict[str, dict[str, Any]]:
        """{name: {kind, std, low, high}}, for the JSON files that record a spec."""
        return {name: dataclasses.asdict(d) for name, d in self.dists}

    @property
    def is_none(self) -> bool:
        """True when every draw is the nominal model (the simulator then runs the nominal model)."""
        return all(self[f].is_fixed_nominal for f in FACTOR_FIELDS) and self[LATENCY].support == (0.0, 0.0)


# The presets, with envs.config's source tags ([ours]: chosen here, since no source gives a
# range; the widths follow benchmark.analysis.robustness's +-2 / +-5 / +-10 % shifts, under
# which the nominal policies lose most of their juggling).
MODEL_NOISE_PRESETS: dict[str, ModelNoiseConfig] = {
    "none": ModelNoiseConfig(),
    "small": ModelNoiseConfig.of({
        "controller.kp": _n(0.02), "controller.kd": _n(0.05),  # [ours] gains as set in [facts] (MjWam4); +-4 % / +-10 %
        "funnel.friction": _n(0.05),  # [ours] +-10 %; [calibration] kept 1.0 against 0.7
        "ball.friction": _n(0.1),  # [ours] rolling +-20 %; [calibration] chose 0.005 over 0.05
        "ball.mass": _n(0.02),  # [thesis] 5.2: 50 g; +-4 % (48-52 g): one ball's sand
        "ball.radius": _n(0.01),  # [thesis] 5.2: 75 mm balls; +-2 % (+-0.75 mm): the shell's tolerance
        "contact.timeconst": _n(0.05),  # [ours] +-10 % of the calibrated 15 ms
        "task.release.height": _n(0.005),  # [thesis] 5.4: about 3 m; +-1 % (+-3 cm)
        LATENCY: _u(0.0, 1.0)}),  # [ours] 0 or 1 ms of the 2 ms control period ([thesis] 5.1: 500 Hz)
    "large": ModelNoiseConfig.of({
        "controller.kp": _n(0.05), "controller.kd": _n(0.1),
        "funnel.friction": _n(0.15),
        "ball.friction": _n(0.25),  # the most a normal factor allows (support 0.5-1.5)
        "ball.mass": _u(1.0, 1.34),  # [facts] 50 g, later models 57 and 67 g: 50-67 g
        "ball.radius": _n(0.02),
        "contact.timeconst": _n(0.15),
        "task.release.height": _n(0.01),  # [facts] later simulations release from 2.0 and 2.7 m: +-2 % here
        LATENCY: _u(0.0, 2.0)}),  # up to one control period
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
    if name == LATENCY and kind != "uniform":
        raise ModelNoiseError(f"model_noise.{LATENCY} is uniform over whole physics steps: give "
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
        d = cfg[name]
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
    d = cfg[LATENCY]
    if not isinstance(d, Dist) or d.kind != "uniform":
        raise ModelNoiseError(f"model_noise.{LATENCY} must be uniform (low, high in ms), got {d!r}")
    _check_low_high(LATENCY, d, *LATENCY_RANGE_MS, " ms")
    return cfg


def flat_spec(spec: Mapping, prefix: str = "") -> dict[str, Any]:
    """A spec's fields by their dotted names: {"ball": {"mass": {"std": 0.03}}} (Hydra's nested
    env.model_noise.ball.mass.std) and {"ball.mass": {"std": 0.03}} both give {"ball.mass": {...}};
    a key that leads to no field is kept as it is, for the caller to refuse."""
    out: dict[str, Any] = {}
    for key, value in spec.items():
        name = f"{prefix}{key}"
        below = [f for f in FIELDS if f.startswith(name + ".")]
        if name not in FIELDS and below and isinstance(value, Mapping):
            out.update(flat_spec(value, name + "."))
        else:
            out[name] = value
    return out


def resolve_model_noise(spec: Any) -> ModelNoiseConfig:
    """A ModelNoiseConfig from a preset name, a dict {preset: name, <field>: {std | low, high}}
    (fields by their dotted names, flat or nested; those left out or None keep the preset's) or a
    ModelNoiseConfig; None is 'none'. Checked."""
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
    spec = flat_spec(spec)
    unknown = sorted(str(k) for k in spec if k not in FIELDS)
    if unknown:
        raise ModelNoiseError(f"unknown key(s) {['model_noise.' + k for k in unknown]}; allowed: "
                              f"{['model_noise.' + k for k in ('preset',) + FIELDS]}")
    base = MODEL_NOISE_PRESETS[preset]
    changes = {name: _dist(name, base[name], spec[name]) for name in spec}
    return check_model_noise(base.replace(changes))


def check_against_model(cfg: ModelNoiseConfig, model_cfg) -> None:
    """The check that needs the model: the contact time constant stays >= 2 physics steps over
    its support (MuJoCo would silently raise it)."""
    dt = model_cfg.physics.timestep
    lo, _ = cfg["contact.timeconst"].support
    for name, sr in (("ball", model_cfg.ball.solref), ("funnel", model_cfg.funnel.solref),
                     ("floor", model_cfg.floor.solref)):
        if sr[0] > 0 and sr[0] * lo < 2 * dt - 1e-12:
            need = 2 * dt / sr[0]
            raise ModelNoiseError(
                f"model_noise.contact.timeconst reaches a factor {lo:g}, which takes the {name} contacts' time "
                f"constant {sr[0]:g} s below 2 physics steps ({2 * dt:g} s): allowed a support >= {need:g}")


# ----------------------------------------------------------------------------- draws
@dataclass(frozen=True)
class ModelDraw:
    """One rollout's drawn parameters: `values` maps each FIELDS name to its absolute value (a
    tuple per joint for the gains; the ball's time constant for contact.timeconst, which scales
    every contact alike; ms for the latency), `factors` each factor name to its factor(s)."""

    values: dict = field(default_factory=dict)
    factors: dict = field(compare=False, repr=False, default_factory=dict)
    latency_steps: int = field(compare=False, repr=False, default=0)  # the latency in physics steps

    def __getitem__(self, name: str) -> Any:
        return self.values[name]

    def record(self) -> dict[str, Any]:
        """The draw as plain JSON values (rollouts.jsonl's "model"), by the fields' dotted names."""
        return {k: (list(v) if isinstance(v, tuple) else v) for k, v in self.values.items()}


#: the record's keys and their widths (the env's ("model", name) outputs are [N, width])
RECORD_WIDTHS = {**_COUNT, LATENCY: 1}


def model_rng(seed: int) -> np.random.Generator:
    """The model draw's stream of rollout `seed`: SeedSequence(seed).spawn(1)[0], independent of
    the set-up noise's np.random.default_rng(seed)."""
    return np.random.default_rng(np.random.SeedSequence(int(seed), spawn_key=(0,)))


def latency_steps(ms: float, step_ms: float) -> int:
    """The physics steps by which a set-point `ms` late reaches the controller: the first step at
    or after its arrival (the margin absorbs the rounding of ms / step for exact multiples)."""
    return math.ceil(ms / step_ms - 1e-9)


def draw(cfg: ModelNoiseConfig, seed: int, model_cfg, task_cfg) -> ModelDraw:
    """The model of rollout `seed`: N_UNIFORMS uniforms in a fixed order, one per scalar (FIELDS
    order, a gain's joints in turn), each a factor on the nominal value."""
    u = iter(model_rng(seed).random(N_UNIFORMS).tolist())
    values, factors = {}, {}
    for name in FACTOR_FIELDS:
        nominal = nominal_value(model_cfg, task_cfg, name)
        f = [cfg[name].value(next(u)) for _ in range(_COUNT[name])]
        if name in _PER_COMPONENT:
            values[name] = tuple(k * x for k, x in zip(nominal, f))
            factors[name] = tuple(f)
        else:
            values[name] = nominal * f[0]
            factors[name] = f[0]
    step_ms = model_cfg.physics.timestep * 1e3
    lat = cfg[LATENCY]
    lo, hi = latency_steps(lat.low, step_ms), latency_steps(lat.high, step_ms)
    steps = min(lo + int(next(u) * (hi - lo + 1)), hi)
    values[LATENCY] = steps * step_ms
    return ModelDraw(values, factors, steps)


class ModelPool:
    """Per-rollout copies of one nominal MjModel, reused across batches: `apply(i, draw)` sets
    copy i's parameters to the draw's (envs.model.Perturbation: from the nominal arrays)."""

    def __init__(self, model: mujoco.MjModel):
        self.base = model
        self.copies: list[mujoco.MjModel] = []
        self.perturbation = Perturbation(model)

    def get(self, i: int) -> mujoco.MjModel:
        while len(self.copies) <= i:
            self.copies.append(copy.copy(self.base))
        return self.copies[i]

    def apply(self, i: int, d: ModelDraw) -> mujoco.MjModel:
        return self.perturbation.apply(self.get(i), d.values, d.factors)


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
