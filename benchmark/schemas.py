"""The dataclasses behind the product's YAML files under configs/, registered in Hydra's ConfigStore.

Each YAML's defaults list names its schema, so a typo'd key or a value of the wrong type fails
when Hydra composes the config, and the YAML holds the dataclass's defaults (tests/test_configs.py
checks every file). A schema's `__post_init__` checks its ranges; `build` makes the schema from a
composed config, so that every check runs where the key's dotted path is known and the message
names it (`robustness.rollouts must be an int in [1, 500] (got 0)`). The training run's and the
learners' schemas are registered by benchmark.train, the investigations' by
benchmark.analysis.schemas, the robot server's (configs/server.yaml, configs/backend/,
configs/env/wam.yaml) by envs.hardware.
"""

from __future__ import annotations

import dataclasses
import math
import numbers
import re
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
    span = f"in [{lo}, {hi}]" if hi is not None else f">= {lo}"
    if isinstance(value, bool) or not isinstance(value, numbers.Integral):
        raise ValueError(f"{name} must be an int {span}{' or null' if allow_none else ''} (got {value!r})")
    if value < lo or (hi is not None and value > hi):
        raise ValueError(f"{name} must be an int {span} (got {value})")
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


_KIND = {str: "a string", int: "an int", float: "a number", bool: "true or false"}


def _typed(name: str, value: Any, hint: Any) -> Any:
    """`value` checked against the annotation `hint` (str, int, float, bool, list[str], dict,
    Optional[...]; anything else is taken as it is): ValueError naming the field otherwise. An
    int is taken for a float, a number for a string (YAML reads `seeds: 5` as an int)."""
    origin, args = typing.get_origin(hint), typing.get_args(hint)
    if origin is typing.Union:
        if value is None and type(None) in args:
            return None
        inner = [a for a in args if a is not type(None)]
        if len(inner) != 1:
            return value
        hint = inner[0]
        origin, args = typing.get_origin(hint), typing.get_args(hint)
    if origin is list:
        if not isinstance(value, list) or (args == (str,) and not all(isinstance(v, str) for v in value)):
            raise ValueError(f"{name} must be a list{' of strings' if args == (str,) else ''} (got {value!r})")
        return list(value)
    if origin is dict:
        if not isinstance(value, dict):
            raise ValueError(f"{name} must be a mapping (got {value!r})")
        return value
    if hint is float and isinstance(value, int) and not isinstance(value, bool):
        return float(value)
    if hint is str and isinstance(value, (int, float)) and not isinstance(value, bool):
        return str(value)
    if hint in _KIND and (not isinstance(value, hint) or (hint in (int, float) and isinstance(value, bool))):
        raise ValueError(f"{name} must be {_KIND[hint]} (got {value!r})")
    return value


def check_types(obj: Any) -> None:
    """Every field of the dataclass `obj` against its annotation (`_typed`), for a config that
    Hydra composes without a ConfigStore schema (benchmark.study's study and launcher configs)."""
    hints = get_type_hints(type(obj))
    for f in dataclasses.fields(obj):
        setattr(obj, f.name, _typed(f.name, getattr(obj, f.name), hints[f.name]))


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
    for f in dataclasses.fields(schema):
        if f.init and f.name not in data and f.default is dataclasses.MISSING \
                and f.default_factory is dataclasses.MISSING:
            raise error(f"{path}{f.name} is required")
    hints = get_type_hints(schema)
    factories = {f.name: f.default_factory for f in dataclasses.fields(schema)}
    kwargs = {}
    for k, v in data.items():
        sub = _schema_of(hints.get(k)) or _schema_of(factories.get(k))  # `model: Any = field(ModelFields)`
        values = typing.get_args(hints.get(k)) if typing.get_origin(hints.get(k)) is dict else ()
        if sub is not None and isinstance(v, dict):
            kwargs[k] = build(sub, v, f"{path}{k}.", error)
        elif len(values) == 2 and _schema_of(values[1]) is not None and isinstance(v, dict):  # dict[str, X]
            kwargs[k] = {key: build(values[1], item, f"{path}{k}.{key}.", error) for key, item in v.items()}
        else:
            kwargs[k] = v
    try:
        return schema(**kwargs)
    except (ValueError, TypeError) as exc:
        if isinstance(exc, error):
            raise
        msg = str(exc)
        # algos.validation names a learner's field ClassName.field: the user types algo.field
        msg = msg.removeprefix(f"{schema.__name__}.")
        if any(msg.startswith(f) for f in fields):
            for name in getattr(exc, "also", ()):  # a check of two fields (envs.config): the other gets the path too
                msg = msg.replace(f" {name} = ", f" {path}{name} = ")
            raise error(f"{path}{msg}") from exc
        if path:  # a key quoted inside the message ("unknown key 'model.ball.x'") gets the path too
            quoted = re.sub(r"'(%s)([.\[])" % "|".join(map(re.escape, fields)), rf"'{path}\1\2", msg)
            msg = quoted if quoted != msg else f"{path.rstrip('.')}: {msg}"
        raise error(msg) from exc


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
    (uniform; controller.latency_ms in ms); null keeps the preset's."""

    kind: Optional[str] = None  # normal | uniform (null: from the keys given, else the preset's)
    std: Optional[float] = None
    low: Optional[float] = None
    high: Optional[float] = None


def _noise_group(name: str, tree: dict[str, Any]) -> type:
    fields = []
    for key, sub in tree.items():
        node = DistNode if sub is None else _noise_group(f"{name}_{key}", sub)
        fields.append((key, node, field(default_factory=node)))
    return dataclasses.make_dataclass(name, fields)


def model_noise_node() -> type:
    """envs.model_noise's spec as a schema: `preset` and one DistNode per parameter, nested by its
    dotted name (env.model_noise.ball.mass.std=0.03 sets one field; a typo fails at compose).
    `env.model_noise=small` is short for env.model_noise.preset=small (benchmark.cli)."""
    from envs.model_noise import FIELDS

    tree: dict[str, Any] = {}
    for name in FIELDS:
        *groups, leaf = name.split(".")
        node = tree
        for g in groups:
            node = node.setdefault(g, {})
        node[leaf] = None
    group = _noise_group("ModelNoiseNode", tree)
    return dataclasses.make_dataclass("ModelNoiseNode", [("preset", str, field(default="none"))] + [
        (f.name, f.type, field(default_factory=f.default_factory)) for f in dataclasses.fields(group)])


ModelNoiseNode = model_noise_node()


def _unset(tree: Any) -> bool:
    return tree is None or (isinstance(tree, dict) and all(_unset(v) for v in tree.values()))


def model_noise_is_none(spec: Any) -> bool:
    """True for the schema's default (preset none, no field set): the nominal model."""
    if spec is None or spec == "none":
        return True
    if not isinstance(spec, dict):
        return False
    return spec.get("preset", "none") in (None, "none") and _unset({k: v for k, v in spec.items() if k != "preset"})


def _plain(node: Any) -> Any:
    """A built schema node (a dataclass) as the plain dict envs takes; dicts and None as they are."""
    return dataclasses.asdict(node) if dataclasses.is_dataclass(node) else node


def check_physics(obj: Any, model_noise: bool = True) -> None:
    """`physics`, `model.*`, `task.*` (and `model_noise`) of a command's schema: envs.config's and
    envs.model_noise's checks, which name the field under `model.` / `task.` / `model_noise.`."""
    from envs.config import env_configs

    model_cfg, _ = env_configs(obj.physics, _plain(getattr(obj, "model", None)), _plain(getattr(obj, "task", None)))
    if model_noise and hasattr(obj, "model_noise"):
        from envs.model_noise import check_against_model, resolve_model_noise

        check_against_model(resolve_model_noise(_plain(obj.model_noise)), model_cfg)


@dataclass
class SimEnvConfig:
    """configs/env/sim.yaml: envs.JugglingEpisodicEnv (the runner adds population, noise, seed)."""

    _target_: str = "envs.JugglingEpisodicEnv"
    time_limit: float = 10.0  # s: rollouts stop after 10 s of juggling ([thesis] 6.2)
    reward_threshold: float = 0.6  # m: a ball below this has dropped ([thesis])
    num_threads: Optional[int] = None  # C threads per batch (null: every CPU this process may use)
    physics: str = "v3"  # the physics version (envs.config.PHYSICS_VERSIONS)
    model: Any = field(default_factory=ModelFields)  # ModelConfig fields, e.g. env.model.ball.mass=0.057
    task: Any = field(default_factory=TaskFields)  # TaskConfig fields, e.g. env.task.release.height=2.9
    # per-rollout model draws (envs.model_noise): env.model_noise=small, env.model_noise.ball.mass.std=0.03
    model_noise: Any = field(default_factory=ModelNoiseNode)

    def __post_init__(self) -> None:
        check_number(self, "time_limit", gt=0.0)
        check_number(self, "reward_threshold", gt=0.0)
        check_int(self, "num_threads", 1, allow_none=True)
        check_physics(self)


@dataclass
class ContextNoiseNode:
    """envs.contextual.ContextNoiseConfig's fields as a mutable schema (stds of the measured
    release; each a finite float >= 0). The defaults are ContextNoiseConfig's
    (tests/test_configs.py checks them); envs.contextual is not imported here, since it imports
    TorchRL and every command imports this module."""

    release_pos_std: float = 0.001  # m, per axis
    release_vel_std: float = 0.005  # m/s, per axis
    release_time_std: float = 0.001  # s

    def __post_init__(self) -> None:
        _check_noise(self)


@dataclass
class ContextualEnvConfig(SimEnvConfig):
    """configs/env/contextual.yaml: envs.contextual.JugglingContextualEpisodicEnv, the simulated env
    whose reset reports ball 2's measured release; SimEnvConfig's keys and `context_noise`."""

    _target_: str = "envs.contextual.JugglingContextualEpisodicEnv"
    # the measurement noise of the reported release: env.context_noise.release_vel_std=0.01
    context_noise: ContextNoiseNode = field(default_factory=ContextNoiseNode)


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
    physics: str = "v3"  # the physics version; hand_tuned is that version's
    model: Any = field(default_factory=ModelFields)  # ModelConfig fields (model.ball.mass=0.057)
    task: Any = field(default_factory=TaskFields)  # TaskConfig fields
    model_noise: Any = field(default_factory=ModelNoiseNode)  # envs.model_noise (model_noise=small)
    noise: Any = None  # the noise group

    def __post_init__(self) -> None:
        from envs.episodic import check_evaluate_args  # JugglingEpisodicEnv.evaluate's checks, its messages

        check_evaluate_args(self.rollouts, self.seed, self.duration)
        check_int(self, "num_threads", 1, allow_none=True)
        check_physics(self)


@dataclass
class CameraConfig:
    lookat: list[float] = field(default_factory=lambda: [0.45, 0.0, 1.05])
    distance: float = 2.4
    azimuth: float = 120.0
    elevation: float = -8.0

    def __post_init__(self) -> None:
        if len(self.lookat) != 3:
            raise ValueError(f"lookat must be a list of 3 floats (got {self.lookat!r})")
        check_number(self, "distance", gt=0.0)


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
    physics: str = "v3"
    model: Any = field(default_factory=ModelFields)
    task: Any = field(default_factory=TaskFields)
    noise: Any = None

    def __post_init__(self) -> None:
        check_number(self, "duration", gt=0.0)
        check_int(self, "seed", 0)
        check_int(self, "fps", 1, 500)
        check_int(self, "width", 16, 4096)
        check_int(self, "height", 16, 4096)
        check_number(self, "frame_at", ge=0.0, allow_none=True)
        if self.frame_at is not None and self.frame_at > self.duration:
            raise ValueError(f"frame_at must be null or in [0, duration = {self.duration:g}] s (got {self.frame_at!r})")
        check_physics(self)


#: config file (relative to configs/) -> its schema, for the commands and tests/test_configs.py
COMMANDS = {"evaluate.yaml": EvaluateConfig, "render.yaml": RenderConfig}


def register() -> None:
    cs = ConfigStore.instance()
    # top-level entries that configs/noise/*.yaml and configs/env/{sim,contextual}.yaml extend (`/<name>@_here_`),
    # so that they are no options of their groups
    cs.store(name="noise_schema", node=NoiseNode)
    cs.store(name="env_sim_schema", node=SimEnvConfig)
    cs.store(name="env_contextual_schema", node=ContextualEnvConfig)
    for path, node in COMMANDS.items():
        cs.store(name=f"{path.removesuffix('.yaml')}_schema", node=node)


register()
