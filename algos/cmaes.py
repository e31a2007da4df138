"""CMA-ES and separable CMA-ES through pycma (package `cma`), behind the ask/tell interface.

pycma minimises, so tell() passes -returns. Per-coordinate initial stds go in as option CMA_stds,
with pycma's step size sigma0 = the config's `sigma_scale` (1: the initial stds as given).
pycma's termination criteria are disabled or made unreachable: with binary or tied returns its
`tolflatfitness` stop fires at once, and the benchmark, not the optimiser, decides when to
stop. pycma only reports stops in es.stop(), which this wrapper never acts on, so ask() keeps
working regardless.

Randomness: pycma draws from its option `randn`; here that is this learner's own
numpy Generator (seeded from `seed`), never numpy's global RNG. The Generator lives inside the
pickled CMAEvolutionStrategy, so state_dict()/load_state_dict() restore it with the rest.
Options for noisy returns and restarts (noise_handling, restarts): see _PycmaLearner.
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
from algos.validation import ConfigError, check_bool, check_float, check_float_list, check_int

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

    sigma_scale: float = 1.0
    """pycma's initial step size, a factor on the initial per-coordinate stds (1: as the protocol
    gives them); in (0, 100]."""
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
    noise_handling: bool = False
    """pycma's uncertainty handling (cma.NoiseHandler): noise_reevals rows of each generation
    re-evaluate earlier ones, sigma grows when their ranks change (module docstring)."""
    noise_reevals: Optional[int] = None
    """With noise_handling: re-evaluations per generation (None: int(2 + rollouts per generation / 20)); >= 1."""
    restarts: int = 0
    """IPOP restarts when pycma's termination criteria fire (0: none; criteria then stay off); >= 0."""
    incpopsize: float = 2.0
    """With restarts: population factor per restart (pycma's incpopsize), rounded up to whole batches; >= 1."""

    def __post_init__(self) -> None:
        check_float(self, "sigma_scale", gt=0.0, le=100.0)
        check_int(self, "popsize", min=2, allow_none=True)
        check_int(self, "seed", min=0)
        check_bool(self, "noise_handling")
        check_int(self, "noise_reevals", min=1, allow_none=True)
        check_int(self, "restarts", min=0)
        check_float(self, "incpopsize", ge=1.0)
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
# with restarts: pycma's termination criteria, but not those of the budget (the benchmark's)
_NO_BUDGET_STOP = {"maxiter": math.inf, "maxfevals": math.inf, "timeout": math.inf}


class FirstReevalsNoiseHandler(cma.NoiseHandler):
    """cma.NoiseHandler that re-evaluates the first lam_reeval solutions, chosen before any return is
    known (pycma's own choice needs the returns first); everything else is pycma's."""

    def indices(self, fit):
        return np.arange(int(self.lam_reeval))


class _Replay:
    """The objective NoiseHandler.reeval calls: the re-evaluation rollouts' values, in order."""

    def __init__(self, values: list[float]):
        self.values = list(values)

    def __call__(self, x, *args) -> float:
        return self.values.pop(0)


class _PycmaLearner(EpisodicLearner):
    """Shared wrapper; subclasses choose full or diagonal covariance.

    Options for noisy returns and restarts, off by default (then ask/tell are exactly the
    above). With either on, the learner asks a fixed batch of n = popsize rollouts per update
    (`popsize`; learner.popsize stays n, which is what benchmark/trainers.py requires: it builds the
    env for n rollouts and checks learner.popsize == rollouts_per_update once), and one pycma
    generation is served as m consecutive batches of n (m = 1 until a restart): the learner asks
    pycma's whole generation at the first of them, hands out n rows per ask(), collects the returns
    and calls es.tell once the m-th batch is told. The mean does not move between those batches, and a
    budget counted in rollouts (the thesis protocol's) counts every row, re-evaluations included.

      noise_handling: pycma's uncertainty handling (UH-CMA-ES, Hansen et al. 2009) with
          cma.NoiseHandler, the way pycma's ask/tell loop uses it (es.tell(X, f); es.sigma *= nh(X, f,
          func, ask)). In fmin, nh(...) re-evaluates r solutions by calling the objective; this loop
          cannot call the objective, so the re-evaluations are rollouts of the same batch: a generation
          is lambda = m n - r pycma samples followed by r rows that repeat the first r of them (epsilon
          = 0: the same vector, a new rollout seed). es.tell gets the lambda first evaluations (as in
          fmin); nh is then called with a func that replays the r repeats, and computes pycma's
          rank-change measure noiseS from the 2 lambda values, and sigma is multiplied by alphasigma =
          1 + 2 / (d + 10) when noiseS > 0 (pycma's treat(); 1.065 for d = 21). Two differences
          from fmin: the re-evaluated solutions are the first r (a random subset: pycma's samples are
          i.i.d.), where pycma takes the first ceil(r/2) and the best of the rest, which needs the
          returns before the re-evaluations are asked (NoiseHandler.indices is overridden); and
          maxevals = 1, so nh.evaluations (pycma's second remedy, averaging more evaluations per
          solution) stays 1: a fixed batch per update cannot grow them. r = noise_reevals, or
          int(2 + m n / 20) (pycma: 2 + lambda / 20, rounded at random).
      restarts, incpopsize: IPOP-CMA-ES (Auger and Hansen 2005; pycma's fmin restarts/incpopsize),
          in the learner: when es.stop() reports a termination criterion after a generation and fewer
          than `restarts` restarts were made, a new CMAEvolutionStrategy starts from the current mean
          (es.result.xfavorite) with the initial step size (sigma_scale on CMA_stds = the initial
          stds) and a population grown by incpopsize: the generation becomes m' = ceil(m * incpopsize)
          batches of n rollouts (pycma's popsize * incpopsize rounded up to a multiple of n, exact for
          incpopsize = 2: n, 2n, 4n, ...), so an update still is n rollouts and a generation m' of
          them. With restarts > 0 pycma's own termination criteria are on (its defaults, e.g. tolfun
          1e-11, tolflatfitness 1, tolfacupx 1e3, tolstagnation), except maxiter, maxfevals and
          timeout (the benchmark sets the budget); `options` may change any of them. On the juggling
          task, flat fitness (more than half a generation at the 10 s cap) fires tolflatfitness, so a
          restart there re-widens the search around a mean that juggles.
    """

    diagonal: bool = False
    min_tell_size = None  # tell() must get exactly the batch that ask() produced

    def __init__(self, x0: Any, sigma0: Any, config: CmaesConfig | None = None):
        super().__init__(x0, sigma0, config)
        cfg = self.config
        # noise handling or restarts: generations served in batches of n (module docstring)
        self._batched = cfg.noise_handling or cfg.restarts > 0
        self._batch = cfg.popsize if cfg.popsize is not None else 4 + int(3 * math.log(self.dim))
        opts: dict[str, Any] = {**_NO_STOP, **_QUIET} if cfg.restarts == 0 else {**_QUIET, **_NO_BUDGET_STOP}
        opts["CMA_stds"] = self.sigma0.numpy().copy()
        opts["seed"] = math.nan  # "do nothing": pycma would otherwise seed numpy's global RNG
        opts["randn"] = NumpyRandn(cfg.seed)
        opts["CMA_diagonal"] = self.diagonal
        if cfg.popsize is not None:
            opts["popsize"] = cfg.popsize
        if cfg.lower is not None or cfg.upper is not None:
            opts["bounds"] = [self._bound(cfg.lower, "lower"), self._bound(cfg.upper, "upper")]
        opts.update(cfg.options or {})
        self._asked: torch.Tensor | None = None
        self._best_return = -math.inf
        self._best_params = self.x0.clone()
        if self._batched:
            self._opts = opts  # for the restarts (randn: the running es's, so the stream continues)
            self._multiple = 1  # batches of n per generation
            self._restarts_done = 0
            self._plan: torch.Tensor | None = None  # the generation's rows: lambda samples, then r repeats
            self._plan_returns: list[torch.Tensor] = []
            self._last_generation: dict[str, float] = {}
            self._reevals, lam = self._sizes(self._multiple)
            opts["popsize"] = lam
            self.nh = (FirstReevalsNoiseHandler(self.dim, maxevals=[1, 1, 1], reevals=self._reevals, epsilon=0)
                       if cfg.noise_handling else None)
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            self.es = cma.CMAEvolutionStrategy(self.x0.numpy().copy(), cfg.sigma_scale, opts)

    def _sizes(self, multiple: int) -> tuple[int, int]:
        """(re-evaluations r, pycma popsize lambda) of a generation of multiple * n rows."""
        cfg = self.config
        rows = multiple * self._batch
        r = 0
        if cfg.noise_handling:
            r = cfg.noise_reevals if cfg.noise_reevals is not None else int(2 + rows / 20)
            if rows - r < 2:
                raise ConfigError(f"{type(cfg).__name__}.noise_reevals must be <= popsize - 2 = {rows - 2} "
                                  f"(got {r}; popsize {rows}): pycma needs 2 samples besides the re-evaluations")
        return r, rows - r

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
        """Rollouts per ask(); with noise_handling or restarts the fixed batch n (a generation may be several)."""
        return self._batch if self._batched else int(self.es.popsize)

    @property
    def generation_rows(self) -> int:
        """Rollouts of one pycma generation (popsize, or a multiple of it after restarts)."""
        return self._multiple * self._batch if self._batched else int(self.es.popsize)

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
        if self._batched:
            return self._ask_batched()
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            x = self.es.ask()
        self._asked = torch.as_tensor(np.asarray(x), dtype=DTYPE)
        return self._asked.clone()

    def _ask_batched(self) -> torch.Tensor:
        if self._plan is None:  # a new generation: pycma's lambda samples, then r repeats of the first r
            with warnings.catch_warnings():
                warnings.simplefilter("ignore")
                x = torch.as_tensor(np.asarray(self.es.ask()), dtype=DTYPE)
            self._plan = torch.cat([x, x[:self._reevals]]) if self._reevals else x
            self._plan_returns = []
        start = len(self._plan_returns) * self._batch
        self._asked = self._plan[start:start + self._batch].clone()
        return self._asked.clone()

    def _check_asked(self, params: torch.Tensor) -> None:
        if self._asked is None:
            raise ValueError("params: tell() needs the batch of the preceding ask(), "
                             "but there was no ask() since the last tell()")
        if not torch.equal(params, self._asked):
            rows = torch.nonzero((params != self._asked).any(dim=1)).flatten().tolist()
            raise ValueError(f"params must be exactly the batch of the last ask() (pycma updates "
                             f"from its own record of it); rows {rows} differ")

    def _tell_batched(self, params: torch.Tensor, returns: torch.Tensor) -> None:
        self._check_asked(params)
        self._asked = None
        self._plan_returns.append(returns.clone())
        i = int(torch.argmax(returns))
        if float(returns[i]) > self._best_return:
            self._best_return = float(returns[i])
            self._best_params = params[i].clone()
        complete = len(self._plan_returns) * self._batch == self._plan.shape[0]
        restarted = self._finish_generation() if complete else False
        self._diagnostics = {
            **self._base_diagnostics(returns),
            "generation_complete": float(complete),
            "generation_rows": float(self._plan.shape[0] if self._plan is not None else self.generation_rows),
            "generation_batches_told": float(len(self._plan_returns)),
            "popsize_pycma": float(self.es.popsize),
            "restarts": float(self._restarts_done),
            "restarted": float(restarted),  # this update ended a generation and pycma's stop started a new run
            **self._last_generation,  # the last completed generation's noise measurement
        }

    def _finish_generation(self) -> bool:
        """es.tell with the generation's lambda returns; noise handling; a restart if pycma stops."""
        r_all = torch.cat(self._plan_returns)
        lam = self._plan.shape[0] - self._reevals
        x = list(self._plan[:lam].numpy())
        fit = (-r_all[:lam]).tolist()  # pycma minimises
        info: dict[str, float] = {}
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            self.es.tell(x, fit)
            if self.nh is not None:
                factor = self.nh(x, fit, _Replay((-r_all[lam:]).tolist()), None)
                self.es.sigma *= factor
                self.es.countevals += self.nh.evaluations_just_done
                info = {"noise_s": float(self.nh.noiseS), "noise_sigma_factor": float(factor),
                        "noise_reevals": float(self.nh.evaluations_just_done)}
        self._plan, self._plan_returns = None, []
        self._last_generation = info
        stop = self.es.stop() if self.config.restarts > 0 else {}
        if stop and self._restarts_done < self.config.restarts:
            self._restart()
            return True
        return False

    def _restart(self) -> None:
        """IPOP: a new pycma run from the current mean, sigma0 again, the population grown by incpopsize."""
        self._multiple = math.ceil(self._multiple * self.config.incpopsize - 1e-9)
        self._restarts_done += 1
        self._reevals, lam = self._sizes(self._multiple)
        if self.nh is not None:
            self.nh.lam_reeval = self._reevals  # its noise measure noiseS carries over
        opts = {**self._opts, "popsize": lam, "randn": self.es.opts["randn"]}
        mean = np.asarray(self.es.result.xfavorite, dtype=float).copy()
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            self.es = cma.CMAEvolutionStrategy(mean, self.config.sigma_scale, opts)

    def _base_diagnostics(self, returns: torch.Tensor) -> dict[str, float]:
        return {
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

    def _tell(self, params: torch.Tensor, returns: torch.Tensor) -> None:
        if self._batched:
            self._tell_batched(params, returns)
            return
        self._check_asked(params)
        fitness = (-returns).tolist()  # pycma minimises
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            self.es.tell(list(self._asked.numpy()), fitness)
        self._asked = None
        i = int(torch.argmax(returns))
        if float(returns[i]) > self._best_return:
            self._best_return = float(returns[i])
            self._best_params = params[i].clone()
        self._diagnostics = self._base_diagnostics(returns)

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
        if self._batched:  # only then, so that a default checkpoint is unchanged
            state["generation"] = {
                "plan": None if self._plan is None else self._plan.clone(),
                "returns": [r.clone() for r in self._plan_returns],
                "multiple": self._multiple, "restarts_done": self._restarts_done, "reevals": self._reevals,
                "last": dict(self._last_generation),
                # the noise handler's state (noiseS, evaluations, lam_reeval); the es pickle holds randn
                "nh_pickle": None if self.nh is None else pickle.dumps(self.nh, protocol=pickle.HIGHEST_PROTOCOL),
            }
        return state

    def load_state_dict(self, state: dict[str, Any]) -> None:
        super().load_state_dict(state)
        self.es = pickle.loads(state["es_pickle"])
        self._asked = None if state["asked"] is None else state["asked"].clone()
        self._best_return = float(state["best_return"])
        self._best_params = state["best_params"].clone()
        if self._batched:
            g = state["generation"]
            self._plan = None if g["plan"] is None else g["plan"].clone()
            self._plan_returns = [r.clone() for r in g["returns"]]
            self._multiple, self._restarts_done = int(g["multiple"]), int(g["restarts_done"])
            self._reevals = int(g["reevals"])
            self._last_generation = dict(g["last"])
            self.nh = None if g["nh_pickle"] is None else pickle.loads(g["nh_pickle"])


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
