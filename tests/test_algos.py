"""Fast checks of the episodic learners (algos): formulas, learning, robustness, checkpoints, configs."""

from __future__ import annotations

import ast
import dataclasses
import inspect
import io
import math
import textwrap
from dataclasses import dataclass

import numpy as np
import pytest
import scipy.special
import torch

import algos
from algos.ereps import solve_dual
from algos.validation import check_float

D = 21  # the juggling policy's parameter count


def target(seed: int, dim: int = D) -> torch.Tensor:
    """A random optimum 1.0 away from the origin."""
    g = torch.Generator().manual_seed(1000 + seed)
    x = torch.randn(dim, generator=g, dtype=torch.float64)
    return x / x.norm()


def run(learner: algos.EpisodicLearner, fitness, updates: int) -> None:
    for _ in range(updates):
        params = learner.ask()
        learner.tell(params, fitness(params))


# --- eREPS: the update is exactly the formulas of thesis 4.3 (with the facts-sheet factor) ---------


def numpy_dual(returns: np.ndarray, eta: float, eps: float) -> float:
    adv = returns - returns.max()
    return eta * eps + eta * math.log(np.mean(np.exp(adv / eta))) + returns.max()


@pytest.mark.parametrize("eps", [0.3, 1.0, 2.0])
def test_ereps_thesis_update_matches_formulas(eps):
    d, n = 3, 25
    learner = algos.make("ereps", np.zeros(d), [0.5, 1.0, 2.0], epsilon=eps, popsize=n,
                         variant="thesis", seed=3)
    params = learner.ask()
    returns = -((params - torch.tensor([1.0, -1.0, 0.5], dtype=torch.float64)) ** 2).sum(1)
    learner.tell(params, returns)
    diag = learner.diagnostics()

    theta, r, eta = params.numpy(), returns.numpy(), diag["eta"]
    # KL bound active (unique best of 25: KL(one-hot) = log 25 > eps): KL(w || uniform) = epsilon
    w = np.exp((r - r.max()) / eta)
    w /= w.sum()
    assert abs(np.sum(w * np.log(n * w)) - eps) < 1e-3
    assert abs(diag["kl_weights"] - eps) < 1e-3
    # eta minimises the dual (independent check by perturbation)
    g = numpy_dual(r, eta, eps)
    assert g <= numpy_dual(r, eta * 1.01, eps) and g <= numpy_dual(r, eta / 1.01, eps)
    # mean and covariance: mu' = sum w theta, Sigma' = sum w d d^T / (1 - sum w^2)
    mu = (w[:, None] * theta).sum(0)
    dev = theta - mu
    sigma = (w[:, None, None] * dev[:, :, None] * dev[:, None, :]).sum(0) / (1.0 - np.sum(w**2))
    np.testing.assert_allclose(learner.mean.numpy(), mu, rtol=0, atol=1e-10)
    np.testing.assert_allclose(learner.covariance.numpy(), sigma, rtol=0, atol=1e-10)
    assert diag["ess"] == pytest.approx(1.0 / np.sum(w**2), rel=1e-12)


def test_ereps_dual_solution_is_the_kl_root_over_scales():
    rng = np.random.default_rng(0)
    for scale in [1e-6, 1.0, 1e4]:
        for _ in range(20):
            r = scale * rng.standard_normal(25)
            eta, _ = solve_dual(r, 2.0, 1e-300)
            w = scipy.special.softmax((r - r.max()) / eta)
            assert abs(np.sum(w * np.log(25 * w)) - 2.0) < 1e-6


def test_ereps_diagnostics_are_consistent_gaussian_quantities():
    learner = algos.make("ereps", np.zeros(4), 1.0, popsize=30, epsilon=0.5, variant="thesis")
    old_mean, old_cov = learner.mean.numpy(), learner.covariance.numpy()
    params = learner.ask()
    learner.tell(params, -(params**2).sum(1))
    diag = learner.diagnostics()
    mean, cov = learner.mean.numpy(), learner.covariance.numpy()
    d = 4
    entropy = 0.5 * (d * math.log(2 * math.pi * math.e) + np.linalg.slogdet(cov)[1])
    inv_old = np.linalg.inv(old_cov)
    kl = 0.5 * (np.trace(inv_old @ cov) + (old_mean - mean) @ inv_old @ (old_mean - mean) - d
                + np.linalg.slogdet(old_cov)[1] - np.linalg.slogdet(cov)[1])
    assert diag["entropy"] == pytest.approx(entropy, rel=1e-10)
    assert diag["kl_gauss"] == pytest.approx(kl, rel=1e-9)
    assert diag["return_max"] == pytest.approx(float((-(params**2).sum(1)).max()))


# --- learning on a 21-D quadratic ---------------------------------------------------------------


@pytest.mark.parametrize("name,config", [("ereps", {}), ("cmaes", {"popsize": 25})])
@pytest.mark.parametrize("seed", [0, 1, 2])
def test_learners_improve_a_21d_quadratic(name, config, seed):
    # measured over 8 seeds (sigma0 0.1 to 0.3): ereps robust ends at 0.13-0.32, cmaes at 0.11-0.16
    x_star = target(seed)
    learner = algos.make(name, torch.zeros(D), 0.2, seed=seed, **config)
    run(learner, lambda p: -((p - x_star) ** 2).sum(1), updates=30)
    assert (learner.mean - x_star).norm() < 0.5 * x_star.norm()


def test_random_search_mean_is_the_best_sample():
    x_star = target(0)
    learner = algos.make("random", torch.zeros(D), 0.2, seed=0)
    assert torch.equal(learner.mean, torch.zeros(D, dtype=torch.float64))  # x0 before any return
    best, best_r = None, -math.inf
    for _ in range(5):
        p = learner.ask()
        r = -((p - x_star) ** 2).sum(1)
        learner.tell(p, r)
        if r.max() > best_r:
            best, best_r = p[r.argmax()], float(r.max())
    assert torch.equal(learner.mean, best)
    assert torch.equal(learner.covariance, torch.diag(torch.full((D,), 0.2, dtype=torch.float64) ** 2))


# --- binary and tied returns --------------------------------------------------------------------


def binary_returns(params: torch.Tensor, x_star: torch.Tensor, radius: float) -> torch.Tensor:
    """10 (juggled the whole rollout) inside a ball around x_star, 0 (dropped) outside."""
    return 10.0 * ((params - x_star).norm(dim=1) < radius).to(torch.float64)


def test_ereps_robust_survives_binary_returns():
    x_star = 0.3 * target(0)
    learner = algos.make("ereps", torch.zeros(D), 0.1, seed=0)
    seen_ties = seen_partial = 0
    for _ in range(60):
        params = learner.ask()
        returns = binary_returns(params, x_star, radius=0.45)
        learner.tell(params, returns)
        diag = learner.diagnostics()
        assert all(math.isfinite(v) for v in diag.values()), diag
        assert torch.linalg.eigvalsh(learner.covariance).min() > 0  # stays positive definite
        seen_ties += diag["tied"] == 1.0
        seen_partial += 0 < float(returns.mean()) < 10
    assert seen_ties > 0 and seen_partial > 0  # both failure modes were exercised


def test_ereps_robust_keeps_distribution_on_all_equal_returns():
    learner = algos.make("ereps", torch.zeros(D), 0.1, seed=0)
    mean, cov = learner.mean, learner.covariance
    for value in (0.0, 10.0):
        learner.tell(learner.ask(), torch.full((25,), value, dtype=torch.float64))
        assert torch.equal(learner.mean, mean) and torch.equal(learner.covariance, cov)
        assert learner.diagnostics()["tied"] == 1.0 and learner.diagnostics()["kl_gauss"] == 0.0
    uniform = algos.make("ereps", torch.zeros(D), 0.1, seed=0, tie_policy="uniform")
    params = uniform.ask()
    uniform.tell(params, torch.zeros(25, dtype=torch.float64))
    torch.testing.assert_close(uniform.mean, params.mean(0), rtol=0, atol=1e-12)  # uniform weights


def test_ereps_thesis_variant_raises_clear_error_on_binary_returns():
    # 4 of 25 samples succeed: KL(w || uniform) can be at most log(25/4) = 1.83 < epsilon = 2, so
    # eta runs to its bound, the other 21 weights underflow to 0 and the plain fit has rank 3 < 21
    learner = algos.make("ereps", torch.zeros(D), 0.1, seed=0, variant="thesis")
    params = learner.ask()
    returns = torch.zeros(25, dtype=torch.float64)
    returns[:4] = 10.0
    mean_before = learner.mean
    with pytest.raises(algos.CovarianceCollapseError, match="singular.*effective sample size 4.00"):
        learner.tell(params, returns)
    assert torch.equal(learner.mean, mean_before)  # the failed update changed nothing
    # epsilon >= log(25): even all weight on the one success is within the bound, so ESS = 1
    loose = algos.make("ereps", torch.zeros(D), 0.1, seed=0, variant="thesis", epsilon=4.0)
    one = torch.zeros(25, dtype=torch.float64)
    one[0] = 10.0
    with pytest.raises(algos.CovarianceCollapseError, match="ESS = 1.000"):
        loose.tell(loose.ask(), one)
    # 3 successes: the bound is active (log(25/3) = 2.12 > 2), the fit is full rank but collapses:
    # ESS 3, and the Gaussian moves much further than epsilon in KL(new || old)
    returns[3] = 0.0
    learner.tell(params, returns)
    diag = learner.diagnostics()
    assert diag["kl_weights"] == pytest.approx(2.0, abs=1e-6)
    assert diag["ess"] < 3.5 and diag["kl_gauss"] > 10 * 2.0
    # with all returns equal the thesis formulas give uniform weights: a plain refit, no error
    learner.tell(params, torch.zeros(25, dtype=torch.float64))
    assert learner.diagnostics()["ess"] == pytest.approx(25.0)


def _lab_reference_wmap(x, w, mu_old, cov_old, eps):
    """The lab's Policy.wml / dual / klm / wmap (hanyas/rl, rl/ereps/ereps.py) in plain numpy:
    SLSQP from nu = 1 on [1e-8, 1e8] (finite-difference gradient instead of autograd)."""
    import scipy.optimize

    d = mu_old.shape[0]

    def wml(nu):
        mu = (np.sum(w[:, None] * x, axis=0) + nu * mu_old) / (np.sum(w) + nu)
        diff = x - mu
        cov = (np.einsum("nk,n,nh->kh", diff, w, diff) + nu * cov_old
               + nu * np.outer(mu - mu_old, mu - mu_old)) / (np.sum(w) + nu)
        return mu, cov

    def loglik(mu, cov):
        diff = mu - x
        return -0.5 * (np.einsum("nk,kh,nh->n", diff, np.linalg.inv(cov), diff)
                       + np.log(np.linalg.det(cov)) + d * np.log(2 * np.pi))

    def klm(mu, cov):  # KL(old || new)
        diff = mu - mu_old
        inv = np.linalg.inv(cov)
        return 0.5 * (np.trace(inv @ cov_old) + diff @ inv @ diff - d
                      + np.log(np.linalg.det(cov) / np.linalg.det(cov_old)))

    def dual(nu):
        mu, cov = wml(float(nu[0]))
        return float(np.sum(w * loglik(mu, cov)) + nu[0] * (eps - klm(mu, cov)))

    res = scipy.optimize.minimize(dual, np.array([1.0]), method="SLSQP", bounds=((1e-8, 1e8),))
    return float(res.x[0]), dual


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_ereps_lab_m_step_is_the_labs_dual_minimiser(seed):
    from algos.ereps import kl_old_new, wmap_m_step

    rng = np.random.default_rng(seed)
    d, n, eps = 4, 40, 0.5
    mu_old, cov_old = rng.normal(size=d), np.diag(rng.uniform(0.5, 2.0, size=d))
    x = rng.multivariate_normal(mu_old, cov_old, size=n)
    ret = -((x - 1.0) ** 2).sum(1)
    w = np.exp((ret - ret.max()) / 2.0)  # unnormalised, the best has weight 1
    t = lambda a: torch.as_tensor(a, dtype=torch.float64)  # noqa: E731
    nu, kl_m, mean, cov = wmap_m_step(t(x), t(w), t(mu_old), t(cov_old), eps)
    nu_ref, dual = _lab_reference_wmap(x, w, mu_old, cov_old, eps)
    assert kl_m == pytest.approx(eps, rel=1e-9)  # the bound is active here: KL(old || new) = epsilon
    assert kl_old_new(t(mu_old), t(cov_old), mean, cov) == pytest.approx(kl_m)
    assert nu == pytest.approx(nu_ref, rel=1e-3)  # the lab's SLSQP finds the same multiplier
    assert dual(np.array([nu])) <= dual(np.array([nu_ref])) + 1e-9  # ours is at least as low
    for other in (0.9 * nu, 1.1 * nu):  # and it is the minimum of the (convex) dual
        assert dual(np.array([nu])) < dual(np.array([other]))
    # a loose bound: the plain weighted fit (nu at its lower bound 1e-8) is inside the trust region
    nu_loose, _, mean_loose, _ = wmap_m_step(t(x), t(w), t(mu_old), t(cov_old), 1e6)
    assert nu_loose == 1e-8
    torch.testing.assert_close(mean_loose, t((w @ x) / w.sum()), rtol=0, atol=1e-6)


def test_ereps_lab_variant_stays_positive_definite_where_thesis_collapses():
    # 4 of 25 succeed: the thesis formulas leave a rank-4 fit (see the test above); the lab's
    # M-step mixes the old covariance in (nu > 0), so the update is full rank and bounded in KL
    returns = torch.zeros(25, dtype=torch.float64)
    returns[:4] = 10.0
    lab = algos.make("ereps", torch.zeros(D), 0.1, seed=0, variant="lab")
    for _ in range(20):
        lab.tell(lab.ask(), returns)
        diag = lab.diagnostics()
        assert diag["nu"] > 1e-8 and diag["kl_m"] == pytest.approx(2.0, rel=1e-6)
        assert torch.linalg.eigvalsh(lab.covariance).min() > 0
    state = lab.state_dict()
    again = algos.make("ereps", torch.zeros(D), 0.1, seed=0, variant="lab")
    again.load_state_dict(state)
    assert torch.equal(again.ask(), lab.ask())


def test_ereps_lab_variant_improves_a_noisy_quadratic():
    rng = np.random.default_rng(0)
    opt = rng.normal(size=D) * 0.05
    learner = algos.make("ereps", torch.zeros(D), 0.02, seed=0, variant="lab")
    gen = torch.Generator().manual_seed(1)
    for _ in range(10):
        x = learner.ask()
        r = -100 * ((x - torch.as_tensor(opt)) ** 2).sum(1) + 0.01 * torch.randn(25, generator=gen, dtype=torch.float64)
        learner.tell(x, r)
    assert float(((learner.mean.numpy() - opt) ** 2).sum()) < 0.5 * float((opt ** 2).sum())


def test_ereps_robust_remedies_floor_and_shrink():
    learner = algos.make("ereps", torch.zeros(D), 0.1, seed=0, shrinkage=0.0, eig_floor=1e-2)
    params = learner.ask()
    returns = torch.zeros(25, dtype=torch.float64)
    returns[0] = 10.0  # all weight on one sample: the fit alone would be the zero matrix
    learner.tell(params, returns)
    evals = torch.linalg.eigvalsh(learner.covariance / 0.01)  # in units of sigma0^2
    assert evals.min() >= 1e-2 * (1 - 1e-9)
    guarded = algos.make("ereps", torch.zeros(D), 0.1, seed=0, min_ess=5.0)
    p = guarded.ask()
    guarded.tell(p, -(p**2).sum(1))
    assert guarded.diagnostics()["ess"] == pytest.approx(5.0, rel=1e-6)
    assert guarded.diagnostics()["kl_weights"] < 2.0  # the guard tightened the bound


# --- CMA-ES -------------------------------------------------------------------------------------


@pytest.mark.parametrize("name", ["cmaes", "sepcmaes"])
def test_pycma_keeps_asking_on_flat_fitness(name):
    learner = algos.make(name, torch.zeros(D), 0.01, seed=0)
    for _ in range(60):
        params = learner.ask()
        assert params.shape == (13, D) and torch.isfinite(params).all()
        learner.tell(params, torch.zeros(13, dtype=torch.float64))
    assert "tolflatfitness" not in learner.es.stop()
    assert torch.isfinite(learner.covariance).all()


def test_pycma_defaults_seed_and_global_rng():
    state = np.random.get_state()[1].copy()
    torch_state = torch.get_rng_state()
    a = algos.make("cmaes", torch.zeros(D), 0.1, seed=7)
    b = algos.make("cmaes", torch.zeros(D), 0.1, seed=7)
    c = algos.make("cmaes", torch.zeros(D), 0.1, seed=8)
    pa, pb, pc = a.ask(), b.ask(), c.ask()
    assert a.popsize == 4 + math.floor(3 * math.log(D)) == 13  # pycma's default 4 + 3 ln d
    assert torch.equal(pa, pb) and not torch.equal(pa, pc)
    assert (np.random.get_state()[1] == state).all()  # never the global numpy RNG
    assert torch.equal(torch.get_rng_state(), torch_state)


@pytest.mark.parametrize("name", ["cmaes", "sepcmaes"])
def test_pycma_covariance_matches_its_samples(name):
    sigma0 = torch.linspace(0.01, 0.2, 5, dtype=torch.float64)  # per coordinate: CMA_stds
    learner = algos.make(name, torch.ones(5), sigma0, seed=0, popsize=20000)
    cov = learner.covariance
    # pycma starts C at diag(1, 1 + 2e-5, 1 + 4e-5, ...) (its own tie breaking), hence rtol 1e-3
    torch.testing.assert_close(cov, torch.diag(sigma0**2), rtol=1e-3, atol=0)
    params = learner.ask()
    sample_cov = torch.cov(params.T)
    torch.testing.assert_close(sample_cov.diagonal(), cov.diagonal(), rtol=0.05, atol=0)
    learner.tell(params, -((params - 1.1) ** 2 / sigma0**2).sum(1))
    params = learner.ask()
    sample_cov, cov = torch.cov(params.T), learner.covariance
    torch.testing.assert_close(sample_cov.diagonal(), cov.diagonal(), rtol=0.1, atol=0)
    # off the diagonal, compare correlations: their standard error is about 1/sqrt(20000) = 0.007
    sd = cov.diagonal().sqrt()
    assert ((sample_cov - cov) / (sd[:, None] * sd[None, :])).abs().max() < 0.05
    torch.testing.assert_close(params.mean(0), learner.mean, rtol=0, atol=0.01)
    if name == "sepcmaes":
        cov = learner.covariance
        assert torch.equal(cov, torch.diag(cov.diagonal()))


@pytest.mark.parametrize("name", ["cmaes", "sepcmaes"])
def test_pycma_sigma_scale_scales_the_initial_search_distribution(name):
    stds = torch.linspace(0.01, 0.2, 5, dtype=torch.float64)
    mean = torch.ones(5, dtype=torch.float64)
    plain = algos.make(name, mean, stds, seed=3, popsize=8)
    half = algos.make(name, mean, stds, seed=3, popsize=8, sigma_scale=0.5)
    torch.testing.assert_close(half.covariance, 0.25 * plain.covariance, rtol=1e-12, atol=0)
    # the same draws (same seed), half as far from the mean
    torch.testing.assert_close(half.ask() - mean, 0.5 * (plain.ask() - mean), rtol=1e-9, atol=1e-15)


def test_pycma_bounds_and_tell_checks():
    learner = algos.make("cmaes", torch.zeros(4), 1.0, seed=0, lower=[-0.1], upper=[0.1, 0.1, 0.1, 0.2])
    params = learner.ask()
    assert (params >= -0.1).all() and (params[:, :3] <= 0.1).all() and (params[:, 3] <= 0.2).all()
    with pytest.raises(ValueError, match="params must be exactly the batch of the last ask"):
        learner.tell(params + 1e-3, torch.zeros(len(params), dtype=torch.float64))
    learner.tell(params, -(params**2).sum(1))
    assert (learner.mean.abs() <= 0.2).all()
    with pytest.raises(ValueError, match="no ask"):
        learner.tell(params, -(params**2).sum(1))
    with pytest.raises(ValueError, match="lower bound"):
        algos.make("cmaes", torch.zeros(4), 1.0, lower=[0.5])
    with pytest.raises(ValueError, match="unknown pycma option"):
        algos.make("cmaes", torch.zeros(4), 1.0, options={"no_such_option": 1})


# --- checkpoints: a restored learner continues bit-identically ------------------------------------


def quadratic(p: torch.Tensor) -> torch.Tensor:
    return -((p - 0.3) ** 2).sum(1)


@pytest.mark.parametrize("name", sorted(algos.REGISTRY))
def test_state_dict_round_trip_is_bit_identical(name):
    original = algos.make(name, torch.zeros(6), 0.2, seed=5)
    run(original, quadratic, updates=3)
    state = original.state_dict()
    buffer = io.BytesIO()
    torch.save(state, buffer)  # a checkpoint file, loadable without unpickling code
    buffer.seek(0)
    restored = algos.make(name, torch.zeros(6), 0.2, seed=5)
    restored.load_state_dict(torch.load(buffer, weights_only=True))
    assert restored.diagnostics() == original.diagnostics()
    for _ in range(3):
        p_orig, p_rest = original.ask(), restored.ask()
        assert torch.equal(p_orig, p_rest)
        original.tell(p_orig, quadratic(p_orig))
        restored.tell(p_rest, quadratic(p_rest))
        assert torch.equal(original.mean, restored.mean)
        if original.covariance is not None:
            assert torch.equal(original.covariance, restored.covariance)
        assert original.diagnostics() == restored.diagnostics()
    assert restored.num_updates == original.num_updates == 6


def test_state_dict_is_a_snapshot_and_checks_its_learner():
    learner = algos.make("ereps", torch.zeros(3), 0.2, seed=0)
    state = learner.state_dict()
    run(learner, quadratic, updates=2)
    fresh = algos.make("ereps", torch.zeros(3), 0.2, seed=0)
    fresh.load_state_dict(state)
    assert torch.equal(fresh.mean, torch.zeros(3, dtype=torch.float64))  # not the later state
    with pytest.raises(ValueError, match="config"):
        algos.make("ereps", torch.zeros(3), 0.2, seed=1).load_state_dict(state)
    with pytest.raises(ValueError, match="learner 'ereps', not 'random'"):
        algos.make("random", torch.zeros(3), 0.2).load_state_dict(state)


# --- configs and inputs: errors name the field ---------------------------------------------------


def test_unknown_config_key_lists_allowed_keys():
    with pytest.raises(TypeError, match=r"unknown config key\(s\) \['epsilom'\].*allowed keys:.*'epsilon'"):
        algos.make("ereps", np.zeros(3), 0.1, epsilom=1.0)
    with pytest.raises(ValueError, match="unknown learner 'nope'; registered:.*'ereps'"):
        algos.make("nope", np.zeros(3), 0.1)


@pytest.mark.parametrize("name,key,value,message", [
    ("ereps", "epsilon", 0.0, r"ErepsConfig.epsilon must be > 0.0"),
    ("ereps", "epsilon", -1.0, r"ErepsConfig.epsilon must be > 0.0"),
    ("ereps", "popsize", 1, r"ErepsConfig.popsize must be an int in \[2, inf\]"),
    ("ereps", "popsize", 2.5, r"ErepsConfig.popsize must be an int"),
    ("ereps", "variant", "fancy", r"ErepsConfig.variant must be one of \['robust', 'thesis', 'lab'\]"),
    ("ereps", "shrinkage", 1.0, r"ErepsConfig.shrinkage must be >= 0.0 and < 1.0"),
    ("ereps", "eta_min", float("nan"), r"ErepsConfig.eta_min must be a finite float"),
    ("cmaes", "popsize", 1, r"CmaesConfig.popsize must be an int in \[2, inf\]"),
    ("cmaes", "sigma_scale", 0.0, r"CmaesConfig.sigma_scale must be > 0.0 and <= 100.0"),
    ("sepcmaes", "sigma_scale", 101.0, r"SepCmaesConfig.sigma_scale must be > 0.0 and <= 100.0"),
    ("sepcmaes", "lower", "abc", r"SepCmaesConfig.lower must be a list of floats"),
    ("random", "recenter", 1, r"RandomSearchConfig.recenter must be True or False"),
    ("random", "popsize", 0, r"RandomSearchConfig.popsize must be an int in \[1, inf\]"),
])
def test_out_of_range_config_values_name_the_field(name, key, value, message):
    with pytest.raises(ValueError, match=message):
        algos.make(name, np.zeros(3), 0.1, **{key: value})


def field_docstrings(cls) -> dict[str, str]:
    """Docstrings written under each field of a dataclass and its dataclass bases."""
    docs = {}
    for klass in reversed(cls.__mro__):
        if not dataclasses.is_dataclass(klass):
            continue
        body = ast.parse(textwrap.dedent(inspect.getsource(klass))).body[0].body
        for stmt, nxt in zip(body, body[1:]):
            if (isinstance(stmt, ast.AnnAssign) and isinstance(nxt, ast.Expr)
                    and isinstance(nxt.value, ast.Constant) and isinstance(nxt.value.value, str)):
                docs[stmt.target.id] = nxt.value.value
    return docs


@pytest.mark.parametrize("name", algos.registered_names())  # both registries: episodic and step-based
def test_config_dataclasses_document_every_field_and_work_with_hydra(name):
    cls = algos.config_class(name)
    assert dataclasses.is_dataclass(cls) and cls.__doc__
    docs = field_docstrings(cls)
    assert [f.name for f in dataclasses.fields(cls) if not docs.get(f.name)] == []
    omegaconf = pytest.importorskip("omegaconf")
    cfg = omegaconf.OmegaConf.structured(cls)  # usable as a Hydra structured config
    assert omegaconf.OmegaConf.to_object(cfg) == cls()
    bad = omegaconf.OmegaConf.merge(cfg, {"seed": -1})  # every learner's seed is an int >= 0
    with pytest.raises(ValueError, match="seed"):  # __post_init__ runs in to_object
        omegaconf.OmegaConf.to_object(bad)
    with pytest.raises(algos.ConfigError, match="unknown config key"):
        algos.make_config(name, no_such_key=1)


def test_the_two_registries_are_disjoint_and_cover_the_registered_names():
    assert not set(algos.REGISTRY) & set(algos.REGISTRY_STEPWISE)
    assert {"ereps", "cmaes", "sepcmaes", "random"} <= set(algos.REGISTRY) and "ppo" in algos.REGISTRY_STEPWISE
    assert algos.registered_names() == sorted({*algos.REGISTRY, *algos.REGISTRY_STEPWISE})


@pytest.mark.parametrize("x0,sigma0,message", [
    (np.zeros((2, 3)), 0.1, r"x0 must have shape \[d\]"),
    ([], 0.1, r"x0 must have shape \[d\]"),
    ([0.0, float("nan")], 0.1, "x0 must be finite"),
    (np.zeros(3), [0.1, 0.1], r"sigma0 must be a scalar or have shape \[3\]"),
    (np.zeros(3), -0.1, "sigma0 must be finite and > 0"),
    (np.zeros(3), [0.1, 0.0, 0.1], "sigma0 must be finite and > 0"),
])
def test_bad_x0_or_sigma0_name_the_field(x0, sigma0, message):
    for name in algos.REGISTRY:
        with pytest.raises(ValueError, match=message):
            algos.make(name, x0, sigma0)


@pytest.mark.parametrize("name", sorted(algos.REGISTRY))
def test_tell_checks_shapes_and_finiteness(name):
    learner = algos.make(name, np.zeros(3), 0.1)
    params = learner.ask()
    assert params.dtype == torch.float64 and params.shape == (learner.popsize, 3)
    n = len(params)
    with pytest.raises(ValueError, match=r"params must have shape \[N, 3\]"):
        learner.tell(params[:, :2], torch.zeros(n))
    with pytest.raises(ValueError, match=rf"returns must have shape \[{n}\]"):
        learner.tell(params, torch.zeros(n + 1))
    bad = torch.zeros(n, dtype=torch.float64)
    bad[1] = float("nan")
    with pytest.raises(ValueError, match=r"returns must be finite \(non-finite entries \[1\]\)"):
        learner.tell(params, bad)
    learner.tell(params, torch.zeros(n))  # float32 returns are fine; nothing was changed above


# --- plugging in a learner from outside the package ---------------------------------------------


@dataclass
class HillClimbConfig:
    """Config of a toy learner registered from this test file."""

    popsize: int = 8
    """Samples per update."""
    seed: int = 0
    """Seed of the learner's generator."""
    step: float = 0.5
    """Fraction of the way to the best sample that the mean moves, in (0, 1]."""

    def __post_init__(self):
        check_float(self, "step", gt=0.0, le=1.0)


@algos.register("test_hillclimb", HillClimbConfig)
class HillClimb(algos.EpisodicLearner):
    state_attributes = ("_mean",)

    def __init__(self, x0, sigma0, config=None):
        super().__init__(x0, sigma0, config)
        self._mean = self.x0.clone()

    @property
    def mean(self):
        return self._mean.clone()

    def _ask(self):
        z = torch.randn(self.popsize, self.dim, generator=self.generator, dtype=torch.float64)
        return self._mean + z * self.sigma0

    def _tell(self, params, returns):
        self._mean = self._mean + self.config.step * (params[returns.argmax()] - self._mean)


def test_learner_registered_outside_the_package_is_makeable_by_name():
    assert algos.REGISTRY["test_hillclimb"] == (HillClimb, HillClimbConfig)
    assert algos.config_class("test_hillclimb") is HillClimbConfig
    learner = algos.make("test_hillclimb", torch.zeros(D), 0.1, step=0.8, seed=1)
    assert isinstance(learner, HillClimb) and learner.popsize == 8
    x_star = target(0)
    run(learner, lambda p: -((p - x_star) ** 2).sum(1), updates=40)
    assert (learner.mean - x_star).norm() < 0.9
    with pytest.raises(ValueError, match=r"HillClimbConfig.step must be > 0.0 and <= 1.0"):
        algos.make("test_hillclimb", torch.zeros(D), 0.1, step=2.0)
    restored = algos.make("test_hillclimb", torch.zeros(D), 0.1, step=0.8, seed=1)
    restored.load_state_dict(learner.state_dict())
    assert torch.equal(restored.ask(), learner.ask())
    with pytest.raises(ValueError, match="already registered"):
        algos.register("test_hillclimb", HillClimbConfig)(type("Other", (HillClimb,), {}))


def test_learners_do_not_import_the_simulator():
    # the episodic learners (vectors and returns only: tests/test_layout.py). algos.ppo is step-based
    # and uses TorchRL, which itself imports mujoco, so it is stubbed out here
    import subprocess
    import sys
    code = ("import sys, types; sys.modules['algos.ppo'] = types.ModuleType('algos.ppo'); import algos; "
            "assert {'ereps', 'cmaes', 'sepcmaes', 'random'} <= set(algos.REGISTRY); "
            "bad = [m for m in ('mujoco', 'envs', 'benchmark', 'dm_control', 'torchrl') if m in sys.modules]; "
            "assert not bad, bad")
    subprocess.run([sys.executable, "-c", code], check=True, cwd=__import__("pathlib").Path(__file__).parents[1])


def test_register_stepwise_validates_and_separates_the_registries():
    @dataclass
    class StepConfig:
        lr: float = 3e-4
        seed: int = 0

        def __post_init__(self):
            check_float(self, "lr", gt=0.0)

    try:
        algos.register_stepwise("_test_step", StepConfig, trainer="some.module:Trainer")
        assert algos.is_stepwise("_test_step") and "_test_step" in algos.registered_names()
        assert algos.config_class("_test_step") is StepConfig
        assert algos.make_config("_test_step", lr=1e-3).lr == 1e-3
        with pytest.raises(algos.ConfigError, match=r"StepConfig.lr must be > 0.0"):
            algos.make_config("_test_step", lr=-1.0)
        with pytest.raises(algos.ConfigError, match="unknown config key.*'lrr'"):
            algos.make_config("_test_step", lrr=1.0)
        with pytest.raises(ValueError, match="step-based learner: it has no ask/tell"):
            algos.make("_test_step", torch.zeros(3), 0.1)
        with pytest.raises(ValueError, match="'module:Class'"):
            algos.register_stepwise("_test_step2", StepConfig, trainer="no_colon")
        with pytest.raises(ValueError, match="already registered as an episodic"):
            algos.register_stepwise("ereps", StepConfig, trainer="m:C")
    finally:
        algos.REGISTRY_STEPWISE.pop("_test_step", None)
