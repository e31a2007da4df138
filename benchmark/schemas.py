"""The dataclasses behind the YAML files under configs/, registered in Hydra's ConfigStore.

BenchMARL's pattern: each YAML's defaults list names its schema, so a typo'd key or a value of the
wrong type fails when Hydra composes the config, and the YAML holds the dataclass's defaults
(tests/test_configs.py checks every file). The training run's and the learners' schemas are
registered by benchmark.train (TrainConfig, one `algo/schema_<name>` per registered learner); the
robot server's configs (configs/server.yaml, configs/backend/, configs/env/wam.yaml) belong to
envs.hardware. Ranges are checked by the commands themselves (one message naming the key).
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field
from typing import Any, Optional

from hydra.core.config_store import ConfigStore


def noise_node() -> type:
    """envs.config.NoiseConfig's fields as a mutable schema (NoiseConfig is frozen, and a frozen
    schema would make every command-line override of noise.* fail)."""
    from envs.config import NoiseConfig

    return dataclasses.make_dataclass(
        "NoiseNode", [(f.name, float, field(default=f.default)) for f in dataclasses.fields(NoiseConfig)])


def sparse_node(cls: type, instance: Any = None) -> type:
    """A schema with every field of the (nested, frozen) envs.config dataclass `cls`, each None by
    default: `model.ball.mass=0.057` sets one field, a typo (`model.ball.mas`) fails at compose,
    and the fields left None keep the physics version's values (envs.config.env_configs)."""
    fields = []
    instance = cls() if instance is None else instance
    for f in dataclasses.fields(cls):
        value = getattr(instance, f.name)
        if dataclasses.is_dataclass(value):
            sub = sparse_node(type(value), value)
            fields.append((f.name, sub, field(default_factory=sub)))
        else:
            fields.append((f.name, Any, field(default=None)))
    return dataclasses.make_dataclass(f"Sparse{cls.__name__}", fields)


def _sparse(name: str) -> type:
    import envs.config

    return sparse_node(getattr(envs.config, name))


ModelFields = _sparse("ModelConfig")
TaskFields = _sparse("TaskConfig")


@dataclass
class DistNode:
    """One envs.model_noise parameter: std (a normal factor, truncated at +-2 std) or low, high
    (uniform; latency_ms in ms); null keeps the preset's."""

    kind: Optional[str] = None  # normal | uniform (null: from the keys given, else the preset's)
    std: Optional[float] = None
    low: Optional[float] = None
    high: Optional[float] = None


def model_noise_node() -> type:
    """envs.model_noise's spec as a schema: `preset` and one DistNode per parameter, so that
    env.model_noise.ball_mass.std=0.03 sets one field and a typo fails at compose.
    `env.model_noise=small` is short for env.model_noise.preset=small (benchmark.cli)."""
    from envs.model_noise import FIELDS

    fields = [("preset", str, field(default="none"))]
    fields += [(name, DistNode, field(default_factory=DistNode)) for name in FIELDS]
    return dataclasses.make_dataclass("ModelNoiseNode", fields)


ModelNoiseNode = model_noise_node()


def model_noise_is_none(spec: Any) -> bool:
    """True for the schema's default (preset none, no field set): the nominal model."""
    if spec is None or spec == "none":
        return True
    if not isinstance(spec, dict):
        return False
    rest = {k: v for k, v in spec.items() if k != "preset"}
    return spec.get("preset", "none") in (None, "none") and all(
        v is None or (isinstance(v, dict) and all(x is None for x in v.values())) for v in rest.values())


@dataclass
class SimEnvConfig:
    """configs/env/sim.yaml: envs.JugglingEpisodicEnv (the runner adds population, noise, seed)."""

    _target_: str = "envs.JugglingEpisodicEnv"
    time_limit: float = 10.0  # s: rollouts stop after 10 s of juggling ([thesis] 6.2)
    reward_threshold: float = 0.6  # m: a ball below this has dropped ([thesis])
    num_threads: Optional[int] = None  # C threads per batch (null: every CPU this process may use)
    physics: str = "v1"  # the physics version (envs.config.PHYSICS_VERSIONS)
    model: Any = field(default_factory=ModelFields)  # ModelConfig fields, e.g. env.model.ball.mass=0.057
    task: Any = field(default_factory=TaskFields)  # TaskConfig fields, e.g. env.task.release.height=2.9
    # per-rollout model draws (envs.model_noise): env.model_noise=small, env.model_noise.ball_mass.std=0.03
    model_noise: Any = field(default_factory=ModelNoiseNode)


@dataclass
class EvaluateConfig:
    """configs/evaluate.yaml: python -m benchmark.evaluate."""

    policy: str = "hand_tuned"  # a named policy (ignored when params is set)
    params: Optional[str] = None  # or a saved vector: .json, .npy, .pt
    rollouts: int = 30
    duration: float = 10.0  # s per rollout
    seed: int = 0  # rollout k uses seed + k
    num_threads: Optional[int] = None
    out: Optional[str] = None  # JSON path (null: evaluate.json in the run directory)
    physics: str = "v1"  # the physics version; hand_tuned is that version's
    model: Any = field(default_factory=ModelFields)  # ModelConfig fields (model.ball.mass=0.057)
    task: Any = field(default_factory=TaskFields)  # TaskConfig fields
    model_noise: Any = field(default_factory=ModelNoiseNode)  # envs.model_noise (model_noise=small)
    noise: Any = None  # the noise group


@dataclass
class CameraConfig:
    lookat: list[float] = field(default_factory=lambda: [0.45, 0.0, 1.05])
    distance: float = 2.4
    azimuth: float = 120.0
    elevation: float = -8.0


@dataclass
class RenderConfig:
    """configs/render.yaml: python -m benchmark.render."""

    policy: str = "hand_tuned"
    params: Optional[str] = None
    duration: float = 4.0  # s simulated
    seed: int = 0
    fps: int = 30
    width: int = 640
    height: int = 480
    camera: CameraConfig = field(default_factory=CameraConfig)
    out: Optional[str] = None  # .mp4 or .gif (null: rollout.mp4 in the run directory)
    frame_at: Optional[float] = None  # also save one PNG frame at this time (s)
    physics: str = "v1"
    model: Any = field(default_factory=ModelFields)
    task: Any = field(default_factory=TaskFields)
    noise: Any = None


@dataclass
class SpeedConfig:
    """configs/speed.yaml: python -m benchmark.speed."""

    population: int = 25
    perturbation: float = 0.002
    duration: float = 10.0
    seed: int = 0
    threads: list[int] = field(default_factory=lambda: [1, 2])
    warmstart: bool = False
    runs: int = 3
    repeats: int = 5
    stepwise_rollouts: int = 5
    stepwise_repeats: int = 3
    stepwise_module: Optional[str] = "benchmark.speed_stepwise"
    out: str = "results/speed.json"
    physics: str = "v1"  # the physics version; the batch is near that version's hand_tuned
    model: Any = field(default_factory=ModelFields)  # ModelConfig fields (model.ball.mass=0.057)
    task: Any = field(default_factory=TaskFields)  # TaskConfig fields
    model_noise: Any = field(default_factory=ModelNoiseNode)  # envs.model_noise (model_noise=small)
    noise: Any = None


def _contacts(tc: float, ratio: float = 1.0, **extra) -> dict:
    ball = {"solref": [tc, ratio], **extra.get("ball", {})}
    return {"ball": ball, "funnel": {"solref": [tc, ratio]}, "floor": {"solref": [tc, ratio]}}


@dataclass
class ConvergenceConfig:
    """configs/convergence.yaml: python -m benchmark.convergence."""

    policies: list[str] = field(default_factory=lambda: [
        "expert_init", "hand_tuned@v0", "hand_tuned@v1", "results/train/study_5000/ereps/seed0.json"])
    rollouts: int = 100
    duration: float = 10.0
    seed: int = 0
    bootstrap: int = 2000
    steps: list[Any] = field(default_factory=lambda: [[0.002, 1], [0.001, 2], [0.0005, 4], [0.00025, 8]])
    integrators: list[str] = field(default_factory=lambda: ["Euler", "implicitfast"])
    families: dict[str, Any] = field(default_factory=lambda: {
        "v0": {"physics_version": "v0"},
        "tc10": {"physics_version": "v0", **_contacts(0.01)},
        "tc20": {"physics_version": "v0", **_contacts(0.02)},
        "v1": {"physics_version": "v1"},
        "mr": {"physics_version": "v0", "ball": {"solref": [-160000, -200]},
               "funnel": {"solref": [-16000, -300]}, "floor": {"solref": [-16000, -200]}},
    })
    only: Optional[list[str]] = None
    num_threads: Optional[int] = None
    out: str = "results/convergence.json"
    figure: Optional[str] = "results/convergence.png"
    noise: Any = None


@dataclass
class CalibrateConfig:
    """configs/calibrate.yaml: python -m benchmark.calibrate."""

    base: dict[str, Any] = field(default_factory=lambda: {
        "physics_version": "v0", "physics": {"timestep": 0.0005, "substeps": 4, "integrator": "Euler"}})
    axes: list[Any] = field(default_factory=lambda: [
        {"field": "contact.solref", "values": [[0.01, 1.0], [0.0125, 1.0], [0.015, 1.0], [0.0175, 1.0],
                                               [0.0125, 1.5], [0.015, 1.5]]},
        {"field": "funnel.friction", "values": [[1.0, 0.005, 0.0001], [0.7, 0.005, 0.0001]]},
        {"field": "ball.friction", "values": [[0.0001, 0.0001, 0.05], [0.0001, 0.0001, 0.005]]},
        {"field": "task.release.time", "values": [-0.17]},
    ])
    rollouts: int = 60
    duration: float = 10.0
    seed: int = 0
    acc_policies: list[str] = field(default_factory=lambda: ["expert_init", "hand_tuned@v0"])
    acc_seconds: float = 5.0
    settle_tolerance: float = 0.005
    hold_time: Optional[float] = None
    choose: bool = True
    num_threads: Optional[int] = None
    out: str = "results/calibration.json"
    noise: Any = None


@dataclass
class RobustnessConfig:
    """configs/robustness.yaml: python -m benchmark.robustness."""

    policy: str = "hand_tuned"
    params: Optional[str] = None
    physics: Optional[str] = None
    rollouts: int = 30
    duration: float = 10.0
    seed: int = 0
    shifts: list[float] = field(default_factory=lambda: [-0.10, -0.05, -0.02, 0.02, 0.05, 0.10])
    parameters: list[str] = field(default_factory=lambda: [
        "controller.kp", "controller.kd", "funnel.friction", "ball.mass", "ball.radius",
        "contact.timeconst", "task.release.height"])
    num_threads: Optional[int] = None
    out: Optional[str] = None
    figure: Optional[str] = None
    model_noise: Any = field(default_factory=ModelNoiseNode)  # envs.model_noise (model_noise=small)
    noise: Any = None


#: config file (relative to configs/) -> its schema, for the commands and tests/test_configs.py
COMMANDS = {"evaluate.yaml": EvaluateConfig, "render.yaml": RenderConfig, "speed.yaml": SpeedConfig,
            "convergence.yaml": ConvergenceConfig, "calibrate.yaml": CalibrateConfig,
            "robustness.yaml": RobustnessConfig}


def register() -> None:
    cs = ConfigStore.instance()
    cs.store(group="noise", name="schema", node=noise_node())
    cs.store(group="env", name="schema_sim", node=SimEnvConfig)
    for path, node in COMMANDS.items():
        cs.store(name=f"{path.removesuffix('.yaml')}_schema", node=node)


register()
