"""Plug in your own learner: this file and configs/algo/my_cem.yaml, nothing else.

    python -m benchmark.train algo=my_cem seed=0

The yaml's `module: examples.my_learner` makes benchmark.train import this module, whose
`@algos.register` decorator adds the learner to the registry under `name: my_cem`. The
runner sets `popsize` (= rollouts_per_update) and `seed` (= the run seed). Every other key of
the yaml is checked as a built-in learner's is: a field of the config dataclass, of its type
(the annotations), in its range (`__post_init__`), so that a typo or a bad value fails before
the first rollout, as one line naming the key (`algo.elite_fraction must be > 0.0 and <= 1.0`).

The learner: the cross-entropy method with a diagonal Gaussian (refit to the best
`elite_fraction` of each batch, the std smoothed towards the refit by `smoothing`).
"""

from __future__ import annotations

from dataclasses import dataclass

import torch

import algos
from algos.validation import check_float, check_int


@dataclass
class CemConfig:
    popsize: int = 25
    """Samples per update (set by the runner to rollouts_per_update)."""
    seed: int = 0
    """Seed of the learner's own generator (set by the runner to the run seed)."""
    elite_fraction: float = 0.2
    """Fraction of each batch the Gaussian is refitted to; in (0, 1]."""
    smoothing: float = 0.5
    """std' = smoothing * std_elite + (1 - smoothing) * std; in (0, 1]."""

    def __post_init__(self) -> None:
        check_int(self, "popsize", min=2)
        check_int(self, "seed", min=0)
        check_float(self, "elite_fraction", gt=0.0, le=1.0)
        check_float(self, "smoothing", gt=0.0, le=1.0)


@algos.register("my_cem", CemConfig)
class CrossEntropyMethod(algos.EpisodicLearner):
    """Diagonal-Gaussian cross-entropy method."""

    state_attributes = ("_mean", "_std")  # saved in checkpoints, with the generator

    def __init__(self, x0, sigma0, config: CemConfig | None = None):
        super().__init__(x0, sigma0, config)  # checks x0 [d], sigma0 (scalar or [d]), seeds self.generator
        self._mean = self.x0.clone()
        self._std = self.sigma0.clone()

    @property
    def mean(self) -> torch.Tensor:
        return self._mean.clone()

    @property
    def covariance(self) -> torch.Tensor:
        return torch.diag(self._std**2)

    def _ask(self) -> torch.Tensor:
        z = torch.randn(self.popsize, self.dim, generator=self.generator, dtype=algos.DTYPE)
        return self._mean + z * self._std

    def _tell(self, params: torch.Tensor, returns: torch.Tensor) -> None:
        k = max(2, round(self.config.elite_fraction * params.shape[0]))
        elite = params[torch.argsort(returns, descending=True, stable=True)[:k]]
        a = self.config.smoothing
        self._mean = elite.mean(0)
        self._std = a * elite.std(0) + (1 - a) * self._std
        self._diagnostics = {"elite_return_min": float(returns.sort(descending=True).values[k - 1]),
                             "std_mean": float(self._std.mean())}
