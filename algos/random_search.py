"""Random search: the baseline every learner should beat.

Samples theta ~ N(center, diag(sigma0^2)) with the covariance fixed at its initial value, and
keeps the best sample seen. `mean` is that best sample (x0 before any return is seen): the
runner evaluates a learner's `mean` as its current policy, and for random search the best
sample is its best guess, since the sampling center carries no information when it never moves.
With recenter=True the samples are drawn around the best sample instead of around x0
(a (1 + lambda) evolution strategy with a fixed step size).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import torch

from algos.base import DTYPE, EpisodicLearner
from algos.registry import register
from algos.validation import check_bool, check_int


@dataclass
class RandomSearchConfig:
    """Config of Gaussian random search."""

    popsize: int = 25
    """Samples per update; >= 1."""
    seed: int = 0
    """Seed of this learner's own torch.Generator."""
    recenter: bool = False
    """False: always sample around x0; True: sample around the best sample so far."""

    def __post_init__(self) -> None:
        check_int(self, "popsize", min=1)
        check_int(self, "seed", min=0)
        check_bool(self, "recenter")


@register("random", RandomSearchConfig)
class RandomSearch(EpisodicLearner):
    """Gaussian random search with a fixed covariance diag(sigma0^2); `mean` is the best sample."""

    state_attributes = ("_best_params", "_best_return")

    def __init__(self, x0: Any, sigma0: Any, config: RandomSearchConfig | None = None):
        super().__init__(x0, sigma0, config)
        self._best_params = self.x0.clone()
        self._best_return = -math.inf

    @property
    def mean(self) -> torch.Tensor:
        """The best sample seen so far (x0 before the first tell)."""
        return self._best_params.clone()

    @property
    def covariance(self) -> torch.Tensor:
        """The fixed sampling covariance diag(sigma0^2)."""
        return torch.diag(self.sigma0**2)

    def _ask(self) -> torch.Tensor:
        center = self._best_params if self.config.recenter else self.x0
        z = torch.randn(self.popsize, self.dim, generator=self.generator, dtype=DTYPE)
        return center + z * self.sigma0

    def _tell(self, params: torch.Tensor, returns: torch.Tensor) -> None:
        i = int(torch.argmax(returns))  # first of any tied best, so ties keep the earlier best
        improved = float(returns[i]) > self._best_return
        if improved:
            self._best_return = float(returns[i])
            self._best_params = params[i].clone()
        self._diagnostics = {
            "return_mean": float(returns.mean()),
            "return_max": float(returns.max()),
            "return_min": float(returns.min()),
            "best_return": self._best_return,
            "improved": float(improved),
        }
