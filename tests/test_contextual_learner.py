"""Contextual REPS (algos.creps): its update against an independent reference, recovery of a known
linear map on a linear-quadratic problem, checkpoints, and the contextual path of the trainer."""

from __future__ import annotations

import dataclasses
import io
import json
import math
from pathlib import Path

import numpy as np
import pytest
import torch
from hydra import compose, initialize_config_dir
from scipy.optimize import minimize
from threadpoolctl import threadpool_limits

import algos
from benchmark import train

CONTEXTUAL_ENV = "env=contextual"  # configs/env/contextual.yaml


@pytest.fixture(autouse=True, scope="module")
def one_thread():
    # as benchmark.trainers runs the learners: L-BFGS-B with BLAS threads, and torch's small algebra
    # on intra-op threads, are many times slower when the cores are contended
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    with threadpool_limits(limits=1, user_api="blas"):
        yield
    torch.set_num_threads(threads)


def lq_problem(d: int, c: int, seed: int):
    """R(phi, theta) = -(theta - b - A phi)^T W (theta - b - A phi): the best theta is the linear map b + A phi."""
    g = torch.Generator().manual_seed(seed)
    a = torch.randn(d, c, generator=g, dtype=torch.float64)
    b = torch.randn(d, generator=g, dtype=torch.float64)
    w = torch.diag(torch.linspace(0.5, 2.0, d, dtype=torch.float64))

    def reward(phi, theta):
        e = theta - b - phi @ a.T
        return -((e @ w) * e).sum(1)

    return a, b, reward, g


# --- the update against a reference -------------------------------------------------------------


def reference_update(phi, theta, returns, mu_old, gain_old, cov_old, cfg):
    """The module docstring's update written out independently: the dual in its plain form (with
    the mean-feature term, unstandardised features) minimised by Nelder-Mead, the regression as an
    augmented least-squares problem."""
    phi, theta, r = phi.numpy(), theta.numpy(), returns.numpy()
    rs = (r - r.mean()) / r.std()
    psi = {"quadratic": np.concatenate([phi, phi**2], axis=1), "linear": phi,
           "none": np.zeros((phi.shape[0], 0))}[cfg.value_features]
    psi_bar = psi.mean(axis=0)

    def g(x):
        eta, v = math.exp(x[0]), x[1:]
        a = rs - psi @ v
        m = a.max()
        return eta * cfg.epsilon + v @ psi_bar + m + eta * math.log(np.mean(np.exp((a - m) / eta)))

    best = None
    for start in (np.zeros(1 + psi.shape[1]), np.r_[1.0, np.zeros(psi.shape[1])]):
        res = minimize(g, start, method="Nelder-Mead", options={"xatol": 1e-12, "fatol": 1e-14, "maxiter": 200000,
                                                                "maxfev": 200000, "adaptive": True})
        best = res if best is None or res.fun < best.fun else best
    eta, v = math.exp(best.x[0]), best.x[1:]
    e = np.exp((rs - psi @ v - (rs - psi @ v).max()) / eta)
    p = e / e.sum()
    n, c = phi.shape
    design = np.concatenate([np.ones((n, 1)), phi], axis=1)
    rows = np.sqrt(p)[:, None] * design
    target = np.sqrt(p)[:, None] * theta
    lam = math.sqrt(cfg.ridge)
    prior_rows = np.concatenate([np.zeros((c, 1)), lam * np.eye(c)], axis=1)
    prior_target = lam * gain_old.numpy().T
    if cfg.mean_map == "joint":
        coef = np.linalg.lstsq(np.vstack([rows, prior_rows]), np.vstack([target, prior_target]), rcond=None)[0]
        mu, gain = coef[0], coef[1:].T
    else:  # mu at K_old, then K at that mu: the same augmented least squares with mu held
        k_old = gain_old.numpy()
        mu = p @ (theta - phi @ k_old.T)
        rows = np.sqrt(p)[:, None] * phi
        target = np.sqrt(p)[:, None] * (theta - mu)
        gain = np.linalg.lstsq(np.vstack([rows, lam * np.eye(c)]), np.vstack([target, lam * k_old.T]), rcond=None)[0].T
    resid = theta - mu - phi @ gain.T
    cov_fit = (resid.T * p) @ resid / (1 - (p**2).sum())
    cov = (1 - cfg.shrinkage) * cov_fit + cfg.shrinkage * cov_old.numpy()
    return p, mu, gain, cov


@pytest.mark.parametrize("features, mean_map", [("linear", "joint"), ("quadratic", "joint"), ("none", "joint"),
                                                ("linear", "mean_first"), ("none", "mean_first")])
def test_update_matches_the_reference_and_meets_the_duals_conditions(features, mean_map):
    d, c, n = 3, 2, 30
    _, _, reward, g = lq_problem(d, c, 0)
    learner = algos.make("creps", torch.zeros(d), 0.5, popsize=n, seed=3, epsilon=0.7, ridge=0.5, eig_floor=0.0,
                         value_features=features, mean_map=mean_map)
    for _ in range(2):  # a few updates first, so that K, mu and Sigma are not the initial ones
        phi = torch.randn(n, c, generator=g, dtype=torch.float64)
        theta = learner.ask_contexts(phi)
        learner.tell_contexts(phi, theta, reward(phi, theta))
    phi = torch.randn(n, c, generator=g, dtype=torch.float64)
    theta = learner.ask_contexts(phi)
    returns = reward(phi, theta) + 0.1 * torch.randn(n, generator=g, dtype=torch.float64)
    old = (learner.mean, learner.gain, learner.covariance)
    learner.tell_contexts(phi, theta, returns)
    p, mu, gain, cov = reference_update(phi, theta, returns, *old, learner.config)
    diag = learner.diagnostics()
    assert diag["kl_weights"] == pytest.approx(0.7, abs=1e-6)  # the KL bound is active at the optimum
    assert diag["feature_mismatch"] < 1e-6  # the reweighted context features match the sampled ones
    assert diag["ess"] == pytest.approx(1 / (p**2).sum(), rel=1e-5)
    np.testing.assert_allclose(learner.mean.numpy(), mu, rtol=1e-5, atol=1e-7)
    np.testing.assert_allclose(learner.gain.numpy(), gain, rtol=1e-5, atol=1e-7)
    np.testing.assert_allclose(learner.covariance.numpy(), cov, rtol=1e-5, atol=1e-9)


# --- recovery of a known linear map --------------------------------------------------------------


@pytest.mark.parametrize("seed, variant", [(0, {}), (1, {}), (0, {"value_features": "none", "mean_map": "mean_first"})])
def test_recovers_a_known_linear_map(seed, variant):
    d, c, n = 4, 2, 40
    a, b, reward, g = lq_problem(d, c, seed)
    learner = algos.make("creps", torch.zeros(d), 1.0, popsize=n, seed=seed, **variant)
    plain = algos.make("creps", torch.zeros(d), 1.0, popsize=n, seed=seed)  # no contexts: phi = 0
    for _ in range(60):
        phi = torch.randn(n, c, generator=g, dtype=torch.float64)
        theta = learner.ask_contexts(phi)
        learner.tell_contexts(phi, theta, reward(phi, theta))
        theta0 = plain.ask()
        plain.tell(theta0, reward(phi, theta0))  # the same contexts drive the returns, unseen
    # measured over seeds 0-3: relative gain error 0.26 % - 0.35 %, mean error 0.002 - 0.008 (no
    # baseline, mean first: 0.19 % - 0.34 %, 0.002 - 0.009)
    assert float((learner.gain - a).norm() / a.norm()) < 0.02
    assert float((learner.mean - b).norm()) < 0.02
    test_phi = torch.randn(500, c, generator=g, dtype=torch.float64)
    regret = -reward(test_phi, learner.policy(test_phi)).mean()
    regret_plain = -reward(test_phi, plain.mean.expand(500, d)).mean()
    assert regret < 0.01 * regret_plain  # a fixed theta cannot answer the context


def test_a_rare_good_rollout_moves_the_mean_as_ereps_does_only_without_baseline_and_mean_first():
    """One return of 8 s among 24 of 2 +- 0.2 s, 7 standard-normal contexts, the good sample's theta
    1 away from the others': the fraction of that deviation the mean takes in one update (median of
    50 draws). eREPS's weighted mean takes about half; the linear baseline lowers the good sample's
    weight and the joint fit gives part of its deviation to K, each to about 0.3; with neither the
    mean takes eREPS's step (the algos.creps docstring's figures are these draws, 200 of them)."""
    from algos.creps import dual_weights, mean_map_fit, solve_dual

    rng = np.random.default_rng(1)
    moved: dict[tuple[str, str], list[float]] = {}
    for _ in range(50):
        r = 2 + 0.2 * rng.standard_normal(25)
        r[0] = 8.0
        phi = rng.standard_normal((25, 7))
        theta = 0.1 * rng.standard_normal((25, 3))
        theta[0] += 1.0
        rs = (r - r.mean()) / r.std()
        for features in ("linear", "none"):
            psi = phi if features == "linear" else np.zeros((25, 0))
            eta, v = solve_dual(rs, psi, 1.0, 1e-8)
            p = torch.as_tensor(dual_weights(rs, psi, eta, v))
            for mode in ("joint", "mean_first"):
                mu, _ = mean_map_fit(torch.as_tensor(phi), torch.as_tensor(theta), p, torch.zeros(3, dtype=torch.float64),
                                     torch.zeros(3, 7, dtype=torch.float64), 1.0, mode)
                moved.setdefault((features, mode), []).append(float(mu.mean()))
    med = {k: float(np.median(v)) for k, v in moved.items()}
    assert 0.45 < med[("none", "mean_first")] < 0.6, med
    assert max(med[("linear", "joint")], med[("none", "joint")], med[("linear", "mean_first")]) < 0.36, med


@pytest.mark.parametrize("variant", [{}, {"value_features": "none", "mean_map": "mean_first"}])
def test_context_columns_answer_those_columns_as_a_learner_that_sees_only_them(variant):
    """A learner told to answer columns [1, 3] of 5-column contexts updates exactly as one that is
    given only those two columns, and the other columns of its K stay 0."""
    d, n = 4, 20
    g = torch.Generator().manual_seed(3)
    cols = [1, 3]
    some = algos.make("creps", torch.zeros(d), 1.0, popsize=n, seed=5, context_columns=cols, **variant)
    only = algos.make("creps", torch.zeros(d), 1.0, popsize=n, seed=5, **variant)
    target = torch.randn(d, 5, generator=g, dtype=torch.float64)
    for _ in range(8):
        phi = torch.randn(n, 5, generator=g, dtype=torch.float64)
        theta_some = some.ask_contexts(phi)
        theta_only = only.ask_contexts(phi[:, cols])
        assert torch.allclose(theta_some, theta_only, rtol=0, atol=1e-12)
        returns = -((theta_some - phi @ target.T) ** 2).sum(1)
        some.tell_contexts(phi, theta_some, returns)
        only.tell_contexts(phi[:, cols], theta_only, returns)
    assert torch.allclose(some.mean, only.mean, rtol=0, atol=1e-10)
    assert torch.allclose(some.gain[:, cols], only.gain, rtol=0, atol=1e-10)
    assert float(only.gain.norm()) > 0.1  # it did learn gains
    assert torch.equal(some.gain[:, [0, 2, 4]], torch.zeros(d, 3, dtype=torch.float64))
    assert torch.allclose(some.covariance, only.covariance, rtol=0, atol=1e-10)


def test_context_columns_recover_the_map_of_the_one_column_that_matters():
    """The linear-quadratic problem with 7 context columns of which only column 4 moves the best
    theta: answering column 4 alone recovers its map, the 6 others are ignored."""
    d, c, n = 4, 7, 25
    g = torch.Generator().manual_seed(0)
    a = torch.zeros(d, c, dtype=torch.float64)
    a[:, 4] = torch.randn(d, generator=g, dtype=torch.float64)
    b = torch.randn(d, generator=g, dtype=torch.float64)

    def reward(phi, theta):
        e = theta - b - phi @ a.T
        return -(e * e).sum(1)

    learner = algos.make("creps", torch.zeros(d), 1.0, popsize=n, seed=0, context_columns=[4],
                         value_features="none", mean_map="mean_first")
    for _ in range(60):
        phi = torch.randn(n, c, generator=g, dtype=torch.float64)
        theta = learner.ask_contexts(phi)
        learner.tell_contexts(phi, theta, reward(phi, theta))
    assert float((learner.gain - a).norm() / a.norm()) < 0.05
    assert float((learner.mean - b).norm()) < 0.05


@pytest.mark.parametrize("value", [[], [-1], [2, 2], [1.5], [True], "4", 3])
def test_context_columns_refuse_what_is_not_a_set_of_columns(value):
    with pytest.raises(algos.ConfigError, match=r"CrepsConfig.context_columns must be None or a non-empty list of distinct ints >= 0 \(got "):
        algos.make("creps", torch.zeros(3), 0.1, context_columns=value)


def test_context_columns_must_index_the_contexts():
    learner = algos.make("creps", torch.zeros(3), 0.1, popsize=4, context_columns=[0, 7])
    with pytest.raises(algos.ConfigError, match=r"context_columns must index the contexts' 7 columns, i.e. lie in \[0, 6\] \(got \[0, 7\]\)"):
        learner.ask_contexts(torch.zeros(4, 7))


def test_context_checks_name_the_argument():
    learner = algos.make("creps", torch.zeros(3), 0.1, popsize=4)
    learner.ask_contexts(torch.zeros(4, 2))
    with pytest.raises(ValueError, match=r"contexts must have c = 2 columns, as before \(got 3\)"):
        learner.ask_contexts(torch.zeros(4, 3))
    with pytest.raises(ValueError, match=r"contexts must have shape \[N, c\]"):
        learner.policy(torch.zeros(4))
    with pytest.raises(ValueError, match="contexts must be finite"):
        learner.policy(torch.full((1, 2), math.nan))
    with pytest.raises(ValueError, match=r"contexts must have one row per params row \(4\), got 3"):
        learner.tell_contexts(torch.zeros(3, 2), torch.zeros(4, 3), torch.zeros(4))
    with pytest.raises(algos.ConfigError, match=r"CrepsConfig.value_features must be one of \['linear', 'quadratic', 'none'\]"):
        algos.make("creps", torch.zeros(3), 0.1, value_features="cubic")
    with pytest.raises(algos.ConfigError, match=r"CrepsConfig.ridge must be >= 0.0"):
        algos.make("creps", torch.zeros(3), 0.1, ridge=-1.0)


def test_equal_returns_keep_the_distribution():
    learner = algos.make("creps", torch.zeros(3), 0.1, popsize=5)
    phi = torch.randn(5, 2, dtype=torch.float64)
    before = (learner.mean, learner.covariance)
    learner.tell_contexts(phi, learner.ask_contexts(phi), torch.full((5,), 10.0))
    assert torch.equal(learner.mean, before[0]) and torch.equal(learner.covariance, before[1])
    assert learner.diagnostics()["tie"] == 1.0 and learner.num_updates == 1


@pytest.mark.parametrize("kw, problem_seed, before, after, window", [
    ({}, 4, 3, 3, 0),
    ({"value_features": "none", "mean_map": "mean_first", "gain_window": 3}, 6, 4, 4, 3),  # the batches kept
], ids=["default", "gain_window"])
def test_contextual_checkpoint_resumes_bit_for_bit(kw, problem_seed, before, after, window):
    d, c, n = 3, 2, 8
    _, _, reward, g = lq_problem(d, c, problem_seed)
    original = algos.make("creps", torch.zeros(d), 0.3, popsize=n, seed=2, **kw)
    phis = [torch.randn(n, c, generator=g, dtype=torch.float64) for _ in range(before + after)]
    for phi in phis[:before]:
        th = original.ask_contexts(phi)
        original.tell_contexts(phi, th, reward(phi, th))
    buffer = io.BytesIO()
    torch.save(original.state_dict(), buffer)
    buffer.seek(0)
    restored = algos.make("creps", torch.zeros(d), 0.3, popsize=n, seed=2, **kw)
    restored.load_state_dict(torch.load(buffer, weights_only=True))
    assert restored.context_dim == c and len(restored._window) == window
    for phi in phis[before:]:
        a, b = original.ask_contexts(phi), restored.ask_contexts(phi)
        assert torch.equal(a, b)
        original.tell_contexts(phi, a, reward(phi, a))
        restored.tell_contexts(phi, b, reward(phi, b))
        assert torch.equal(original.gain, restored.gain) and torch.equal(original.covariance, restored.covariance)
    assert original.diagnostics() == restored.diagnostics()


# --- the trainer's contextual path -----------------------------------------------------------------

TINY = ["rollouts_per_update=6", "eval_rollouts=3", "env.time_limit=2.0", "env.num_threads=1", "progress=false"]


def config(*overrides: str):
    with initialize_config_dir(config_dir=train.CONFIG_DIR, version_base="1.3"):
        return compose("train", overrides=list(overrides))


def lines(path: Path) -> list[dict]:
    return [{k: v for k, v in json.loads(x).items() if k != "wall_time"} for x in path.read_text().splitlines()]


def test_training_on_the_contextual_env_feeds_the_measured_release_and_resumes(tmp_path):
    from envs.contextual import ContextNoiseConfig, JugglingContextualEpisodicEnv

    args = ["algo=creps", "seed=4", CONTEXTUAL_ENV, *TINY]
    full = train.run_training(config(*args, "updates=3"), tmp_path / "full")
    records = lines(tmp_path / "full" / "rollouts.jsonl")
    env = JugglingContextualEpisodicEnv(1, time_limit=2.0, num_threads=1)
    try:
        for r in records[:4]:
            assert r["context"] == env.contexts([r["seed"]])[0].tolist()
        nominal, scale = env.context_nominal.tolist(), env.context_scale.tolist()
    finally:
        env.close()
    m = full["learner_metrics"]
    assert m["context_nominal"] == nominal and m["context_scale"] == scale
    assert m["context_noise"] == dataclasses.asdict(ContextNoiseConfig()) and m["out_of_bounds"] == "clip"
    assert len(m["context_gain"]) == 21 and len(m["context_gain"][0]) == 7
    assert any(abs(x) > 0 for row in m["context_gain"] for x in row)  # the gain moved from 0
    # two updates, then resumed to three: the same run
    train.run_training(config(*args, "updates=2"), tmp_path / "cut")
    resumed = train.run_training(config(*args, "updates=3", "resume=true"), tmp_path / "cut")
    assert resumed == full
    assert lines(tmp_path / "cut" / "rollouts.jsonl") == records


def test_an_ordinary_learner_on_the_contextual_env_runs_the_plain_task(tmp_path):
    args = ["algo=cmaes", "seed=1", "updates=2", *TINY]
    plain = train.run_training(config(*args), tmp_path / "plain")
    ctx = train.run_training(config(*args, CONTEXTUAL_ENV), tmp_path / "ctx")
    assert lines(tmp_path / "plain" / "rollouts.jsonl") == lines(tmp_path / "ctx" / "rollouts.jsonl")
    assert ctx == plain


def test_env_contextual_takes_its_context_noise_and_the_run_records_it(tmp_path):
    """env.context_noise.<field> reaches the env: the contexts the learner saw, the spread that
    standardised them and the summary's record are those of that measurement noise."""
    from envs.contextual import JugglingContextualEpisodicEnv

    noise = {"release_pos_std": 0.002, "release_vel_std": 0.01, "release_time_std": 0.0}
    cfg = config("algo=creps", "seed=1", "updates=1", CONTEXTUAL_ENV, *TINY,
                 *[f"env.context_noise.{k}={v}" for k, v in noise.items()])
    assert cfg.env.context_noise == noise
    summary = train.run_training(cfg, tmp_path / "run")
    env = JugglingContextualEpisodicEnv(1, time_limit=2.0, num_threads=1, context_noise=noise)
    try:
        records = lines(tmp_path / "run" / "rollouts.jsonl")
        assert [r["context"] for r in records] == env.contexts([r["seed"] for r in records]).tolist()
        assert summary["learner_metrics"]["context_scale"] == env.context_scale.tolist()
    finally:
        env.close()
    assert summary["learner_metrics"]["context_noise"] == noise


def test_learner_cost_times_a_contextual_learner_with_contexts(tmp_path):
    """benchmark.analysis.learner_cost asks and tells creps with synthetic contexts of the
    contextual env's width, and says so in its row."""
    from benchmark.analysis import learner_cost
    from envs.contextual import CONTEXT_DIM

    assert learner_cost.CONTEXT_DIM == CONTEXT_DIM
    out = tmp_path / "cost.json"
    result = learner_cost.main(["--algos", "creps", "ereps", "--updates", "3", "--popsize", "8", "--no-simulator",
                                "--out", str(out)])
    rows = {r["algo"]: r for r in json.loads(out.read_text())["learners"]}
    assert rows["creps"]["contexts"] == CONTEXT_DIM and "contexts" not in rows["ereps"]
    assert len(rows["creps"]["ask_seconds"]) == len(rows["creps"]["tell_seconds"]) == 3
    assert all(t > 0 for t in rows["creps"]["tell_seconds"])
    assert result["learners"][0]["algo"] == "creps"


def test_learner_cost_takes_a_config_with_a_list():
    """--algos name:key=value,... splits at commas outside brackets, so a list value is one key."""
    from benchmark.analysis.learner_cost import parse_spec

    assert parse_spec("creps:value_features=none,context_columns=[3,4,5],ridge=25") == \
        ("creps", {"value_features": "none", "context_columns": [3, 4, 5], "ridge": 25})
    assert parse_spec("turbo:acquisition=ei") == ("turbo", {"acquisition": "ei"})


# --- the gain fitted to a window of batches (gain_window) -------------------------------------------


def test_a_windowed_gain_is_the_pooled_ridge_regression_of_its_batches():
    """gain_window = 3: after 5 updates, K is the ridge regression (toward the K before the update)
    of theta - mu_b on phi over the last 3 batches, each sample weighted by its own batch's dual
    weights, written out here as one augmented least-squares problem; a window of 1 is mean_first's
    per-batch fit."""
    from algos.creps import dual_weights, solve_dual

    d, c, n, ridge = 3, 2, 10, 4.0
    _, _, reward, g = lq_problem(d, c, 5)
    learner = algos.make("creps", torch.zeros(d), 0.5, popsize=n, seed=1, value_features="none",
                         mean_map="mean_first", ridge=ridge, gain_window=3)
    kept = []
    for _ in range(5):
        phi = torch.randn(n, c, generator=g, dtype=torch.float64)
        theta = learner.ask_contexts(phi)
        r = reward(phi, theta)
        gain_before = learner.gain
        learner.tell_contexts(phi, theta, r)
        rs = ((r - r.mean()) / r.std()).numpy()
        psi = np.zeros((n, 0))
        eta, v = solve_dual(rs, psi, 1.0, 1e-8)
        kept.append((phi.numpy(), theta.numpy() - learner.mean.numpy()[None], dual_weights(rs, psi, eta, v)))
    rows = [np.sqrt(p)[:, None] * ph for ph, _, p in kept[-3:]] + [math.sqrt(ridge) * np.eye(c)]
    targets = [np.sqrt(p)[:, None] * t for _, t, p in kept[-3:]] + [math.sqrt(ridge) * gain_before.numpy().T]
    want = np.linalg.lstsq(np.concatenate(rows), np.concatenate(targets), rcond=None)[0].T
    assert np.allclose(learner.gain.numpy(), want, rtol=0, atol=1e-10)
    assert len(learner._window) == 3

    one = algos.make("creps", torch.zeros(d), 0.5, popsize=n, seed=1, value_features="none", mean_map="mean_first",
                     ridge=ridge)
    wide = algos.make("creps", torch.zeros(d), 0.5, popsize=n, seed=1, value_features="none", mean_map="mean_first",
                      ridge=ridge, gain_window=50)
    phi = torch.randn(n, c, generator=g, dtype=torch.float64)
    for lr in (one, wide):
        th = lr.ask_contexts(phi)
        lr.tell_contexts(phi, th, reward(phi, th))
    assert torch.allclose(one.gain, wide.gain, rtol=0, atol=1e-12) and torch.equal(one.mean, wide.mean)


def test_a_window_of_batches_learns_a_strongly_pulled_gain_faster():
    """The linear-quadratic problem at ridge 25 (K_old weighs 25 batches' worth): fitted to one
    batch, K has recovered little of the map after 60 updates; fitted to the last 20, far more."""
    err = {}
    for window in (1, 20):
        a, _, reward, g = lq_problem(4, 3, 0)
        learner = algos.make("creps", torch.zeros(4), 1.0, popsize=25, seed=0, value_features="none",
                             mean_map="mean_first", ridge=25.0, gain_window=window)
        for _ in range(60):
            phi = torch.randn(25, 3, generator=g, dtype=torch.float64)
            theta = learner.ask_contexts(phi)
            learner.tell_contexts(phi, theta, reward(phi, theta))
        err[window] = float((learner.gain - a).norm() / a.norm())
    assert err[1] > 0.7 and err[20] < 0.35, err


@pytest.mark.parametrize("kw, message", [
    ({"gain_window": 0}, r"CrepsConfig.gain_window must be an int in \[1, 1000\]"),
    ({"gain_window": 2.5}, r"CrepsConfig.gain_window must be an int \(got 2.5\)"),
    ({"gain_window": 2}, r"CrepsConfig.gain_window > 1 needs mean_map = 'mean_first' \(got gain_window = 2, mean_map = 'joint'\)"),
])
def test_gain_window_refuses_what_it_cannot_do(kw, message):
    with pytest.raises(algos.ConfigError, match=message):
        algos.make("creps", torch.zeros(3), 0.1, **kw)
