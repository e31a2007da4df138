"""The TuRBO-1 learner (algos/turbo.py, BoTorch): it learns, its config checks, its trust region,
its checkpoint, and a killed training run that resumes to the same rollouts.jsonl."""

from __future__ import annotations

import io
import json
import os
import subprocess
import sys
from pathlib import Path

import pytest
import torch

import algos
import crash
from algos.turbo import Turbo, TurboConfig

REPO = Path(__file__).resolve().parents[1]
D = 21


def target(seed: int) -> torch.Tensor:
    g = torch.Generator().manual_seed(1000 + seed)
    x = torch.randn(D, generator=g, dtype=torch.float64)
    return x / x.norm()


def noisy_quadratic(x_star: torch.Tensor, seed: int):
    gen = torch.Generator().manual_seed(seed)
    return lambda p: -((p - x_star) ** 2).sum(1) + 0.05 * torch.randn(p.shape[0], generator=gen, dtype=torch.float64)


def run(learner, fitness, updates: int) -> None:
    for _ in range(updates):
        params = learner.ask()
        learner.tell(params, fitness(params))


@pytest.mark.parametrize("seed", [1, 2, 3])
def test_the_mean_improves_on_a_noisy_21d_quadratic(seed):
    # 8 updates of 10 from 1.0 away (10 sigma0; the juggling optimum is ~6 sigma0 from x0); over
    # seeds 0-5 the mean ended 0.69-0.93 away (seeds 1, 2, 3: 0.79, 0.69, 0.84); fitting the
    # hyperparameters at every tell (refit_every=1, mll=gpytorch)
    # 0.57-0.81 (0.81, 0.57, 0.77), but for seed 0, whose mean stayed at x0 (1.00): x0's one
    # lucky return kept the best posterior mean for 8 updates
    x_star = target(seed)
    learner = algos.make("turbo", torch.zeros(D), 0.1, popsize=10, seed=seed)
    run(learner, noisy_quadratic(x_star, seed), updates=8)
    assert (learner.mean - x_star).norm() < 0.9
    # the mean is a told point (the incumbent), the trust region's centre
    assert learner.diagnostics()["n_train"] == 80
    assert torch.equal(learner.mean, learner._X[learner._centre_index])


@pytest.mark.parametrize("key,value,message", [
    ("popsize", 0, r"TurboConfig.popsize must be an int in \[1, inf\]"),
    ("box_sigmas", 0.0, r"TurboConfig.box_sigmas must be > 0.0"),
    ("length_init", 2.0, r"TurboConfig.length_init must be >= 0.0078125 and <= 1.6"),
    ("length_min", -1.0, r"TurboConfig.length_min must be > 0.0"),
    ("success_tolerance", 0, r"TurboConfig.success_tolerance must be an int in \[1, inf\]"),
    ("success_margin", -0.1, r"TurboConfig.success_margin must be >= 0.0"),
    ("failure_tolerance", 0, r"TurboConfig.failure_tolerance must be an int or None|TurboConfig.failure_tolerance must be an int in \[1, inf\]"),
    ("acquisition", "ucb", r"TurboConfig.acquisition must be one of \['ts', 'ei'\]"),
    ("n_candidates", 10, r"TurboConfig.n_candidates must be an int in \[25, inf\]"),
    ("lengthscale_init", 5.0, r"TurboConfig.lengthscale_init must be >= 0.005 and <= 4.0"),
    ("max_train", 1, r"TurboConfig.max_train must be an int in \[2, inf\]"),
    ("fit_maxiter", 0.5, r"TurboConfig.fit_maxiter must be an int"),
    ("refit_every", 0, r"TurboConfig.refit_every must be an int in \[1, inf\]"),
    ("mll", "exact", r"TurboConfig.mll must be one of \['direct', 'gpytorch'\]"),
    ("ei_raw_samples", 1, r"TurboConfig.ei_raw_samples must be an int in \[2, inf\]"),
    ("ei_maxiter", 0, r"TurboConfig.ei_maxiter must be an int in \[1, inf\]"),
    ("seed", -1, r"TurboConfig.seed must be an int in \[0, inf\]"),
])
def test_config_errors_name_the_field_and_its_range(key, value, message):
    with pytest.raises(algos.ConfigError, match=message):
        algos.make("turbo", torch.zeros(3), 0.1, **{key: value})


def test_the_direct_likelihood_equals_gpytorchs_in_value_and_gradient():
    from botorch.optim.closures import get_loss_closure_with_grads
    from botorch.optim.utils import get_parameters
    from gpytorch.mlls import ExactMarginalLogLikelihood

    from algos.turbo import _direct_mll_closure

    learner = algos.make("turbo", torch.zeros(D), 0.1, popsize=10, seed=0)
    run(learner, noisy_quadratic(target(0), 0), updates=3)
    model, _, _ = learner._model(learner._train_indices())
    model.load_state_dict(learner._hypers)  # fitted hyperparameters, not the initial ones
    with torch.no_grad():  # and off a fit's optimum, so that the gradients are not ~0
        model.covar_module.base_kernel.raw_lengthscale.add_(0.3 * torch.randn(D, generator=torch.Generator().manual_seed(0),
                                                                             dtype=torch.float64))
        model.likelihood.noise_covar.raw_noise.add_(0.5)
    mll = ExactMarginalLogLikelihood(model.likelihood, model).train()
    reference = get_loss_closure_with_grads(mll, get_parameters(mll, requires_grad=True))
    value, grads = reference()
    value, grads = float(value.detach()), [g.clone() for g in grads]
    direct_value, direct_grads = _direct_mll_closure(mll)()
    assert abs(float(direct_value.detach()) - value) < 1e-12 * max(1.0, abs(value))
    for g, h in zip(grads, direct_grads):
        assert torch.allclose(h, g, rtol=1e-9, atol=1e-12)
        assert g.abs().max() > 1e-6


def test_refit_every_fits_the_hyperparameters_every_kth_tell_and_conditions_between():
    learner = algos.make("turbo", torch.zeros(D), 0.1, popsize=10, seed=0, refit_every=3)
    f = noisy_quadratic(target(0), 0)
    refits, hypers = [], []
    for _ in range(7):
        params = learner.ask()
        learner.tell(params, f(params))
        refits.append(learner.diagnostics()["refit"])
        hypers.append(learner._hypers["covar_module.base_kernel.raw_lengthscale"].clone())
    assert refits == [1.0, 0.0, 0.0, 1.0, 0.0, 0.0, 1.0]  # a region's first tell, then every 3rd
    assert torch.equal(hypers[1], hypers[0]) and torch.equal(hypers[2], hypers[0])
    assert not torch.equal(hypers[3], hypers[2])
    assert learner.diagnostics()["n_train"] == 70  # conditioned on all the data all the same


def test_length_max_below_length_min_is_refused():
    with pytest.raises(algos.ConfigError, match="TurboConfig.length_init must be >= 0.5 and <= 0.1"):
        TurboConfig(length_min=0.5, length_max=0.1, length_init=0.3)


def test_the_trust_region_doubles_halves_and_restarts():
    learner = algos.make("turbo", torch.zeros(D), 0.1, popsize=25, seed=0, success_tolerance=2,
                         failure_tolerance=2)
    assert learner.failure_tolerance == 2
    learner._update_region(True)
    assert learner._length == 0.1
    learner._update_region(True)
    assert learner._length == 0.2 and learner._successes == 0  # doubled after 2 successes
    learner._update_region(False)
    learner._update_region(True)  # a success resets the failures
    learner._update_region(False)
    assert learner._length == 0.2
    learner._update_region(False)
    assert learner._length == 0.1 and learner._failures == 0  # halved after 2 failures in a row
    for _ in range(20):
        learner._update_region(True)
    assert learner._length == 1.6  # at most length_max
    # TuRBO's failure tolerance ceil(max(4, d) / q) when none is given
    assert algos.make("turbo", torch.zeros(D), 0.1, popsize=10).failure_tolerance == 3


def test_flat_returns_shrink_the_region_until_it_restarts_around_the_incumbent():
    learner = algos.make("turbo", torch.zeros(D), 0.1, popsize=25, seed=0)  # failure tolerance 1
    lengths = []
    for _ in range(5):
        params = learner.ask()
        learner.tell(params, torch.zeros(25))  # all equal: never a success
        lengths.append(learner.trust_region["length"])
    # the initial design does not count; then 0.05, 0.025, 0.0125, 0.00625 < length_min: restart
    assert lengths == [0.1, 0.05, 0.025, 0.0125, 0.1]
    assert learner.trust_region["restarts"] == 1 and learner.trust_region["points"] == 0
    assert learner.diagnostics()["restarted"] == 1.0
    centre = learner.mean
    design = learner.ask()  # a fresh Sobol design whose first row is the incumbent
    assert torch.allclose(design[0], centre, rtol=0, atol=1e-15)
    box = 0.1 * (2 * 6.0 * 0.1) / 2 + 1e-12  # half the side: length_init * box width / 2
    assert ((design - centre).abs() <= box).all()


def test_same_seed_same_run_other_seed_other_run_and_the_global_rng_is_untouched():
    def asks(seed):
        learner = algos.make("turbo", torch.zeros(D), 0.1, popsize=10, seed=seed)
        f = noisy_quadratic(target(0), 0)
        out = []
        for _ in range(3):
            out.append(learner.ask())
            learner.tell(out[-1], f(out[-1]))
        return torch.stack(out), learner.mean

    torch.manual_seed(123)
    before = torch.get_rng_state()
    a, mean_a = asks(0)
    assert torch.equal(torch.get_rng_state(), before)
    b, mean_b = asks(0)
    assert torch.equal(a, b) and torch.equal(mean_a, mean_b)
    c, _ = asks(1)
    assert not torch.equal(a, c)


@pytest.mark.parametrize("acquisition", ["ts", "ei"])
def test_a_checkpoint_round_trip_gives_the_identical_next_ask(acquisition):
    kw = {"popsize": 6, "seed": 5, "acquisition": acquisition, "n_candidates": 100, "max_train": 12,
          "ei_raw_samples": 16, "ei_maxiter": 5}  # ei: few optimiser iterations, to keep the test fast
    f = noisy_quadratic(target(1), 1)
    original = algos.make("turbo", torch.zeros(D), 0.1, **kw)
    run(original, f, updates=3)  # 18 points: the training set is capped at 12
    assert original.diagnostics()["n_train"] == 12
    buffer = io.BytesIO()
    torch.save(original.state_dict(), buffer)  # a checkpoint file, loadable without unpickling code
    buffer.seek(0)
    restored = algos.make("turbo", torch.zeros(D), 0.1, **kw)
    restored.load_state_dict(torch.load(buffer, weights_only=True))
    assert torch.equal(restored.mean, original.mean) and restored.diagnostics() == original.diagnostics()
    for _ in range(2):
        p_orig, p_rest = original.ask(), restored.ask()
        assert torch.equal(p_orig, p_rest)
        r = f(p_orig)
        original.tell(p_orig, r)
        restored.tell(p_rest, r)
        assert torch.equal(original.mean, restored.mean)
        assert original.diagnostics() == restored.diagnostics()
        assert original.trust_region == restored.trust_region
    with pytest.raises(ValueError, match="config"):
        algos.make("turbo", torch.zeros(D), 0.1, **{**kw, "seed": 6}).load_state_dict(original.state_dict())


def test_the_learner_imports_neither_envs_nor_benchmark():
    # algos.ppo is step-based and uses TorchRL, which imports mujoco: stubbed out, as in test_algos
    code = ("import sys, types; sys.modules['algos.ppo'] = types.ModuleType('algos.ppo'); "
            "import torch, algos; assert 'botorch' not in sys.modules, 'import algos imported botorch'; "
            "l = algos.make('turbo', torch.zeros(4), 0.1, popsize=4, n_candidates=8); "
            "p = l.ask(); l.tell(p, -(p**2).sum(1)); l.ask(); "
            "bad = [m for m in ('mujoco', 'envs', 'benchmark', 'dm_control') if m in sys.modules]; "
            "assert not bad, bad; assert 'botorch' in sys.modules")
    subprocess.run([sys.executable, "-c", code], check=True, cwd=REPO)


# --- a killed training run resumes to the identical rollouts.jsonl ------------------------------


def _lines(path: Path) -> list[dict]:
    return [{k: v for k, v in json.loads(x).items() if k != "wall_time"} for x in path.read_text().splitlines()]


def _cli(*args: str, env: dict | None = None, check: bool = True) -> subprocess.CompletedProcess:
    proc = subprocess.run([sys.executable, "-m", "benchmark.train", *args], cwd=REPO, capture_output=True,
                          text=True, env={**os.environ, **(env or {})}, timeout=300)
    if check and proc.returncode != 0:
        raise AssertionError(f"exit {proc.returncode}\n{proc.stdout}\n{proc.stderr}")
    return proc


def _train_in_process(args: list[str], run_dir: Path) -> None:
    from hydra import compose, initialize_config_dir

    from benchmark import train

    with initialize_config_dir(config_dir=train.CONFIG_DIR, version_base="1.3"):
        cfg = compose("train", overrides=list(args))
    run_dir.mkdir(parents=True)
    train.run_training(cfg, run_dir)


def test_a_killed_run_resumes_to_identical_rollouts(tmp_path):
    # 3 updates of 6 rollouts cut at 1 s, 2 evaluations each; killed in update 2 after its
    # rollouts were logged (before its checkpoint), so the resumed run redoes update 2 from the
    # checkpoint of update 1: a GP rebuilt from the checkpoint asks, and update 3 follows.
    # (Killed right after a checkpoint is tests/test_train.py's other case, the same code path.)
    args = ["algo=turbo", "seed=1", "rollouts_per_update=6", "updates=3", "eval_rollouts=2",
            "env.time_limit=1.0", "env.num_threads=1", "algo.n_candidates=50", "progress=false"]
    full, cut = tmp_path / "full", tmp_path / "cut"
    _train_in_process(args, full)  # the uninterrupted run, in this process (one launch fewer)
    killed = _cli(*args, f"hydra.run.dir={cut}", env=crash.killed(crash.IN_UPDATE, 2), check=False)
    assert killed.returncode == 75, killed.stderr
    assert not (cut / "summary.json").exists() and len(_lines(cut / "rollouts.jsonl")) == 12
    _cli(*args, f"hydra.run.dir={cut}", "resume=true")
    assert _lines(cut / "rollouts.jsonl") == _lines(full / "rollouts.jsonl")
    assert (cut / "summary.json").read_bytes() == (full / "summary.json").read_bytes()
    assert json.loads((cut / "timing.json").read_text())["resumed_from_update"] == 1
    thetas = [r["theta"] for r in _lines(full / "rollouts.jsonl")]
    assert len({tuple(t) for t in thetas}) == 18  # every rollout its own parameters


def test_the_hydra_config_composes_with_its_schema():
    from hydra import compose, initialize_config_dir
    from hydra.errors import ConfigCompositionException
    from omegaconf import OmegaConf

    from benchmark import train

    with initialize_config_dir(config_dir=train.CONFIG_DIR, version_base="1.3"):
        cfg = compose("train", overrides=["algo=turbo", "+experiment=thesis", "algo.length_init=0.2"])
        assert cfg.algo.name == "turbo" and cfg.algo.length_init == 0.2 and cfg.rollouts_per_update == 25
        with pytest.raises(ConfigCompositionException):
            compose("train", overrides=["algo=turbo", "algo.lenght_init=0.2"])
    fields = {k: v for k, v in OmegaConf.to_container(cfg.algo).items() if k not in ("name", "module")}
    assert TurboConfig(**fields) == TurboConfig(length_init=0.2)
    assert isinstance(algos.make("turbo", torch.zeros(D), 0.1, **fields), Turbo)


def test_learner_cost_writes_its_json(tmp_path):
    from benchmark.analysis import learner_cost

    out = tmp_path / "cost.json"
    result = learner_cost.main(["--algos", "turbo:n_candidates=20", "random", "--updates", "2", "--popsize", "4",
                                "--time-limit", "0.5", "--out", str(out)])
    assert json.loads(out.read_text()) == json.loads(json.dumps(result))
    assert [r["algo"] for r in result["learners"]] == ["turbo:n_candidates=20", "random"]
    assert all(len(r["ask_seconds"]) == 2 and r["mean_update_seconds"] > 0 for r in result["learners"])
    assert [b["rollouts"] for b in result["batches"]] == [4, 4]
    assert set(result["share_of_batch_wall"]) == {"turbo:n_candidates=20", "random"}
    with pytest.raises(SystemExit):
        learner_cost.main(["--algos", "turbo:lenght_init=0.2", "--out", str(out)])
