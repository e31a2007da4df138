"""Episodic REPS (thesis section 4.3): a Gaussian search distribution updated under a KL bound.

One update:
  1. dual  g(eta) = eta*epsilon + eta*log(mean_i exp((R_i - max R)/eta)) + max R, minimised over
     eta >= eta_min (L-BFGS-B on log eta with the analytic gradient; Brent's method polishes the
     root of g'(eta) = epsilon - KL(w || uniform) if L-BFGS-B stops short);
  2. weights w_i = exp((R_i - max R)/eta) / sum_j exp((R_j - max R)/eta);
  3. mean  mu' = sum_i w_i theta_i;
  4. covariance Sigma' = sum_i w_i (theta_i - mu')(theta_i - mu')^T / (1 - sum_i w_i^2), the
     unbiased weighted estimate (the thesis typesets the factor upside down; facts sheet).

variant="thesis" applies exactly these formulas. With binary or tied returns, or an effective
sample size below d + 1, they give a singular covariance (facts sheet, "Known pitfalls of eREPS
here"); then tell() raises CovarianceCollapseError and leaves the learner unchanged.

variant="robust" (the default) adds the facts sheet's remedies, each switchable in the config:
  (a) all returns equal: the returns carry no information, so tie_policy="keep" leaves the
      distribution as it is ("uniform" refits to the sample with uniform weights instead);
  (b) shrinkage: Sigma' = (1 - beta) * Sigma_fit + beta * Sigma_old, beta = `shrinkage`, so a fit
      to the 2 to 3 effective samples that epsilon=2 leaves cannot collapse the covariance;
  (c) an eigenvalue floor: eigenvalues of Sigma' in units of the initial std (diag(sigma0)^-1
      Sigma' diag(sigma0)^-1) are kept >= `eig_floor`, so Sigma' stays positive definite;
  (d) optional min_ess guard: if the weights' effective sample size is below `min_ess`, eta is
      raised until it is not (a tighter KL bound for that update).

How the default was chosen (benchmark.study, thesis protocol 25 x 20 from expert_init with init
std 0.005, noise=default, tuning seeds 100-102 kept apart from the study's seeds 0-9; per-run
JSON of the study under results/train/): variant="thesis" raised CovarianceCollapseError in
update 4 or 5 on all three seeds (ESS 2.6 to 3.1, numerical rank 15 to 19 of 21). Of the robust
settings tried - shrinkage 0.5 / 0.8 / 0.95, epsilon 1 instead of 2, min_ess 5, and init std 0.01
or 0.0025 instead of 0.005 (a runner setting) - none reached a mean policy that juggles 10 s in
10 of 10 evaluations within 500 rollouts, and none was better than shrinkage 0.8 with epsilon 2
beyond the seed-to-seed spread (final mean-policy durations 1 to 9 s for every setting), so the
default keeps the thesis epsilon 2 and the mildest remedy that never failed. The measured budget
at which it does succeed is in results/train/.

variant="lab" is eREPS as the group's public code implements it (hanyas/rl, rl/ereps/ereps.py;
facts sheet, "eREPS as the group's public code implements it"). Its E-step is the thesis's (the
same dual, the same eta), but the weights are not normalised (w_i = exp((R_i - max R)/eta), the
best rollout has weight 1), and its M-step is a weighted MAP fit under a KL trust region:

  mu(nu)    = (sum_i w_i theta_i + nu mu_old) / (sum_i w_i + nu)
  Sigma(nu) = (sum_i w_i d_i d_i^T + nu Sigma_old + nu (mu(nu) - mu_old)(mu(nu) - mu_old)^T) / (sum_i w_i + nu),
              d_i = theta_i - mu(nu),

the maximiser of sum_i w_i log N(theta_i; mu, Sigma) - nu KL(pi_old || N(mu, Sigma)), with nu >= 0 the
minimiser of the dual D(nu) = sum_i w_i log N(theta_i; mu(nu), Sigma(nu)) + nu (epsilon - KL(pi_old || pi(nu)))
over [1e-8, 1e8] (the same epsilon as the E-step). The lab minimises D with SLSQP from nu = 1;
here D'(nu) = epsilon - KL(pi_old || pi(nu)) (envelope theorem) and KL falls as nu grows, so the
minimiser is nu = 1e-8 if the plain fit already satisfies the bound and otherwise the root of
KL(pi_old || pi(nu)) = epsilon, found by Brent's method on log nu (the same point, to machine
precision; tests/test_algos.py checks it against the lab's SLSQP). nu > 0 mixes the old
covariance into the fit, which is what keeps a fit to 2 to 3 effective samples positive
definite. Not ported: the lab loop's stop when the entropy falls below -300 (the protocol's
budget ends long before: 21-D at std 0.005 starts at -81). `shrinkage`, `eig_floor`, `min_ess`
and `tie_policy` are not used by this variant.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import numpy as np
import scipy.optimize
import scipy.special
import torch

from algos.base import DTYPE, CovarianceCollapseError, EpisodicLearner, gaussian_entropy, gaussian_kl
from algos.registry import register
from algos.validation import check_choice, check_float, check_int


VARIANTS = ("robust", "thesis", "lab")
NU_BOUNDS = (1e-8, 1e8)  # the lab's bounds on the M-step multiplier


@dataclass
class ErepsConfig:
    """Config of eREPS; defaults follow the thesis (epsilon 2, 25 rollouts per update)."""

    epsilon: float = 2.0
    """KL bound between the sample weights and uniform weights (thesis: 2.0); > 0."""
    popsize: int = 25
    """Rollouts per update (thesis: 25); >= 2."""
    variant: str = "robust"
    """"robust": thesis formulas plus the remedies below; "thesis": plain formulas, no remedies;
    "lab": the group's public code (weighted-MAP M-step under the KL bound; module docstring)."""
    seed: int = 0
    """Seed of this learner's own torch.Generator."""
    eta_min: float = 1e-8
    """Lower bound of the dual variable eta (in return units); > 0."""
    tie_policy: str = "keep"
    """Robust only. All returns equal: "keep" the distribution, or refit with "uniform" weights."""
    shrinkage: float = 0.8
    """Robust only. beta in Sigma' = (1 - beta) Sigma_fit + beta Sigma_old; in [0, 1)."""
    eig_floor: float = 1e-4
    """Robust only. Floor of the covariance's eigenvalues in units of sigma0^2 (1e-4: std >= 1% of sigma0); >= 0."""
    min_ess: float = 0.0
    """Robust only. Raise eta until the weights' effective sample size is >= min_ess (0: off); >= 0."""

    def __post_init__(self) -> None:
        check_float(self, "epsilon", gt=0.0)
        check_int(self, "popsize", min=2)
        check_choice(self, "variant", VARIANTS)
        check_int(self, "seed", min=0)
        check_float(self, "eta_min", gt=0.0)
        check_choice(self, "tie_policy", ("keep", "uniform"))
        check_float(self, "shrinkage", ge=0.0, lt=1.0)
        check_float(self, "eig_floor", ge=0.0)
        check_float(self, "min_ess", ge=0.0)


def _weights(adv: np.ndarray, eta: float) -> np.ndarray:
    """Normalised weights exp(adv/eta); adv = R - max R <= 0."""
    return scipy.special.softmax(adv / eta)


def weights_kl(w: np.ndarray) -> float:
    """KL of the weights to uniform: sum_i w_i log(N w_i), with 0 log 0 = 0."""
    n = w.shape[0]
    nz = w > 0
    return float(np.sum(w[nz] * np.log(n * w[nz])))


def solve_dual(returns: np.ndarray, epsilon: float, eta_min: float) -> tuple[float, dict[str, float]]:
    """Minimise the eREPS dual over eta >= eta_min; returns eta and solver diagnostics."""
    r_max = float(returns.max())
    adv = returns - r_max
    n = returns.shape[0]
    spread = float(-adv.min())
    if spread == 0.0:
        return eta_min, {"dual_iterations": 0.0, "dual_polished": 0.0}

    def dual(log_eta: np.ndarray) -> tuple[float, np.ndarray]:
        eta = math.exp(float(log_eta[0]))
        z = adv / eta
        lse = float(scipy.special.logsumexp(z)) - math.log(n)
        w = np.exp(z - scipy.special.logsumexp(z))
        g = eta * epsilon + eta * lse + r_max
        dg_deta = epsilon + lse - float(w @ z)  # = epsilon - KL(w || uniform)
        return g, np.array([eta * dg_deta])  # chain rule for d/d(log eta)

    x_min = math.log(eta_min)
    x0 = max(math.log(spread), x_min)  # eta ~ return spread is within a few e-folds of the optimum
    res = scipy.optimize.minimize(dual, np.array([x0]), jac=True, method="L-BFGS-B",
                                  bounds=[(x_min, None)],
                                  options={"ftol": 1e-15, "gtol": 1e-12, "maxiter": 200})
    log_eta = float(res.x[0])
    info = {"dual_iterations": float(res.nit), "dual_polished": 0.0}

    # The constraint is active iff KL at eta_min exceeds epsilon; then the optimum solves
    # KL(w(eta)) = epsilon, which Brent's method finds to machine precision if L-BFGS-B stopped short.
    def kl_gap(x: float) -> float:
        return weights_kl(_weights(adv, math.exp(x))) - epsilon

    if kl_gap(x_min) > 0 and abs(kl_gap(log_eta)) > 1e-9:
        lo, hi = x_min, max(log_eta, x0)
        while kl_gap(hi) > 0:  # KL decreases to 0 as eta grows, so this ends
            hi += 2.0
        log_eta = scipy.optimize.brentq(kl_gap, lo, hi, xtol=1e-14, rtol=1e-14, maxiter=500)
        info["dual_polished"] = 1.0
    elif kl_gap(x_min) <= 0:
        log_eta = x_min  # constraint inactive (e.g. many tied best returns): eta at its bound
    return math.exp(log_eta), info


def _raise_eta_for_ess(adv: np.ndarray, eta: float, min_ess: float) -> float:
    """Smallest eta >= the given one whose weights have an effective sample size >= min_ess."""
    n = adv.shape[0]
    if min_ess >= n:
        return math.inf  # only uniform weights reach ESS = N

    def ess_gap(x: float) -> float:
        w = _weights(adv, math.exp(x))
        return 1.0 / float(w @ w) - min_ess

    lo = math.log(eta)
    if ess_gap(lo) >= 0:
        return eta
    hi = lo + 2.0
    while ess_gap(hi) < 0:  # ESS grows to N as eta grows
        hi += 2.0
    return math.exp(scipy.optimize.brentq(ess_gap, lo, hi, xtol=1e-12, maxiter=500))


def weighted_fit(params: torch.Tensor, w: torch.Tensor, mean_old: torch.Tensor, cov_old: torch.Tensor,
                 nu: float) -> tuple[torch.Tensor, torch.Tensor]:
    """The lab's wml(): the maximiser of sum_i w_i log N(theta_i; mu, Sigma) - nu KL(pi_old || N(mu, Sigma))."""
    total = float(w.sum()) + nu
    mean = (w @ params + nu * mean_old) / total
    dev = params - mean
    shift = (mean - mean_old)[:, None]
    cov = ((w[:, None] * dev).T @ dev + nu * cov_old + nu * (shift @ shift.T)) / total
    return mean, 0.5 * (cov + cov.T)


def kl_old_new(mean_old: torch.Tensor, cov_old: torch.Tensor, mean: torch.Tensor, cov: torch.Tensor) -> float:
    """KL(N(mean_old, cov_old) || N(mean, cov)); inf if cov is not numerically positive definite."""
    chol, info = torch.linalg.cholesky_ex(cov)
    if int(info) != 0:
        return math.inf
    d = mean.shape[0]
    a = torch.cholesky_solve(cov_old, chol)  # cov^-1 cov_old
    b = torch.linalg.solve_triangular(chol, (mean - mean_old)[:, None], upper=False)
    logdet = 2 * torch.log(torch.diagonal(chol)).sum()
    logdet_old = torch.linalg.slogdet(cov_old)[1]
    return float(0.5 * (torch.trace(a) + (b * b).sum() - d + logdet - logdet_old))


def wmap_m_step(params: torch.Tensor, w: torch.Tensor, mean_old: torch.Tensor, cov_old: torch.Tensor,
                epsilon: float) -> tuple[float, float, torch.Tensor, torch.Tensor]:
    """The lab's wmap(): nu minimising the M-step dual; returns (nu, KL(old || new), mean, cov)."""
    lo, hi = (math.log(b) for b in NU_BOUNDS)

    def gap(log_nu: float) -> float:  # = -D'(nu): KL(old || pi(nu)) - epsilon, falling in nu
        mean, cov = weighted_fit(params, w, mean_old, cov_old, math.exp(log_nu))
        return min(kl_old_new(mean_old, cov_old, mean, cov) - epsilon, 1e30)  # a singular fit: +1e30

    if gap(lo) <= 0:
        nu = NU_BOUNDS[0]  # the plain weighted fit is inside the trust region
    elif gap(hi) >= 0:
        nu = NU_BOUNDS[1]  # (not reached in practice: at nu = 1e8 the fit is the old distribution)
    else:
        nu = math.exp(scipy.optimize.brentq(gap, lo, hi, xtol=1e-12, rtol=1e-12, maxiter=500))
    mean, cov = weighted_fit(params, w, mean_old, cov_old, nu)
    return nu, kl_old_new(mean_old, cov_old, mean, cov), mean, cov


@register("ereps", ErepsConfig)
class EREPS(EpisodicLearner):
    """Episodic REPS with a full-covariance Gaussian search distribution N(mean, covariance)."""

    state_attributes = ("_mean", "_cov", "_chol")
    min_tell_size = 2

    def __init__(self, x0: Any, sigma0: Any, config: ErepsConfig | None = None):
        super().__init__(x0, sigma0, config)
        self._mean = self.x0.clone()
        self._cov = torch.diag(self.sigma0**2)
        self._chol = torch.diag(self.sigma0.clone())

    @property
    def mean(self) -> torch.Tensor:
        return self._mean.clone()

    @property
    def covariance(self) -> torch.Tensor:
        return self._cov.clone()

    def _ask(self) -> torch.Tensor:
        z = torch.randn(self.popsize, self.dim, generator=self.generator, dtype=DTYPE)
        return self._mean + z @ self._chol.T

    def _tell(self, params: torch.Tensor, returns: torch.Tensor) -> None:
        cfg = self.config
        if cfg.variant == "lab":
            self._tell_lab(params, returns)
            return
        robust = cfg.variant == "robust"
        r = returns.numpy()
        n = r.shape[0]
        base = {"return_mean": float(r.mean()), "return_max": float(r.max()),
                "return_min": float(r.min())}
        tied = bool(r.max() == r.min())

        if tied and robust and cfg.tie_policy == "keep":
            # no information in the returns: keep N(mean, cov); the dual would put eta at its bound
            self._diagnostics = {**base, "eta": cfg.eta_min, "kl_weights": 0.0, "ess": float(n),
                                 "entropy": gaussian_entropy(self._chol), "kl_gauss": 0.0,
                                 "tied": 1.0, "shrinkage": 1.0, "eig_floored": 0.0,
                                 "dual_iterations": 0.0, "dual_polished": 0.0}
            return

        eta, info = solve_dual(r, cfg.epsilon, cfg.eta_min)
        adv = r - r.max()
        if robust and cfg.min_ess > 0:
            eta = _raise_eta_for_ess(adv, eta, cfg.min_ess)
        w_np = np.full(n, 1.0 / n) if math.isinf(eta) else _weights(adv, eta)
        w = torch.from_numpy(w_np)
        sum_w2 = float(w @ w)
        ess = 1.0 / sum_w2

        mean = w @ params
        dev = params - mean
        scatter = (w[:, None] * dev).T @ dev
        denom = 1.0 - sum_w2  # 0 when one sample carries all the weight
        if robust:
            cov_fit = scatter / denom if denom > 1e-12 else torch.zeros_like(scatter)
            beta = cfg.shrinkage
            cov = (1.0 - beta) * cov_fit + beta * self._cov
            cov, floored = self._floor_eigenvalues(0.5 * (cov + cov.T))
            cov, chol = self._robust_cholesky(cov)
        else:
            if denom <= 1e-12:
                raise CovarianceCollapseError(
                    f"eREPS (variant='thesis'): one sample carries all the weight (ESS = {ess:.3f}), "
                    "so the weighted covariance is 0/0; use variant='robust'")
            cov = scatter / denom
            cov = 0.5 * (cov + cov.T)
            chol = self._thesis_cholesky(cov, ess, eta)
            beta, floored = 0.0, 0

        self._diagnostics = {
            **base, "eta": float(eta), "kl_weights": weights_kl(w_np), "ess": ess,
            "entropy": gaussian_entropy(chol), "kl_gauss": gaussian_kl(mean, chol, self._mean, self._chol),
            "tied": float(tied), "shrinkage": float(beta), "eig_floored": float(floored), **info,
        }
        self._mean, self._cov, self._chol = mean, cov, chol

    def _tell_lab(self, params: torch.Tensor, returns: torch.Tensor) -> None:
        """variant="lab": the thesis E-step, unnormalised weights, the weighted-MAP M-step."""
        cfg = self.config
        r = returns.numpy()
        eta, info = solve_dual(r, cfg.epsilon, cfg.eta_min)
        adv = r - r.max()
        w_np = np.exp(adv / eta)  # unnormalised: the best rollout has weight 1
        w = torch.from_numpy(w_np)
        nu, kl_m, mean, cov = wmap_m_step(params, w, self._mean, self._cov, cfg.epsilon)
        cov, chol = self._robust_cholesky(0.5 * (cov + cov.T))
        w_norm = w_np / w_np.sum()
        self._diagnostics = {
            "return_mean": float(r.mean()), "return_max": float(r.max()), "return_min": float(r.min()),
            "eta": float(eta), "kl_weights": weights_kl(w_norm), "ess": 1.0 / float(w_norm @ w_norm),
            "entropy": gaussian_entropy(chol), "kl_gauss": gaussian_kl(mean, chol, self._mean, self._chol),
            "kl_m": kl_m, "nu": nu, "tied": float(r.max() == r.min()), **info,
        }
        self._mean, self._cov, self._chol = mean, cov, chol

    def _floor_eigenvalues(self, cov: torch.Tensor) -> tuple[torch.Tensor, int]:
        """Keep the eigenvalues of diag(sigma0)^-1 cov diag(sigma0)^-1 >= eig_floor."""
        floor = self.config.eig_floor
        if floor <= 0:
            return cov, 0
        s = self.sigma0
        scaled = cov / (s[:, None] * s[None, :])
        evals, evecs = torch.linalg.eigh(scaled)
        low = evals < floor
        if not low.any():
            return cov, 0
        scaled = (evecs * evals.clamp(min=floor)) @ evecs.T
        scaled = 0.5 * (scaled + scaled.T)
        return scaled * (s[:, None] * s[None, :]), int(low.sum())

    def _robust_cholesky(self, cov: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """(cov, Cholesky factor); if rounding leaves cov not PD, add the smallest jitter that fixes it."""
        chol, info = torch.linalg.cholesky_ex(cov)
        var0 = self.sigma0**2
        jitter = float(torch.finfo(DTYPE).eps) * max(float((torch.diagonal(cov) / var0).mean()), 1e-300)
        while int(info) != 0:  # jitter in units of the initial variance, growing tenfold
            cov = cov + jitter * torch.diag(var0)
            chol, info = torch.linalg.cholesky_ex(cov)
            jitter *= 10.0
        return cov, chol

    def _thesis_cholesky(self, cov: torch.Tensor, ess: float, eta: float) -> torch.Tensor:
        """Cholesky factor of the plain fit, or CovarianceCollapseError if it is numerically singular."""
        evals = torch.linalg.eigvalsh(cov)
        tol = float(evals.max()) * self.dim * float(torch.finfo(DTYPE).eps)
        rank = int((evals > tol).sum())
        chol, info = torch.linalg.cholesky_ex(cov)
        if rank < self.dim or int(info) != 0:
            cause = ("tied or binary returns pushed eta to its bound and zeroed the weights of all but "
                     "the best samples" if eta <= self.config.eta_min * (1 + 1e-9) else
                     f"the KL bound epsilon = {self.config.epsilon} leaves too few effective samples")
            raise CovarianceCollapseError(
                f"eREPS (variant='thesis'): the fitted covariance is singular (numerical rank {rank} "
                f"of {self.dim}, effective sample size {ess:.2f}, eta {eta:.3g}); a full covariance "
                f"needs ESS > d = {self.dim}, and {cause}. Use variant='robust' (shrinkage and "
                "an eigenvalue floor), a larger popsize or a smaller epsilon.")
        return chol
