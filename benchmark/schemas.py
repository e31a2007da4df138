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


@dataclass
class SimEnvConfig:
    """configs/env/sim.yaml: envs.JugglingEpisodicEnv (the runner adds population, noise, seed)."""

    _target_: str = "envs.JugglingEpisodicEnv"
    time_limit: float = 10.0  # s: rollouts stop after 10 s of juggling ([thesis] 6.2)
    reward_threshold: float = 0.6  # m: a ball below this has dropped ([thesis])
    num_threads: Optional[int] = None  # C threads per batch (null: every CPU this process may use)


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
    noise: Any = None


#: config file (relative to configs/) -> its schema, for the commands and tests/test_configs.py
COMMANDS = {"evaluate.yaml": EvaluateConfig, "render.yaml": RenderConfig, "speed.yaml": SpeedConfig}


def register() -> None:
    cs = ConfigStore.instance()
    cs.store(group="noise", name="schema", node=noise_node())
    cs.store(group="env", name="schema_sim", node=SimEnvConfig)
    for path, node in COMMANDS.items():
        cs.store(name=f"{path.removesuffix('.yaml')}_schema", node=node)


register()
