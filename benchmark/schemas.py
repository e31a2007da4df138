"""The dataclasses behind the YAML files under configs/, registered in Hydra's ConfigStore.

BenchMARL's pattern: each YAML's defaults list names its schema, so a typo'd key or a value of the
wrong type fails when Hydra composes the config, and the YAML holds the dataclass's defaults
(tests/test_configs.py checks every file). The training run's and the learners' schemas are
registered by benchmark.train (TrainConfig, one `algo_<name>_schema` per registered learner); the
robot server's configs (configs/server.yaml, configs/backend/, configs/env/wam.yaml) belong to
envs.hardware. A schema's `__post_init__` checks its ranges; `build` makes the schema from a
composed config, so that every check runs where the key's dotted path is known and the message
names it (`robustness.rollouts must be an int in [1, 500] (got 0)`).
"""

from __future__ import annotations

import dataclasses
import math
import numbers
import typing
from dataclasses import dataclass, field
from typing import Any, Optional, get_type_hints

from hydra.core.config_store import ConfigStore

from benchmark.cli import ConfigError, unknown_key_message


# --- the range checks a schema's __post_init__ calls; a message starts with the field's name and
# `build` prefixes the dotted path of the schema


def check_int(obj: Any, name: str, lo: int, hi: Optional[int] = None, allow_none: bool = False) -> None:
    value = getattr(obj, name)
    if value is None and allow_none:
        return
    span = f"[{lo}, {hi if hi is not None else 'inf'}]"
    if isinstance(value, bool) or not isinstance(value, numbers.Integral):
        raise ValueError(f"{name} must be an int in {span}{' or null' if allow_none else ''} (got {value!r})")
    if value < lo or (hi is not None and value > hi):
        raise ValueError(f"{name} must be an int in {span} (got {value})")
    setattr(obj, name, int(value))


def check_number(obj: Any, name: str, *, gt: Optional[float] = None, ge: Optional[float] = None,
                 allow_none: bool = False) -> None:
    """A finite number > gt (or >= ge), normalised to float."""
    value = getattr(obj, name)
    if value is None and allow_none:
        return
    bound = f"> {gt:g}" if gt is not None else f">= {ge:g}"
    if (isinstance(value, bool) or not isinstance(value, numbers.Real) or not math.isfinite(value)
            or (gt is not None and not value > gt) or (ge is not None and not value >= ge)):
        raise ValueError(f"{name} must be a finite float {bound}{' or null' if allow_none else ''} (got {value!r})")
    setattr(obj, name, float(value))


def check_choice(obj: Any, name: str, choices: typing.Sequence[str], allow_none: bool = False) -> None:
    value = getattr(obj, name)
    if not (value is None and allow_none) and value not in choices:
        raise ValueError(f"{name} must be one of {list(choices)}{' or null' if allow_none else ''} (got {value!r})")


def check_bool(obj: Any, name: str) -> None:
    value = getattr(obj, name)
    if not isinstance(value, bool):
        raise ValueError(f"{name} must be true or false (got {value!r})")


def _schema_of(hint: Any) -> Optional[type]:
    """The dataclass a field holds (`X` or `Optional[X]`), else None."""
    if isinstance(hint, type) and dataclasses.is_dataclass(hint):
        return hint
    if typing.get_origin(hint) is typing.Union:
        inner = [a for a in typing.get_args(hint) if a is not type(None)]
        if len(inner) == 1:
            return _schema_of(inner[0])
    return None


def build(schema: type, data: Any, path: str = "", error: type[Exception] = ConfigError) -> Any:
    """`schema(**data)`, its nested schemas built the same way: an unknown key, and every
    ValueError or TypeError of a `__post_init__`, raise `error` with one line that starts with
    the dotted key (`path` is the schema's own, e.g. "robustness."). `data` is a mapping or a
    DictConfig (resolved; the `hydra` node is not part of a command's config)."""
    from omegaconf import DictConfig, OmegaConf

    if isinstance(data, DictConfig):
        data = {k: v for k, v in OmegaConf.to_container(data, resolve=True).items() if k != "hydra"}
    fields = [f.name for f in dataclasses.fields(schema) if f.init]
    if data is None:
        data = {}
    if not isinstance(data, dict):
        raise error(f"{path.rstrip('.')} must be a mapping of {[path + k for k in fields]} (got {data!r})")
    for k in data:
        if k not in fields:
            raise error(unknown_key_message(f"{path}{k}", data[k], [path + f for f in fields]))
    hints = get_type_hints(schema)
    factories = {f.name: f.default_factory for f in dataclasses.fields(schema)}
    kwargs = {}
    for k, v in data.items():
        sub = _schema_of(hints.get(k)) or _schema_of(factories.get(k))  # `model: Any = field(ModelFields)`
        kwargs[k] = build(sub, v, f"{path}{k}.", error) if sub is not None and isinstance(v, dict) else v
    try:
        return schema(**kwargs)
    except (ValueError, TypeError) as exc:
        if isinstance(exc, error):
            raise
        msg = str(exc)
        # algos.validation names a learner's field ClassName.field: the user types algo.field
        msg = msg.removeprefix(f"{schema.__name__}.")
        if not any(msg.startswith(f) for f in fields):
            msg = f"{path.rstrip('.') or 'config'}: {msg}" if path else msg
            raise error(msg) from exc
        raise error(f"{path}{msg}") from exc


def _check_noise(self: Any) -> None:
    for f in dataclasses.fields(self):
        check_number(self, f.name, ge=0.0)


def noise_node() -> type:
    """envs.config.NoiseConfig's fields as a mutable schema (NoiseConfig is frozen, and a frozen
    schema would make every command-line override of noise.* fail); each a finite float >= 0."""
    from envs.config import NoiseConfig

    return dataclasses.make_dataclass(
        "NoiseNode", [(f.name, float, field(default=f.default)) for f in dataclasses.fields(NoiseConfig)],
        namespace={"__post_init__": _check_noise})


NoiseNode = noise_node()


def sparse_node(cls: type, instance: Any = None) -> type:
    """A schema with every field of the (nested, frozen) envs.config dataclass `cls`, each None by
    default: `model.ball.mass=0.057` sets one field, a typo (`model.ball.mas`) fails at compose,
    and the fields left None keep the physics version's values (envs.config.env_configs)."""
    fields = []
    instance = cls() if instance is None else instance
    for f in dataclasses.fields(cls):
        value = getattr(instance, f.name)
        if dataclasses.is_dataclass(value):
            sub = sparse_node(type(value), value)
            fields.append((f.name, sub, field(default_factory=sub)))
        else:
            fields.append((f.name, Any, field(default=None)))
    return dataclasses.make_dataclass(f"Sparse{cls.__name__}", fields)


def _sparse(name: str) -> type:
    import envs.config

    return sparse_node(getattr(envs.config, name))


ModelFields = _sparse("ModelConfig")
TaskFields = _sparse("TaskConfig")


@dataclass
class DistNode:
    """One envs.model_noise parameter: std (a normal factor, truncated at +-2 std) or low, high
    (uniform; latency_ms in ms); null keeps the preset's."""

    kind: Optional[str] = None  # normal | uniform (null: from the keys given, else the preset's)
    std: Optional[float] = None
    low: Optional[float] = None
    high: Optional[float] = None


def model_noise_node() -> type:
    """envs.model_noise's spec as a schema: `preset` and one DistNode per parameter, so that
    env.model_noise.ball_mass.std=0.03 sets one field and a typo fails at compose.
    `env.model_noise=small` is short for env.model_noise.preset=small (benchmark.cli)."""
    from envs.model_noise import FIELDS

    fields = [("preset", str, field(default="none"))]
    fields += [(name, DistNode, field(default_factory=DistNode)) for name in FIELDS]
    return dataclasses.make_dataclass("ModelNoiseNode", fields)


ModelNoiseNode = model_noise_node()


def model_noise_is_none(spec: Any) -> bool:
    """True for the schema's default (preset none, no field set): the nominal model."""
    if spec is None or spec == "none":
        return True
    if not isinstance(spec, dict):
        return False
    rest = {k: v for k, v in spec.items() if k != "preset"}
    return spec.get("preset", "none") in (None, "none") and all(
        v is None or (isinstance(v, dict) and all(x is None for x in v.values())) for v in rest.values())


@dataclass
class SimEnvConfig:
    """configs/env/sim.yaml: envs.JugglingEpisodicEnv (the runner adds population, noise, seed)."""

    _target_: str = "envs.JugglingEpisodicEnv"
    time_limit: float = 10.0  # s: rollouts stop after 10 s of juggling ([thesis] 6.2)
    reward_threshold: float = 0.6  # m: a ball below this has dropped ([thesis])
    num_threads: Optional[int] = None  # C threads per batch (null: every CPU this process may use)
    physics: str = "v2"  # the physics version (envs.config.PHYSICS_VERSIONS)
    model: Any = field(default_factory=ModelFields)  # ModelConfig fields, e.g. env.model.ball.mass=0.057
    task: Any = field(default_factory=TaskFields)  # TaskConfig fields, e.g. env.task.release.height=2.9
    # per-rollout model draws (envs.model_noise): env.model_noise=small, env.model_noise.ball_mass.std=0.03
    model_noise: Any = field(default_factory=ModelNoiseNode)

    def __post_init__(self) -> None:
        check_number(self, "time_limit", gt=0.0)
        check_int(self, "num_threads", 1, allow_none=True)


@dataclass
class EvaluateConfig:
    """configs/evaluate.yaml: python -m benchmark.evaluate."""

    policy: str = "hand_tuned"  # a named policy (ignored when params is set)
    params: Optional[str] = None  # or a saved vector: .json, .npy, .pt
    rollouts: int = 30
    duration: float = 10.0  # s per rollout
    seed: int = 0  # rollout k uses seed + k
    num_threads: Optional[int] = None
    out: Optional[str] = None  # JSON path (null: evaluate.json in the run directory)
    physics: str = "v2"  # the physics version; hand_tuned is that version's
    model: Any = field(default_factory=ModelFields)  # ModelConfig fields (model.ball.mass=0.057)
    task: Any = field(default_factory=TaskFields)  # TaskConfig fields
    model_noise: Any = field(default_factory=ModelNoiseNode)  # envs.model_noise (model_noise=small)
    noise: Any = None  # the noise group


@dataclass
class CameraConfig:
    lookat: list[float] = field(default_factory=lambda: [0.45, 0.0, 1.05])
    distance: float = 2.4
    azimuth: float = 120.0
    elevation: float = -8.0


@dataclass
class RenderConfig:
    """configs/render.yaml: python -m benchmark.render."""

    policy: str = "hand_tuned"
    params: Optional[str] = None
    duration: float = 4.0  # s simulated
    seed: int = 0
    fps: int = 30
    width: int = 640
    height: int = 480
    camera: CameraConfig = field(default_factory=CameraConfig)
    out: Optional[str] = None  # .mp4 or .gif (null: rollout.mp4 in the run directory)
    frame_at: Optional[float] = None  # also save one PNG frame at this time (s)
    physics: str = "v2"
    model: Any = field(default_factory=ModelFields)
    task: Any = field(default_factory=TaskFields)
    noise: Any = None


@dataclass
class SpeedConfig:
    """configs/speed.yaml: python -m benchmark.analysis.speed."""

    population: int = 25
    perturbation: float = 0.002
    duration: float = 10.0
    seed: int = 0
    threads: list[int] = field(default_factory=lambda: [1, 2])
    warmstart: bool = False
    runs: int = 3
    repeats: int = 5
    stepwise_rollouts: int = 5
    stepwise_repeats: int = 3
    stepwise_module: Optional[str] = "benchmark.analysis.speed_stepwise"
    out: str = "results/speed.json"
    physics: str = "v2"  # the physics version; the batch is near that version's hand_tuned
    model: Any = field(default_factory=ModelFields)  # ModelConfig fields (model.ball.mass=0.057)
    task: Any = field(default_factory=TaskFields)  # TaskConfig fields
    model_noise: Any = field(default_factory=ModelNoiseNode)  # envs.model_noise (model_noise=small)
    noise: Any = None


def _contacts(tc: float, ratio: float = 1.0, **extra) -> dict:
    ball = {"solref": [tc, ratio], **extra.get("ball", {})}
    return {"ball": ball, "funnel": {"solref": [tc, ratio]}, "floor": {"solref": [tc, ratio]}}


@dataclass
class ConvergenceConfig:
    """configs/convergence.yaml: python -m benchmark.analysis.convergence."""

    policies: list[str] = field(default_factory=lambda: [
        "expert_init", "hand_tuned@v0", "hand_tuned@v1", "results/studies/v0_budget/ereps_5000/seed0.json"])
    rollouts: int = 100
    duration: float = 10.0
    seed: int = 0
    bootstrap: int = 2000
    steps: list[Any] = field(default_factory=lambda: [[0.002, 1], [0.001, 2], [0.0005, 4], [0.00025, 8]])
    integrators: list[str] = field(default_factory=lambda: ["Euler", "implicitfast"])
    families: dict[str, Any] = field(default_factory=lambda: {
        "v0": {"physics_version": "v0"},
        "tc10": {"physics_version": "v0", **_contacts(0.01)},
        "tc20": {"physics_version": "v0", **_contacts(0.02)},
        "v1": {"physics_version": "v1"},
        "mr": {"physics_version": "v0", "ball": {"solref": [-160000, -200]},
               "funnel": {"solref": [-16000, -300]}, "floor": {"solref": [-16000, -200]}},
    })
    only: Optional[list[str]] = None
    num_threads: Optional[int] = None
    out: str = "results/convergence.json"
    figure: Optional[str] = "results/convergence.png"
    noise: Any = None


@dataclass
class CalibrateConfig:
    """configs/calibrate.yaml: python -m benchmark.analysis.calibrate."""

    base: dict[str, Any] = field(default_factory=lambda: {
        "physics_version": "v0", "physics": {"timestep": 0.0005, "substeps": 4, "integrator": "Euler"}})
    axes: list[Any] = field(default_factory=lambda: [
        {"field": "contact.solref", "values": [[0.01, 1.0], [0.0125, 1.0], [0.015, 1.0], [0.0175, 1.0],
                                               [0.0125, 1.5], [0.015, 1.5]]},
        {"field": "funnel.friction", "values": [[1.0, 0.005, 0.0001], [0.7, 0.005, 0.0001]]},
        {"field": "ball.friction", "values": [[0.0001, 0.0001, 0.05], [0.0001, 0.0001, 0.005]]},
        {"field": "task.release.time", "values": [-0.17]},
    ])
    rollouts: int = 60
    duration: float = 10.0
    seed: int = 0
    acc_policies: list[str] = field(default_factory=lambda: ["expert_init", "hand_tuned@v0"])
    acc_seconds: float = 5.0
    settle_tolerance: float = 0.005
    hold_time: Optional[float] = None
    choose: bool = True
    num_threads: Optional[int] = None
    out: str = "results/calibration.json"
    noise: Any = None


@dataclass
class RobustnessConfig:
    """configs/robustness.yaml: python -m benchmark.analysis.robustness."""

    policy: str = "hand_tuned"
    params: Optional[str] = None
    physics: Optional[str] = None
    rollouts: int = 30
    duration: float = 10.0
    seed: int = 0
    shifts: list[float] = field(default_factory=lambda: [-0.10, -0.05, -0.02, 0.02, 0.05, 0.10])
    parameters: list[str] = field(default_factory=lambda: [
        "controller.kp", "controller.kd", "funnel.friction", "ball.mass", "ball.radius",
        "contact.timeconst", "task.release.height"])
    num_threads: Optional[int] = None
    out: Optional[str] = None
    figure: Optional[str] = None
    model_noise: Any = field(default_factory=ModelNoiseNode)  # envs.model_noise (model_noise=small)
    noise: Any = None


#: config file (relative to configs/) -> its schema, for the commands and tests/test_configs.py
COMMANDS = {"evaluate.yaml": EvaluateConfig, "render.yaml": RenderConfig, "speed.yaml": SpeedConfig,
            "convergence.yaml": ConvergenceConfig, "calibrate.yaml": CalibrateConfig,
            "robustness.yaml": RobustnessConfig}


def register() -> None:
    cs = ConfigStore.instance()
    # top-level entries that configs/noise/*.yaml and configs/env/sim.yaml extend (`/<name>@_here_`),
    # so that they are no options of their groups
    cs.store(name="noise_schema", node=NoiseNode)
    cs.store(name="env_sim_schema", node=SimEnvConfig)
    for path, node in COMMANDS.items():
        cs.store(name=f"{path.removesuffix('.yaml')}_schema", node=node)


register()
