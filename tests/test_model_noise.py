"""Model uncertainty: envs.model_noise's per-rollout model draws, through the simulator, the
episodic env, training (rollouts.jsonl, +experiment=robust) and the command line."""

from __future__ import annotations

import dataclasses
import json
import subprocess
import sys
from pathlib import Path

from machine_rounding import assert_same_up_to_rounding

import mujoco
import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from mujoco import rollout as mj_rollout
from omegaconf import OmegaConf
from tensordict import TensorDict

from envs import JugglingEpisodicEnv
from envs.config import physics_configs, task_config
from envs.model_noise import (FACTOR_RANGE, FIELDS, LATENCY_RANGE_MS, MODEL_NOISE_PRESETS, TRUNCATE,
                              ModelNoiseConfig, ModelNoiseError, check_model_noise, draw, resolve_model_noise)
from envs.physics_loop import control_times
from envs.policies import named
from envs.policy import control_sequence
from envs.simulate import Simulator

REPO = Path(__file__).resolve().parents[1]
REFERENCE = REPO / "tests" / "data" / "train_reference"


def configs(physics="v1", time_limit=1.5):
    mc, tc = physics_configs(physics)
    return mc, dataclasses.replace(tc, noise=task_config(noise="default").noise, time_limit=time_limit)


def batch(n_each=4, physics="v1"):
    return np.stack([named("expert_init", physics).numpy()] * n_each + [named("hand_tuned", physics).numpy()] * n_each)


def run(model_noise, seeds, threads=1, thetas=None, physics="v1", time_limit=1.5, **kw):
    mc, tc = configs(physics, time_limit)
    sim = Simulator(mc, tc, num_threads=threads, model_noise=model_noise)
    try:
        return sim.rollout(batch(physics=physics) if thetas is None else thetas, seeds=seeds, **kw)
    finally:
        sim.close()


def same_bits(a, b) -> bool:
    a, b = np.asarray(a), np.asarray(b)
    return a.dtype == b.dtype and a.shape == b.shape and a.tobytes() == b.tobytes()


# --- none is the nominal model, bit for bit ---------------------------------------------------


def test_model_noise_none_is_the_nominal_model_bit_for_bit():
    seeds = list(range(40, 48))
    ref = run(None, seeds, threads=2, record=True)
    assert ref.model is None and ref.draws is None
    for spec in ("none", {"preset": "none"}, MODEL_NOISE_PRESETS["none"],
                 {"preset": "none", "controller.kp": {"std": 0.0}, "controller": {"latency_ms": {"low": 0, "high": 0}}}):
        res = run(spec, seeds, threads=2, record=True)
        assert res.model is None
        for k in ("duration", "catches", "peak_acc_g", "torque_limit_fraction", "steps", "state", "sensordata"):
            assert same_bits(getattr(res, k), getattr(ref, k)), (spec, k)


def test_the_nominal_outcomes_are_those_before_model_noise():
    """Pinned at d9003f6, where the simulator has no model noise: v1, set-up noise default, 3 s, seeds 40..47."""
    mc, tc = configs("v1", 3.0)
    sim = Simulator(mc, tc, num_threads=2, model_noise="none")
    try:
        r = sim.rollout(batch(), seeds=list(range(40, 48)))
    finally:
        sim.close()
    # bit for bit on the CPU kind that pinned them, up to rounding on another (tests/machine_rounding.py)
    assert_same_up_to_rounding(
        {"duration": r.duration.tolist(), "catches": r.catches.tolist(), "peak_acc_g": r.peak_acc_g.tolist()},
        {"duration": [2.321, 1.665, 1.6640000000000001, 1.682, 3.0, 3.0, 3.0, 3.0], "catches": [2, 2, 2, 2, 6, 6, 6, 6],
         "peak_acc_g": [6.9144638489861725, 6.723389679337213, 6.726771220923213, 6.749027263966168,
                        6.602756532927634, 6.68902053986262, 6.4828821205505305, 6.693962484044965]})


def test_a_reference_training_run_with_model_noise_none_is_the_committed_one(tmp_path):
    """tests/data/train_reference/cmaes, with env.model_noise=none spelled out: the same rollouts."""
    from hydra import compose, initialize_config_dir

    from benchmark import train

    args = ["algo=cmaes", "seed=1", "rollouts_per_update=6", "updates=2", "eval_rollouts=2", "env.time_limit=2.0",
            "env.num_threads=1", "env.physics=v0", "progress=false", "env.model_noise.preset=none"]
    with initialize_config_dir(config_dir=train.CONFIG_DIR, version_base="1.3"):
        cfg = compose("train", overrides=args)
    train.run_training(cfg, tmp_path)

    def rollouts(p):
        return [{k: v for k, v in json.loads(x).items() if k != "wall_time"} for x in p.read_text().splitlines()]

    assert_same_up_to_rounding(rollouts(tmp_path / "rollouts.jsonl"), rollouts(REFERENCE / "cmaes" / "rollouts.jsonl"))
    # the fingerprint of a run at model_noise none has no model_noise, as a config without the key
    assert "model_noise" not in train.fingerprint(cfg)["env"] and "robustness" not in train.fingerprint(cfg)


# --- a rollout's model is a function of its seed --------------------------------------------------


def test_the_same_seed_gives_the_same_model_and_rollout_with_1_and_2_threads():
    seeds = list(range(100, 108))
    one, two = run("small", seeds, threads=1), run("small", seeds, threads=2)
    for k in one.model:
        assert same_bits(one.model[k], two.model[k]), k
    for k in ("duration", "catches", "peak_acc_g", "torque_limit_fraction", "steps"):
        assert same_bits(getattr(one, k), getattr(two, k)), k
    # and whatever the batch: rollout seed 103 alone, first in a batch of one, runs the same model
    th = batch()[3:4]
    alone = run("small", [103], threads=2, thetas=th)
    assert alone.draws[0] == one.draws[3]
    assert same_bits(alone.duration, one.duration[3:4]) and same_bits(alone.peak_acc_g, one.peak_acc_g[3:4])


def test_the_model_draw_does_not_change_the_set_up_draws():
    mc, tc = configs()
    nominal = Simulator(mc, tc, num_threads=1)
    noisy = Simulator(mc, tc, num_threads=1, model_noise={"preset": "none", "controller.kp": {"std": 0.05}})
    try:
        for s in (0, 7, 12345):
            assert same_bits(nominal.initial_state(s), noisy._drawn_initial_state(s, noisy.draw_model(s)))
    finally:
        nominal.close()
        noisy.close()


def test_different_seeds_draw_different_models_within_their_supports():
    mc, tc = configs()
    cfg = resolve_model_noise("large")
    draws = [draw(cfg, s, mc, tc) for s in range(200)]
    assert len({d["ball.mass"] for d in draws}) == 200 and len({d["controller.kp"] for d in draws}) == 200
    assert {d["controller.latency_ms"] for d in draws} == {0.0, 1.0, 2.0}
    for d in draws:
        assert 0.05 <= d["ball.mass"] <= 0.05 * 1.34
        assert all(abs(k / k0 - 1) <= TRUNCATE * cfg["controller.kp"].std + 1e-12
                   for k, k0 in zip(d["controller.kp"], mc.controller.kp))
    assert draw(cfg, 5, mc, tc) == draw(cfg, 5, mc, tc)


def test_latency_is_a_command_transport_delay_of_the_reference():
    """A model with only a 2 ms latency runs exactly the nominal model on the reference schedule
    shifted by 2 physics steps (the start set-point held before t = 0)."""
    assert control_times(0, 5, 0.001, 2, delay_steps=1).tolist() == [0.0, 0.0, 0.0, 0.002, 0.002]
    assert control_times(3, 3, 0.001, 2).tolist() == control_times(5, 3, 0.001, 2, delay_steps=2).tolist()
    mc, tc = configs(time_limit=0.6)
    tc = dataclasses.replace(tc, noise=task_config(noise="none").noise)
    th = named("hand_tuned").numpy()
    sim = Simulator(mc, tc, num_threads=1, model_noise={"controller.latency_ms": {"low": 2, "high": 2}})
    try:
        res = sim.rollout(th[None], seeds=[3], record=True, early_stop=False)
        assert res.model["controller.latency_ms"].tolist() == [[2.0]]
        n = res.state.shape[1]
        ctrl, _ = control_sequence(th, n + 2, sim.dt, sim.policy_cfg, warn=False, substeps=sim.substeps)
        shifted = np.concatenate([ctrl[:1], ctrl[:1], ctrl[:n - 2]])[None]
        st, _ = mj_rollout.rollout(sim.model, mujoco.MjData(sim.model), sim.initial_state(None)[None], shifted)
        # the drawn model is a copy of the nominal one with its arrays reset (mj_setConst run again)
        assert np.array_equal(res.state[0], st[0])
    finally:
        sim.close()


def test_a_drawn_model_sets_the_parameters_it_records():
    mc, tc = configs()
    sim = Simulator(mc, tc, num_threads=1, model_noise="large")
    try:
        d = sim.draw_model(11)
        m = sim._model_pool.apply(0, d)
        ball = m.geom("ball1").id
        assert m.actuator_gainprm[:4, 0].tolist() == list(d["controller.kp"])
        assert m.actuator_biasprm[4:8, 2].tolist() == [-k for k in d["controller.kd"]]
        assert m.geom_size[ball, 0] == d["ball.radius"] == m.geom_rbound[ball]
        assert m.body_mass[m.body("ball2").id] == d["ball.mass"]
        assert m.geom_solref[ball, 0] == d["contact.timeconst"]
        assert m.geom_friction[m.geom("funnel_panel3").id, 0] == d["funnel.friction"]
        assert m.geom_friction[ball, 2] == d["ball.friction"]
        # reused for another draw: every randomised array starts from the nominal model again
        sim._model_pool.apply(0, sim.draw_model(12))
        again = sim._model_pool.apply(0, d)
        fresh = type(sim._model_pool)(sim.model).apply(0, d)
        for name in ("actuator_gainprm", "actuator_biasprm", "geom_friction", "geom_size", "geom_solref", "body_mass",
                     "body_inertia", "body_subtreemass", "body_invweight0", "dof_invweight0"):
            assert same_bits(getattr(again, name), getattr(fresh, name)), name
        assert sim.model.geom_size[ball, 0] == mc.ball.radius  # the nominal model is never touched
    finally:
        sim.close()


# --- the draws are recorded --------------------------------------------------------------------


def test_the_env_outputs_each_rollouts_model():
    env = JugglingEpisodicEnv(population=3, time_limit=0.5, model_noise="small", num_threads=1, seed=20)
    try:
        out = env.step(TensorDict({"action": named("hand_tuned").expand(3, -1).clone()}, batch_size=[3]))["next"]
        assert out["model", "controller.kp"].shape == (3, 4) and out["model", "ball.mass"].shape == (3, 1)
        mc, tc = env.model_cfg, env.task_cfg
        for i in range(3):
            d = draw(env.model_noise, 20 + i, mc, tc)
            assert out["model", "ball.mass"][i, 0].item() == d["ball.mass"]
            assert out["model", "controller.kd"][i].tolist() == list(d["controller.kd"])
        assert len(set(out["model", "task.release.height"].reshape(-1).tolist())) == 3
        ev = env.evaluate(named("hand_tuned"), 2, seed=5)
        assert ev["model"]["controller.latency_ms"].shape == (2, 1)
        assert "model" not in env.evaluate(named("hand_tuned"), 2, seed=5, nominal_model=True)
    finally:
        env.close()
    nominal = JugglingEpisodicEnv(population=2, time_limit=0.5, num_threads=1)
    try:
        assert "model" not in nominal.reset().keys() and "model" not in nominal.observation_spec.keys()
    finally:
        nominal.close()


def test_a_robust_run_logs_the_draws_evaluates_nominal_and_on_shifted_models(tmp_path, monkeypatch):
    from hydra import compose, initialize_config_dir

    from benchmark import train

    with initialize_config_dir(config_dir=train.CONFIG_DIR, version_base="1.3"):
        cfg = compose("train", overrides=[
            "+experiment=robust", "algo=cmaes", "updates=1", "rollouts_per_update=3", "env.time_limit=1",
            "eval_rollouts=2", "env.num_threads=1", "progress=false", "robustness.rollouts=2",
            "robustness.parameters=[ball.mass,controller.kp]"])
    assert cfg.env.model_noise.preset == "small" and cfg.robustness.shifts == [-0.05, 0.05]
    calls = []
    real = JugglingEpisodicEnv.evaluate

    def spy(self, *a, **kw):
        calls.append(kw.get("nominal_model"))
        return real(self, *a, **kw)

    monkeypatch.setattr(JugglingEpisodicEnv, "evaluate", spy)
    summary = train.run_training(cfg, tmp_path)
    assert calls == [True, True]  # the mean-policy evaluations after updates 0 and 1: on the nominal model
    assert summary["evaluated_updates"] == [0, 1] and len(summary["mean_policy_duration_per_update"]) == 2
    recs = [json.loads(x) for x in (tmp_path / "rollouts.jsonl").read_text().splitlines()]
    assert len(recs) == 3 and all(set(r["model"]) == set(FIELDS) for r in recs)
    assert len({r["model"]["ball.mass"] for r in recs}) == 3 and len(recs[0]["model"]["controller.kp"]) == 4
    mc, tc = physics_configs("v3")  # the default physics, which the run uses
    d = draw(resolve_model_noise("small"), recs[1]["seed"], mc, tc)
    assert recs[1]["model"] == json.loads(json.dumps(d.record()))
    rob = json.loads((tmp_path / "robustness.json").read_text())
    assert set(rob["shifts"]) == {"ball.mass", "controller.kp"}
    assert [r["shift"] for r in rob["shifts"]["ball.mass"]] == [-0.05, 0.05]
    assert rob["rollouts"] == 2 and rob["nominal_mean_duration"] > 0 and "worst_kept" in rob
    assert rob["trained_model_noise"]["controller.kp"]["std"] == 0.02


def test_a_study_under_model_noise_keeps_robustness_in_its_per_run_file(tmp_path):
    """benchmark.study under +experiment=robust: the per-run file carries the run's robustness.json
    (a clean checkout has no run directory), made under drawn models."""
    conf = tmp_path / "conf" / "study"
    conf.mkdir(parents=True)
    (conf / "small.yaml").write_text(
        "seeds: 0\noverrides: [+experiment=robust, robustness.rollouts=2, 'robustness.parameters=[ball.mass]', "
        "updates=1, rollouts_per_update=3, eval_rollouts=2, env.time_limit=1.0]\nlearners: {random: {algo: random}}\n")
    proc = subprocess.run([sys.executable, "-m", "benchmark.study", "study=small", f"hydra.searchpath=[file://{conf.parent}]",
                           f"out={tmp_path / 'small'}", f"runs={tmp_path / 'runs'}"], cwd=REPO, capture_output=True,
                          text=True, timeout=900)
    assert proc.returncode == 0, proc.stderr[-3000:]
    per_run = json.loads((tmp_path / "small" / "random" / "seed0.json").read_text())
    assert set(per_run["robustness"]["shifts"]) == {"ball.mass"} and per_run["robustness"]["rollouts"] == 2
    assert per_run["robustness"]["trained_model_noise"]["ball.mass"]["std"] > 0  # trained on drawn models


def test_the_fingerprint_holds_model_noise_in_one_form_whatever_its_spelling():
    """A job's definition hashes benchmark.train.fingerprint: the same spec spelled nested (the
    command line's), with flat dotted names or with the fingerprint's own keys gives one
    fingerprint, so the committed studies' definitions stay theirs."""
    from hydra import compose, initialize_config_dir
    from omegaconf import OmegaConf

    from benchmark import train

    with initialize_config_dir(config_dir=train.CONFIG_DIR, version_base="1.3"):
        cfg = compose("train", overrides=["+experiment=robust", "algo=cmaes", "env.model_noise.ball.mass.std=0.03",
                                          "env.model_noise.controller.latency_ms.high=2"])
    cfg, _ = train.resolve(cfg)
    fp = train.fingerprint(cfg)
    assert fp["env"]["model_noise"]["ball_mass"] == {"kind": None, "std": 0.03, "low": None, "high": None}
    assert fp["env"]["model_noise"]["kp"] == {"kind": None, "std": None, "low": None, "high": None}
    assert set(fp["env"]["model_noise"]) == {"preset", *train.MODEL_NOISE_KEYS.values()}
    plain = OmegaConf.to_container(cfg, resolve=True)
    unset = {"kind": None, "std": None, "low": None, "high": None}
    spellings = [
        {"preset": "small", "ball.mass": {"std": 0.03}, "controller.latency_ms": {"high": 2}},
        {"preset": "small", **{k: dict(unset) for k in train.MODEL_NOISE_KEYS.values()},
         "ball_mass": {**unset, "std": 0.03}, "latency_ms": {**unset, "high": 2}},
    ]
    for spec in spellings:
        other = json.loads(json.dumps(plain))
        other["env"]["model_noise"] = spec
        assert train.fingerprint(OmegaConf.create(other)) == fp, spec


# --- refused before any simulation ---------------------------------------------------------------


@pytest.mark.parametrize("spec, field", [
    ({"ball.mass": {"std": -0.01}}, "model_noise.ball.mass.std"),
    ({"ball": {"mass": {"std": 0.6}}}, "model_noise.ball.mass.std"),  # 1 - 2 std < 0: a negative mass
    ({"ball.radius": {"low": 0.0, "high": 1.1}}, "model_noise.ball.radius.low"),
    ({"funnel.friction": {"low": 1.2, "high": 1.1}}, "model_noise.funnel.friction"),
    ({"contact": {"timeconst": {"std": float("nan")}}}, "model_noise.contact.timeconst.std"),
    ({"controller.latency_ms": {"low": 0, "high": 3}}, "model_noise.controller.latency_ms.high"),
    ({"controller.latency_ms": {"low": -1, "high": 1}}, "model_noise.controller.latency_ms.low"),
    ({"controller": {"latency_ms": {"std": 1}}}, "model_noise.controller.latency_ms"),
    ({"controller.kp": {"std": 0.1, "low": 0.9}}, "model_noise.controller.kp"),
    ({"ball.mas": {"std": 0.1}}, "model_noise.ball.mas"),
    ({"ball_mass": {"std": 0.1}}, "model_noise.ball_mass"),  # one name per quantity: its dotted one
    ({"preset": "medium"}, "model_noise.preset"),
])
def test_out_of_range_specs_are_refused_naming_the_field(spec, field, monkeypatch):
    def no_simulation(*a, **kw):
        raise AssertionError("simulated")

    monkeypatch.setattr(Simulator, "rollout", no_simulation)
    with pytest.raises(ModelNoiseError, match=field.replace(".", r"\.")):
        resolve_model_noise(spec)
    with pytest.raises(ValueError, match=field.replace(".", r"\.")):
        JugglingEpisodicEnv(population=2, model_noise=spec)


def test_specs_the_model_cannot_represent_are_refused():
    mc0, _ = physics_configs("v0")  # 2 ms steps and 4 ms contacts, at MuJoCo's limit of 2 steps
    with pytest.raises(ValueError, match=r"model_noise\.contact\.timeconst"):
        Simulator(mc0, model_noise="small")


def test_a_latency_between_physics_steps_takes_effect_at_the_next_step():
    """The controller reads the set-point at physics steps: on a 2 ms step (v0, v3) a latency of
    up to 1 ms is 0 or 1 step (2 ms), uniformly; on 1 ms and 0.5 ms steps the multiples are exact."""
    from envs.model_noise import latency_steps

    assert [latency_steps(ms, 2.0) for ms in (0.0, 0.5, 1.0, 2.0)] == [0, 1, 1, 1]
    assert [latency_steps(ms, 0.5) for ms in (0.0, 0.5, 1.0, 1.5, 2.0)] == [0, 1, 2, 3, 4]
    assert latency_steps(1.0, physics_configs("v2")[0].physics.timestep * 1e3) == 2  # 0.0005 s x 1e3 rounds
    tc = physics_configs("v3")[1]
    for version, expect in (("v0", {0.0, 2.0}), ("v3", {0.0, 2.0}), ("v1", {0.0, 1.0}), ("v2", {0.0, 0.5, 1.0})):
        mc = physics_configs(version)[0]
        got = {draw(resolve_model_noise({"controller.latency_ms": {"low": 0, "high": 1}}), s, mc, tc)
               ["controller.latency_ms"] for s in range(60)}
        assert got == expect, (version, got)
    sim = Simulator(physics_configs("v3")[0], model_noise="small", num_threads=1)  # the small preset on v3
    sim.close()


def test_the_command_line_refuses_a_bad_spec_in_one_line(tmp_path):
    run_dir = tmp_path / "run"
    proc = subprocess.run([sys.executable, "-m", "benchmark.train", "env.model_noise.ball.mass.std=-1",
                           "updates=1", f"hydra.run.dir={run_dir}"], cwd=REPO, capture_output=True, text=True,
                          timeout=300)
    assert proc.returncode == 2, proc.stderr[-2000:]
    lines = proc.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("error: env.model_noise.ball.mass.std = -1.0 is out of range"), lines
    assert not run_dir.exists()


def test_the_commands_take_the_preset_shorthand_and_refuse_a_typo_at_compose():
    from hydra import compose, initialize_config_dir
    from hydra.errors import ConfigCompositionException
    from omegaconf import OmegaConf

    import benchmark.analysis.schemas  # noqa: F401  (registers the speed and robustness schemas)
    import benchmark.train  # noqa: F401  (registers the train and learner schemas)
    from benchmark.cli import preset_shorthand
    from benchmark.train import CONFIG_DIR

    with initialize_config_dir(config_dir=CONFIG_DIR, version_base="1.3"):
        for name in ("evaluate", "speed", "robustness"):
            cfg = compose(name, overrides=preset_shorthand(["model_noise=small", "model_noise.ball.mass.std=0.03"]))
            spec = resolve_model_noise(OmegaConf.to_container(cfg.model_noise))
            assert spec["ball.mass"].std == 0.03 and spec["controller.kp"] == MODEL_NOISE_PRESETS["small"]["controller.kp"]
            with pytest.raises(ConfigCompositionException, match="mas"):
                compose(name, overrides=["model_noise.ball.mas.std=1"])
        cfg = compose("train", overrides=preset_shorthand(["env.model_noise=large"]))
        assert resolve_model_noise(OmegaConf.to_container(cfg.env.model_noise)) == MODEL_NOISE_PRESETS["large"]


def test_the_preset_shorthand():
    from benchmark.cli import preset_shorthand

    assert preset_shorthand(["env.model_noise=small", "model_noise=none,large", "env.model_noise.controller.kp.std=0.1",
                             "a=b"]) == ["env.model_noise.preset=small", "model_noise.preset=none,large",
                                         "env.model_noise.controller.kp.std=0.1", "a=b"]


# --- the spec parser, fuzzed -----------------------------------------------------------------------

_num = st.one_of(st.floats(allow_nan=True, allow_infinity=True, width=64), st.integers(-5, 5), st.none(),
                 st.booleans(), st.text(max_size=3))
_dist = st.one_of(st.none(), st.text(max_size=3), st.dictionaries(
    st.sampled_from(["std", "low", "high", "kind", "sd"]), st.one_of(_num, st.sampled_from(["normal", "uniform", "x"])),
    max_size=4))
_spec = st.one_of(st.sampled_from(["none", "small", "large", "huge"]), st.none(),
                  st.dictionaries(st.sampled_from(list(FIELDS) + ["preset", "mass", "ball_mass"]),
                                  st.one_of(_dist, st.sampled_from(["none", "small", "large"])), max_size=5))


@settings(max_examples=30, deadline=2000, suppress_health_check=[HealthCheck.too_slow])
@given(_spec)
def test_fuzzed_specs_are_refused_with_a_named_field_or_draw_within_range(spec):
    try:
        cfg = resolve_model_noise(spec)
    except ModelNoiseError as exc:
        assert str(exc).startswith(("model_noise", "unknown key")) and "\n" not in str(exc)
        return
    assert isinstance(cfg, ModelNoiseConfig) and check_model_noise(cfg) is cfg
    for name in FIELDS:
        lo, hi = cfg[name].support
        rng = LATENCY_RANGE_MS if name == "controller.latency_ms" else FACTOR_RANGE
        assert rng[0] <= lo <= hi <= rng[1], (name, lo, hi)
    mc, tc = physics_configs("v1")
    d = draw(cfg, 3, mc, tc)
    assert 0.025 <= d["ball.mass"] <= 0.1 and d["controller.latency_ms"] in (0.0, 1.0, 2.0)


def test_every_preset_is_valid_and_none_is_nominal():
    assert MODEL_NOISE_PRESETS["none"].is_none
    for name, cfg in MODEL_NOISE_PRESETS.items():
        assert check_model_noise(cfg) is cfg, name
    assert not MODEL_NOISE_PRESETS["small"].is_none and not MODEL_NOISE_PRESETS["large"].is_none


# --- the step-based env shares the draws ----------------------------------------------------------


@pytest.mark.parametrize("model_noise", ["none", "large"])
def test_the_step_env_with_zero_residual_runs_the_episodic_env_rollouts_on_the_same_models(model_noise):
    """Episode seed s of the step env runs the model (latency included) of the episodic env's
    rollout seed s: with a zero residual, the same durations, bit for bit."""
    from envs.stepwise import StepCore

    n = 4
    ep = JugglingEpisodicEnv(population=n, time_limit=2.0, model_noise=model_noise, num_threads=1, seed=30)
    core = StepCore(n, control_hz=50, reference="hand_tuned", time_limit=2.0, model_noise=model_noise, seed=30,
                    num_threads=2)
    try:
        out = ep.step(TensorDict({"action": named("hand_tuned").expand(n, -1).clone()}, batch_size=[n]))["next"]
        core.reset()
        if model_noise != "none":
            rec = core.model_records()
            for k in rec:
                assert same_bits(rec[k], out["model", k].numpy()), k
            assert rec["controller.latency_ms"].ravel().tolist() != [0.0] * n  # the latency path is exercised
        done, dur = np.zeros(n, bool), np.zeros(n)
        while not done.all():
            _, term, trunc = core.step(np.zeros((n, 4)))
            dur = np.where(done, dur, core.duration())
            done |= term | trunc
            if (term | trunc).any() and not done.all():
                core.reset(term | trunc)  # finished sub-envs start new episodes (their durations are kept)
        assert same_bits(dur, out["duration"].reshape(-1).numpy())
    finally:
        ep.close()
        core.close()


def test_the_step_env_outputs_each_episodes_model():
    from torchrl.envs.utils import check_env_specs

    from envs.stepwise import JugglingStepEnv

    env = JugglingStepEnv(2, time_limit=0.2, model_noise="small", num_threads=1, seed=9)
    try:
        check_env_specs(env)
        env.set_seed(9)
        td = env.reset()
        mc, tc = physics_configs("v1")
        assert td["model", "ball.mass"][1, 0].item() == draw(resolve_model_noise("small"), 10, mc, tc)["ball.mass"]
    finally:
        env.close()


def test_robustness_shifts_and_parameters_have_one_check_for_train_and_the_command():
    import pytest

    from benchmark.contract import TrainConfigError
    from benchmark.train import check_robustness_config
    from envs.model_shift import PARAMETERS, check_shifts_and_parameters

    assert check_shifts_and_parameters([-0.05, 0.05], None) == ([-0.05, 0.05], list(PARAMETERS))
    for shifts in ([], [0.5], [True], ["0.1"]):
        with pytest.raises(ValueError, match=r"^shifts must be a non-empty list of numbers in \(-0.5, 0.5\)"):
            check_shifts_and_parameters(shifts, None)
    with pytest.raises(TrainConfigError, match=r"^robustness.shifts must be a non-empty list"):
        check_robustness_config({"shifts": [0.7]})
    with pytest.raises(TrainConfigError, match=r"^robustness.parameters: unknown \['ball.colour'\]"):
        check_robustness_config({"parameters": ["ball.colour"]})
    with pytest.raises(TrainConfigError, match=r"^robustness.parameters: unknown \[\]; allowed a non-empty"):
        check_robustness_config({"parameters": []})


def test_every_perturbable_parameter_has_one_dotted_name_everywhere():
    """envs.config.PERTURBABLE is the one table: the shifts, the model noise spec and its schema,
    the records and the drawn models follow it, each parameter by its dotted config name."""
    from benchmark.schemas import ModelNoiseNode
    from envs.config import PERTURBABLE, scaled
    from envs.model_noise import LATENCY, RECORD_WIDTHS
    from envs.model_shift import PARAMETERS, check_shifts_and_parameters

    def leaves(obj, prefix=""):
        out = {}
        for f in dataclasses.fields(obj):
            v = getattr(obj, f.name)
            out.update(leaves(v, f"{prefix}{f.name}.") if dataclasses.is_dataclass(v) else {prefix + f.name: v})
        return out

    mc, tc = physics_configs("v3")
    names = [p.name for p in PERTURBABLE]
    assert list(FIELDS) == names + [LATENCY] and list(RECORD_WIDTHS) == list(FIELDS)
    assert set(PARAMETERS) <= set(names) and check_shifts_and_parameters([0.1], names)[1] == names
    spec = OmegaConf.to_container(OmegaConf.structured(ModelNoiseNode))
    assert sorted(k for k in _dotted_leaves(spec) if k != "preset") == sorted(FIELDS)
    for p in PERTURBABLE:
        # a shift changes the fields the parameter names, and only those
        m2, t2 = scaled(mc, tc, p.name, 1.1)
        changed = {k for k, v in {**leaves(m2), **{f"task.{k}": v for k, v in leaves(t2).items()}}.items()
                   if v != {**leaves(mc), **{f"task.{k}": v for k, v in leaves(tc).items()}}[k]}
        assert changed == set(p.paths), (p.name, changed)
        # a draw of this parameter alone moves it in the record and, but for the launcher, in the model
        sim = Simulator(mc, tc, num_threads=1, model_noise={p.name: {"std": 0.1}})
        try:
            d = sim.draw_model(3)
            assert [k for k, v in d.record().items() if v != _nominal(mc, tc)[k]] == [p.name]
            drawn = sim._model_pool.apply(0, d)
            moved = [a for a in ("actuator_gainprm", "geom_friction", "geom_size", "geom_solref", "body_mass")
                     if not np.array_equal(getattr(drawn, a), getattr(sim.model, a))]
            assert bool(moved) == (not p.name.startswith("task.")), (p.name, moved)
        finally:
            sim.close()


def _dotted_leaves(tree, prefix=""):
    out = []
    for k, v in tree.items():
        if isinstance(v, dict) and set(v) != {"kind", "std", "low", "high"}:
            out += _dotted_leaves(v, f"{prefix}{k}.")
        else:
            out.append(prefix + k)
    return out


def _nominal(mc, tc):
    from envs.model_noise import nominal_draw

    return nominal_draw(mc, tc).record()
