"""Contextual REPS: a linear-Gaussian upper-level policy theta ~ N(mu + K phi, Sigma) under a KL bound.

The learner sees context vectors phi [c] (features of what the robot measures before the
episode, standardised by the caller), parameter vectors theta [d] and returns; it imports nothing
from envs or benchmark. One update from N samples (phi_i, theta_i, R_i) (Kupcsik et al. 2013;
Deisenroth, Neumann and Peters 2013, "A Survey on Policy Search for Robotics", 2.4.2.2): the dual
over eta and a context baseline v, the weights, a weighted ridge regression of theta on (1, phi)
for (mu, K), and the residuals' covariance with eREPS's remedies (the steps: ContextualREPS).
Without contexts (`ask()` / `tell(params, returns)`) phi = 0: eREPS with a weighted mean.

    theta = learner.ask_contexts(phi)            # [N, d] for contexts [N, c]
    learner.tell_contexts(phi, theta, returns)
    learner.policy(phi)                          # the mean policy mu + K phi, [N, d]
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any, ClassVar, List, Optional

import numpy as np
import torch

from algos.base import DTYPE, EpisodicLearner, gaussian_entropy
from algos.registry import register
from algos.validation import ConfigError, check_choice, check_float, check_index_list, check_int


@dataclass
class CrepsConfig:
    """Config of contextual REPS (linear-Gaussian policy in standardised context features)."""

    fingerprint_neutral: ClassVar[dict[str, Any]] = {"context_columns": None, "gain_window": 1}
    """Fields added after runs of this learner were committed, each with the value that runs the
    code those runs ran: at that value the field is left out of a run's fingerprint
    (benchmark.train.fingerprint), so the field's arrival leaves earlier runs' study definitions as
    they were."""

    epsilon: float = 1.0
    """KL bound between the reweighted and the sampled distribution over (context, theta); > 0."""
    popsize: int = 25
    """Samples per update; >= 2."""
    seed: int = 0
    """Seed of this learner's own torch.Generator."""
    value_features: str = "linear"
    """The dual's baseline V(phi) = v^T psi: linear (psi = phi) | quadratic (psi = (phi, phi^2)), which
    needs many more samples per update than its 2c features | none (V = 0: eREPS's weights; module
    docstring)."""
    ridge: float = 1.0
    """Weight of the old gain K in the mean-map regression, in units of the weighted sample; >= 0."""
    mean_map: str = "joint"
    """joint: (mu, K) by one weighted ridge regression of theta on (1, phi); mean_first: mu the
    weighted mean of theta - K_old phi (eREPS's step), then K by the regression of what is left
    (module docstring, step 3)."""
    shrinkage: float = 0.8
    """Sigma' = (1 - shrinkage) Sigma_fit + shrinkage Sigma_old (eREPS robust's default); in [0, 1)."""
    eig_floor: float = 1e-4
    """Floor of Sigma's eigenvalues in units of the initial std squared; in [0, 1]."""
    eta_min: float = 1e-8
    """Lower bound of the dual's temperature (in standardised return units); > 0."""
    context_columns: Optional[List[int]] = None
    """The context columns the policy answers (distinct indices into the caller's [N, c] contexts;
    None: all). The others are seen and ignored: their columns of K stay 0, and neither the
    baseline nor the regression uses them. Fewer columns leave fewer gains to fit from a batch."""
    gain_window: int = 1
    """The batches whose weighted samples K is fitted to: this one and the gain_window - 1 before
    it, each batch weighing 1 (mean_first only; 1: this batch alone). Each kept sample's target is
    theta minus the mean of its own update, so a drifting mean does not leak into K (class
    docstring, step 3). More batches give the gains more evidence per fit than one batch holds."""

    def __post_init__(self) -> None:
        check_float(self, "epsilon", gt=0.0, le=100.0)
        check_int(self, "popsize", min=2)
        check_int(self, "seed", min=0)
        check_choice(self, "value_features", ("linear", "quadratic", "none"))
        check_float(self, "ridge", ge=0.0, le=1e6)
        check_choice(self, "mean_map", ("joint", "mean_first"))
        check_float(self, "shrinkage", ge=0.0, lt=1.0)
        check_float(self, "eig_floor", ge=0.0, le=1.0)
        check_float(self, "eta_min", gt=0.0, le=1.0)
        check_index_list(self, "context_columns")
        check_int(self, "gain_window", min=1, max=1000)
        if self.gain_window > 1 and self.mean_map != "mean_first":
            raise ConfigError(f"CrepsConfig.gain_window > 1 needs mean_map = 'mean_first' "
                              f"(got gain_window = {self.gain_window}, mean_map = {self.mean_map!r})")


def value_features(phi: np.ndarray, kind: str) -> np.ndarray:
    """psi [N, k]: phi, phi and its squares, or no feature (k = 0)."""
    if kind == "none":
        return np.zeros((phi.shape[0], 0))
    return phi if kind == "linear" else np.concatenate([phi, phi**2], axis=1)


def solve_dual(returns: np.ndarray, psi: np.ndarray, epsilon: float, eta_min: float) -> tuple[float, np.ndarray]:
    """(eta, v) minimising g(eta, v) (module docstring, step 1) for returns [N] and features psi [N, k]."""
    from scipy.optimize import minimize

    n, k = psi.shape
    centred = psi - psi.mean(axis=0)  # the mean_i psi_i term then vanishes; the weights are unchanged
    sd = centred.std(axis=0)
    z = np.divide(centred, sd, out=np.zeros_like(centred), where=sd > 0)  # conditioning; constant columns: 0

    def dual(x: np.ndarray) -> tuple[float, np.ndarray]:
        eta, v = math.exp(x[0]), x[1:]
        adv = returns - z @ v
        m = adv.max()
        e = np.exp((adv - m) / eta)
        s = e.sum()
        p = e / s
        log_mean = math.log(s / n)
        g = eta * epsilon + m + eta * log_mean
        d_eta = epsilon + log_mean - float(p @ (adv - m)) / eta
        return g, np.concatenate([[eta * d_eta], -(p @ z)])

    x0 = np.zeros(1 + k)
    res = minimize(dual, x0, jac=True, method="L-BFGS-B",
                   bounds=[(math.log(eta_min), math.log(1e6))] + [(None, None)] * k,
                   options={"maxiter": 1000, "ftol": 1e-14, "gtol": 1e-10})
    eta, v = math.exp(res.x[0]), res.x[1:]
    return eta, np.divide(v, sd, out=np.zeros_like(v), where=sd > 0)  # v for the centred, unscaled psi


def dual_weights(returns: np.ndarray, psi: np.ndarray, eta: float, v: np.ndarray) -> np.ndarray:
    """p [N]: exp((R_i - v^T psi_i) / eta), normalised (psi centred as in solve_dual)."""
    adv = returns - (psi - psi.mean(axis=0)) @ v
    e = np.exp((adv - adv.max()) / eta)
    return e / e.sum()


def mean_map_fit(phi: torch.Tensor, theta: torch.Tensor, p: torch.Tensor, mu_old: torch.Tensor,
                 gain_old: torch.Tensor, ridge: float, mode: str = "joint") -> tuple[torch.Tensor, torch.Tensor]:
    """(mu [d], K [d, c]) of the weighted ridge regression, or mean first (module docstring, step 3)."""
    n, c = phi.shape
    if mode == "mean_first":
        corrected = theta - phi @ gain_old.T  # theta with K_old's part of the context taken out
        mu = p @ corrected
        if c == 0:
            return mu, gain_old.clone()
        resid = corrected - mu[None]  # what K_old and the new mean leave
        gram = phi.T @ (p[:, None] * phi) + ridge * torch.eye(c, dtype=DTYPE)
        step = torch.linalg.lstsq(gram, phi.T @ (p[:, None] * resid), driver="gelsd").solution  # [c, d]
        return mu, gain_old + step.T
    design = torch.cat([torch.ones(n, 1, dtype=DTYPE), phi], dim=1)  # [N, 1 + c]
    gram = design.T @ (p[:, None] * design)
    rhs = design.T @ (p[:, None] * theta)
    if ridge > 0 and c > 0:
        penalty = torch.diag(torch.cat([torch.zeros(1, dtype=DTYPE), torch.full((c,), ridge, dtype=DTYPE)]))
        gram = gram + penalty
        rhs = rhs + penalty @ torch.cat([mu_old[None], gain_old.T], dim=0)
    coef = torch.linalg.lstsq(gram, rhs, driver="gelsd").solution  # [1 + c, d]; min-norm if singular
    return coef[0].clone(), coef[1:].T.clone()


@register("creps", CrepsConfig)
class ContextualREPS(EpisodicLearner):
    """Contextual REPS with a linear-Gaussian policy theta ~ N(mu + K phi, Sigma) (module docstring).

      1. dual  g(eta, v) = eta epsilon + v^T mean_i psi_i + eta log mean_i exp((R_i - v^T psi_i) / eta),
         minimised over eta >= eta_min and v (L-BFGS-B, analytic gradient). psi are the value
         features of the context, psi = phi ("linear", the default) or (phi, phi^2) ("quadratic": a
         quadratic return in theta makes the best achievable return quadratic in phi), so V(phi) =
         v^T psi is a baseline that removes what the context alone explains from the returns. The
         quadratic baseline overfits few samples: with c = 7 and 25 samples (14 features) it explains
         the returns away, eta falls to eta_min and the weights degenerate (measured on synthetic
         juggling-like returns: feature mismatch up to 3, 120 ms per dual), where the linear one
         solves in about 4 ms with the constraints met to 1e-7; diagnostics()["feature_mismatch"]
         shows it. Even the linear baseline takes a rare good rollout's return partly for its
         context's: with 7 features and 25 samples it fits much of one outlier, so that sample's
         weight falls (synthetic: one return of 8 among 24 of 2 +- 0.2, standard-normal phi; the
         outlier's weight 0.30 in the median of 200 draws against eREPS's 0.52). "none" (psi empty,
         V = 0) keeps eREPS's weights exp(R / eta) and drops the context-matching constraint; the
         weighted regression of step 3 is a conditional fit of theta on phi, which a weighting by the
         context alone does not bias;
      2. weights p_i = exp((R_i - v^T psi_i) / eta) / sum_j (...): KL(p || uniform) <= epsilon, and the
         reweighted context features match the sampled ones, sum_i p_i psi_i = mean_i psi_i;
      3. mean map by weighted ridge regression of theta on (1, phi), the gain pulled toward the old one:
            (mu, K) = argmin sum_i p_i ||theta_i - mu - K phi_i||^2 + ridge ||K - K_old||_F^2
         (ridge is in units of the weighted sample: the feature block of sum_i p_i (1, phi_i)(1, phi_i)^T
         is about the identity for standardised contexts and well-spread weights, so ridge = 1 weighs
         K_old like the sample). With the weight on a few samples, a small ridge lets K explain their
         deviation by their contexts (|phi| ~ sqrt(c)) rather than move mu: in the draws above the
         mean moves 0.27 of the outlier's deviation at ridge 1 against 0.48 at ridge 25 (no baseline;
         eREPS's weighted mean 0.51). A ridge of about the population (ridge = N) makes K follow only
         what the batches repeat, but also learns a K that matters from the first update on too slowly
         (the linear-quadratic test problem: gain error 0.85-0.90 after 60 updates at ridge 40
         against 0.3 % at ridge 1). mean_map = "mean_first" gives mu eREPS's step instead,
         mu = sum_i p_i (theta_i - K_old phi_i), and fits K's change to what is left,
            dK = argmin sum_i p_i ||theta_i - mu - K_old phi_i - dK phi_i||^2 + ridge ||dK||_F^2,
         one block-coordinate sweep of the same objective (mu at K = K_old, then K at the new mu), which
         puts a rare good sample's deviation into the mean first. gain_window = W > 1 fits that K to
         the last W batches, sum_b sum_i p_bi ||theta_bi - mu_b - K phi_bi||^2 + ridge ||K - K_old||^2,
         each batch with its own weights and its own update's mean mu_b (on the linear-quadratic test
         problem at ridge 25, W = 20 recovers 80 % of the map in 60 updates where W = 1 recovers 16 %);
      4. covariance of the residuals r_i = theta_i - mu - K phi_i, Sigma_fit = sum_i p_i r_i r_i^T /
         (1 - sum_i p_i^2), with eREPS's robust remedies (algos.ereps): Sigma' = (1 - shrinkage)
         Sigma_fit + shrinkage Sigma_old, and eigenvalues in units of the initial std floored at
         eig_floor, so a fit to few effective samples stays positive definite.

    All returns equal (no information): the distribution is kept. The returns are standardised
    before the dual (the weights do not change; eta is reported in the returns' units).

    Without contexts (`ask()` / `tell(params, returns)`, e.g. on the plain task) phi = 0 for every
    sample: the update is eREPS's with the mean a weighted mean, and K is only pulled toward itself.
    The context dimension c is fixed by the first contextual call.
    """

    state_attributes = ("_mu", "_gain", "_chol", "context_dim", "_window")

    def __init__(self, x0: Any, sigma0: Any, config: CrepsConfig | None = None):
        super().__init__(x0, sigma0, config)
        self._mu = self.x0.clone()
        self._chol = torch.diag(self.sigma0.clone())
        self.context_dim: int | None = None
        self._gain = torch.zeros(self.dim, 0, dtype=DTYPE)
        # gain_window > 1: the last batches' answered contexts, theta - their update's mu, weights
        self._window: list[dict[str, torch.Tensor]] = []

    # --- the policy ---------------------------------------------------------------------------

    @property
    def mean(self) -> torch.Tensor:
        """mu: the mean policy at phi = 0 (the nominal context for standardised features)."""
        return self._mu.clone()

    @property
    def gain(self) -> torch.Tensor:
        """K [d, c] (c = 0 before the first contextual call)."""
        return self._gain.clone()

    @property
    def covariance(self) -> torch.Tensor:
        return self._chol @ self._chol.T

    def policy(self, contexts: Any) -> torch.Tensor:
        """The mean policy mu + K phi for contexts [N, c] -> [N, d]."""
        phi = self._contexts(contexts)
        return self._mu[None] + phi @ self._gain.T

    # --- contextual ask/tell --------------------------------------------------------------------

    def ask_contexts(self, contexts: Any) -> torch.Tensor:
        """One sample theta ~ N(mu + K phi_i, Sigma) per context row: [N, c] -> float64 [N, d]."""
        phi = self._contexts(contexts)
        z = torch.randn(phi.shape[0], self.dim, generator=self.generator, dtype=DTYPE)
        return self._mu[None] + phi @ self._gain.T + z @ self._chol.T

    def tell_contexts(self, contexts: Any, params: Any, returns: Any) -> None:
        """Update from the contexts [N, c], parameter vectors [N, d] and returns [N] (higher is better)."""
        phi = self._contexts(contexts)
        params, returns = self.check_tell_inputs(params, returns)
        if phi.shape[0] != params.shape[0]:
            raise ValueError(f"contexts must have one row per params row ({params.shape[0]}), got {phi.shape[0]}")
        self._update(phi, params, returns)
        self.num_updates += 1

    def _contexts(self, contexts: Any) -> torch.Tensor:
        try:
            phi = torch.as_tensor(contexts, dtype=DTYPE).detach().clone()
        except (TypeError, ValueError, RuntimeError) as exc:
            raise ValueError(f"contexts must be an [N, c] array of numbers: {exc}") from None
        if phi.ndim != 2 or phi.shape[0] < 1 or phi.shape[1] < 1:
            raise ValueError(f"contexts must have shape [N, c] with N, c >= 1 (got {list(phi.shape)})")
        if not torch.isfinite(phi).all():
            raise ValueError("contexts must be finite")
        if self.context_dim is None:
            cols = self.config.context_columns
            if cols is not None and max(cols) >= phi.shape[1]:
                raise ConfigError(f"CrepsConfig.context_columns must index the contexts' {phi.shape[1]} columns, "
                                  f"i.e. lie in [0, {phi.shape[1] - 1}] (got {cols})")
            self.context_dim = int(phi.shape[1])
            self._gain = torch.zeros(self.dim, self.context_dim, dtype=DTYPE)
        elif phi.shape[1] != self.context_dim:
            raise ValueError(f"contexts must have c = {self.context_dim} columns, as before (got {phi.shape[1]})")
        return phi

    # --- without contexts: phi = 0 -------------------------------------------------------------

    def _zero_contexts(self, n: int) -> torch.Tensor:
        return torch.zeros(n, self._gain.shape[1], dtype=DTYPE)

    def _ask(self) -> torch.Tensor:
        z = torch.randn(self.popsize, self.dim, generator=self.generator, dtype=DTYPE)
        return self._mu[None] + z @ self._chol.T

    def _tell(self, params: torch.Tensor, returns: torch.Tensor) -> None:
        self._update(self._zero_contexts(params.shape[0]), params, returns)

    # --- the update ---------------------------------------------------------------------------

    def _update(self, phi: torch.Tensor, params: torch.Tensor, returns: torch.Tensor) -> None:
        cfg = self.config
        r = returns.numpy()
        base = {"return_mean": float(r.mean()), "return_max": float(r.max()), "return_min": float(r.min())}
        spread = float(r.std())
        if not spread > 0:  # all returns equal: nothing to learn from
            self._diagnostics = {**base, "tie": 1.0, "entropy": gaussian_entropy(self._chol),
                                 "gain_norm": float(self._gain.norm())}
            return
        cols = cfg.context_columns if cfg.context_columns is not None and phi.shape[1] else None
        used = phi if cols is None else phi[:, cols]  # the columns the policy answers
        psi = value_features(used.numpy(), cfg.value_features)
        rs = (r - r.mean()) / spread
        eta, v = solve_dual(rs, psi, cfg.epsilon, cfg.eta_min)
        p_np = dual_weights(rs, psi, eta, v)
        p = torch.as_tensor(p_np, dtype=DTYPE)
        gain_old = self._gain if cols is None else self._gain[:, cols]
        mu, gain_used = mean_map_fit(used, params, p, self._mu, gain_old, cfg.ridge, cfg.mean_map)
        if cfg.gain_window > 1 and used.shape[1]:
            gain_used = self._window_gain(used, params - mu[None], p, gain_old)
        if cols is None:
            gain = gain_used
        else:
            gain = torch.zeros_like(self._gain)
            gain[:, cols] = gain_used
        resid = params - mu[None] - phi @ gain.T
        cov_fit = (resid.T @ (p[:, None] * resid)) / max(1.0 - float((p * p).sum()), 1e-12)
        cov_old = self._chol @ self._chol.T
        cov = (1 - cfg.shrinkage) * cov_fit + cfg.shrinkage * cov_old
        cov, floored = self._floor_eigenvalues(cov)
        self._mu, self._gain, self._chol = mu, gain, torch.linalg.cholesky(cov)
        kl = float(np.sum(p_np * np.log(np.maximum(p_np * len(p_np), 1e-300))))
        self._diagnostics = {**base, "tie": 0.0, "eta": eta * spread, "kl_weights": kl,
                             "ess": float(1.0 / (p * p).sum()), "entropy": gaussian_entropy(self._chol),
                             "gain_norm": float(gain.norm()), "eig_floored": float(floored),
                             "feature_mismatch": float(np.abs(p_np @ (psi - psi.mean(axis=0))).max()) if psi.size else 0.0}

    def _window_gain(self, phi: torch.Tensor, target: torch.Tensor, p: torch.Tensor,
                     gain_old: torch.Tensor) -> torch.Tensor:
        """K of step 3 fitted to the window's batches (gain_window): with this batch kept beside
        the earlier ones, K = argmin sum_b sum_i p_bi ||t_bi - K phi_bi||^2 + ridge ||K - K_old||^2,
        where t_bi = theta_bi - mu_b (mu_b: the mean of batch b's own update). With one batch it
        is mean_first's K."""
        self._window = [*self._window, {"phi": phi.clone(), "target": target.clone(), "p": p.clone()}]
        self._window = self._window[-self.config.gain_window:]
        c = phi.shape[1]
        gram = self.config.ridge * torch.eye(c, dtype=DTYPE)
        rhs = torch.zeros(c, self.dim, dtype=DTYPE)
        for b in self._window:
            wphi = b["p"][:, None] * b["phi"]
            gram = gram + b["phi"].T @ wphi
            rhs = rhs + wphi.T @ (b["target"] - b["phi"] @ gain_old.T)
        step = torch.linalg.lstsq(gram, rhs, driver="gelsd").solution  # [c, d]
        return gain_old + step.T

    def _floor_eigenvalues(self, cov: torch.Tensor) -> tuple[torch.Tensor, int]:
        """cov with the eigenvalues of diag(sigma0)^-1 cov diag(sigma0)^-1 kept >= eig_floor."""
        s = self.sigma0
        scaled = cov / (s[:, None] * s[None, :])
        scaled = 0.5 * (scaled + scaled.T)
        vals, vecs = torch.linalg.eigh(scaled)
        floor = self.config.eig_floor
        low = int((vals < floor).sum())
        vals = torch.clamp(vals, min=max(floor, 1e-300))
        scaled = (vecs * vals) @ vecs.T
        return scaled * (s[:, None] * s[None, :]), low
