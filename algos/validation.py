"""Checks for learner configs and inputs; every message names the field and what it allows.

Config dataclasses call these from `__post_init__`, so a config built by `algos.make`, by hand or
by Hydra (`OmegaConf.to_object` of a structured config) is validated the same way.
"""

from __future__ import annotations

import math
import numbers
from collections.abc import Sequence
from typing import Any


class ConfigError(TypeError, ValueError):
    """A learner config is wrong (unknown key, wrong type, value out of range).

    Subclasses both TypeError and ValueError, so either `except` clause catches it.
    """


class MissingDependencyError(ConfigError, ImportError):
    """A learner needs an optional extra that is not installed; the message names the pip command.

    An ImportError, and a ConfigError so that the commands report it as one line (exit status 2).
    """


def _where(cfg: Any, name: str) -> str:
    return f"{type(cfg).__name__}.{name}"


def check_int(cfg: Any, name: str, *, min: int | None = None, max: int | None = None,
              allow_none: bool = False) -> None:
    """Require getattr(cfg, name) to be an int in [min, max] (or None if allowed); normalise to int."""
    value = getattr(cfg, name)
    if value is None and allow_none:
        return
    if isinstance(value, bool) or not isinstance(value, numbers.Integral):
        if isinstance(value, numbers.Real) and float(value).is_integer():
            value = int(value)  # 25.0 from a yaml file is accepted as 25
        else:
            allowed = "an int" + (" or None" if allow_none else "")
            raise ConfigError(f"{_where(cfg, name)} must be {allowed} (got {value!r})")
    value = int(value)
    if (min is not None and value < min) or (max is not None and value > max):
        lo = "-inf" if min is None else str(min)
        hi = "inf" if max is None else str(max)
        raise ConfigError(f"{_where(cfg, name)} must be an int in [{lo}, {hi}] (got {value})")
    setattr(cfg, name, value)


def check_float(cfg: Any, name: str, *, gt: float | None = None, ge: float | None = None,
                lt: float | None = None, le: float | None = None, allow_none: bool = False,
                allow_inf: bool = False) -> None:
    """Require getattr(cfg, name) to be a real number in the given range; normalise to float."""
    value = getattr(cfg, name)
    if value is None and allow_none:
        return
    if isinstance(value, bool) or not isinstance(value, numbers.Real):
        allowed = "a float" + (" or None" if allow_none else "")
        raise ConfigError(f"{_where(cfg, name)} must be {allowed} (got {value!r})")
    value = float(value)
    parts = []
    if gt is not None:
        parts.append(f"> {gt}")
    if ge is not None:
        parts.append(f">= {ge}")
    if lt is not None:
        parts.append(f"< {lt}")
    if le is not None:
        parts.append(f"<= {le}")
    allowed = " and ".join(parts) if parts else "finite"
    if math.isnan(value) or (math.isinf(value) and not allow_inf):
        raise ConfigError(f"{_where(cfg, name)} must be a finite float, {allowed} (got {value})")
    if ((gt is not None and not value > gt) or (ge is not None and not value >= ge)
            or (lt is not None and not value < lt) or (le is not None and not value <= le)):
        raise ConfigError(f"{_where(cfg, name)} must be {allowed} (got {value})")
    setattr(cfg, name, value)


def check_bool(cfg: Any, name: str) -> None:
    """Require getattr(cfg, name) to be a bool."""
    value = getattr(cfg, name)
    if not isinstance(value, bool):
        raise ConfigError(f"{_where(cfg, name)} must be True or False (got {value!r})")


def check_choice(cfg: Any, name: str, choices: Sequence[str]) -> None:
    """Require getattr(cfg, name) to be one of the given strings."""
    value = getattr(cfg, name)
    if value not in choices:
        raise ConfigError(f"{_where(cfg, name)} must be one of {list(choices)} (got {value!r})")


def check_float_list(cfg: Any, name: str, *, allow_none: bool = True) -> None:
    """Require a list of finite-or-infinite floats (e.g. bounds); normalise to list[float]."""
    value = getattr(cfg, name)
    if value is None and allow_none:
        return
    if isinstance(value, (str, bytes)) or not isinstance(value, Sequence):
        try:  # numpy arrays, torch tensors, OmegaConf ListConfig
            value = list(value)
        except TypeError:
            raise ConfigError(f"{_where(cfg, name)} must be a list of floats or None "
                              f"(got {value!r})") from None
    out = []
    for v in value:
        if isinstance(v, bool) or not isinstance(v, numbers.Real) or math.isnan(float(v)):
            raise ConfigError(f"{_where(cfg, name)} must be a list of floats or None "
                              f"(got element {v!r})")
        out.append(float(v))
    setattr(cfg, name, out)


def check_index_list(cfg: Any, name: str) -> None:
    """Require None or a non-empty list of distinct ints >= 0 (e.g. columns); normalise to list[int]."""
    value = getattr(cfg, name)
    if value is None:
        return
    message = f"{_where(cfg, name)} must be None or a non-empty list of distinct ints >= 0 (got {value!r})"
    if isinstance(value, (str, bytes)):
        raise ConfigError(message)
    try:
        items = list(value)
    except TypeError:
        raise ConfigError(message) from None
    if not items or any(isinstance(v, bool) or not isinstance(v, numbers.Integral) or v < 0 for v in items) \
            or len(set(items)) != len(items):
        raise ConfigError(message)
    setattr(cfg, name, [int(v) for v in items])
