"""The README's "plug in your own learner" example: a new file and a config, nothing else touched."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest
from hydra import compose, initialize_config_dir

from benchmark import train

REPO = Path(__file__).resolve().parents[1]


def test_plugin_learner_trains_through_benchmark_train(tmp_path):
    # the command the README gives, on a tiny budget, in a fresh process (nothing pre-imported)
    run_dir = tmp_path / "run"
    proc = subprocess.run(
        [sys.executable, "-m", "benchmark.train", "algo=my_cem", "seed=2", "rollouts_per_update=6", "updates=2",
         "eval_rollouts=2", "env.time_limit=2.0", "env.num_threads=1", "progress=false",
         f"hydra.run.dir={run_dir}"], cwd=REPO, capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, proc.stderr
    summary = json.loads((run_dir / "summary.json").read_text())
    assert summary["algo"] == "my_cem" and summary["rollouts_used"] == 12
    assert summary["algo_config"] == {"elite_fraction": 0.2, "smoothing": 0.5, "popsize": 6, "seed": 2}
    assert len((run_dir / "rollouts.jsonl").read_text().splitlines()) == 12


def test_plugin_is_only_a_file_and_a_config():
    # nothing in the suite names the example: it is found through algo.module alone
    for package in ("algos", "benchmark", "envs"):
        for path in (REPO / package).rglob("*.py"):
            assert "my_cem" not in path.read_text() and "my_learner" not in path.read_text(), path
    assert "module: examples.my_learner" in (REPO / "configs" / "algo" / "my_cem.yaml").read_text()


def test_plugin_config_is_validated(tmp_path):
    with initialize_config_dir(config_dir=train.CONFIG_DIR, version_base="1.3"):
        cfg = compose("train", overrides=["algo=my_cem", "algo.elite_fraction=1.5", "env.time_limit=1.0"])
    with pytest.raises(train.TrainConfigError, match=r"^algo.elite_fraction must be > 0.0 and <= 1.0 \(got 1.5\)"):
        train.run_training(cfg, tmp_path)
    with initialize_config_dir(config_dir=train.CONFIG_DIR, version_base="1.3"):
        cfg = compose("train", overrides=["algo=my_cem", "algo.module=examples.no_such_module"])
    with pytest.raises(train.TrainConfigError, match="algo.module 'examples.no_such_module' cannot be imported"):
        train.run_training(cfg, tmp_path)
