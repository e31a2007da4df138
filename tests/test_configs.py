"""Every YAML under configs/ holds its dataclass's defaults, and names it (Hydra's ConfigStore)."""

from __future__ import annotations

import dataclasses
import importlib
import inspect
import shutil
from pathlib import Path

import pytest
from hydra import compose, initialize_config_dir
from hydra.errors import ConfigCompositionException
from omegaconf import OmegaConf

import algos
from benchmark import schemas, train
from benchmark.analysis import schemas as analysis_schemas
from benchmark.trainers import EpisodicTrainer

COMMANDS = {**schemas.COMMANDS, **analysis_schemas.COMMANDS}  # config file -> its schema

CONFIGS = Path(train.CONFIG_DIR)
# not checked here: the robot server's (envs.hardware, its own tests), the study command's primary
# config and the studies (tests/test_study.py composes and validates every one)
OTHERS = {"server.yaml", "backend/sim.yaml", "backend/wam.yaml", "env/wam.yaml", "studies.yaml"} | {
    str(p.relative_to(CONFIGS)) for p in (CONFIGS / "study").glob("*.yaml")}


def defaults_of(cls) -> dict:
    return OmegaConf.to_container(OmegaConf.structured(cls))


def values(path: str, drop=("defaults", "hydra")) -> dict:
    return {k: v for k, v in OmegaConf.to_container(OmegaConf.load(CONFIGS / path)).items() if k not in drop}


def expected(path: str) -> dict:
    """The defaults the file must hold, from its dataclass."""
    from envs.config import NOISE_PRESETS

    if path == "train.yaml":
        return defaults_of(train.TrainConfig)
    if path in COMMANDS:
        return {k: v for k, v in defaults_of(COMMANDS[path]).items() if k != "noise"}
    if path.startswith("noise/"):
        return dataclasses.asdict(NOISE_PRESETS[Path(path).stem])
    if path == "env/sim.yaml":
        return defaults_of(schemas.SimEnvConfig)
    if path == "env/contextual.yaml":  # its context_noise comes from the env/context_noise group
        return {k: v for k, v in defaults_of(schemas.ContextualEnvConfig).items() if k != "context_noise"}
    if path == "env/context_noise/default.yaml":
        return defaults_of(schemas.ContextNoiseNode)
    if path == "env/context_noise/none.yaml":
        from envs.contextual import resolve_context_noise

        return dataclasses.asdict(resolve_context_noise("none"))
    if path.startswith("algo/"):
        name = values(path)["name"]
        module = values(path).get("module")
        if module:  # a plug-in: its module registers it
            importlib.import_module(module)
            cls = algos.config_class(name)
            return {"name": name, "module": module, **{f.name: f.default for f in dataclasses.fields(cls)
                                                       if f.name not in train.RUN_SET}}
        return {k: v for k, v in defaults_of(train.algo_node(name)).items() if k != "module"}
    if path.startswith("launcher/"):  # the study command's launchers
        from benchmark import study

        return dataclasses.asdict(study.LAUNCHERS[Path(path).stem]())
    if path == "experiment/thesis.yaml":  # the thesis protocol: the episodic defaults, spelled out
        tc = defaults_of(train.TrainConfig)
        return {"rollouts_per_update": EpisodicTrainer.defaults["rollouts_per_update"], "updates": tc["updates"],
                "eval_rollouts": tc["eval_rollouts"], "env": {"time_limit": defaults_of(schemas.SimEnvConfig)["time_limit"]}}
    if path == "experiment/robust.yaml":  # the thesis protocol under model noise, with the end-of-run robustness
        tc = defaults_of(train.TrainConfig)
        rc = defaults_of(train.RobustnessEvalConfig)
        return {"rollouts_per_update": EpisodicTrainer.defaults["rollouts_per_update"], "updates": tc["updates"],
                "eval_rollouts": tc["eval_rollouts"],
                "env": {"time_limit": defaults_of(schemas.SimEnvConfig)["time_limit"], "model_noise": {"preset": "small"}},
                "robustness": rc}
    raise AssertionError(f"configs/{path} has no dataclass in this test: add it (or to OTHERS, saying why)")


ALL = sorted(str(p.relative_to(CONFIGS)) for p in CONFIGS.rglob("*.yaml"))


@pytest.mark.parametrize("path", [p for p in ALL if p not in OTHERS])
def test_every_yaml_equals_its_dataclass_defaults(path):
    exp = expected(path)
    # the sparse model/task field schemas (every envs.config field, None) live in the schema only
    for key in ("model", "task", "model_noise"):
        if isinstance(exp.get(key), dict) and key not in values(path):
            sub = exp.pop(key)
            if key == "model_noise":  # envs.model_noise's spec: preset none, every field unset
                assert sub.pop("preset") == "none", f"{path}: model_noise's preset is not none"
            assert not _leaves(sub), f"{path}: {key} has set fields in its schema"
    assert values(path) == exp


def _leaves(tree: dict) -> list:
    return [v for x in tree.values() for v in (_leaves(x) if isinstance(x, dict) else [x]) if v is not None]


def test_the_model_and_task_schemas_cover_every_envs_config_field():
    """Every ModelConfig / TaskConfig field is settable from the command line, a typo fails at compose."""
    from envs.config import ModelConfig, TaskConfig

    def names(obj, prefix=""):
        out = []
        for f in dataclasses.fields(obj):
            v = getattr(obj, f.name)
            out += names(v, f"{prefix}{f.name}.") if dataclasses.is_dataclass(v) else [prefix + f.name]
        return out

    for cls, node in ((ModelConfig, schemas.ModelFields), (TaskConfig, schemas.TaskFields)):
        assert names(cls()) == names(node())
    cfg = compose_cmd("evaluate", ["model.ball.mass=0.057", "task.release.height=2.9"])
    assert cfg.model.ball.mass == 0.057 and cfg.task.release.height == 2.9 and cfg.model.ball.radius is None
    with pytest.raises(ConfigCompositionException):
        compose_cmd("evaluate", ["model.ball.mas=0.057"])


def compose_cmd(name, overrides):
    from hydra import compose, initialize_config_dir

    with initialize_config_dir(config_dir=str(CONFIGS), version_base="1.3"):
        return compose(name, overrides=overrides)


def test_the_thesis_defaults_and_the_yaml_agree():
    # EpisodicTrainer.defaults fill the keys train.yaml leaves null: the documented thesis values
    assert EpisodicTrainer.defaults == {"rollouts_per_update": 25, "init.policy": "expert_init",
                                        "init.std_rad": 0.005, "init.std_s": 0.005, "out_of_bounds": "clip"}
    from envs.config import NoiseConfig, task_config

    assert dataclasses.asdict(NoiseConfig()) == values("noise/default.yaml")
    assert task_config().time_limit == values("env/sim.yaml")["time_limit"]
    params = inspect.signature(importlib.import_module("envs").JugglingEpisodicEnv.__init__).parameters
    assert {k for k in values("env/sim.yaml") if not k.startswith("_")} <= set(params)


def test_context_noise_presets_are_the_envs_default_and_none_and_fields_still_override():
    """configs/env/context_noise/: default is ContextNoiseConfig's defaults, none is
    resolve_context_noise('none'); env/context_noise=none composes to it, and a field set after the
    preset wins."""
    from envs.contextual import ContextNoiseConfig, resolve_context_noise

    assert values("env/context_noise/default.yaml") == dataclasses.asdict(ContextNoiseConfig())
    assert values("env/context_noise/none.yaml") == dataclasses.asdict(resolve_context_noise("none"))
    with initialize_config_dir(config_dir=str(train.CONFIG_DIR), version_base="1.3"):
        plain = compose("train", overrides=["env=contextual"])
        exact = compose("train", overrides=["env=contextual", "env/context_noise=none"])
        mixed = compose("train", overrides=["env=contextual", "env/context_noise=none",
                                            "env.context_noise.release_vel_std=0.02"])
    assert OmegaConf.to_container(plain.env.context_noise) == dataclasses.asdict(ContextNoiseConfig())
    assert OmegaConf.to_container(exact.env.context_noise) == {"release_pos_std": 0.0, "release_vel_std": 0.0,
                                                               "release_time_std": 0.0}
    assert OmegaConf.to_container(mixed.env.context_noise)["release_vel_std"] == 0.02


def test_the_contextual_env_schema_is_the_sim_schema_and_the_envs_context_noise():
    """env=contextual has every key of env=sim, and its context_noise node ContextNoiseConfig's fields
    and defaults; both YAMLs' keys are arguments of their env classes."""
    from envs.contextual import ContextNoiseConfig, JugglingContextualEpisodicEnv

    sim, ctx = defaults_of(schemas.SimEnvConfig), defaults_of(schemas.ContextualEnvConfig)
    assert {k: v for k, v in ctx.items() if k not in ("_target_", "context_noise")} == \
        {k: v for k, v in sim.items() if k != "_target_"}
    assert ctx["context_noise"] == dataclasses.asdict(ContextNoiseConfig())
    assert ctx["_target_"] == f"{JugglingContextualEpisodicEnv.__module__}.{JugglingContextualEpisodicEnv.__name__}"
    params = inspect.signature(JugglingContextualEpisodicEnv.__init__).parameters
    assert "context_noise" in params and values("env/contextual.yaml").keys() - {"_target_", "context_noise"} <= \
        inspect.signature(importlib.import_module("envs").JugglingEpisodicEnv.__init__).parameters.keys()


def test_every_yaml_with_a_dataclass_names_its_schema():
    for path in ALL:
        if path in OTHERS or path.startswith(("experiment/", "launcher/", "env/context_noise/")):
            continue  # launcher/: benchmark.study checks them against its dataclasses when it loads them;
            # env/context_noise/: merged into env=contextual's typed node (schemas.ContextNoiseNode)
        raw = OmegaConf.to_container(OmegaConf.load(CONFIGS / path))
        if raw.get("module"):  # a plug-in's learner is registered only when its module is imported
            continue
        names = [d.removeprefix("/").removesuffix("@_here_") for d in raw.get("defaults", []) if isinstance(d, str)]
        assert any(n.endswith("_schema") for n in names), path


def test_a_typo_in_a_yaml_fails_when_hydra_composes_it(tmp_path):
    conf = tmp_path / "configs"
    shutil.copytree(CONFIGS, conf)
    text = (conf / "algo" / "cmaes.yaml").read_text()
    (conf / "algo" / "cmaes.yaml").write_text(text.replace("options: null", "optoins: null"))
    (conf / "noise" / "default.yaml").write_text((conf / "noise" / "default.yaml").read_text()
                                                 .replace("release_vel_std: 0.01", "release_vel_std: fast"))
    with initialize_config_dir(config_dir=str(conf), version_base="1.3"):
        with pytest.raises(ConfigCompositionException, match="optoins"):
            compose("train", overrides=["algo=cmaes"])
        with pytest.raises(ConfigCompositionException, match="release_vel_std"):
            compose("train", overrides=["algo=ereps"])
        compose("train", overrides=["algo=ereps", "noise=none"])  # the other files still compose
    (conf / "env" / "context_noise" / "none.yaml").write_text("release_vel_sd: 0.0\n")
    with initialize_config_dir(config_dir=str(conf), version_base="1.3"):
        with pytest.raises(ConfigCompositionException, match="release_vel_sd"):
            compose("train", overrides=["env=contextual", "env/context_noise=none"])
