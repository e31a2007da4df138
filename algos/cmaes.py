"""CMA-ES and separable CMA-ES through pycma (package `cma`), behind the ask/tell interface.

pycma minimises, so tell() passes -returns. Per-coordinate initial stds go in as sigma0 = 1 with
option CMA_stds = sigma0. pycma's termination criteria are disabled or made unreachable: with
binary or tied returns its `tolflatfitness` stop fires at once (facts sheet, "CMA-ES and PPO
facts"), and the benchmark, not the optimiser, decides when to stop. pycma only reports stops
in es.stop(), which this wrapper never acts on, so ask() keeps working regardless.

Randomness: pycma draws from its option `randn`; here that is this learner's own
numpy Generator (seeded from `seed`), never numpy's global RNG. The Generator lives inside the
pickled CMAEvolutionStrategy, so state_dict()/load_state_dict() restore it with the rest.
"""

from __future__ import annotations

import math
import pickle
import warnings
from dataclasses import dataclass
from typing import Any, Dict, List, Optional

import numpy as np
import torch

from algos.base import DTYPE, EpisodicLearner
from algos.registry import register
from algos.validation import ConfigError, check_float_list, check_int

with warnings.catch_warnings():
    warnings.simplefilter("ignore")  # pycma warns at import that matplotlib is missing
    import cma


class NumpyRandn:
    """pycma's `randn(lam, N)` drawn from a private numpy Generator (picklable, unlike a lambda)."""

    def __init__(self, seed: int):
        self.rng = np.random.default_rng(seed)

    def __call__(self, *shape: int) -> np.ndarray:
        return self.rng.standard_normal(shape)


@dataclass
class CmaesConfig:
    """Config of (separable) CMA-ES via pycma."""

    popsize: Optional[int] = None
    """Samples per update; None: pycma's default 4 + floor(3 ln d) (13 for d = 21); >= 2."""
    seed: int = 0
    """Seed of this learner's own numpy Generator used by pycma."""
    lower: Optional[List[float]] = None
    """Lower bounds, one per coordinate (or one for all), or None: pycma option 'bounds'."""
    upper: Optional[List[float]] = None
    """Upper bounds, one per coordinate (or one for all), or None: pycma option 'bounds'."""
    options: Optional[Dict[str, Any]] = None
    """Further pycma options (cma.CMAOptions names), applied after this wrapper's own."""

    def __post_init__(self) -> None:
        check_int(self, "popsize", min=2, allow_none=True)
        check_int(self, "seed", min=0)
        check_float_list(self, "lower")
        check_float_list(self, "upper")
        if self.options is not None:
            try:
                self.options = dict(self.options)
            except (TypeError, ValueError):
                raise ConfigError(f"{type(self).__name__}.options must be a dict of pycma options or None "
                                  f"(got {self.options!r})") from None
            known = cma.CMAOptions()
            unknown = sorted(k for k in self.options if k not in known)
            if unknown:
                raise ConfigError(f"{type(self).__name__}.options has unknown pycma option(s) {unknown}; "
                                  "see cma.CMAOptions() for the allowed names")
            reserved = sorted(k for k in self.options if k in _OWN_OPTIONS)
            if reserved:
                raise ConfigError(f"{type(self).__name__}.options may not set {reserved}: "
                                  "use the config fields popsize, seed, lower and upper")


# options the wrapper derives from its config fields and x0 / sigma0
_OWN_OPTIONS = ("popsize", "seed", "randn", "bounds", "CMA_stds", "CMA_diagonal")

# termination off: pycma must keep going on flat fitness (binary returns) and long runs
_NO_STOP = {
    "tolflatfitness": 1e30, "tolfun": 0.0, "tolfunhist": 0.0, "tolfunrel": 0.0,
    "tolx": 1e-300, "tolstagnation": 1 << 60, "tolfacupx": math.inf, "tolupsigma": math.inf,
    "tolconditioncov": math.inf, "maxiter": math.inf, "maxfevals": math.inf, "timeout": math.inf,
    "tolxstagnation": False,  # False turns it off
}
# quiet, and no output files
_QUIET = {"verbose": -9, "verb_log": 0, "verb_disp": 0, "verb_plot": 0, "verb_time": False}


class _PycmaLearner(EpisodicLearner):
    """Shared wrapper; subclasses choose full or diagonal covariance."""

    diagonal: bool = False
    min_tell_size = None  # tell() must get exactly the batch that ask() produced

    def __init__(self, x0: Any, sigma0: Any, config: CmaesConfig | None = None):
        super().__init__(x0, sigma0, config)
        cfg = self.config
        opts: dict[str, Any] = {**_NO_STOP, **_QUIET}
        opts["CMA_stds"] = self.sigma0.numpy().copy()
        opts["seed"] = math.nan  # "do nothing": pycma would otherwise seed numpy's global RNG
        opts["randn"] = NumpyRandn(cfg.seed)
        opts["CMA_diagonal"] = self.diagonal
        if cfg.popsize is not None:
            opts["popsize"] = cfg.popsize
        if cfg.lower is not None or cfg.upper is not None:
            opts["bounds"] = [self._bound(cfg.lower, "lower"), self._bound(cfg.upper, "upper")]
        opts.update(cfg.options or {})
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            self.es = cma.CMAEvolutionStrategy(self.x0.numpy().copy(), 1.0, opts)
        self._asked: torch.Tensor | None = None
        self._best_return = -math.inf
        self._best_params = self.x0.clone()

    def _bound(self, values: list[float] | None, field: str) -> list[float] | None:
        if values is None:
            return None
        if len(values) not in (1, self.dim):
            raise ConfigError(f"{type(self.config).__name__}.{field} must have 1 or d = {self.dim} "
                              f"entries (got {len(values)})")
        out = values * self.dim if len(values) == 1 else list(values)
        x0 = self.x0.tolist()
        bad = [i for i, (b, x) in enumerate(zip(out, x0)) if (x < b if field == "lower" else x > b)]
        if bad:
            raise ConfigError(f"x0 lies outside the {field} bound in coordinates {bad}")
        return out

    @property
    def popsize(self) -> int:
        return int(self.es.popsize)

    @property
    def mean(self) -> torch.Tensor:
        """Distribution mean; with bounds, mapped into the feasible domain as pycma's xfavorite."""
        return torch.as_tensor(np.asarray(self.es.result.xfavorite), dtype=DTYPE).clone()

    @property
    def covariance(self) -> torch.Tensor:
        """sigma^2 * D C D with D = diag(CMA_stds scaling), before any bound transformation."""
        scaling = np.asarray(self.es.sigma_vec.scaling, dtype=float) * np.ones(self.dim)
        if self.diagonal:
            c = np.diag(np.asarray(self.es.sm.variances, dtype=float))
        else:
            c = np.asarray(self.es.sm.covariance_matrix, dtype=float)
        cov = self.es.sigma**2 * (scaling[:, None] * c * scaling[None, :])
        return torch.as_tensor(cov, dtype=DTYPE)

    def _ask(self) -> torch.Tensor:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            x = self.es.ask()
        self._asked = torch.as_tensor(np.asarray(x), dtype=DTYPE)
        return self._asked.clone()

    def _tell(self, params: torch.Tensor, returns: torch.Tensor) -> None:
        if self._asked is None:
            raise ValueError("params: tell() needs the batch of the preceding ask(), "
                             "but there was no ask() since the last tell()")
        if not torch.equal(params, self._asked):
            rows = torch.nonzero((params != self._asked).any(dim=1)).flatten().tolist()
            raise ValueError(f"params must be exactly the batch of the last ask() (pycma updates "
                             f"from its own record of it); rows {rows} differ")
        fitness = (-returns).tolist()  # pycma minimises
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            self.es.tell(list(self._asked.numpy()), fitness)
        self._asked = None
        i = int(torch.argmax(returns))
        if float(returns[i]) > self._best_return:
            self._best_return = float(returns[i])
            self._best_params = params[i].clone()
        self._diagnostics = {
            "sigma": float(self.es.sigma),
            "condition_number": float(self.es.condition_number),
            "std_min": float(np.min(self.es.stds)),
            "std_max": float(np.max(self.es.stds)),
            "return_mean": float(returns.mean()),
            "return_max": float(returns.max()),
            "return_min": float(returns.min()),
            "best_return": self._best_return,
            "iteration": float(self.es.countiter),
            "pycma_stop_flags": float(len(self.es.stop())),
        }

    @property
    def best_params(self) -> torch.Tensor:
        """The best sample seen so far (x0 before the first tell)."""
        return self._best_params.clone()

    def state_dict(self) -> dict[str, Any]:
        state = super().state_dict()
        state["es_pickle"] = pickle.dumps(self.es, protocol=pickle.HIGHEST_PROTOCOL)
        state["asked"] = None if self._asked is None else self._asked.clone()
        state["best_return"] = self._best_return
        state["best_params"] = self._best_params.clone()
        return state

    def load_state_dict(self, state: dict[str, Any]) -> None:
        super().load_state_dict(state)
        self.es = pickle.loads(state["es_pickle"])
        self._asked = None if state["asked"] is None else state["asked"].clone()
        self._best_return = float(state["best_return"])
        self._best_params = state["best_params"].clone()


@register("cmaes", CmaesConfig)
class CMAES(_PycmaLearner):
    """CMA-ES with a full covariance matrix."""

    diagonal = False


@dataclass
class SepCmaesConfig(CmaesConfig):
    """Config of separable CMA-ES (diagonal covariance, pycma option CMA_diagonal=True)."""


@register("sepcmaes", SepCmaesConfig)
class SepCMAES(_PycmaLearner):
    """Separable CMA-ES: a diagonal covariance, learned with pycma's faster sep-CMA rates."""

    diagonal = True
