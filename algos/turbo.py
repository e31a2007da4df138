"""TuRBO-1: Bayesian optimisation in a trust region, on BoTorch (Eriksson et al., NeurIPS 2019).

For a robot-learning user every rollout costs robot time, so the learner models the returns
with a Gaussian process over the d = 21 parameters and spends each batch where the model
expects improvement, following BoTorch's TuRBO-1 tutorial (tutorials/turbo_1): an ARD
Matern-5/2 GP with a learned noise on the unit cube of the box x0 +- box_sigmas * sigma0; one
update Thompson-samples (or, acquisition="ei", maximises qLogEI for) a population inside a trust
region around the incumbent, which doubles after success_tolerance successes and halves after
failure_tolerance failures, and restarts below length_min. The details, the incumbent (`mean`,
the policy the runner evaluates), the cost caps and the randomness: see Turbo.

BoTorch is imported when a TuRBO learner is made, not by `import algos`.
"""

from __future__ import annotations

import contextlib
import math
import warnings
from dataclasses import dataclass
from typing import Any, Iterator, Optional

import torch

from algos.base import DTYPE, EpisodicLearner
from algos.registry import register
from algos.validation import ConfigError, check_choice, check_float, check_int

@dataclass
class TurboConfig:
    """Config of TuRBO-1 (BoTorch): a GP, batch Thompson sampling or qLogEI, one trust region."""

    popsize: int = 25
    """Samples per update (the batch size q); >= 1."""
    seed: int = 0
    """Seed of this learner's own torch.Generator (BoTorch runs under a fork of the global RNG seeded from it)."""
    box_sigmas: float = 6.0
    """The GP's domain: x0 +- box_sigmas * sigma0 per coordinate, scaled to [0, 1]^d; > 0."""
    length_init: float = 0.1
    """Initial (and after a restart) trust-region side, in units of the box (0.1 of a 6-sigma0 box:
    +-0.6 sigma0; on the synthetic juggling-like returns of benchmark.analysis.learner_cost 0.4 and 0.2 did
    worse); in [length_min, length_max]."""
    length_min: float = 0.0078125
    """A region with a side below this restarts (TuRBO: 0.5**7); > 0."""
    length_max: float = 1.6
    """Largest trust-region side (TuRBO: 1.6; the region is clipped to the box); >= length_init."""
    success_tolerance: int = 3
    """Successes in a row that double the side (the TuRBO paper: 3); >= 1."""
    incumbent_lcb: float = 1.0
    """The incumbent maximises posterior mean - incumbent_lcb * posterior std (of the latent
    return, standardised) over the GP's points; 0: the posterior mean alone; >= 0."""
    success_margin: float = 0.1
    """A point replaces the centre (the incumbent) when its posterior mean beats the centre's by this
    many standard deviations of the returns, and that is a success if it is new; >= 0."""
    failure_tolerance: Optional[int] = None
    """Failures in a row that halve the side; None: TuRBO's ceil(max(4, d) / popsize); >= 1."""
    acquisition: str = "ts"
    """ts: Thompson sampling on Sobol candidates | ei: batch qLogEI by optimize_acqf (costlier)."""
    n_candidates: int = 300
    """Sobol candidates per Thompson-sampling batch (a joint posterior sample over all of them); >= popsize."""
    lengthscale_init: float = 0.3
    """The GP's lengthscales before the first fit of a region, in units of the box; in [0.005, 4].
    GPyTorch's default (2.0 here) suits data spread over the whole box, as in the tutorial; here
    a region's first batch fills 0.1 of it, and from 2.0 the fit stayed near-linear (on the noisy
    21-D quadratic of tests/test_turbo.py the mean after 8 updates of 10 ended 0.80-0.97 from the
    optimum, 1.0 at the start, over 6 seeds; from 0.3 0.57-0.84)."""
    max_train: int = 100
    """Most points the GP is fitted to (best quarter by return, the most recent, the incumbent); >= 2."""
    fit_maxiter: int = 10
    """L-BFGS-B iterations per GP fit; >= 1. Each fit starts from the last one's hyperparameters,
    so they keep converging over the updates; 10 is about 13 likelihood evaluations, and 30 did
    no better on the synthetic returns of benchmark.analysis.learner_cost."""
    mll: str = "direct"
    """The loss L-BFGS-B minimises in a fit (both this GP's exact marginal log likelihood, through
    botorch.fit.fit_gpytorch_mll): direct: written out in torch for this GP (Matern-5/2 ARD,
    constant mean, Gaussian noise; values and gradients equal GPyTorch's to ~1e-13, at about half
    the cost) | gpytorch: gpytorch.mlls.ExactMarginalLogLikelihood through linear_operator."""
    refit_every: int = 2
    """The hyperparameters are fitted at every refit_every-th tell (and at a region's first); at
    the others the GP is only conditioned on the new data with the last fit's hyperparameters (no
    L-BFGS-B), the fit being most of an update's cost; 1: fit at every tell. On the synthetic
    returns of benchmark.analysis.learner_cost (10 seeds) 2, 3 and 4 do as well as 1 within the
    seeds' spread, at about half the cost of an update; >= 1."""
    ei_restarts: int = 2
    """acquisition=ei: optimize_acqf num_restarts; >= 1."""
    ei_raw_samples: int = 128
    """acquisition=ei: optimize_acqf raw_samples; >= ei_restarts."""
    ei_maxiter: int = 20
    """acquisition=ei: L-BFGS-B iterations of optimize_acqf over the popsize x d batch; >= 1."""

    def __post_init__(self) -> None:
        check_int(self, "popsize", min=1)
        check_int(self, "seed", min=0)
        check_float(self, "box_sigmas", gt=0.0)
        check_float(self, "length_min", gt=0.0)
        check_float(self, "length_max", gt=0.0)
        check_float(self, "length_init", ge=self.length_min, le=self.length_max)
        check_int(self, "success_tolerance", min=1)
        check_int(self, "failure_tolerance", min=1, allow_none=True)
        check_float(self, "success_margin", ge=0.0)
        check_float(self, "incumbent_lcb", ge=0.0)
        check_choice(self, "acquisition", ("ts", "ei"))
        check_int(self, "n_candidates", min=self.popsize)
        check_float(self, "lengthscale_init", ge=0.005, le=4.0)
        check_int(self, "max_train", min=2)
        check_int(self, "fit_maxiter", min=1)
        check_int(self, "refit_every", min=1)
        check_choice(self, "mll", ("direct", "gpytorch"))
        check_int(self, "ei_restarts", min=1)
        check_int(self, "ei_raw_samples", min=self.ei_restarts)
        check_int(self, "ei_maxiter", min=1)
        if self.length_max < self.length_min:
            raise ConfigError(f"{type(self).__name__}.length_max must be >= length_min = {self.length_min} "
                              f"(got {self.length_max})")


@contextlib.contextmanager
def _botorch_rng(seed: int) -> Iterator[None]:
    """Run BoTorch / GPyTorch with the global RNG seeded from `seed` and one torch thread,
    restoring both afterwards.

    One thread: the GP's matrices are at most max_train x max_train, too small to gain from
    threads, and a second torch thread that contends with the simulation's makes a fit many
    times slower; it also makes the arithmetic independent of the thread count.
    """
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        with torch.random.fork_rng(devices=[]):
            # the CPU generator, as torch.manual_seed does (which also seeds the accelerators,
            # none used here, at ~1 ms a call)
            torch.default_generator.manual_seed(seed)
            with warnings.catch_warnings():
                warnings.simplefilter("ignore")  # InputDataWarning, BadInitialCandidatesWarning, ...
                yield
    finally:
        torch.set_num_threads(threads)


def _direct_mll_closure(mll):
    """A BoTorch forward-backward closure of -mll for Turbo's GP, written out in torch.

    ExactMarginalLogLikelihood divided by n, as GPyTorch computes it for a SingleTaskGP with a
    ScaleKernel(MaternKernel(nu=2.5, ARD)), a ConstantMean and a GaussianLikelihood, none with a
    prior (tests/test_turbo.py checks the value and the gradients against GPyTorch's). It skips
    GPyTorch's lazy kernels and linear operators, about half the cost of a likelihood evaluation
    at 100 points. The parameters (raw, through their constraints) are the model's own, in the
    order fit_gpytorch_mll_scipy passes them to the optimiser.
    """
    from botorch.optim.closures import ForwardBackwardClosure
    from botorch.optim.utils import get_parameters
    from linear_operator.utils.cholesky import psd_safe_cholesky

    model = mll.model
    kernel = model.covar_module
    x, y = model.train_inputs[0], model.train_targets
    n = y.shape[-1]
    eye = torch.eye(n, dtype=x.dtype)
    root5 = math.sqrt(5.0)

    def forward() -> torch.Tensor:
        z = (x - x.mean(0)) / kernel.base_kernel.lengthscale.reshape(-1)  # centred, as GPyTorch
        zz = z.pow(2).sum(-1)
        sq = (zz[:, None] + zz[None, :] - 2.0 * z @ z.T).clamp_min(1e-30)
        r = sq.sqrt()
        k = kernel.outputscale * ((1.0 + root5 * r + (5.0 / 3.0) * sq) * torch.exp(-root5 * r))
        chol = psd_safe_cholesky(k + model.likelihood.noise * eye)
        a = torch.linalg.solve_triangular(chol, (y - model.mean_module.constant)[:, None], upper=False)
        log_lik = -0.5 * (a.pow(2).sum() + n * math.log(2.0 * math.pi)) - chol.diagonal().log().sum()
        return -log_lik / n

    return ForwardBackwardClosure(forward, get_parameters(mll, requires_grad=True))


@register("turbo", TurboConfig)
class Turbo(EpisodicLearner):
    """TuRBO-1 on BoTorch; `mean` is the incumbent (a told point with the best posterior mean).

    - Inputs are scaled to the unit cube of the box x0 +- box_sigmas * sigma0 (per coordinate);
      outputs are standardised over the GP's training set. The GP is a SingleTaskGP with an ARD
      Matern-5/2 kernel (lengthscales in [0.005, 4] of the box, the tutorial's, starting from
      lengthscale_init since a region's data fill a small part of the box) and a Gaussian
      likelihood whose noise is learned (in [1e-4, 1] of the return variance: the returns are noisy,
      unlike the tutorial's noise-free Ackley), fitted by L-BFGS-B on the marginal likelihood.
    - One update asks one population: `acquisition="ts"` (default) Thompson-samples popsize
      distinct points out of n_candidates Sobol candidates in the trust region (each coordinate
      perturbed from the centre with probability min(1, 20 / d)); `acquisition="ei"` maximises
      batch qLogEI (BoTorch's numerically sound qEI) over the trust region with optimize_acqf,
      which costs far more per update.
    - The trust region is a box around the centre with side `length` (in units of the box), shaped
      by the GP's lengthscales (their geometric mean is 1) and clipped to the unit cube. After
      each batch the GP is conditioned on it (its hyperparameters refitted at every refit_every-th
      batch); the point with the best score (below: the posterior mean less one posterior std)
      replaces the centre if it beats the centre's own score by success_margin return standard
      deviations, and the batch is a success if that point is one of its own (TuRBO's 1e-3 margin
      on noise-free values would count the tiny differences between the posterior means of the
      batch's points near the centre as successes: in a thesis run the region keeps doubling while
      the batches drop the balls after 1.3 s); after success_tolerance successes in a row the
      length doubles (at most length_max), after failure_tolerance failures in a row it halves,
      and below length_min the region restarts: length_init again, around the incumbent, with the
      data of the old region dropped (as TuRBO does: its GP has collapsed onto the old region) and
      a fresh Sobol design whose first row is the incumbent.
    - The first batch (and the first after a restart) is that Sobol design around the centre;
      it does not count as a success or a failure.

    `mean` (the policy the runner evaluates) and the trust-region centre are the incumbent: the
    point, among those the GP was fitted to, with the highest lower confidence bound, posterior
    mean - incumbent_lcb (1) x posterior std of the latent return, kept until another beats it by
    success_margin (so that the evaluated policy does not hop between near-equal neighbours; x0
    before the first tell). Why not the best observation: returns are noisy (a rollout's juggling
    duration varies with the release noise, and is nearly bimodal: a drop within a few seconds or
    the full 10 s), so the best single observation is biased upwards (the maximum of many noisy
    draws is mostly luck). The posterior mean pools the neighbouring rollouts and the learned
    noise, and the bound also discounts a point that is good only through its own one return
    (with the posterior mean alone, a thesis run's mean policy falls from 10 s in 10 of 10
    evaluations at update 13 to 3.3 s at update 20 while its batches juggle 5.7 s on average).
    Observed points only (not the maximiser over the whole region): the GP is trusted where it
    has data, and a maximiser off the data is an extrapolation.

    Cost: the GP's training set is capped at max_train points (the best quarter by return plus the
    most recent, plus the incumbent), the fit at fit_maxiter L-BFGS-B iterations, warm-started from
    the previous fit's hyperparameters, at every refit_every-th tell only, on a marginal likelihood
    written out in torch (mll="direct": GPyTorch's value and gradient at about half the cost). The
    next ask reuses the tell's GP (and its prediction caches) when its training rows are the same,
    which gives the same asks as rebuilding it from the state. `python -m benchmark.analysis.learner_cost`
    measures the share of ask + tell in an update's wall time (results/learner_cost.json).

    Randomness: BoTorch and GPyTorch draw from torch's global generator. Every ask and tell draws
    a seed from this learner's own torch.Generator and runs BoTorch inside
    torch.random.fork_rng() seeded with it, so the global RNG is left as it was and a run is
    bit-identical for the same seed. The state (data, hyperparameters, trust region, generator)
    is in state_dict(), and ask() rebuilds the GP from it, so a restored learner asks the same.
    """

    state_attributes = ("_X", "_Y", "_hypers", "_length", "_successes", "_failures", "_restarts",
                        "_centre", "_centre_index", "_centre_value", "_best_return", "_told", "_unfitted")

    def __init__(self, x0: Any, sigma0: Any, config: TurboConfig | None = None):
        super().__init__(x0, sigma0, config)
        import botorch  # noqa: F401  (fail at construction, not at the first ask, if it is missing)

        cfg = self.config
        self.failure_tolerance = (cfg.failure_tolerance if cfg.failure_tolerance is not None
                                  else math.ceil(max(4.0, float(self.dim)) / cfg.popsize))
        self._lo = self.x0 - cfg.box_sigmas * self.sigma0
        self._width = 2.0 * cfg.box_sigmas * self.sigma0
        self._X = torch.empty(0, self.dim, dtype=DTYPE)  # this region's data, parameter space
        self._Y = torch.empty(0, dtype=DTYPE)             # and its returns
        self._hypers: Optional[dict[str, torch.Tensor]] = None  # the last GP fit
        self._length = float(cfg.length_init)
        self._successes = 0
        self._failures = 0
        self._restarts = 0
        self._centre = self.x0.clone()
        self._centre_index: Optional[int] = None  # row of _X that is the centre (None: x0, not told)
        self._centre_value = -math.inf             # its lower confidence bound, return units
        self._best_return = -math.inf              # best single observation (diagnostics only)
        self._told = 0
        self._unfitted = 0  # tells since the hyperparameters were last fitted
        # the last tell's GP and its rows of _X, for the next ask (not state: ask rebuilds the same
        # GP from the state when it is missing, or when the centre's move changed the rows)
        self._last_model: Optional[tuple[torch.Tensor, Any]] = None

    # --- the interface --------------------------------------------------------------------

    @property
    def mean(self) -> torch.Tensor:
        """The incumbent, which is the trust-region centre (x0 before the first tell)."""
        return self._centre.clone()

    def _ask(self) -> torch.Tensor:
        seed = self._draw_seed()
        centre = self._to_unit(self._centre)
        q = self.popsize
        with _botorch_rng(seed):
            if self._X.shape[0] == 0:  # the initial design of a (re)started region
                lb, ub = self._region(centre, None)
                sobol = torch.quasirandom.SobolEngine(self.dim, scramble=True, seed=seed % (2**31))
                u = lb + (ub - lb) * sobol.draw(q).to(DTYPE)
                u[0] = centre
            else:
                u = self._acquire(centre, seed)
        return self._from_unit(u)

    def _tell(self, params: torch.Tensor, returns: torch.Tensor) -> None:
        seed = self._draw_seed()
        first = self._X.shape[0] == 0
        n_old = self._X.shape[0]
        self._X = torch.cat([self._X, params])
        self._Y = torch.cat([self._Y, returns])
        self._told += params.shape[0]
        self._best_return = max(self._best_return, float(returns.max()))
        idx = self._train_indices()
        refit = self._hypers is None or self._unfitted + 1 >= self.config.refit_every
        self._unfitted = 0 if refit else self._unfitted + 1
        with _botorch_rng(seed):
            model, y_mean, y_std = self._fit(idx, refit)
            with torch.no_grad():  # the training points and the old centre, in one posterior
                both = torch.cat([self._X[idx], self._centre[None]])
                post = model.posterior(self._to_unit(both))
                # a lower confidence bound of the return: a point's one lucky return scores less
                # than a neighbourhood of consistent ones
                score = (post.mean.reshape(-1)
                         - self.config.incumbent_lcb * post.variance.clamp_min(0).sqrt().reshape(-1))
        mu, old = score[:-1], score[-1]
        k = int(torch.argmax(mu))
        # the centre moves only to a point that beats it by success_margin (return stds): the
        # batch's points near the centre share its posterior mean, and the largest of their tiny
        # differences would otherwise move it, and count as a success, at every update
        moved = first or float(mu[k]) > float(old) + self.config.success_margin
        success = (not first) and moved and bool(idx[k] >= n_old)
        if moved:
            self._centre_index = int(idx[k])
            self._centre = self._X[self._centre_index].clone()
        self._centre_value = (float(mu[k]) if moved else float(old)) * y_std + y_mean
        self._hypers = {k_: v.detach().clone() for k_, v in model.state_dict().items()}
        lengthscale = model.covar_module.base_kernel.lengthscale.detach().reshape(-1)
        noise = float(model.likelihood.noise.detach().reshape(-1)[0])
        self._last_model = (idx, model)
        restarted = False
        if not first:
            self._update_region(success)
            if self._length < self.config.length_min:
                restarted = True
                self._restart()
        self._diagnostics = {
            "length": self._length,
            "success": float(success),
            "successes": float(self._successes),
            "failures": float(self._failures),
            "restarted": float(restarted),
            "restarts": float(self._restarts),
            "n_train": float(idx.numel()),
            "refit": float(refit),
            "incumbent_bound": self._centre_value,  # its lower confidence bound, return units
            "noise_std": math.sqrt(noise) * y_std,
            "lengthscale_median": float(lengthscale.median()),
            "lengthscale_min": float(lengthscale.min()),
            "return_mean": float(returns.mean()),
            "return_max": float(returns.max()),
            "return_min": float(returns.min()),
            "best_return": self._best_return,
        }

    def load_state_dict(self, state: dict[str, Any]) -> None:
        super().load_state_dict(state)
        self._last_model = None

    # --- TuRBO ----------------------------------------------------------------------------

    def _update_region(self, success: bool) -> None:
        if success:
            self._successes += 1
            self._failures = 0
        else:
            self._successes = 0
            self._failures += 1
        if self._successes == self.config.success_tolerance:
            self._length = min(2.0 * self._length, self.config.length_max)
            self._successes = 0
        elif self._failures == self.failure_tolerance:
            self._length /= 2.0
            self._failures = 0

    def _restart(self) -> None:
        """A fresh region of side length_init around the incumbent, without the old data."""
        self._restarts += 1
        self._length = float(self.config.length_init)
        self._successes = self._failures = 0
        self._X = torch.empty(0, self.dim, dtype=DTYPE)
        self._Y = torch.empty(0, dtype=DTYPE)
        self._hypers = None
        self._unfitted = 0
        self._last_model = None
        self._centre_index = None

    def _train_indices(self) -> torch.Tensor:
        """Rows of _X the GP is fitted to: all if at most max_train, else the best quarter by
        return, the incumbent, and the most recent to fill max_train; sorted."""
        n, m = self._X.shape[0], self.config.max_train
        if n <= m:
            return torch.arange(n)
        keep = torch.zeros(n, dtype=torch.bool)
        order = torch.argsort(self._Y, descending=True, stable=True)
        keep[order[: m // 4]] = True
        if self._centre_index is not None:
            keep[self._centre_index] = True
        for i in range(n - 1, -1, -1):
            if int(keep.sum()) >= m:
                break
            keep[i] = True
        return torch.nonzero(keep).reshape(-1)

    def _model(self, idx: torch.Tensor):
        """The GP on rows idx (unit inputs, standardised returns) and the standardisation."""
        from botorch.models import SingleTaskGP
        from gpytorch.constraints import Interval
        from gpytorch.kernels import MaternKernel, ScaleKernel
        from gpytorch.likelihoods import GaussianLikelihood

        x = self._to_unit(self._X[idx])
        y = self._Y[idx]
        y_mean = float(y.mean())
        y_std = float(y.std()) if y.numel() > 1 else 0.0
        if not y_std > 1e-12:  # all returns equal (or one point): nothing to scale
            y_std = 1.0
        covar = ScaleKernel(MaternKernel(nu=2.5, ard_num_dims=self.dim,
                                         lengthscale_constraint=Interval(0.005, 4.0)))
        likelihood = GaussianLikelihood(noise_constraint=Interval(1e-4, 1.0))
        covar.base_kernel.lengthscale = self.config.lengthscale_init  # the fit starts here (or warm)
        model = SingleTaskGP(x, ((y - y_mean) / y_std)[:, None], covar_module=covar, likelihood=likelihood,
                             outcome_transform=None).to(DTYPE)
        return model, y_mean, y_std

    def _fit(self, idx: torch.Tensor, refit: bool = True):
        """The GP on rows idx, its hyperparameters fitted (warm) if refit, else the last fit's."""
        from botorch.exceptions import ModelFittingError
        from botorch.fit import fit_gpytorch_mll
        from gpytorch.mlls import ExactMarginalLogLikelihood

        model, y_mean, y_std = self._model(idx)
        if self._hypers is not None:
            model.load_state_dict(self._hypers)  # warm start
        if not refit:
            model.eval()
            return model, y_mean, y_std
        mll = ExactMarginalLogLikelihood(model.likelihood, model)
        closure = _direct_mll_closure(mll) if self.config.mll == "direct" else None
        try:
            fit_gpytorch_mll(mll, closure=closure,
                             optimizer_kwargs={"options": {"maxiter": self.config.fit_maxiter}})
        except ModelFittingError:  # keep the starting hyperparameters; the GP is still usable
            pass
        model.eval()
        return model, y_mean, y_std

    def _region(self, centre: torch.Tensor, lengthscale: Optional[torch.Tensor]):
        """Trust-region bounds in unit coordinates, shaped by the lengthscales, clipped to [0, 1]."""
        if lengthscale is None:
            w = torch.ones(self.dim, dtype=DTYPE)
        else:
            w = lengthscale / lengthscale.mean()
            w = w / torch.prod(w.pow(1.0 / len(w)))
        half = w * self._length / 2.0
        return torch.clamp(centre - half, 0.0, 1.0), torch.clamp(centre + half, 0.0, 1.0)

    def _acquire(self, centre: torch.Tensor, seed: int) -> torch.Tensor:
        import gpytorch

        idx = self._train_indices()
        if self._last_model is not None and torch.equal(self._last_model[0], idx):
            model = self._last_model[1]  # the same GP, with its prediction caches already computed
        else:
            model, _, _ = self._model(idx)
            model.load_state_dict(self._hypers)
            model.eval()
        lengthscale = model.covar_module.base_kernel.lengthscale.detach().reshape(-1)
        lb, ub = self._region(centre, lengthscale)
        q = self.popsize
        with gpytorch.settings.max_cholesky_size(float("inf")):
            if self.config.acquisition == "ts":
                from botorch.generation import MaxPosteriorSampling

                n = self.config.n_candidates
                sobol = torch.quasirandom.SobolEngine(self.dim, scramble=True, seed=seed % (2**31))
                pert = lb + (ub - lb) * sobol.draw(n).to(DTYPE)
                prob = min(20.0 / self.dim, 1.0)
                mask = torch.rand(n, self.dim, dtype=DTYPE) <= prob
                empty = torch.nonzero(mask.sum(dim=1) == 0).reshape(-1)
                mask[empty, torch.randint(0, self.dim, (len(empty),))] = True
                cand = centre.expand(n, self.dim).clone()
                cand[mask] = pert[mask]
                with torch.no_grad():
                    u = MaxPosteriorSampling(model=model, replacement=False)(cand, num_samples=q)
            else:
                from botorch.acquisition import qLogExpectedImprovement
                from botorch.optim import optimize_acqf

                with torch.no_grad():
                    best_f = model.posterior(self._to_unit(self._X[idx])).mean.max()
                acqf = qLogExpectedImprovement(model, best_f=best_f)
                u, _ = optimize_acqf(acqf, bounds=torch.stack([lb, ub]), q=q,
                                     num_restarts=self.config.ei_restarts,
                                     raw_samples=self.config.ei_raw_samples,
                                     options={"maxiter": self.config.ei_maxiter})
        return u.detach().to(DTYPE).reshape(q, self.dim)

    # --- helpers --------------------------------------------------------------------------

    def _draw_seed(self) -> int:
        return int(torch.randint(0, 2**62, (1,), generator=self.generator))

    def _to_unit(self, x: torch.Tensor) -> torch.Tensor:
        return (x - self._lo) / self._width

    def _from_unit(self, u: torch.Tensor) -> torch.Tensor:
        return (self._lo + u * self._width).to(DTYPE)

    @property
    def trust_region(self) -> dict[str, Any]:
        """The region's side (units of the box), counters and restarts, for inspection."""
        return {"length": self._length, "successes": self._successes, "failures": self._failures,
                "restarts": self._restarts, "failure_tolerance": self.failure_tolerance,
                "points": int(self._X.shape[0])}
