"""Learners by name.

Episodic (ask/tell) learners: `@register(name, Config)` on a class, `make(name, x0, sigma0, **config)`
to build one. Step-based learners (PPO): `register_stepwise(name, Config, trainer="module:Class")`, where the
class implements benchmark.contract.Trainer (learn one update, evaluate, state_dict); benchmark.train
validates the config the same way and runs it in the same loop as the episodic learners. The
trainer is a string so that algos never imports benchmark (algos sees vectors
and returns only).
"""

from __future__ import annotations

import dataclasses
from typing import Any, Callable, TypeVar

from algos.base import EpisodicLearner
from algos.validation import ConfigError

#: name -> (learner class, config dataclass)
REGISTRY: dict[str, tuple[type[EpisodicLearner], type]] = {}

#: name -> (config dataclass, "module:Class" of its benchmark.contract.Trainer), for step-based learners
REGISTRY_STEPWISE: dict[str, tuple[type, str]] = {}

L = TypeVar("L", bound=type[EpisodicLearner])


def register(name: str, config_cls: type) -> Callable[[L], L]:
    """Class decorator that makes a learner available to `make(name, ...)`.

    `config_cls` must be a dataclass with a `seed` field (and `popsize` unless the learner
    overrides the `popsize` property); validate its fields in `__post_init__`.
    """
    if not isinstance(name, str) or not name:
        raise ValueError(f"learner name must be a non-empty string (got {name!r})")
    if not (isinstance(config_cls, type) and dataclasses.is_dataclass(config_cls)):
        raise TypeError(f"config_cls for learner {name!r} must be a @dataclass class (got {config_cls!r})")
    if "seed" not in {f.name for f in dataclasses.fields(config_cls)}:
        raise TypeError(f"config_cls {config_cls.__name__} for learner {name!r} needs a 'seed: int' field")

    def decorator(cls: L) -> L:
        if not (isinstance(cls, type) and issubclass(cls, EpisodicLearner)):
            raise TypeError(f"@register({name!r}) must decorate an EpisodicLearner subclass (got {cls!r})")
        if name in REGISTRY_STEPWISE:
            raise ValueError(f"learner name {name!r} is already registered as a step-based learner")
        old = REGISTRY.get(name)
        # re-running the same module (e.g. a re-import) may re-register; a different class may not
        if old is not None and (old[0].__module__, old[0].__qualname__) != (cls.__module__, cls.__qualname__):
            raise ValueError(f"learner name {name!r} is already registered by "
                             f"{old[0].__module__}.{old[0].__qualname__}")
        cls.name = name
        cls.config_cls = config_cls
        REGISTRY[name] = (cls, config_cls)
        return cls

    return decorator


def register_stepwise(name: str, config_cls: type, trainer: str) -> None:
    """Register a step-based learner: its config dataclass and its Trainer class "module:Class".

    benchmark.train builds `config_cls(**cfg.algo)` (same checks as episodic configs: unknown keys
    and out-of-range values fail at once) and then runs `Class(run)` in its one loop.
    """
    if not isinstance(name, str) or not name:
        raise ValueError(f"learner name must be a non-empty string (got {name!r})")
    if not (isinstance(config_cls, type) and dataclasses.is_dataclass(config_cls)):
        raise TypeError(f"config_cls for learner {name!r} must be a @dataclass class (got {config_cls!r})")
    if not (isinstance(trainer, str) and trainer.count(":") == 1 and all(trainer.split(":"))):
        raise ValueError(f"trainer for learner {name!r} must be a 'module:Class' string (got {trainer!r})")
    if name in REGISTRY:
        raise ValueError(f"learner name {name!r} is already registered as an episodic learner")
    old = REGISTRY_STEPWISE.get(name)
    if old is not None and (old[0].__module__, old[0].__qualname__, old[1]) != (
            config_cls.__module__, config_cls.__qualname__, trainer):
        raise ValueError(f"step-based learner {name!r} is already registered with {old}")
    REGISTRY_STEPWISE[name] = (config_cls, trainer)


def is_stepwise(name: str) -> bool:
    """True if `name` is a registered step-based learner."""
    return name in REGISTRY_STEPWISE


def registered_names() -> list[str]:
    """All learner names, episodic and step-based."""
    return sorted({*REGISTRY, *REGISTRY_STEPWISE})


def _lookup(name: str) -> tuple[type[EpisodicLearner], type]:
    try:
        return REGISTRY[name]
    except KeyError:
        extra = (f" ({name!r} is a step-based learner: it has no ask/tell)"
                 if name in REGISTRY_STEPWISE else "")
        raise ValueError(f"unknown learner {name!r}{extra}; registered: {sorted(REGISTRY)}") from None


def config_class(name: str) -> type:
    """The config dataclass of a registered learner, episodic or step-based (e.g. for Hydra)."""
    if name in REGISTRY_STEPWISE:
        return REGISTRY_STEPWISE[name][0]
    if name not in REGISTRY:
        raise ValueError(f"unknown learner {name!r}; registered: {registered_names()}")
    return REGISTRY[name][1]


def make_config(name: str, **config: Any) -> Any:
    """Build and validate the config of learner `name`; unknown keys raise ConfigError."""
    config_cls = config_class(name)
    allowed = [f.name for f in dataclasses.fields(config_cls) if f.init]
    unknown = sorted(k for k in config if k not in allowed)
    if unknown:
        raise ConfigError(f"unknown config key(s) {unknown} for learner {name!r}; "
                          f"allowed keys: {allowed}")
    return config_cls(**config)


def make(name: str, x0: Any, sigma0: Any, **config: Any) -> EpisodicLearner:
    """Build the registered learner `name` around the initial mean x0 [d] and std sigma0 ([d] or scalar)."""
    cls, _ = _lookup(name)
    return cls(x0, sigma0, make_config(name, **config))
