"""Episodic REPS (thesis section 4.3): a Gaussian search distribution updated under a KL bound.

One update:
  1. dual  g(eta) = eta*epsilon + eta*log(mean_i exp((R_i - max R)/eta)) + max R, minimised over
     eta >= eta_min (L-BFGS-B on log eta with the analytic gradient; Brent's method polishes the
     root of g'(eta) = epsilon - KL(w || uniform) if L-BFGS-B stops short);
  2. weights w_i = exp((R_i - max R)/eta) / sum_j exp((R_j - max R)/eta);
  3. mean  mu' = sum_i w_i theta_i;
  4. covariance Sigma' = sum_i w_i (theta_i - mu')(theta_i - mu')^T / (1 - sum_i w_i^2), the
     unbiased weighted estimate (the thesis typesets the factor upside down).

Three variants (`variant`: thesis, robust (the default), lab) and three remedies (an entropy
floor, importance reuse, a KL bound schedule), each a config field: see EREPS.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any, Optional

import numpy as np
import scipy.optimize
import scipy.special
import torch

from algos.base import DTYPE, CovarianceCollapseError, EpisodicLearner, gaussian_entropy, gaussian_kl
from algos.registry import register
from algos.validation import ConfigError, check_choice, check_float, check_int


VARIANTS = ("robust", "thesis", "lab")
ENTROPY_FLOORS = ("off", "step", "schedule")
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
    entropy_floor: str = "off"
    """Robust and lab. "off", "step" (H(pi') >= H(pi_old) - entropy_budget) or "schedule"
    (H(pi') >= H(pi_0) - t * entropy_budget after update t); robust: replaces the shrinkage."""
    entropy_budget: float = 1.0
    """Robust and lab, with entropy_floor on: entropy loss allowed per update, in nats; > 0."""
    reuse_updates: int = 0
    """Robust and lab. Pool the last K updates' rollouts with self-normalised importance weights
    (0: off); >= 0."""
    reuse_weights: str = "mixture"
    """With reuse_updates > 0: behaviour density of a pooled sample, "mixture" (all pooled batches'
    distributions, weights <= the number of batches) or "own" (the one that sampled it)."""
    epsilon_final: Optional[float] = None
    """Robust and lab. KL bound reached after epsilon_updates updates (None: epsilon throughout); > 0."""
    epsilon_schedule: str = "linear"
    """With epsilon_final set: "linear" or "geometric" decay from epsilon to epsilon_final."""
    epsilon_updates: int = 20
    """With epsilon_final set: update epsilon_updates - 1 (counting from 0) uses epsilon_final; >= 1."""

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
        check_choice(self, "entropy_floor", ENTROPY_FLOORS)
        check_float(self, "entropy_budget", gt=0.0)
        check_int(self, "reuse_updates", min=0)
        check_choice(self, "reuse_weights", ("mixture", "own"))
        check_float(self, "epsilon_final", gt=0.0, allow_none=True)
        check_choice(self, "epsilon_schedule", ("linear", "geometric"))
        check_int(self, "epsilon_updates", min=1)
        if self.variant == "thesis":
            for name, off in (("entropy_floor", "off"), ("reuse_updates", 0), ("epsilon_final", None)):
                if getattr(self, name) != off:
                    raise ConfigError(f"{type(self).__name__}.{name} must be {off!r} with variant='thesis' "
                                      f"(got {getattr(self, name)!r}): the thesis variant is the plain "
                                      "formulas; use variant='robust' or 'lab' for the remedies")

    @property
    def remedies(self) -> bool:
        """Whether any of the remedies (entropy floor, reuse, KL schedule) is on."""
        return self.entropy_floor != "off" or self.reuse_updates > 0 or self.epsilon_final is not None

    def epsilon_at(self, t: int) -> float:
        """The KL bound of the t-th update (t = 0 for the first)."""
        if self.epsilon_final is None:
            return self.epsilon
        f = min(t / max(self.epsilon_updates - 1, 1), 1.0)
        if self.epsilon_schedule == "linear":
            return self.epsilon + (self.epsilon_final - self.epsilon) * f
        return self.epsilon * (self.epsilon_final / self.epsilon) ** f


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

    def kl_gap(x: float) -> float:
        return weights_kl(_weights(adv, math.exp(x))) - epsilon

    return _minimise_dual(dual, kl_gap, spread, eta_min)


def _minimise_dual(dual, kl_gap, spread: float, eta_min: float) -> tuple[float, dict[str, float]]:
    """L-BFGS-B on log eta from eta = the return spread, then Brent's method on the KL gap."""
    x_min = math.log(eta_min)
    x0 = max(math.log(spread), x_min)  # eta ~ return spread is within a few e-folds of the optimum
    res = scipy.optimize.minimize(dual, np.array([x0]), jac=True, method="L-BFGS-B",
                                  bounds=[(x_min, None)],
                                  options={"ftol": 1e-15, "gtol": 1e-12, "maxiter": 200})
    log_eta = float(res.x[0])
    info = {"dual_iterations": float(res.nit), "dual_polished": 0.0}

    # The constraint is active iff KL at eta_min exceeds epsilon; then the optimum solves
    # KL(w(eta)) = epsilon, which Brent's method finds to machine precision if L-BFGS-B stopped short.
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

    return _raise_until(ess_gap, eta)


def _raise_until(ess_gap, eta: float) -> float:
    """The smallest eta' >= eta with ess_gap(log eta') >= 0 (ESS grows with eta)."""
    lo = math.log(eta)
    if ess_gap(lo) >= 0:
        return eta
    hi = lo + 2.0
    while ess_gap(hi) < 0:  # ESS grows to its maximum as eta grows
        hi += 2.0
    return math.exp(scipy.optimize.brentq(ess_gap, lo, hi, xtol=1e-12, maxiter=500))


# --- remedies for premature convergence: importance-weighted E-step, entropy floor -----------------


def weights_kl_to(w: np.ndarray, log_q: np.ndarray) -> float:
    """KL(w || q) = sum_i w_i (log w_i - log q_i), with 0 log 0 = 0."""
    nz = w > 0
    return float(np.sum(w[nz] * (np.log(w[nz]) - log_q[nz])))


def _weights_q(adv: np.ndarray, eta: float, log_q: np.ndarray) -> np.ndarray:
    """Normalised weights q_i exp(adv_i / eta)."""
    return scipy.special.softmax(adv / eta + log_q)


def solve_dual_q(returns: np.ndarray, log_q: np.ndarray, epsilon: float,
                 eta_min: float) -> tuple[float, dict[str, float]]:
    """solve_dual with base weights q (log q normalised: logsumexp(log_q) = 0) instead of uniform:
    g(eta) = eta epsilon + eta log sum_i q_i exp((R_i - max R)/eta) + max R, g' = epsilon - KL(w || q)."""
    r_max = float(returns.max())
    adv = returns - r_max
    spread = float(-adv.min())
    if spread == 0.0:
        return eta_min, {"dual_iterations": 0.0, "dual_polished": 0.0}

    def dual(log_eta: np.ndarray) -> tuple[float, np.ndarray]:
        eta = math.exp(float(log_eta[0]))
        z = adv / eta
        lse = float(scipy.special.logsumexp(z + log_q))
        w = np.exp(z + log_q - lse)
        g = eta * epsilon + eta * lse + r_max
        return g, np.array([eta * (epsilon + lse - float(w @ z))])

    def kl_gap(x: float) -> float:
        return weights_kl_to(_weights_q(adv, math.exp(x), log_q), log_q) - epsilon

    return _minimise_dual(dual, kl_gap, spread, eta_min)


def _raise_eta_for_ess_q(adv: np.ndarray, eta: float, min_ess: float, log_q: np.ndarray) -> float:
    """_raise_eta_for_ess with base weights q: ESS grows to 1 / sum q_i^2 as eta grows."""
    q = np.exp(log_q)
    if min_ess >= 1.0 / float(q @ q):
        return math.inf  # only w = q reaches the importance weights' own ESS

    def ess_gap(x: float) -> float:
        w = _weights_q(adv, math.exp(x), log_q)
        return 1.0 / float(w @ w) - min_ess

    return _raise_until(ess_gap, eta)


def gaussian_logpdf(x: torch.Tensor, mean: torch.Tensor, chol: torch.Tensor) -> torch.Tensor:
    """log N(x_i; mean, L L^T) for the rows of x [N, d]."""
    d = mean.shape[0]
    z = torch.linalg.solve_triangular(chol, (x - mean).T, upper=False)  # [d, N]
    return -0.5 * (z * z).sum(0) - torch.log(torch.diagonal(chol)).sum() - 0.5 * d * math.log(2 * math.pi)


def entropy_floor_projection(cov: torch.Tensor, chol_old: torch.Tensor,
                             target: float) -> tuple[torch.Tensor, float, float]:
    """Raise the eigenvalues lambda_i of A = L_old^-1 cov L_old^-T to max(lambda_i, c) with the c that
    makes the entropy equal `target` (if it is below). Returns (cov', entropy of cov before, c or 0)."""
    d = cov.shape[0]
    h_old = gaussian_entropy(chol_old)
    a = torch.linalg.solve_triangular(chol_old, cov, upper=False)
    a = torch.linalg.solve_triangular(chol_old, a.T, upper=False)  # L^-1 cov L^-T (cov symmetric)
    lam, vecs = torch.linalg.eigh(0.5 * (a + a.T))
    h_fit = h_old + 0.5 * float(torch.log(lam).sum()) if float(lam.min()) > 0 else -math.inf
    if h_fit >= target:
        return cov, h_fit, 0.0
    s = 2.0 * (target - h_old)  # the required sum_i log max(lambda_i, c)
    lam_sorted = torch.sort(lam).values.tolist()
    start = max(1, sum(1 for v in lam_sorted if v <= 0))
    c = None
    for k in range(start, d + 1):  # floor the k smallest; the rest keep their values
        rest = lam_sorted[k:]
        log_c = (s - sum(math.log(v) for v in rest)) / k
        c_k = math.exp(log_c)
        if c_k >= lam_sorted[k - 1] * (1 - 1e-12) and (k == d or c_k <= lam_sorted[k] * (1 + 1e-12)):
            c = c_k
            break
    if c is None:  # rounding at a boundary: bisection on log c
        def gap(x: float) -> float:
            return float(torch.log(torch.clamp(lam, min=math.exp(x))).sum()) - s
        c = math.exp(scipy.optimize.brentq(gap, -700.0, 700.0, xtol=1e-14, maxiter=500))
    lam_new = torch.clamp(lam, min=c)
    a_new = (vecs * lam_new) @ vecs.T
    out = chol_old @ a_new @ chol_old.T
    return 0.5 * (out + out.T), h_fit, c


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
    """Episodic REPS with a full-covariance Gaussian search distribution N(mean, covariance).

    variant="thesis" applies exactly these formulas. With binary or tied returns, or an effective
    sample size below d + 1, they give a singular covariance; then tell() raises
    CovarianceCollapseError and leaves the learner unchanged.

    variant="robust" (the default) adds remedies, each switchable in the config:
      (a) all returns equal: the returns carry no information, so tie_policy="keep" leaves the
          distribution as it is ("uniform" refits to the sample with uniform weights instead);
      (b) shrinkage: Sigma' = (1 - beta) * Sigma_fit + beta * Sigma_old, beta = `shrinkage`, so a fit
          to the 2 to 3 effective samples that epsilon=2 leaves cannot collapse the covariance;
      (c) an eigenvalue floor: eigenvalues of Sigma' in units of the initial std (diag(sigma0)^-1
          Sigma' diag(sigma0)^-1) are kept >= `eig_floor`, so Sigma' stays positive definite;
      (d) optional min_ess guard: if the weights' effective sample size is below `min_ess`, eta is
          raised until it is not (a tighter KL bound for that update).

    The default keeps the thesis epsilon 2 and the mildest remedy that never fails in the tuning
    runs (benchmark.study, thesis protocol 25 x 20 from expert_init with init std 0.005,
    noise=default, tuning seeds 100-102 apart from the studies' seeds 0-9): there variant="thesis"
    raises CovarianceCollapseError in update 4 or 5 on all three seeds (ESS 2.6 to 3.1, numerical
    rank 15 to 19 of 21), and of shrinkage 0.5 / 0.8 / 0.95, epsilon 1 instead of 2, min_ess 5 and
    init std 0.01 or 0.0025 instead of 0.005 (a runner setting) none reaches a mean policy that
    juggles 10 s in 10 of 10 evaluations within 500 rollouts, and none is better than shrinkage 0.8
    with epsilon 2 beyond the seed-to-seed spread (final mean-policy durations 1 to 9 s for every
    setting). The budget at which it does succeed: results/studies/v0_budget.

    variant="lab" is eREPS as the group's public code implements it (github.com/hanyas/rl,
    rl/ereps/ereps.py). Its E-step is the thesis's (the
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

    Remedies, each a config field, off by default (then the update above is bit-identical),
    usable with variant="robust" and variant="lab" (variant="thesis" refuses them: it is the plain
    formulas):

      (1) an adaptive entropy floor, `entropy_floor` = "step" | "schedule" with `entropy_budget` = b nats:
          "step" keeps H(pi') >= H(pi_old) - b (the bounded entropy loss per update of MORE, Abdolmaleki
          et al. 2015), "schedule" keeps H(pi') >= H(pi_0) - t b after the t-th update. If the fit falls
          below the floor, the eigenvalues lambda_i of A = L_old^-1 Sigma' L_old^-T (Sigma' in the old
          distribution's whitened coordinates; L_old L_old^T = Sigma_old) are raised to max(lambda_i, c),
          with the one c (closed form, water-filling) that puts the entropy exactly on the floor: only
          the directions that shrank most grow, the directions the fit kept are untouched. MORE itself
          solves for the entropy bound's multiplier omega, which scales the whole new covariance; a
          scalar scale cannot repair the rank-2 to 3 fits of the robust variant without shrinkage (it
          would inflate the kept directions by orders of magnitude), hence the water-filling. With
          c <= 1 (always in "step" mode, the floor is below H(pi_old)) every raised lambda_i moves towards
          1 and Sigma' only grows, so KL(pi_old || pi') falls: the lab's trust region still holds. With
          variant="robust" the floor replaces the fixed shrinkage for that run (beta = 0: the plain
          weighted fit, the eigenvalue floor, then the entropy floor).
      (2) importance reuse, `reuse_updates` = K >= 1: the update pools this batch with the last K
          batches, each sample weighted by the self-normalised importance weight
          q_i = (pi(theta_i) / pi_b(theta_i)) / sum_j (pi(theta_j) / pi_b(theta_j)), pi the current search
          distribution (the one this batch came from). `reuse_weights` = "own": pi_b is the distribution
          that sampled theta_i (this batch's q_i are then equal). On a 21-D quadratic at epsilon 2 the
          entropy falls by several nats per update, so an old sample near the new mean has a ratio of
          e^3 and more, one old sample takes nearly all the weight and the importance weights' ESS is
          about 1. "mixture" (the default) is the balance heuristic of multiple importance sampling
          (Veach and Guibas 1995): pi_b is the batch-size-weighted mixture of the pooled batches'
          distributions, which contains pi, so every ratio is <= K + 1. Each batch is stored with the
          mean and Cholesky factor it was sampled from. The E-step is REPS with base
          weights q: g(eta) = eta epsilon + eta log sum_i q_i exp((R_i - max R)/eta) + max R, whose
          minimiser gives w_i ~ q_i exp((R_i - max R)/eta) with KL(w || q) = epsilon; the M-step (robust
          or lab) fits the pooled samples with these weights (lab: n_pool w, which is the lab's
          unnormalised weights when q is uniform). kl_weights is KL(w || q), ess is 1 / sum w_i^2 over
          the pooled samples, ess_is = 1 / sum q_i^2. The buffer is part of state_dict().
      (3) a KL bound schedule, `epsilon_final` (None: off) with `epsilon_schedule` = "linear" |
          "geometric" over `epsilon_updates` updates: the t-th update (t = 0, 1, ...) uses
          epsilon_t = epsilon + (epsilon_final - epsilon) f or epsilon (epsilon_final / epsilon)^f,
          f = min(t / (epsilon_updates - 1), 1), so update epsilon_updates - 1 and all later ones use
          epsilon_final (the lab uses epsilon_t in both its E- and M-step).

    Diagnostics of every update: eta, kl_weights (sample KL), ess, entropy, kl_gauss (KL(new || old)),
    and per remedy that is on: entropy_floor_target, entropy_fit (before the floor), entropy_floored
    (0/1), entropy_floor_c; reused_samples (old samples in the pool), pooled_samples, ess_is;
    epsilon_now.
    """

    state_attributes = ("_mean", "_cov", "_chol")
    min_tell_size = 2

    def __init__(self, x0: Any, sigma0: Any, config: ErepsConfig | None = None):
        super().__init__(x0, sigma0, config)
        self._mean = self.x0.clone()
        self._cov = torch.diag(self.sigma0**2)
        self._chol = torch.diag(self.sigma0.clone())
        self._reuse: list[dict[str, torch.Tensor]] = []  # reuse_updates > 0: the last batches told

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
        eps = cfg.epsilon_at(self.num_updates)
        extra: dict[str, float] = {}
        if cfg.epsilon_final is not None:
            extra["epsilon_now"] = eps
        log_q = None
        batch = None
        if cfg.reuse_updates > 0:  # this batch and the distribution that sampled it, for later updates
            batch = {"params": params.clone(), "returns": returns.clone(), "mean": self._mean.clone(),
                     "chol": self._chol.clone()}
            params_all, returns_all, log_q = self._pool(params, returns)
            extra.update({"reused_samples": float(params_all.shape[0] - params.shape[0]),
                          "pooled_samples": float(params_all.shape[0]),
                          "ess_is": 1.0 / float(np.exp(2 * log_q).sum())})
            params, returns = params_all, returns_all
        if cfg.variant == "lab":
            self._tell_lab(params, returns, eps, log_q, extra)
        else:
            self._tell_robust_or_thesis(params, returns, eps, log_q, extra)
        if batch is not None:
            self._reuse = (self._reuse + [batch])[-cfg.reuse_updates:]

    def _pool(self, params: torch.Tensor, returns: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, np.ndarray]:
        """The last reuse_updates batches and this one (last), with normalised log importance weights
        log q_i = log pi(theta_i) - log pi_b(theta_i) - log sum_j (...): pi_b is the distribution that
        sampled theta_i ("own") or the batch-size-weighted mixture of all pooled batches' ("mixture")."""
        batches = self._reuse + [{"params": params, "returns": returns, "mean": self._mean, "chol": self._chol}]
        p_all = torch.cat([b["params"] for b in batches])
        r_all = torch.cat([b["returns"] for b in batches])
        log_pi = gaussian_logpdf(p_all, self._mean, self._chol)
        if self.config.reuse_weights == "own":
            log_b = torch.cat([gaussian_logpdf(b["params"], b["mean"], b["chol"]) for b in batches])
        else:  # the balance heuristic: every pooled sample under the mixture of the behaviour distributions
            sizes = torch.tensor([float(b["params"].shape[0]) for b in batches], dtype=DTYPE)
            comp = torch.stack([gaussian_logpdf(p_all, b["mean"], b["chol"]) for b in batches])  # [M, N]
            log_b = torch.logsumexp(comp + torch.log(sizes / sizes.sum())[:, None], dim=0)
        log_ratio = (log_pi - log_b).numpy()
        return p_all, r_all, log_ratio - float(scipy.special.logsumexp(log_ratio))

    def _entropy_target(self) -> float:
        """The entropy floor of the update now being made (num_updates before it)."""
        cfg = self.config
        if cfg.entropy_floor == "step":
            return gaussian_entropy(self._chol) - cfg.entropy_budget
        return gaussian_entropy(torch.diag(self.sigma0)) - (self.num_updates + 1) * cfg.entropy_budget

    def _apply_entropy_floor(self, cov: torch.Tensor, extra: dict[str, float]) -> torch.Tensor:
        if self.config.entropy_floor == "off":
            return cov
        target = self._entropy_target()
        cov, h_fit, c = entropy_floor_projection(cov, self._chol, target)
        extra.update({"entropy_floor_target": target, "entropy_fit": h_fit,
                      "entropy_floored": float(c > 0), "entropy_floor_c": c})
        return cov

    def _tell_robust_or_thesis(self, params: torch.Tensor, returns: torch.Tensor, epsilon: float,
                               log_q: np.ndarray | None, extra: dict[str, float]) -> None:
        cfg = self.config
        robust = cfg.variant == "robust"
        r = returns.numpy()
        n = r.shape[0]
        base = {"return_mean": float(r.mean()), "return_max": float(r.max()),
                "return_min": float(r.min())}
        tied = bool(r.max() == r.min())

        if tied and robust and cfg.tie_policy == "keep":
            # no information in the returns: keep N(mean, cov); the dual would put eta at its bound
            ess = float(n) if log_q is None else 1.0 / float(np.exp(2 * log_q).sum())
            self._diagnostics = {**base, "eta": cfg.eta_min, "kl_weights": 0.0, "ess": ess,
                                 "entropy": gaussian_entropy(self._chol), "kl_gauss": 0.0,
                                 "tied": 1.0, "shrinkage": 1.0, "eig_floored": 0.0,
                                 "dual_iterations": 0.0, "dual_polished": 0.0, **extra}
            return

        adv = r - r.max()
        if log_q is None:
            eta, info = solve_dual(r, epsilon, cfg.eta_min)
            if robust and cfg.min_ess > 0:
                eta = _raise_eta_for_ess(adv, eta, cfg.min_ess)
            w_np = np.full(n, 1.0 / n) if math.isinf(eta) else _weights(adv, eta)
            kl_w = weights_kl(w_np)
        else:
            eta, info = solve_dual_q(r, log_q, epsilon, cfg.eta_min)
            if robust and cfg.min_ess > 0:
                eta = _raise_eta_for_ess_q(adv, eta, cfg.min_ess, log_q)
            w_np = np.exp(log_q) if math.isinf(eta) else _weights_q(adv, eta, log_q)
            kl_w = weights_kl_to(w_np, log_q)
        w = torch.from_numpy(w_np)
        sum_w2 = float(w @ w)
        ess = 1.0 / sum_w2

        mean = w @ params
        dev = params - mean
        scatter = (w[:, None] * dev).T @ dev
        denom = 1.0 - sum_w2  # 0 when one sample carries all the weight
        if robust:
            cov_fit = scatter / denom if denom > 1e-12 else torch.zeros_like(scatter)
            beta = 0.0 if cfg.entropy_floor != "off" else cfg.shrinkage  # the floor replaces the shrinkage
            cov = (1.0 - beta) * cov_fit + beta * self._cov
            cov, floored = self._floor_eigenvalues(0.5 * (cov + cov.T))
            cov = self._apply_entropy_floor(cov, extra)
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
            **base, "eta": float(eta), "kl_weights": kl_w, "ess": ess,
            "entropy": gaussian_entropy(chol), "kl_gauss": gaussian_kl(mean, chol, self._mean, self._chol),
            "tied": float(tied), "shrinkage": float(beta), "eig_floored": float(floored), **info, **extra,
        }
        self._mean, self._cov, self._chol = mean, cov, chol

    def _tell_lab(self, params: torch.Tensor, returns: torch.Tensor, epsilon: float,
                  log_q: np.ndarray | None, extra: dict[str, float]) -> None:
        """variant="lab": the thesis E-step, unnormalised weights, the weighted-MAP M-step."""
        cfg = self.config
        r = returns.numpy()
        adv = r - r.max()
        if log_q is None:
            eta, info = solve_dual(r, epsilon, cfg.eta_min)
            w_np = np.exp(adv / eta)  # unnormalised: the best rollout has weight 1
        else:
            eta, info = solve_dual_q(r, log_q, epsilon, cfg.eta_min)
            w_np = np.exp(adv / eta + log_q + math.log(r.shape[0]))  # n q_i exp(adv_i / eta)
        w = torch.from_numpy(w_np)
        nu, kl_m, mean, cov = wmap_m_step(params, w, self._mean, self._cov, epsilon)
        if cfg.entropy_floor != "off":
            cov = self._apply_entropy_floor(0.5 * (cov + cov.T), extra)
            if extra["entropy_floored"]:
                extra["kl_m_floored"] = kl_old_new(self._mean, self._cov, mean, cov)
        cov, chol = self._robust_cholesky(0.5 * (cov + cov.T))
        w_norm = w_np / w_np.sum()
        kl_w = weights_kl(w_norm) if log_q is None else weights_kl_to(w_norm, log_q)
        self._diagnostics = {
            "return_mean": float(r.mean()), "return_max": float(r.max()), "return_min": float(r.min()),
            "eta": float(eta), "kl_weights": kl_w, "ess": 1.0 / float(w_norm @ w_norm),
            "entropy": gaussian_entropy(chol), "kl_gauss": gaussian_kl(mean, chol, self._mean, self._chol),
            "kl_m": kl_m, "nu": nu, "tied": float(r.max() == r.min()), **info, **extra,
        }
        self._mean, self._cov, self._chol = mean, cov, chol

    def state_dict(self) -> dict[str, Any]:
        state = super().state_dict()
        if self.config.reuse_updates > 0:  # only then, so that a default checkpoint is unchanged
            state["reuse_buffer"] = [{k: v.clone() for k, v in b.items()} for b in self._reuse]
        return state

    def load_state_dict(self, state: dict[str, Any]) -> None:
        super().load_state_dict(state)
        if self.config.reuse_updates > 0:
            self._reuse = [{k: v.clone() for k, v in b.items()} for b in state["reuse_buffer"]]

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
