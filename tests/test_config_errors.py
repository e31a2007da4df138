"""Every config error, Hydra's or the suite's, reaches the user as one line naming the dotted key,
the value and what is allowed; exit status 2; no run directory left behind.

The error classes run through the real command line (a fresh interpreter, from an empty
directory); the numeric ranges are fuzzed in process (compose + the checks the command runs),
since a subprocess per example would take minutes."""

from __future__ import annotations

import math
import os
import subprocess
import sys

import pytest
from hydra import compose, initialize_config_dir
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from benchmark import train

FAST = ["updates=1", "rollouts_per_update=2", "eval_rollouts=1", "env.time_limit=0.1", "env.num_threads=1",
        "progress=false"]

# (command, overrides, the line's start, words it must also hold)
CASES = {
    # a value of the wrong type: Hydra's ValidationError, with the key it names apart
    "type": ("train", ["algo.epsilon=abc"], "algo.epsilon must be a float (got 'abc')", []),
    "type_bool": ("train", ["resume=maybe"], "resume must be true or false (got 'maybe')", []),
    "type_list": ("train", ["init.std=[a]"], "init.std[0] must be a float (got 'a')", []),
    # an unknown nested key: the allowed keys, no `+key` advice (with or without the +)
    "unknown": ("train", ["algo.epsilonn=2"], "unknown key 'algo.epsilonn' (= 2); allowed: algo.name,",
                ["algo.epsilon,", "algo.shrinkage"]),
    "unknown_plus": ("train", ["+algo.epsilonn=2"], "unknown key 'algo.epsilonn' (= 2); allowed:", ["algo.epsilon,"]),
    "unknown_top": ("train", ["+updatess=3"], "unknown key 'updatess' (= 3); allowed: seed,", ["updates,", "noise"]),
    "unknown_model": ("train", ["env.model.ball.masss=0.1"], "unknown key 'env.model.ball.masss' (= 0.1); allowed:",
                      ["env.model.ball.mass"]),
    # out of range: the dataclasses' __post_init__
    "range_top": ("train", ["rollouts_per_update=1"], "rollouts_per_update must be an int in [2, 500] (got 1)", []),
    "range_learner": ("train", ["algo.epsilon=-1"], "algo.epsilon must be > 0.0 (got -1.0)", []),
    "range_nested": ("train", ["+experiment=robust", "robustness.rollouts=0"],
                     "robustness.rollouts must be an int in [1, 500] (got 0)", []),
    "range_noise": ("train", ["noise.release_pos_std=-0.1"], "noise.release_pos_std must be a finite float >= 0", []),
    "range_env": ("train", ["env.time_limit=0"], "env.time_limit must be a finite float > 0 (got 0.0)", []),
    "range_model": ("train", ["env.model.ball.mass=-1"], "env.model.ball.mass", ["-1", "(0, 1]"]),
    # a plug-in learner (examples/my_learner.py): the same three checks
    "plugin_type": ("train", ["algo=my_cem", "algo.elite_fraction=maybe"],
                    "algo.elite_fraction must be a float (got 'maybe')", []),
    "plugin_unknown": ("train", ["algo=my_cem", "+algo.csa=maybe"],
                       "unknown key 'algo.csa' (= 'maybe'); allowed: algo.name, algo.module, algo.elite_fraction", []),
    "plugin_range": ("train", ["algo=my_cem", "algo.smoothing=0"], "algo.smoothing must be > 0.0 and <= 1.0 (got 0.0)",
                     []),
    # the other commands: the same translation of Hydra's errors, the same schema check
    "evaluate_type": ("evaluate", ["rollouts=abc"], "rollouts must be an int (got 'abc')", []),
    "render_unknown": ("render", ["camera.zoom=2"], "unknown key 'camera.zoom' (= 2); allowed: camera.lookat,", []),
    "speed_unknown": ("analysis.speed", ["+repeat=2"], "unknown key 'repeat' (= 2); allowed: population,", ["repeats"]),
    "robustness_model": ("analysis.robustness", ["+model_noise.ball.mass.sd=1"],
                         "unknown key 'model_noise.ball.mass.sd' (= 1); allowed:", ["model_noise.ball.mass.std"]),
    "convergence_unknown": ("analysis.convergence", ["rollout=3"], "unknown key 'rollout' (= 3); allowed: policies,",
                            ["rollouts"]),
    "calibrate_noise": ("analysis.calibrate", ["noise.init_qpos_std=-1"],
                        "noise.init_qpos_std must be a finite float >= 0", []),
    # every command's ranges are its schema's __post_init__: one line, never a traceback
    "train_physics": ("train", ["env.physics=v9"], "env.physics must be one of ['v0', 'v1', 'v2', 'v3'] (got 'v9')", []),
    "train_model_noise": ("train", ["env.model_noise.ball.mass.std=-1"],
                          "env.model_noise.ball.mass.std = -1.0 is out of range: allowed [0, 0.25]", []),
    "train_model_noise_unknown": ("train", ["env.model_noise.ball.mas.std=1"],
                                  "unknown key 'env.model_noise.ball.mas' (= 1); allowed:", ["env.model_noise.ball.mass"]),
    # env=contextual: env=sim's schema and the context_noise node
    "contextual_range": ("train", ["algo=creps", "env=contextual", "env.context_noise.release_vel_std=-0.01"],
                         "env.context_noise.release_vel_std must be a finite float >= 0 (got -0.01)", []),
    "contextual_unknown": ("train", ["algo=creps", "env=contextual", "env.context_noise.release_vel=0.01"],
                           "unknown key 'env.context_noise.release_vel' (= 0.01); allowed: "
                           "env.context_noise.release_pos_std, env.context_noise.release_vel_std", []),
    "contextual_type": ("train", ["algo=creps", "env=contextual", "env.context_noise.release_time_std=abc"],
                        "env.context_noise.release_time_std must be a float (got 'abc')", []),
    "contextual_on_sim": ("train", ["algo=creps", "env.context_noise.release_vel_std=0.01"],
                          "unknown key 'env.context_noise' (= 0.01); allowed: env._target_,", ["env.model_noise"]),
    "contextual_noise_preset": ("train", ["algo=creps", "env=contextual", "env/context_noise=nne"],
                                "In 'env/contextual': Could not find 'env/context_noise/nne'", ["default, none"]),
    "contextual_noise_on_sim": ("train", ["algo=creps", "env/context_noise=none"],
                                "env/context_noise is a group of env=contextual only; select it first", []),
    "creps_context_columns": ("train", ["algo=creps", "env=contextual", "algo.context_columns=[9]"],
                              "CrepsConfig.context_columns must index the contexts' 7 columns, i.e. lie in [0, 6] (got [9])", []),
    "contextual_physics": ("train", ["env=contextual", "env.physics=v9"],
                           "env.physics must be one of ['v0', 'v1', 'v2', 'v3'] (got 'v9')", []),
    "evaluate_range": ("evaluate", ["rollouts=0"], "rollouts must be an int >= 1 (got 0)", []),
    "evaluate_model": ("evaluate", ["model.ball.mass=-1"], "model.ball.mass = -1.0 is out of range: allowed (0, 1] kg", []),
    "evaluate_model_noise": ("evaluate", ["model_noise.controller.kp.std=0.9"],
                             "model_noise.controller.kp.std = 0.9 is out of range: allowed [0, 0.25]", []),
    "render_range": ("render", ["fps=0"], "fps must be an int in [1, 500] (got 0)", []),
    "render_type": ("render", ["width=wide"], "width must be an int (got 'wide')", []),
    "render_frame": ("render", ["duration=2", "frame_at=3"], "frame_at must be null or in [0, duration = 2] s (got 3.0)", []),
    "speed_range": ("analysis.speed", ["threads=[0]"], "threads must be a non-empty list of ints >= 1 (got [0])", []),
    "robustness_rollouts": ("analysis.robustness", ["rollouts=0"], "rollouts must be an int >= 1 (got 0)", []),
    "robustness_seed": ("analysis.robustness", ["seed=-1"], "seed must be an int >= 0 (got -1)", []),
    "robustness_duration": ("analysis.robustness", ["duration=-1"], "duration must be a finite float > 0 (got -1.0)", []),
    "robustness_threads": ("analysis.robustness", ["num_threads=0"], "num_threads must be an int >= 1 (got 0)", []),
    "robustness_physics": ("analysis.robustness", ["physics=v9"], "physics must be one of ['v0', 'v1', 'v2', 'v3'] (got 'v9')",
                           []),
    "robustness_parameters": ("analysis.robustness", ["parameters=[ball.colour]"], "parameters: unknown ['ball.colour']",
                              ["ball.mass"]),
    "robustness_model_noise": ("analysis.robustness", ["physics=v0", "model_noise=small"],
                               "model_noise.contact.timeconst reaches a factor 0.9", []),
    "convergence_range": ("analysis.convergence", ["rollouts=1"], "rollouts must be an int >= 2 (got 1)", []),
    "convergence_only": ("analysis.convergence", ["only=[v9]"], "only must be null or a non-empty list of families", []),
    "calibrate_range": ("analysis.calibrate", ["rollouts=2"], "rollouts must be an int >= 3 (got 2)", []),
}


@pytest.mark.parametrize("case", sorted(CASES))
def test_each_error_class_is_one_line_naming_the_dotted_key(case, tmp_path):
    command, overrides, start, words = CASES[case]
    extra = FAST if command == "train" else []
    env = {k: v for k, v in os.environ.items() if k != "HYDRA_FULL_ERROR"}
    p = subprocess.run([sys.executable, "-m", f"benchmark.{command}", *extra, *overrides], cwd=tmp_path,
                       capture_output=True, text=True, env=env, timeout=300)
    lines = [x for x in p.stderr.splitlines() if x.strip()]
    assert p.returncode == 2, (p.returncode, p.stderr[-3000:])
    assert len(lines) == 1, p.stderr[-3000:]
    assert lines[0].startswith(f"error: {start}"), lines[0]
    for w in words:
        assert w in lines[0], (w, lines[0])
    assert "+" + overrides[-1].lstrip("+").split("=")[0] not in lines[0]  # no Hydra `+key` advice
    assert "Traceback" not in p.stderr
    assert list(tmp_path.iterdir()) == [], [str(x) for x in tmp_path.rglob("*")]  # no run directory


# --- fuzzed ranges, in process -------------------------------------------------------------


def composed(*overrides: str):
    with initialize_config_dir(config_dir=train.CONFIG_DIR, version_base="1.3"):
        return compose("train", overrides=[*FAST, *overrides])


def refusal(check, cfg) -> str | None:
    try:
        check(cfg)
    except train.TrainConfigError as exc:
        return str(exc)
    return None


FUZZ = settings(max_examples=30, deadline=None, suppress_health_check=[HealthCheck.too_slow])
FLOATS = st.one_of(st.floats(allow_nan=True, allow_infinity=True), st.floats(-2.0, 5.0))


@FUZZ
@given(st.integers(-10, 700))
def test_rollouts_per_update_is_an_int_in_its_range(n):
    msg = refusal(train.check_train_config, composed(f"rollouts_per_update={n}"))
    assert (msg is None) == (2 <= n <= 500), (n, msg)
    if msg is not None:
        assert msg == f"rollouts_per_update must be an int in [2, 500] (got {n})"


@FUZZ
@given(st.integers(-10, 10_020))
def test_updates_and_eval_every_are_ints_in_their_range(n):
    for key in ("updates", "eval_every"):
        msg = refusal(train.check_train_config, composed(f"{key}={n}"))
        assert (msg is None) == (1 <= n <= 9999), (key, n, msg)
        if msg is not None:
            assert msg.startswith(f"{key} must be an int in [1, 9999] (got {n})")


@FUZZ
@given(FLOATS)
def test_time_limit_is_a_finite_float_above_zero(x):
    msg = refusal(train.check_env_config, composed(f"env.time_limit={x!r}"))
    assert (msg is None) == (math.isfinite(x) and x > 0), (x, msg)
    if msg is not None:
        assert msg.startswith("env.time_limit must be a finite float > 0 (got ")


@FUZZ
@given(FLOATS)
def test_noise_is_a_finite_float_at_least_zero(x):
    msg = refusal(train.noise_fields, composed(f"noise.release_vel_std={x!r}"))
    assert (msg is None) == (math.isfinite(x) and x >= 0), (x, msg)
    if msg is not None:
        assert msg.startswith("noise.release_vel_std must be a finite float >= 0 (got ")


@FUZZ
@given(FLOATS)
def test_context_noise_is_a_finite_float_at_least_zero(x):
    msg = refusal(train.check_env_config, composed("env=contextual", f"env.context_noise.release_pos_std={x!r}"))
    assert (msg is None) == (math.isfinite(x) and x >= 0), (x, msg)
    if msg is not None:
        assert msg.startswith("env.context_noise.release_pos_std must be a finite float >= 0 (got ")


@FUZZ
@given(FLOATS)
def test_a_learner_field_is_checked_under_its_dotted_key(x):
    cfg = composed(f"algo.epsilon={x!r}")

    def check(c):
        train.learner_fields(c, train.check_train_config(c))

    msg = refusal(check, cfg)
    assert (msg is None) == (math.isfinite(x) and x > 0), (x, msg)
    if msg is not None:
        assert msg.startswith("algo.epsilon must be ") and "ErepsConfig" not in msg, msg


def test_help_lists_the_options_a_user_chooses_and_no_schema(tmp_path):
    p = subprocess.run([sys.executable, "-m", "benchmark.train", "--help"], cwd=tmp_path, capture_output=True,
                       text=True, timeout=300)
    assert p.returncode == 0, p.stderr[-2000:]
    groups = p.stdout.split("== Configuration groups ==")[1].split("== Config ==")[0]
    algo = next(line for line in groups.splitlines() if line.startswith("algo: "))
    assert {"ereps", "cmaes", "ppo", "my_cem"} <= set(algo.removeprefix("algo: ").split(", ")), algo
    assert "schema" not in groups, groups


def test_every_command_s_default_config_passes_its_schema():
    """The schemas refuse nothing their own YAML files hold (the checks run on the composed config)."""
    from benchmark.analysis import schemas as analysis_schemas
    from benchmark.cli import check_command
    from benchmark import schemas

    with initialize_config_dir(config_dir=train.CONFIG_DIR, version_base="1.3"):
        for path, schema in {**schemas.COMMANDS, **analysis_schemas.COMMANDS}.items():
            check_command(compose(path.removesuffix(".yaml")), schema)
        cfg, _ = train.resolve(compose("train"))
    train.check_env_config(cfg)
    train.learner_fields(cfg, train.check_train_config(cfg))
