"""The learners' options: eREPS remedies (entropy floor, importance reuse, KL bound schedule)
and CMA-ES noise handling and IPOP restarts; each off by default (tests/test_algos.py and the
reference runs of tests/test_contract.py pin the default updates)."""

from __future__ import annotations

import io
import math

import numpy as np
import pytest
import scipy.optimize
import scipy.special
import scipy.stats
import torch

import algos
from algos.base import gaussian_entropy
from algos.ereps import entropy_floor_projection

D = 21
NOISE = 0.3  # return noise of the quadratic below (its returns span about 1 in a batch at the start)


def noisy_quadratic(seed: int):
    """An optimum ~N(0, 0.05^2) per coordinate, returns -100 |x - opt|^2 + N(0, NOISE^2)."""
    opt = torch.as_tensor(np.random.default_rng(seed).normal(size=D) * 0.05)
    gen = torch.Generator().manual_seed(100 + seed)

    def f(x: torch.Tensor) -> torch.Tensor:
        return -100 * ((x - opt) ** 2).sum(1) + NOISE * torch.randn(x.shape[0], generator=gen, dtype=torch.float64)

    return opt, f


def run(learner, f, updates: int) -> list[dict]:
    diags = []
    for _ in range(updates):
        x = learner.ask()
        learner.tell(x, f(x))
        diags.append(learner.diagnostics())
    return diags


def round_trip(learner):
    buffer = io.BytesIO()
    torch.save(learner.state_dict(), buffer)  # a checkpoint file, loadable without unpickling code
    buffer.seek(0)
    return torch.load(buffer, weights_only=True)


# --- eREPS remedies --------------------------------------------------------------------------------

EREPS_REMEDIES = {
    "entropy_step": {"entropy_floor": "step", "entropy_budget": 1.0},
    "entropy_schedule": {"entropy_floor": "schedule", "entropy_budget": 1.0},
    "reuse_mixture": {"reuse_updates": 2},
    "reuse_own": {"reuse_updates": 2, "reuse_weights": "own"},
    "eps_linear": {"epsilon_final": 0.5},
    "eps_geometric": {"epsilon_final": 0.5, "epsilon_schedule": "geometric"},
}


@pytest.mark.parametrize("variant", ["lab", "robust"])
@pytest.mark.parametrize("remedy", sorted(set(EREPS_REMEDIES) - {"reuse_own"}))
def test_ereps_remedy_improves_a_noisy_21d_quadratic(variant, remedy):
    # not reuse_weights="own": one old sample takes nearly all the importance weight (ess_is ~ 1,
    # algos/ereps.py), and with variant=lab it ends at 0.78 of the start distance on seed 0
    for seed in (0, 1):
        opt, f = noisy_quadratic(seed)
        learner = algos.make("ereps", torch.zeros(D), 0.02, seed=seed, variant=variant, **EREPS_REMEDIES[remedy])
        run(learner, f, updates=10)  # 250 rollouts
        assert float(((learner.mean - opt) ** 2).sum()) < 0.75 * float((opt ** 2).sum())


def test_entropy_floor_projection_is_water_filling_in_the_old_metric():
    g = torch.Generator().manual_seed(0)
    m = torch.randn(6, 6, generator=g, dtype=torch.float64)
    cov_old = m @ m.T + 0.5 * torch.eye(6, dtype=torch.float64)
    chol_old = torch.linalg.cholesky(cov_old)
    u = torch.randn(6, 2, generator=g, dtype=torch.float64)
    cov = chol_old @ (u @ u.T + 1e-6 * torch.eye(6, dtype=torch.float64)) @ chol_old.T  # rank ~2 in the old metric
    h_old = gaussian_entropy(chol_old)
    out, h_fit, c = entropy_floor_projection(cov, chol_old, h_old - 1.5)
    assert h_fit < h_old - 1.5 and 0 < c < 1
    assert gaussian_entropy(torch.linalg.cholesky(out)) == pytest.approx(h_old - 1.5, abs=1e-9)
    a = torch.linalg.solve(chol_old, torch.linalg.solve(chol_old, out).T)  # L^-1 out L^-T
    lam_in = torch.linalg.eigvalsh(torch.linalg.solve(chol_old, torch.linalg.solve(chol_old, cov).T))
    assert torch.allclose(torch.linalg.eigvalsh(a), torch.sort(torch.clamp(lam_in, min=c)).values, rtol=1e-8)
    same, _, c0 = entropy_floor_projection(cov_old, chol_old, h_old - 1.0)  # above the floor: untouched
    assert c0 == 0.0 and torch.equal(same, cov_old)


@pytest.mark.parametrize("variant", ["lab", "robust"])
@pytest.mark.parametrize("mode", ["step", "schedule"])
def test_entropy_floor_holds_even_on_binary_returns(variant, mode):
    # 3 of 25 succeed: the weights leave an ESS near 3, which collapses a plain full-covariance fit
    budget = 0.5
    learner = algos.make("ereps", torch.zeros(D), 0.1, seed=0, variant=variant, entropy_floor=mode,
                         entropy_budget=budget)
    h0 = gaussian_entropy(torch.diag(torch.full((D,), 0.1, dtype=torch.float64)))
    floored = 0
    for t in range(12):
        h_old = gaussian_entropy(torch.linalg.cholesky(learner.covariance))
        x = learner.ask()
        r = torch.zeros(25, dtype=torch.float64)
        r[torch.argsort(x[:, 0])[-3:]] = 10.0  # the 3 largest first coordinates juggle
        learner.tell(x, r)
        d = learner.diagnostics()
        floor = h_old - budget if mode == "step" else h0 - (t + 1) * budget
        assert d["entropy_floor_target"] == pytest.approx(floor, abs=1e-9)
        assert d["entropy"] >= floor - 1e-7
        floored += d["entropy_floored"]
        if variant == "lab":
            assert d["kl_m"] <= 2.0 + 1e-6
            if d["entropy_floored"]:
                assert d["kl_m_floored"] <= d["kl_m"] + 1e-9  # raising the small eigenvalues keeps the trust region
        else:
            assert d["shrinkage"] == 0.0  # the floor replaces the fixed shrinkage
    assert floored >= 6  # the floor did bind (these returns shrink the fit hard)
    assert float(learner.mean[0]) > 0.1  # and the mean still moved towards the successes


def _reference_pooled_update(batches, mean, cov, eps):
    """numpy/scipy transcription: mixture importance weights over the pooled batches, the REPS dual
    with base weights q solved as KL(w || q) = eps, and the weighted mean."""
    x = np.concatenate([b[0] for b in batches])
    r = np.concatenate([b[1] for b in batches])
    log_pi = scipy.stats.multivariate_normal(mean, cov).logpdf(x)
    comp = np.stack([scipy.stats.multivariate_normal(b[2], b[3]).logpdf(x) for b in batches])
    log_mix = scipy.special.logsumexp(comp, axis=0) - math.log(len(batches))  # equal batch sizes
    log_q = log_pi - log_mix
    log_q -= scipy.special.logsumexp(log_q)
    adv = r - r.max()

    def w_of(log_eta):
        return scipy.special.softmax(adv / math.exp(log_eta) + log_q)

    def gap(log_eta):
        w = w_of(log_eta)
        return float(np.sum(w * (np.log(w + 1e-300) - log_q))) - eps

    w = w_of(scipy.optimize.brentq(gap, -30, 30, xtol=1e-13))
    return 1.0 / float(w @ w), w @ x, 1.0 / float(np.exp(2 * log_q).sum())


@pytest.mark.parametrize("variant", ["lab", "robust"])
def test_importance_reuse_pools_batches_and_computes_ess_over_them(variant):
    opt, f = noisy_quadratic(3)
    learner = algos.make("ereps", torch.zeros(D), 0.02, seed=3, variant=variant, reuse_updates=2)
    history = []  # (params, returns, mean, cov) of every batch
    for t in range(4):
        mean, cov = learner.mean.numpy(), learner.covariance.numpy()
        x = learner.ask()
        r = f(x)
        history.append((x.numpy(), r.numpy(), mean, cov))
        learner.tell(x, r)
        d = learner.diagnostics()
        pooled = history[-3:]
        assert d["pooled_samples"] == 25 * len(pooled) and d["reused_samples"] == 25 * (len(pooled) - 1)
        ess, w_mean, ess_is = _reference_pooled_update(pooled, mean, cov, 2.0)
        assert d["kl_weights"] == pytest.approx(2.0, abs=1e-6)
        assert d["ess"] == pytest.approx(ess, rel=1e-5)
        assert d["ess_is"] == pytest.approx(ess_is, rel=1e-8)
        if t >= 1:
            assert d["ess_is"] > 25  # old samples do carry weight: more than this batch's 25
        if variant == "robust":  # its mean update is the weighted mean of the pooled samples
            assert np.allclose(learner.mean.numpy(), w_mean, rtol=1e-6, atol=1e-10)
    assert len(learner.state_dict()["reuse_buffer"]) == 2


@pytest.mark.parametrize("config", [
    {"variant": "lab", "reuse_updates": 2},
    {"variant": "robust", "reuse_updates": 3, "reuse_weights": "own", "min_ess": 4.0},
    {"variant": "lab", "entropy_floor": "schedule", "epsilon_final": 0.5, "epsilon_updates": 4, "reuse_updates": 1},
])
def test_ereps_remedy_state_round_trips_bit_identically(config):
    _, f = noisy_quadratic(0)
    _, g = noisy_quadratic(0)
    original = algos.make("ereps", torch.zeros(D), 0.02, seed=5, **config)
    run(original, f, updates=3)
    restored = algos.make("ereps", torch.zeros(D), 0.02, seed=5, **config)
    restored.load_state_dict(round_trip(original))
    assert restored.diagnostics() == original.diagnostics()
    for _ in range(3):  # the same returns for both: the noise generator is drawn once per batch
        p_orig, p_rest = original.ask(), restored.ask()
        assert torch.equal(p_orig, p_rest)
        r = f(p_orig)
        original.tell(p_orig, r)
        restored.tell(p_rest, r.clone())
        assert torch.equal(original.mean, restored.mean) and torch.equal(original.covariance, restored.covariance)
        assert original.diagnostics() == restored.diagnostics()
    fresh = algos.make("ereps", torch.zeros(D), 0.02, seed=5, **config)
    state = round_trip(original)
    del state["reuse_buffer"]
    with pytest.raises(ValueError, match="reuse_buffer"):
        fresh.load_state_dict(state)


@pytest.mark.parametrize("schedule", ["linear", "geometric"])
@pytest.mark.parametrize("variant", ["lab", "robust"])
def test_kl_bound_schedule_reaches_epsilon_final(schedule, variant):
    _, f = noisy_quadratic(1)
    learner = algos.make("ereps", torch.zeros(D), 0.02, seed=1, variant=variant, epsilon=2.0,
                         epsilon_final=0.25, epsilon_schedule=schedule, epsilon_updates=5)
    diags = run(learner, f, updates=7)
    eps = [d["epsilon_now"] for d in diags]
    frac = np.minimum(np.arange(7) / 4, 1.0)
    expect = 2.0 + (0.25 - 2.0) * frac if schedule == "linear" else 2.0 * (0.25 / 2.0) ** frac
    assert np.allclose(eps, expect, rtol=1e-12)
    assert eps[4] == pytest.approx(0.25) and eps[5] == eps[6] == pytest.approx(0.25)
    for d in diags:  # the bound is active in both steps
        assert d["kl_weights"] == pytest.approx(d["epsilon_now"], rel=1e-6)
        if variant == "lab" and d["nu"] > 1e-8:
            assert d["kl_m"] == pytest.approx(d["epsilon_now"], rel=1e-6)


def test_remedies_off_add_no_diagnostics_or_state():
    learner = algos.make("ereps", torch.zeros(D), 0.02, seed=0, variant="lab")
    _, f = noisy_quadratic(0)
    d = run(learner, f, updates=1)[0]
    assert not {"epsilon_now", "entropy_floored", "reused_samples", "ess_is"} & set(d)
    assert "reuse_buffer" not in learner.state_dict()
    assert {"kl_weights", "ess", "entropy"} <= set(d)


@pytest.mark.parametrize("key,value,message", [
    ("entropy_floor", "always", r"ErepsConfig.entropy_floor must be one of \['off', 'step', 'schedule'\]"),
    ("entropy_budget", 0.0, r"ErepsConfig.entropy_budget must be > 0.0"),
    ("reuse_updates", -1, r"ErepsConfig.reuse_updates must be an int in \[0, inf\]"),
    ("reuse_weights", "uniform", r"ErepsConfig.reuse_weights must be one of \['mixture', 'own'\]"),
    ("epsilon_final", 0.0, r"ErepsConfig.epsilon_final must be > 0.0"),
    ("epsilon_final", "small", r"ErepsConfig.epsilon_final must be a float or None"),
    ("epsilon_schedule", "cosine", r"ErepsConfig.epsilon_schedule must be one of \['linear', 'geometric'\]"),
    ("epsilon_updates", 0, r"ErepsConfig.epsilon_updates must be an int in \[1, inf\]"),
])
def test_ereps_remedy_config_errors_name_the_field_and_range(key, value, message):
    with pytest.raises(ValueError, match=message):
        algos.make("ereps", np.zeros(3), 0.1, variant="lab", **{key: value})


@pytest.mark.parametrize("key,value", [("entropy_floor", "step"), ("reuse_updates", 2), ("epsilon_final", 0.5)])
def test_thesis_variant_refuses_the_remedies(key, value):
    with pytest.raises(ValueError, match=rf"ErepsConfig.{key} must be .* with variant='thesis'"):
        algos.make("ereps", np.zeros(3), 0.1, variant="thesis", **{key: value})


# --- CMA-ES: noise handling and IPOP restarts ------------------------------------------------------

CMAES_OPTIONS = {
    "noise_handling": {"noise_handling": True},
    # tolfun 3: a returns range below 3 (the noise alone spans about 1.2 of a batch) fires pycma's stop
    # within the budget, so restarts do happen here (1 to 3 by update 8)
    "restarts": {"restarts": 3, "options": {"tolfun": 3.0}},
    "both": {"noise_handling": True, "noise_reevals": 4, "restarts": 2, "incpopsize": 1.5,
             "options": {"tolfun": 3.0}},
}


@pytest.mark.parametrize("option", sorted(CMAES_OPTIONS))
def test_cmaes_option_improves_a_noisy_21d_quadratic(option):
    for seed in (0, 1):
        opt, f = noisy_quadratic(seed)
        learner = algos.make("cmaes", torch.zeros(D), 0.02, seed=seed, popsize=25, **CMAES_OPTIONS[option])
        diags = run(learner, f, updates=12)  # 300 rollouts
        assert learner.popsize == 25  # still 25 rollouts per update
        assert float(((learner.mean - opt) ** 2).sum()) < 0.5 * float((opt ** 2).sum())
        if option != "noise_handling":
            assert diags[-1]["restarts"] >= 1


def test_cmaes_options_off_or_idle_are_the_default_learner():
    """restarts that never fire: the same samples as the default wrapper (m = 1, no re-evaluations)."""
    _, f = noisy_quadratic(0)
    _, g = noisy_quadratic(0)
    plain = algos.make("cmaes", torch.zeros(D), 0.02, seed=0, popsize=12)
    idle = algos.make("cmaes", torch.zeros(D), 0.02, seed=0, popsize=12, restarts=2, options={"tolfun": 1e-300})
    for _ in range(4):
        a, b = plain.ask(), idle.ask()
        assert torch.equal(a, b)
        plain.tell(a, f(a))
        idle.tell(b, g(b))
    assert torch.equal(plain.mean, idle.mean) and idle.diagnostics()["restarts"] == 0
    assert "generation" not in plain.state_dict() and "generation" in idle.state_dict()


def test_cmaes_restart_fires_on_the_stop_criterion_and_grows_the_population():
    opt = torch.full((D,), 0.01, dtype=torch.float64)
    learner = algos.make("cmaes", torch.zeros(D), 0.02, seed=0, popsize=10, restarts=2, incpopsize=2.0,
                         options={"tolfun": 1e-2})  # the returns' range (about 0.01) trips it at once
    seen = []
    for _ in range(12):
        x = learner.ask()
        assert x.shape == (10, D)  # the trainer's rollouts_per_update never changes
        learner.tell(x, -((x - opt) ** 2).sum(1))
        d = learner.diagnostics()
        seen.append((d["restarts"], d["generation_rows"], d["popsize_pycma"], d["restarted"]))
    assert seen[0] == (1.0, 20.0, 20.0, 1.0)  # pycma's tolfun fired after generation 1: popsize 10 -> 20
    assert max(s[0] for s in seen) == 2 and (2.0, 40.0, 40.0, 1.0) in seen  # and again: 20 -> 40
    assert learner.diagnostics()["restarts"] == 2 and learner.generation_rows == 40  # restarts=2: no third
    assert learner.popsize == 10


def test_cmaes_restart_starts_from_the_current_mean_with_sigma0():
    opt = torch.full((D,), 0.01, dtype=torch.float64)
    learner = algos.make("cmaes", torch.zeros(D), 0.02, seed=0, popsize=10, restarts=1, options={"tolfun": 1e-2})
    x = learner.ask()
    es_before = learner.es
    learner.tell(x, -((x - opt) ** 2).sum(1))
    assert learner.es is not es_before and learner.diagnostics()["restarted"] == 1.0
    assert np.allclose(learner.mean.numpy(), es_before.result.xfavorite) and learner.es.sigma == 1.0
    assert np.allclose(learner.covariance.diagonal().numpy(), 0.02**2, rtol=1e-3)  # CMA_stds = sigma0 again


def test_cmaes_noise_handling_re_evaluates_and_raises_sigma_under_noise():
    # pure noise: rank changes between the two evaluations are large, so noiseS > 0 and sigma grows
    learner = algos.make("cmaes", torch.zeros(D), 0.02, seed=0, popsize=20, noise_handling=True)
    gen = torch.Generator().manual_seed(0)
    for _ in range(3):
        x = learner.ask()
        assert torch.equal(x[-3:], x[:3])  # r = int(2 + 20 / 20) = 3 re-evaluations of the first 3
        sigma = learner.es.sigma
        learner.tell(x, torch.randn(20, generator=gen, dtype=torch.float64))
        d = learner.diagnostics()
        assert d["popsize_pycma"] == 17 and d["noise_reevals"] == 3
        if d["noise_s"] > 0:
            assert d["noise_sigma_factor"] == pytest.approx(1 + 2 / (D + 10))
    assert learner.nh.noiseS > 0
    # noise-free: the re-evaluations repeat the first values exactly, noiseS falls below 0
    quiet = algos.make("cmaes", torch.zeros(D), 0.02, seed=0, popsize=20, noise_handling=True)
    for _ in range(3):
        x = quiet.ask()
        quiet.tell(x, -((x - 0.01) ** 2).sum(1))
    assert quiet.nh.noiseS < 0 and quiet.diagnostics()["noise_sigma_factor"] == 1.0


@pytest.mark.parametrize("config", [
    {"noise_handling": True},
    {"restarts": 2, "options": {"tolfun": 1.0}},
    {"noise_handling": True, "restarts": 2, "incpopsize": 3.0, "options": {"tolfun": 1.0}},
])
@pytest.mark.parametrize("name", ["cmaes", "sepcmaes"])  # the same wrapper
def test_cmaes_option_state_round_trips_mid_generation(config, name):
    opt = torch.full((6,), 0.3, dtype=torch.float64)

    def f(x):
        return -((x - opt) ** 2).sum(1) + 0.01 * torch.sin(1e3 * x.sum(1))  # deterministic, rugged

    original = algos.make(name, torch.zeros(6), 0.2, seed=5, popsize=8, **config)
    for _ in range(10):  # to a checkpoint inside a generation (and, with restarts, after one)
        run(original, f, updates=1)
        if (original._plan is not None or "restarts" not in config) and original.diagnostics()["restarts"] >= (
                "restarts" in config):
            break
    assert original.diagnostics()["restarts"] >= ("restarts" in config)
    assert "restarts" not in config or len(round_trip(original)["generation"]["returns"]) >= 1  # mid-generation
    restored = algos.make(name, torch.zeros(6), 0.2, seed=5, popsize=8, **config)
    restored.load_state_dict(round_trip(original))
    assert restored.diagnostics() == original.diagnostics()
    for _ in range(5):
        a, b = original.ask(), restored.ask()
        assert torch.equal(a, b)
        original.tell(a, f(a))
        restored.tell(b, f(b))
        assert torch.equal(original.mean, restored.mean) and original.diagnostics() == restored.diagnostics()


@pytest.mark.parametrize("key,value,message", [
    ("noise_handling", 1, r"CmaesConfig.noise_handling must be True or False"),
    ("noise_reevals", 0, r"CmaesConfig.noise_reevals must be an int in \[1, inf\]"),
    ("restarts", -1, r"CmaesConfig.restarts must be an int in \[0, inf\]"),
    ("incpopsize", 0.5, r"CmaesConfig.incpopsize must be >= 1.0"),
])
def test_cmaes_option_config_errors_name_the_field(key, value, message):
    with pytest.raises(ValueError, match=message):
        algos.make("cmaes", np.zeros(3), 0.1, **{key: value})


def test_cmaes_noise_reevals_must_leave_two_samples():
    with pytest.raises(ValueError, match=r"CmaesConfig.noise_reevals must be <= popsize - 2 = 4"):
        algos.make("cmaes", np.zeros(3), 0.1, popsize=6, noise_handling=True, noise_reevals=5)
