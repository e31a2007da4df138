"""The episodic learner interface: ask a batch of parameter vectors, tell their returns.

A learner sees vectors and returns only (tests/test_layout.py checks it): it imports nothing
from envs or benchmark, so it works on any black-box problem. Higher return is better.
"""

from __future__ import annotations

import abc
import dataclasses
import math
from typing import Any, ClassVar

import torch

DTYPE = torch.float64


class CovarianceCollapseError(RuntimeError):
    """The fitted search distribution is singular, so it cannot be sampled from."""


def as_vector(value: Any, field: str) -> torch.Tensor:
    """Turn a tensor or array-like into a 1-D float64 tensor; errors name the field."""
    try:
        t = torch.as_tensor(value, dtype=DTYPE).detach().clone()
    except (TypeError, ValueError, RuntimeError) as exc:
        raise ValueError(f"{field} must be a 1-D sequence of numbers (got {value!r}): {exc}") from None
    if t.ndim != 1 or t.numel() == 0:
        raise ValueError(f"{field} must have shape [d] with d >= 1 (got shape {list(t.shape)})")
    if not torch.isfinite(t).all():
        raise ValueError(f"{field} must be finite (got {t.tolist()})")
    return t


def initial_stds(sigma0: Any, dim: int) -> torch.Tensor:
    """sigma0 as a positive [d] tensor: a scalar is broadcast, a vector must have length d."""
    try:
        s = torch.as_tensor(sigma0, dtype=DTYPE).detach().clone()
    except (TypeError, ValueError, RuntimeError) as exc:
        raise ValueError(f"sigma0 must be a positive scalar or a [d] vector (got {sigma0!r}): {exc}") from None
    if s.ndim == 0:
        s = s.expand(dim).clone()
    if s.shape != (dim,):
        raise ValueError(f"sigma0 must be a scalar or have shape [{dim}] like x0 (got shape {list(s.shape)})")
    if not (torch.isfinite(s).all() and (s > 0).all()):
        raise ValueError(f"sigma0 must be finite and > 0 in every coordinate (got {s.tolist()})")
    return s


def gaussian_entropy(chol: torch.Tensor) -> float:
    """Entropy of N(mu, L L^T): 0.5 * log det(2 pi e Sigma)."""
    d = chol.shape[0]
    return float(0.5 * d * math.log(2 * math.pi * math.e) + torch.log(torch.diagonal(chol)).sum())


def gaussian_kl(mean_new: torch.Tensor, chol_new: torch.Tensor,
                mean_old: torch.Tensor, chol_old: torch.Tensor) -> float:
    """KL(N_new || N_old) from the two Cholesky factors."""
    d = mean_new.shape[0]
    a = torch.linalg.solve_triangular(chol_old, chol_new, upper=False)  # L_old^-1 L_new
    b = torch.linalg.solve_triangular(chol_old, (mean_old - mean_new)[:, None], upper=False)
    logdet_old = 2 * torch.log(torch.diagonal(chol_old)).sum()
    logdet_new = 2 * torch.log(torch.diagonal(chol_new)).sum()
    return float(0.5 * ((a * a).sum() + (b * b).sum() - d + logdet_old - logdet_new))


class EpisodicLearner(abc.ABC):
    """Base class of the ask/tell learners.

    Subclasses implement `_ask()`, `_tell(params, returns)` and the `mean` property, and name
    the attributes that make up their state in `state_attributes` (tensors, numbers, strings,
    bytes, or dicts/lists of those). The base class supplies input checks, the seeded
    `self.generator` (a torch.Generator, never the global RNG), `diagnostics()`, and a
    `state_dict()` / `load_state_dict()` that restore the generator too, so a restored
    learner continues bit-identically.

    Registered learners get the class attributes `name` and `config_cls` from `algos.register`.
    """

    name: ClassVar[str] = ""
    config_cls: ClassVar[type | None] = None
    # attribute names saved by state_dict() besides the generator, the diagnostics and num_updates
    state_attributes: ClassVar[tuple[str, ...]] = ()

    def __init__(self, x0: Any, sigma0: Any, config: Any = None):
        if config is None:
            if self.config_cls is None:
                raise TypeError(f"{type(self).__name__} needs a config (it is not registered)")
            config = self.config_cls()
        if self.config_cls is not None and not isinstance(config, self.config_cls):
            raise TypeError(f"{type(self).__name__} expects a {self.config_cls.__name__} config "
                            f"(got {type(config).__name__})")
        self.config = config
        self.x0 = as_vector(x0, "x0")
        self.dim = int(self.x0.shape[0])
        self.sigma0 = initial_stds(sigma0, self.dim)
        self.generator = torch.Generator(device="cpu")
        self.generator.manual_seed(int(getattr(config, "seed", 0)))
        self.num_updates = 0
        self._diagnostics: dict[str, float] = {}

    # --- the interface --------------------------------------------------------------------

    @property
    def popsize(self) -> int:
        """Number of parameter vectors that ask() returns."""
        return int(self.config.popsize)

    def ask(self) -> torch.Tensor:
        """Sample the next batch of parameter vectors, float64 [popsize, d]."""
        params = self._ask()
        if params.dtype != DTYPE or params.shape != (self.popsize, self.dim):
            raise RuntimeError(f"{type(self).__name__}._ask returned {params.dtype} {list(params.shape)}, "
                               f"expected float64 [{self.popsize}, {self.dim}]")
        return params

    def tell(self, params: Any, returns: Any) -> None:
        """Update the learner with the returns (higher is better) of the given parameter vectors."""
        params, returns = self.check_tell_inputs(params, returns)
        self._tell(params, returns)
        self.num_updates += 1

    @property
    @abc.abstractmethod
    def mean(self) -> torch.Tensor:
        """The learner's current best guess of the parameters, float64 [d]."""

    @property
    def covariance(self) -> torch.Tensor | None:
        """Covariance of the search distribution, float64 [d, d], or None if it has none."""
        return None

    def diagnostics(self) -> dict[str, float]:
        """Scalars describing the last tell() (empty before the first)."""
        return dict(self._diagnostics)

    def state_dict(self) -> dict[str, Any]:
        """Everything needed to continue bit-identically; loadable with torch.load(weights_only=True)."""
        state = {
            "learner": self.name or type(self).__name__,
            "config": dataclasses.asdict(self.config) if dataclasses.is_dataclass(self.config) else None,
            "dim": self.dim,
            "num_updates": self.num_updates,
            "generator": self.generator.get_state(),
            "diagnostics": dict(self._diagnostics),
        }
        for attr in self.state_attributes:
            state[attr] = _copy_state(getattr(self, attr))
        return state

    def load_state_dict(self, state: dict[str, Any]) -> None:
        """Restore a state_dict() of a learner of the same kind, config and dimension."""
        mine = self.state_dict()
        if state.get("learner") != mine["learner"]:
            raise ValueError(f"state_dict is of learner {state.get('learner')!r}, not {mine['learner']!r}")
        if state.get("dim") != self.dim:
            raise ValueError(f"state_dict has dimension {state.get('dim')}, this learner {self.dim}")
        if state.get("config") != mine["config"]:
            raise ValueError(f"state_dict config {state.get('config')} differs from this learner's "
                             f"config {mine['config']}: make the learner with the same config first")
        missing = [k for k in mine if k not in state]
        if missing:
            raise ValueError(f"state_dict lacks the keys {missing}")
        self.num_updates = int(state["num_updates"])
        self.generator.set_state(state["generator"].clone())
        self._diagnostics = dict(state["diagnostics"])
        for attr in self.state_attributes:
            setattr(self, attr, _copy_state(state[attr]))

    # --- for subclasses -------------------------------------------------------------------

    @abc.abstractmethod
    def _ask(self) -> torch.Tensor:
        """Return float64 [popsize, d] samples."""

    @abc.abstractmethod
    def _tell(self, params: torch.Tensor, returns: torch.Tensor) -> None:
        """Update from checked float64 params [N, d] and returns [N]."""

    #: smallest batch tell() accepts; None means exactly popsize
    min_tell_size: ClassVar[int | None] = 1

    def check_tell_inputs(self, params: Any, returns: Any) -> tuple[torch.Tensor, torch.Tensor]:
        """params -> float64 [N, d], returns -> float64 [N], both finite; errors name the field."""
        try:
            params = torch.as_tensor(params, dtype=DTYPE)
        except (TypeError, ValueError, RuntimeError) as exc:
            raise ValueError(f"params must be a [N, {self.dim}] array of numbers: {exc}") from None
        try:
            returns = torch.as_tensor(returns, dtype=DTYPE)
        except (TypeError, ValueError, RuntimeError) as exc:
            raise ValueError(f"returns must be a [N] array of numbers: {exc}") from None
        if params.ndim != 2 or params.shape[1] != self.dim:
            raise ValueError(f"params must have shape [N, {self.dim}] (got {list(params.shape)})")
        n = params.shape[0]
        if returns.ndim != 1 or returns.shape[0] != n:
            raise ValueError(f"returns must have shape [{n}] to match params [{n}, {self.dim}] "
                             f"(got {list(returns.shape)})")
        if self.min_tell_size is None:
            if n != self.popsize:
                raise ValueError(f"params must have popsize={self.popsize} rows (got {n})")
        elif n < self.min_tell_size:
            raise ValueError(f"params must have at least {self.min_tell_size} rows (got {n})")
        if not torch.isfinite(params).all():
            rows = torch.nonzero(~torch.isfinite(params).all(dim=1)).flatten().tolist()
            raise ValueError(f"params must be finite (non-finite rows {rows})")
        if not torch.isfinite(returns).all():
            rows = torch.nonzero(~torch.isfinite(returns)).flatten().tolist()
            raise ValueError(f"returns must be finite (non-finite entries {rows}); "
                             "repeat corrupted rollouts instead of passing nan or inf")
        return params, returns


def _copy_state(value: Any) -> Any:
    """A copy that later updates of the learner cannot alter."""
    if isinstance(value, torch.Tensor):
        return value.detach().clone()
    if isinstance(value, dict):
        return {k: _copy_state(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return type(value)(_copy_state(v) for v in value)
    return value  # numbers, strings, bytes, None: immutable
