"""PGPE with the ClipUp optimiser, through EvoTorch's functional API, behind the ask/tell interface.

PGPE (Sehnke et al. 2010) searches with a separable Gaussian N(center, diag(stdev^2)); the
gradient of the expected (rank-transformed) return moves the center through ClipUp (Toklu,
Liskowski and Srivastava 2020: a normalised gradient step, heavy-ball momentum, and a cap on
the velocity's norm), and the stdevs by a plain gradient step limited to a relative change per
update. The adapter calls `evotorch.algorithms.functional.pgpe / pgpe_ask / pgpe_tell`, whose
state is a named tuple of tensors, so the whole search state is a few vectors.

Why EvoTorch's functional API: it is a maintained library built on torch (installed here already,
so it adds no second array stack and pulls no other torch), its functional ask/tell is
stateless apart from the state tuple this adapter keeps, and it ships PGPE with ClipUp as its
reference configuration. Its cost: it pulls ray (~250 MB installed), and `import evotorch` imports
ray (not started) and takes seconds. So EvoTorch is the optional extra `pgpe` (`pip install
'juggling-bench[pgpe]'`), imported when a learner is made, not when `algos` is imported; without
it, making a learner raises MissingDependencyError naming that command.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any, Optional

import torch

from algos.base import DTYPE, EpisodicLearner
from algos.registry import register
from algos.validation import ConfigError, MissingDependencyError, check_bool, check_choice, check_float, check_int

RANKINGS = ("centered", "linear", "nes", "normalized", "raw")
EXTRA = "pip install 'juggling-bench[pgpe]'"  # the optional extra that installs EvoTorch (pyproject.toml)


def evotorch_functional():
    """EvoTorch's functional API (evotorch.algorithms.functional); MissingDependencyError, naming
    the extra's pip command, when EvoTorch (or a package it imports) is missing."""
    try:
        from evotorch.algorithms import functional
    except ImportError as exc:
        raise MissingDependencyError(f"algo=pgpe needs EvoTorch, which cannot be imported ({exc}): {EXTRA} "
                                     "(from a checkout: pip install -e '.[pgpe]')") from exc
    return functional


@dataclass
class PgpeConfig:
    """Config of PGPE with ClipUp via EvoTorch's functional API."""

    popsize: int = 24
    """Samples per update; even when symmetric; >= 2."""
    seed: int = 0
    """Seed of this learner's own torch.Generator (EvoTorch's sampler draws from it)."""
    sigma_scale: float = 1.0
    """Initial stdev as a factor on the initial per-coordinate stds; in (0, 100]."""
    max_speed: float = 1.0 / 15.0
    """ClipUp's cap on the center's velocity norm, as a fraction of the initial search radius
    ||sigma_scale * sigma0||; in (0, 10]."""
    center_learning_rate: Optional[float] = None
    """ClipUp's step size, as a fraction of the initial search radius; None: max_speed / 2 (ClipUp's
    default); in (0, 10]."""
    momentum: float = 0.9
    """ClipUp's heavy-ball momentum (EvoTorch's default); in [0, 1)."""
    stdev_learning_rate: float = 0.1
    """Step size of the stdev gradient; in (0, 10]."""
    stdev_max_change: float = 0.2
    """Largest relative change of each stdev per update (EvoTorch's default); in (0, 1]."""
    ranking: str = "centered"
    """Rank transform of the returns: centered | linear | nes | normalized | raw (EvoTorch's names)."""
    symmetric: bool = True
    """Antithetic pairs (center +- stdev * z); needs an even popsize."""

    def __post_init__(self) -> None:
        check_int(self, "popsize", min=2)
        check_int(self, "seed", min=0)
        check_float(self, "sigma_scale", gt=0.0, le=100.0)
        check_float(self, "max_speed", gt=0.0, le=10.0)
        check_float(self, "center_learning_rate", gt=0.0, le=10.0, allow_none=True)
        check_float(self, "momentum", ge=0.0, lt=1.0)
        check_float(self, "stdev_learning_rate", gt=0.0, le=10.0)
        check_float(self, "stdev_max_change", gt=0.0, le=1.0)
        check_choice(self, "ranking", RANKINGS)
        check_bool(self, "symmetric")
        if self.symmetric and self.popsize % 2:
            raise ConfigError(f"{type(self).__name__}.popsize must be even with symmetric=true (antithetic "
                              f"pairs) (got {self.popsize}); give an even rollouts_per_update, or symmetric=false")


@register("pgpe", PgpeConfig)
class PGPE(EpisodicLearner):
    """PGPE with ClipUp (EvoTorch functional): separable Gaussian search, normalised-gradient center steps.

    Scales: the initial stdev is sigma_scale * sigma0 per coordinate. ClipUp's max speed is given as
    a fraction of the initial search radius R = ||sigma_scale * sigma0|| (`max_speed`, default 1/15:
    R is 15 max speeds, the ratio of the ClipUp paper's settings, not tuned on this task), and its
    step size is max_speed / 2 (ClipUp's default) unless `center_learning_rate` is set.

    Sampling: symmetric=True draws antithetic pairs (center +- stdev * z), so popsize must be even.
    The returns are ranked by `ranking` (EvoTorch's names); with "centered" (EvoTorch's default) tied
    returns, e.g. rollouts that all reach the time limit, still get distinct ranks by their order.

    Randomness: EvoTorch samples from torch's global generator and takes no generator argument. ask()
    therefore runs the sampler inside torch.random.fork_rng() with the global state set from this
    learner's own generator and writes the advanced state back, so the global RNG is left as it
    was and the generator (saved by state_dict()) carries the stream.
    """

    min_tell_size = None  # the gradient estimate pairs the rows of the asked batch

    def __init__(self, x0: Any, sigma0: Any, config: PgpeConfig | None = None):
        pgpe = evotorch_functional().pgpe  # first: without EvoTorch, the message says how to install it
        super().__init__(x0, sigma0, config)
        cfg = self.config
        stdev = cfg.sigma_scale * self.sigma0
        radius = float(stdev.norm())
        lr = cfg.center_learning_rate if cfg.center_learning_rate is not None else cfg.max_speed / 2
        self.pgpe_state = pgpe(center_init=self.x0.clone(), center_learning_rate=lr * radius,
                          stdev_learning_rate=cfg.stdev_learning_rate, objective_sense="max",
                          ranking_method=cfg.ranking, optimizer="clipup",
                          optimizer_config={"max_speed": cfg.max_speed * radius, "momentum": cfg.momentum},
                          stdev_init=stdev.clone(), stdev_max_change=cfg.stdev_max_change,
                          symmetric=cfg.symmetric)
        self._asked: torch.Tensor | None = None
        self._best_return = -math.inf
        self._best_params = self.x0.clone()

    @property
    def mean(self) -> torch.Tensor:
        return self.pgpe_state.optimizer_state.center.detach().clone().to(DTYPE)

    @property
    def covariance(self) -> torch.Tensor:
        return torch.diag(self.pgpe_state.stdev.detach().to(DTYPE) ** 2)

    @property
    def best_params(self) -> torch.Tensor:
        """The best sample seen so far (x0 before the first tell)."""
        return self._best_params.clone()

    def _ask(self) -> torch.Tensor:
        from evotorch.algorithms.functional import pgpe_ask

        with torch.random.fork_rng(devices=[]):  # EvoTorch draws from the global generator
            torch.set_rng_state(self.generator.get_state())
            params = pgpe_ask(self.pgpe_state, popsize=self.popsize)
            self.generator.set_state(torch.get_rng_state())
        self._asked = params.detach().to(DTYPE).clone()
        return self._asked.clone()

    def _tell(self, params: torch.Tensor, returns: torch.Tensor) -> None:
        from evotorch.algorithms.functional import pgpe_tell

        if self._asked is None:
            raise ValueError("tell() needs the batch of the last ask(): call ask() first")
        if not torch.equal(params, self._asked):
            rows = torch.nonzero((params != self._asked).any(dim=1)).flatten().tolist()
            raise ValueError(f"params must be exactly the batch of the last ask() (the gradient estimate "
                             f"pairs its rows); rows {rows} differ")
        old_center = self.pgpe_state.optimizer_state.center
        new = pgpe_tell(self.pgpe_state, self._asked.clone(), returns.clone())
        center, stdev = new.optimizer_state.center, new.stdev
        if not (torch.isfinite(center).all() and torch.isfinite(stdev).all() and (stdev > 0).all()):
            raise RuntimeError("PGPE's update gave a non-finite center or a non-positive stdev "
                               "(e.g. a zero gradient, which ClipUp normalises); the state is kept as it was")
        self.pgpe_state = new
        self._asked = None
        i = int(torch.argmax(returns))
        if float(returns[i]) > self._best_return:
            self._best_return = float(returns[i])
            self._best_params = params[i].clone()
        self._diagnostics = {
            "step_norm": float((center - old_center).norm()),
            "velocity_norm": float(new.optimizer_state.velocity.norm()),
            "std_min": float(stdev.min()),
            "std_max": float(stdev.max()),
            "radius": float(stdev.norm()),
            "return_mean": float(returns.mean()),
            "return_max": float(returns.max()),
            "return_min": float(returns.min()),
            "best_return": self._best_return,
        }

    # the state tuple as plain tensors (a checkpoint loads with torch.load(weights_only=True));
    # the rest of EvoTorch's state tuple is the config's and is rebuilt from it
    def state_dict(self) -> dict[str, Any]:
        state = super().state_dict()
        opt = self.pgpe_state.optimizer_state
        state["pgpe"] = {"center": opt.center.clone(), "velocity": opt.velocity.clone(),
                         "stdev": self.pgpe_state.stdev.clone()}
        state["asked"] = None if self._asked is None else self._asked.clone()
        state["best_return"] = self._best_return
        state["best_params"] = self._best_params.clone()
        return state

    def load_state_dict(self, state: dict[str, Any]) -> None:
        super().load_state_dict(state)
        p = state["pgpe"]
        opt = self.pgpe_state.optimizer_state._replace(center=p["center"].clone(), velocity=p["velocity"].clone())
        self.pgpe_state = self.pgpe_state._replace(optimizer_state=opt, stdev=p["stdev"].clone())
        self._asked = None if state["asked"] is None else state["asked"].clone()
        self._best_return = float(state["best_return"])
        self._best_params = state["best_params"].clone()
