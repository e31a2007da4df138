"""LRA-CMA-ES through the `cmaes` package (CyberAgent AI Lab), behind the ask/tell interface.

`cmaes.CMA(..., lr_adapt=True)` is CMA-ES with learning-rate adaptation (Nomura, Akimoto and Ono,
"CMA-ES with Learning Rate Adaptation", 2023/2024): it estimates the signal-to-noise ratio of the
mean and covariance updates and shrinks their learning rates when the updates are mostly noise,
which is the regime of noisy rollout returns. `lr_adapt=False` gives the package's plain CMA-ES.

The adapter is thin: per-coordinate initial stds go in as the package's step size sigma and
covariance, sigma = sigma_scale * max(sigma0) and C = diag((sigma0 / max(sigma0))^2), so the
initial stds are sigma_scale * sigma0 and C is of order 1 (the package floors eigenvalues of C
at 1e-8, which stds of 5e-3 squared would come near). The package minimises, so tell() passes
-returns. It never stops by itself (its `should_stop()` is only a query, which this adapter
does not act on): the benchmark sets the budget.
"""

from __future__ import annotations

import math
import pickle
from dataclasses import dataclass
from typing import Any, Optional

import numpy as np
import torch

from algos.base import DTYPE, EpisodicLearner
from algos.registry import register
from algos.validation import check_bool, check_float, check_int

from cmaes import CMA


@dataclass
class LraCmaesConfig:
    """Config of LRA-CMA-ES via the `cmaes` package."""

    sigma_scale: float = 1.0
    """Initial step size as a factor on the initial per-coordinate stds (1: as the protocol gives
    them); in (0, 100]."""
    popsize: Optional[int] = None
    """Samples per update; None: the package's default 4 + floor(3 ln d) (13 for d = 21); >= 2."""
    seed: int = 0
    """Seed of the package's numpy RandomState."""
    lr_adapt: bool = True
    """Learning-rate adaptation (LRA-CMA-ES); False: the package's plain CMA-ES."""

    def __post_init__(self) -> None:
        check_float(self, "sigma_scale", gt=0.0, le=100.0)
        check_int(self, "popsize", min=2, allow_none=True)
        check_int(self, "seed", min=0, max=2**32 - 1)  # numpy RandomState seeds are 32-bit
        check_bool(self, "lr_adapt")


@register("lracmaes", LraCmaesConfig)
class LraCMAES(EpisodicLearner):
    """CMA-ES with learning-rate adaptation (cmaes.CMA, lr_adapt=True).

    Randomness: the package draws from its own numpy RandomState seeded with `seed`. Its pickling
    drops that RandomState (CMA.__getstate__ skips `_rng`, and __setstate__ puts in an unseeded one)
    and re-symmetrises the covariance from its upper triangle, so a checkpoint of the pickled
    object would resume neither the samples nor the covariance bit for bit. state_dict() therefore
    pickles the object's attribute dict as it is, the RandomState and the exact covariance included.
    """

    min_tell_size = None  # the package updates from exactly the population it asked

    def __init__(self, x0: Any, sigma0: Any, config: LraCmaesConfig | None = None):
        super().__init__(x0, sigma0, config)
        cfg = self.config
        scale = float(self.sigma0.max())
        rel = (self.sigma0 / scale).numpy()
        popsize = cfg.popsize if cfg.popsize is not None else 4 + int(3 * math.log(self.dim))
        self.opt = CMA(mean=self.x0.numpy().copy(), sigma=cfg.sigma_scale * scale, cov=np.diag(rel**2),
                       seed=cfg.seed, population_size=popsize, lr_adapt=cfg.lr_adapt)
        self._asked: torch.Tensor | None = None
        self._best_return = -math.inf
        self._best_params = self.x0.clone()

    @property
    def popsize(self) -> int:
        return int(self.opt.population_size)

    @property
    def mean(self) -> torch.Tensor:
        return torch.as_tensor(self.opt.mean.copy(), dtype=DTYPE)

    @property
    def covariance(self) -> torch.Tensor:
        """sigma^2 C of the package's search distribution."""
        return torch.as_tensor(self.opt._sigma ** 2 * self.opt._C, dtype=DTYPE)

    @property
    def best_params(self) -> torch.Tensor:
        """The best sample seen so far (x0 before the first tell)."""
        return self._best_params.clone()

    def _ask(self) -> torch.Tensor:
        rows = [self.opt.ask() for _ in range(self.popsize)]
        self._asked = torch.as_tensor(np.stack(rows), dtype=DTYPE)
        return self._asked.clone()

    def _tell(self, params: torch.Tensor, returns: torch.Tensor) -> None:
        if self._asked is None:
            raise ValueError("tell() needs the batch of the last ask(): call ask() first")
        if not torch.equal(params, self._asked):
            rows = torch.nonzero((params != self._asked).any(dim=1)).flatten().tolist()
            raise ValueError(f"params must be exactly the batch of the last ask() (the package updates "
                             f"from its own samples); rows {rows} differ")
        x = self._asked.numpy()
        self.opt.tell([(x[i].copy(), float(-returns[i])) for i in range(x.shape[0])])  # it minimises
        self._asked = None
        i = int(torch.argmax(returns))
        if float(returns[i]) > self._best_return:
            self._best_return = float(returns[i])
            self._best_params = params[i].clone()
        d2 = np.linalg.eigvalsh((self.opt._C + self.opt._C.T) / 2)
        self._diagnostics = {
            "sigma": float(self.opt._sigma),
            "eta_mean": float(self.opt._eta_mean),  # the adapted learning rates (1 without lr_adapt)
            "eta_sigma": float(self.opt._eta_Sigma),
            "condition_number": float(math.sqrt(max(d2.max(), 0.0) / max(d2.min(), 1e-300))),
            "std_min": float(self.opt._sigma * math.sqrt(max(np.diag(self.opt._C).min(), 0.0))),
            "std_max": float(self.opt._sigma * math.sqrt(max(np.diag(self.opt._C).max(), 0.0))),
            "return_mean": float(returns.mean()),
            "return_max": float(returns.max()),
            "return_min": float(returns.min()),
            "best_return": self._best_return,
            "generation": float(self.opt.generation),
        }

    def state_dict(self) -> dict[str, Any]:
        state = super().state_dict()
        # the attribute dict, not the object: the package's pickling drops the RandomState
        state["cma_attributes_pickle"] = pickle.dumps(dict(vars(self.opt)), protocol=pickle.HIGHEST_PROTOCOL)
        state["asked"] = None if self._asked is None else self._asked.clone()
        state["best_return"] = self._best_return
        state["best_params"] = self._best_params.clone()
        return state

    def load_state_dict(self, state: dict[str, Any]) -> None:
        super().load_state_dict(state)
        opt = CMA.__new__(CMA)
        opt.__dict__.update(pickle.loads(state["cma_attributes_pickle"]))
        self.opt = opt
        self._asked = None if state["asked"] is None else state["asked"].clone()
        self._best_return = float(state["best_return"])
        self._best_params = state["best_params"].clone()
