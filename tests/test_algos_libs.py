"""The learners from maintained libraries (LRA-CMA-ES from `cmaes`, PGPE with ClipUp from EvoTorch):
ask/tell, learning, checkpoints that resume bit for bit, config checks, and a run of each through
the training command (a tiny budget, killed, resumed equal to an uninterrupted run)."""

from __future__ import annotations

import io
import json
import os
import pickle
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch
from hydra import compose, initialize_config_dir
from omegaconf import open_dict
from omegaconf.errors import ConfigAttributeError

import algos
import crash
from benchmark import train
from benchmark.runlog import RunLog

REPO = Path(__file__).resolve().parents[1]
LIBS = ["lracmaes", "pgpe"]
D = 21


def quadratic(p: torch.Tensor, x_star: torch.Tensor) -> torch.Tensor:
    return -((p - x_star) ** 2).sum(1)


def target(seed: int, dim: int = D) -> torch.Tensor:
    x = torch.randn(dim, generator=torch.Generator().manual_seed(1000 + seed), dtype=torch.float64)
    return x / x.norm()


# --- the learners on their own --------------------------------------------------------------------


@pytest.mark.parametrize("name", LIBS)
@pytest.mark.parametrize("seed", [0, 1])
def test_learner_improves_a_21d_quadratic(name, seed):
    # 40 updates of 24 from distance 1 with sigma0 0.2, seeds 0-7: measured 0.18-0.29 (lracmaes), 0.13-0.21 (pgpe)
    x_star = target(seed)
    learner = algos.make(name, torch.zeros(D), 0.2, seed=seed, popsize=24)
    for _ in range(40):
        p = learner.ask()
        learner.tell(p, quadratic(p, x_star))
    assert (learner.mean - x_star).norm() < 0.5
    assert learner.num_updates == 40 and learner.covariance.shape == (D, D)


@pytest.mark.parametrize("name", LIBS)
def test_seeded_draws_leave_the_global_rng_alone(name):
    before = torch.get_rng_state()
    np_before = np.random.get_state()[1].copy()
    a = algos.make(name, torch.zeros(5), 0.1, seed=3, popsize=6).ask()
    b = algos.make(name, torch.zeros(5), 0.1, seed=3, popsize=6).ask()
    c = algos.make(name, torch.zeros(5), 0.1, seed=4, popsize=6).ask()
    assert torch.equal(a, b) and not torch.equal(a, c)
    assert torch.equal(torch.get_rng_state(), before)
    assert np.array_equal(np.random.get_state()[1], np_before)


def test_lracmaes_initial_stds_are_sigma_scale_times_sigma0():
    sigma0 = torch.tensor([0.005, 0.005, 0.02, 0.001], dtype=torch.float64)
    learner = algos.make("lracmaes", torch.ones(4), sigma0, sigma_scale=2.0, popsize=1000, seed=9)
    assert torch.allclose(learner.covariance, torch.diag((2.0 * sigma0) ** 2), rtol=1e-12, atol=0)
    z = (learner.ask() - 1.0) / (2.0 * sigma0)
    assert 0.9 < float(z.std()) < 1.1  # 4000 draws: a wrong scale shows as 2x or 0.5x


def test_lracmaes_adapts_its_learning_rate_and_plain_cma_does_not():
    g = torch.Generator().manual_seed(0)
    x_star = target(0, 8)
    runs = {}
    for lr_adapt in (True, False):
        learner = algos.make("lracmaes", torch.zeros(8), 0.3, popsize=12, lr_adapt=lr_adapt)
        for _ in range(15):
            p = learner.ask()
            learner.tell(p, quadratic(p, x_star) + 2.0 * torch.randn(12, generator=g, dtype=torch.float64))
        runs[lr_adapt] = learner.diagnostics()
    assert runs[True]["eta_mean"] < 1.0 and runs[False]["eta_mean"] == 1.0  # noisy returns: eta shrinks


def test_pgpe_symmetric_draws_are_antithetic_and_the_step_is_capped():
    learner = algos.make("pgpe", torch.zeros(D), 0.2, popsize=8, max_speed=0.1)
    p = learner.ask()
    assert torch.allclose(p[0::2] + p[1::2], torch.zeros(4, D, dtype=torch.float64), atol=1e-15)
    radius = 0.2 * D ** 0.5
    for _ in range(5):
        old = learner.mean
        learner.tell(p, quadratic(p, 10 * target(0)))
        assert float((learner.mean - old).norm()) <= 0.1 * radius * (1 + 1e-12)  # ClipUp's max speed
        p = learner.ask()
    assert learner.diagnostics()["velocity_norm"] == pytest.approx(0.1 * radius)  # a far target: at the cap


@pytest.mark.parametrize("name", LIBS)
@pytest.mark.parametrize("cut", ["after_tell", "after_ask"])
def test_checkpoint_resumes_bit_for_bit(name, cut):
    x_star = target(2, 6)
    original = algos.make(name, torch.zeros(6), 0.2, seed=5, popsize=6)
    for _ in range(3):
        p = original.ask()
        original.tell(p, quadratic(p, x_star))
    pending = original.ask() if cut == "after_ask" else None
    buffer = io.BytesIO()
    torch.save(original.state_dict(), buffer)  # a checkpoint file, loaded without unpickling code
    buffer.seek(0)
    restored = algos.make(name, torch.zeros(6), 0.2, seed=5, popsize=6)
    restored.load_state_dict(torch.load(buffer, weights_only=True))
    if pending is not None:  # told the batch asked before the checkpoint
        for learner in (original, restored):
            learner.tell(pending, quadratic(pending, x_star))
    for _ in range(4):
        p_orig, p_rest = original.ask(), restored.ask()
        assert torch.equal(p_orig, p_rest)
        original.tell(p_orig, quadratic(p_orig, x_star))
        restored.tell(p_rest, quadratic(p_rest, x_star))
        assert torch.equal(original.mean, restored.mean)
        assert torch.equal(original.covariance, restored.covariance)
        assert original.diagnostics() == restored.diagnostics()


def test_lracmaes_checkpoint_keeps_what_the_package_pickling_drops():
    # the package's own pickling replaces the RandomState by an unseeded one: its next samples
    # differ from the original's; this adapter's checkpoint continues the stream
    learner = algos.make("lracmaes", torch.zeros(4), 0.2, seed=1, popsize=4)
    learner.ask()
    naive = pickle.loads(pickle.dumps(learner.opt))
    assert not np.array_equal(naive.ask(), learner.opt.ask())
    restored = algos.make("lracmaes", torch.zeros(4), 0.2, seed=1, popsize=4)
    restored.load_state_dict(learner.state_dict())
    assert np.array_equal(restored.opt.ask(), learner.opt.ask())


@pytest.mark.parametrize("name", LIBS)
def test_tell_takes_exactly_the_asked_batch(name):
    learner = algos.make(name, torch.zeros(3), 0.1, popsize=4)
    with pytest.raises(ValueError, match="call ask"):
        learner.tell(torch.zeros(4, 3), torch.zeros(4))
    p = learner.ask()
    with pytest.raises(ValueError, match="popsize=4 rows"):
        learner.tell(p[:2], torch.zeros(2))
    q = p.clone()
    q[1, 0] += 1.0
    with pytest.raises(ValueError, match=r"rows \[1\] differ"):
        learner.tell(q, torch.zeros(4))


# --- configs ---------------------------------------------------------------------------------------


@pytest.mark.parametrize("name,key,value,message", [
    ("lracmaes", "sigma_scale", 0.0, r"LraCmaesConfig.sigma_scale must be > 0.0 and <= 100.0"),
    ("lracmaes", "popsize", 1, r"LraCmaesConfig.popsize must be an int in \[2, inf\]"),
    ("lracmaes", "lr_adapt", "yes", r"LraCmaesConfig.lr_adapt must be True or False"),
    ("lracmaes", "seed", 2**32, r"LraCmaesConfig.seed must be an int in \[0, 4294967295\]"),
    ("pgpe", "popsize", 25, r"PgpeConfig.popsize must be even with symmetric=true"),
    ("pgpe", "max_speed", 0.0, r"PgpeConfig.max_speed must be > 0.0 and <= 10.0"),
    ("pgpe", "momentum", 1.0, r"PgpeConfig.momentum must be >= 0.0 and < 1.0"),
    ("pgpe", "stdev_max_change", 1.5, r"PgpeConfig.stdev_max_change must be > 0.0 and <= 1.0"),
    ("pgpe", "ranking", "best", r"PgpeConfig.ranking must be one of \['centered', 'linear'"),
])
def test_out_of_range_values_name_the_field(name, key, value, message):
    with pytest.raises(algos.ConfigError, match=message):
        algos.make(name, np.zeros(3), 0.1, **{key: value})


def test_pgpe_odd_popsize_runs_without_symmetric_sampling():
    learner = algos.make("pgpe", np.zeros(3), 0.1, popsize=25, symmetric=False)
    p = learner.ask()
    learner.tell(p, -p.pow(2).sum(1))
    assert p.shape == (25, 3) and not torch.allclose(p[0], -p[1])


@pytest.mark.parametrize("name", LIBS)
def test_unknown_keys_are_refused(name, tmp_path):
    with pytest.raises(algos.ConfigError, match=r"unknown config key\(s\) \['sigma_scal'\].*allowed keys:.*'sigma_scale'"):
        algos.make(name, np.zeros(3), 0.1, sigma_scal=1.0)
    cfg = config(f"algo={name}", *TINY)
    with pytest.raises(ConfigAttributeError, match="Key 'sigma_scal' not in"):  # the ConfigStore schema
        with open_dict(cfg):
            cfg.algo.sigma_scal = 1.0


# --- through the training command -------------------------------------------------------------------

# a tiny budget: 2 s rollouts (the expert initialisation drops a ball within 1 to 3 s, so returns
# differ), 4 rollouts per update (even: PGPE's antithetic pairs), one C thread
TINY = ["rollouts_per_update=4", "updates=3", "eval_rollouts=2", "env.time_limit=2.0", "env.num_threads=1",
        "progress=false"]


def config(*overrides: str):
    with initialize_config_dir(config_dir=train.CONFIG_DIR, version_base="1.3"):
        return compose("train", overrides=list(overrides))


def lines(path: Path) -> list[dict]:
    return [{k: v for k, v in json.loads(x).items() if k != "wall_time"} for x in path.read_text().splitlines()]


@pytest.mark.parametrize("name,where", [("lracmaes", crash.AFTER_UPDATE), ("pgpe", crash.IN_UPDATE)])
def test_command_line_run_killed_and_resumed_equals_an_uninterrupted_run(name, where, tmp_path):
    full, cut = tmp_path / "full", tmp_path / "cut"
    # the real command: asks and tells through benchmark.train, killed in or after update 2
    proc = subprocess.run([sys.executable, "-m", "benchmark.train", f"algo={name}", "seed=2", *TINY,
                           f"hydra.run.dir={cut}"], cwd=REPO, capture_output=True, text=True,
                          env=crash.killed(where, 2), timeout=300)
    assert proc.returncode == 75, proc.stdout + proc.stderr
    records = lines(cut / "rollouts.jsonl")
    assert [(r["update"], r["index"]) for r in records] == [(u, i) for u in (1, 2) for i in range(4)]
    assert len({r["duration"] for r in records}) > 1  # returns that differ reached the learner
    done, state = RunLog(cut, resume=True).load_checkpoint()
    assert state["trainer"]["learner"]["learner"] == name
    assert state["trainer"]["learner"]["num_updates"] == done == (2 if where == crash.AFTER_UPDATE else 1)
    # resumed, and an uninterrupted run of the same config
    resumed = train.run_training(config(f"algo={name}", "seed=2", *TINY, "resume=true"), cut)
    summary = train.run_training(config(f"algo={name}", "seed=2", *TINY), full)
    assert summary["algo"] == name and summary["rollouts_used"] == 12
    assert lines(cut / "rollouts.jsonl") == lines(full / "rollouts.jsonl")
    assert (cut / "summary.json").read_bytes() == (full / "summary.json").read_bytes()
    assert resumed == summary


def test_making_and_using_the_new_learners_imports_no_simulator():
    # algos sees vectors and returns only; EvoTorch (imported when a PGPE learner is made) brings
    # gymnasium and ray, not MuJoCo. algos.ppo is step-based and imports TorchRL, so it is stubbed
    code = ("import sys, types; sys.modules['algos.ppo'] = types.ModuleType('algos.ppo'); import algos, torch; "
            "algos.make('pgpe', torch.zeros(3), 0.1, popsize=4).ask(); algos.make('lracmaes', torch.zeros(3), 0.1).ask(); "
            "algos.make('creps', torch.zeros(3), 0.1).ask_contexts(torch.zeros(25, 2)); "
            "bad = [m for m in ('mujoco', 'envs', 'benchmark', 'dm_control', 'torchrl') if m in sys.modules]; "
            "assert not bad, bad; assert 'evotorch' in sys.modules")
    subprocess.run([sys.executable, "-c", code], check=True, cwd=REPO, timeout=300)


# --- EvoTorch is an optional extra ------------------------------------------------------------------


def test_without_evotorch_making_pgpe_says_how_to_install_it(monkeypatch):
    for name in [m for m in sys.modules if m == "evotorch" or m.startswith("evotorch.")] + ["evotorch"]:
        monkeypatch.setitem(sys.modules, name, None)  # `import evotorch...` raises ModuleNotFoundError
    with pytest.raises(ImportError) as info:
        algos.make("pgpe", torch.zeros(3), 0.1, popsize=4)
    assert isinstance(info.value, algos.ConfigError)  # the commands' one-line error
    msg = str(info.value)
    assert len(msg.splitlines()) == 1 and msg.startswith("algo=pgpe needs EvoTorch") and \
        "pip install 'juggling-bench[pgpe]'" in msg, msg
    algos.make("lracmaes", torch.zeros(3), 0.1).ask()  # the other learners need no EvoTorch


def test_without_evotorch_the_training_command_fails_in_one_line(tmp_path):
    code = ("import runpy, sys; sys.modules['evotorch'] = None; "
            "sys.argv = ['benchmark.train', 'algo=pgpe', 'updates=1', 'rollouts_per_update=2', 'eval_rollouts=1', "
            "'env.time_limit=0.1', 'env.num_threads=1', 'progress=false']; "
            "runpy.run_module('benchmark.train', run_name='__main__', alter_sys=True)")  # as python -m
    env = {k: v for k, v in os.environ.items() if k != "HYDRA_FULL_ERROR"}
    p = subprocess.run([sys.executable, "-c", code], cwd=tmp_path, capture_output=True, text=True, env=env,
                       timeout=300)
    lines = [x for x in p.stderr.splitlines() if x.strip()]
    assert p.returncode == 2 and len(lines) == 1, p.stderr[-3000:]
    assert lines[0].startswith("error: algo=pgpe needs EvoTorch") and "pip install 'juggling-bench[pgpe]'" in lines[0]
    assert list(tmp_path.iterdir()) == []  # no run directory


def test_evotorch_is_the_pgpe_extra_and_ci_installs_it():
    import re
    import tomllib

    project = tomllib.loads((REPO / "pyproject.toml").read_text())["project"]
    assert not [d for d in project["dependencies"] if d.startswith("evotorch")]
    assert project["optional-dependencies"]["pgpe"] == ["evotorch>=0.6.1,<0.7"]
    (line,) = [x for x in (REPO / ".ci" / "setup").read_text().splitlines() if re.search(r"pip install .*-e ", x)]
    extras = re.search(r'"\.\[([\w,]+)\]"', line).group(1).split(",")
    assert "pgpe" in extras and set(extras) <= set(project["optional-dependencies"]), line
