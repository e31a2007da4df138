"""The dataclasses behind the investigations' YAML files under configs/ (speed, convergence,
calibrate, robustness), registered in Hydra's ConfigStore as `<command>_schema`.

As the product's (benchmark.schemas, whose checks and sparse model nodes they use): each YAML's
defaults list names its schema, its `__post_init__` checks the ranges, and
benchmark.cli.check_command builds it from the composed config, so that an error names the
dotted key, its value and what is allowed.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any, Optional

from hydra.core.config_store import ConfigStore

from benchmark.schemas import (ModelFields, ModelNoiseNode, TaskFields, check_bool, check_int, check_number,
                               check_physics)
from benchmark.seeds import MAX_BATCH


def _check_list(obj: Any, name: str, check, what: str, allow_empty: bool = False) -> None:
    values = getattr(obj, name)
    if not isinstance(values, list) or (not values and not allow_empty) or not all(check(v) for v in values):
        raise ValueError(f"{name} must be a {'' if allow_empty else 'non-empty '}list of {what} (got {values!r})")


def _int_at_least(lo: int):
    return lambda v: isinstance(v, int) and not isinstance(v, bool) and v >= lo


@dataclass
class SpeedConfig:
    """configs/speed.yaml: python -m benchmark.analysis.speed."""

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
    stepwise_module: Optional[str] = "benchmark.analysis.speed_stepwise"
    out: str = "results/speed.json"
    physics: str = "v3"  # the physics version; the batch is near that version's hand_tuned
    model: Any = field(default_factory=ModelFields)  # ModelConfig fields (model.ball.mass=0.057)
    task: Any = field(default_factory=TaskFields)  # TaskConfig fields
    model_noise: Any = field(default_factory=ModelNoiseNode)  # envs.model_noise (model_noise=small)
    noise: Any = None

    def __post_init__(self) -> None:
        check_int(self, "population", 1, MAX_BATCH)
        check_number(self, "perturbation", ge=0.0)
        check_number(self, "duration", gt=0.0)
        check_int(self, "seed", 0)
        _check_list(self, "threads", _int_at_least(1), "ints >= 1")
        check_bool(self, "warmstart")
        check_int(self, "runs", 1)
        check_int(self, "repeats", 1)
        check_int(self, "stepwise_rollouts", 0)
        check_int(self, "stepwise_repeats", 0)
        check_physics(self)


def _contacts(tc: float, ratio: float = 1.0, **extra) -> dict:
    ball = {"solref": [tc, ratio], **extra.get("ball", {})}
    return {"ball": ball, "funnel": {"solref": [tc, ratio]}, "floor": {"solref": [tc, ratio]}}


def _is_step(v: Any) -> bool:
    return (isinstance(v, (list, tuple)) and len(v) == 2 and isinstance(v[0], (int, float)) and v[0] > 0
            and _int_at_least(1)(v[1]))


@dataclass
class ConvergenceConfig:
    """configs/convergence.yaml: python -m benchmark.analysis.convergence."""

    policies: list[str] = field(default_factory=lambda: [
        "expert_init", "hand_tuned@v0", "hand_tuned@v1", "results/studies/v0_budget/ereps_5000/seed0.json"])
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

    def __post_init__(self) -> None:
        from envs.config import INTEGRATORS

        _check_list(self, "policies", lambda v: isinstance(v, str), "policy names or files")
        check_int(self, "rollouts", 2)
        check_number(self, "duration", gt=0.0)
        check_int(self, "seed", 0)
        check_int(self, "bootstrap", 1)
        _check_list(self, "steps", _is_step, "[timestep s > 0, substeps >= 1] pairs")
        _check_list(self, "integrators", lambda v: v in INTEGRATORS, f"integrators of {list(INTEGRATORS)}")
        if self.only is not None:
            unknown = [f for f in self.only if f not in self.families]
            if unknown or not self.only:
                raise ValueError(f"only must be null or a non-empty list of families of {list(self.families)} "
                                 f"(got {self.only!r})")
        check_int(self, "num_threads", 1, allow_none=True)


@dataclass
class CalibrateConfig:
    """configs/calibrate.yaml: python -m benchmark.analysis.calibrate."""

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

    def __post_init__(self) -> None:
        for i, ax in enumerate(self.axes):
            if not isinstance(ax, dict) or set(ax) != {"field", "values"} or not ax["values"]:
                raise ValueError(f"axes[{i}] must be {{field: <dotted field>, values: [...]}} with values (got {ax!r})")
        check_int(self, "rollouts", 3)
        check_number(self, "duration", gt=0.0)
        check_int(self, "seed", 0)
        check_number(self, "acc_seconds", gt=0.0)
        check_number(self, "settle_tolerance", gt=0.0)
        check_number(self, "hold_time", gt=0.0, allow_none=True)
        check_bool(self, "choose")
        check_int(self, "num_threads", 1, allow_none=True)


@dataclass
class RobustnessConfig:
    """configs/robustness.yaml: python -m benchmark.analysis.robustness."""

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

    def __post_init__(self) -> None:
        from envs.model_shift import check_shifts_and_parameters

        check_int(self, "rollouts", 1)
        check_number(self, "duration", gt=0.0)
        check_int(self, "seed", 0)
        check_int(self, "num_threads", 1, allow_none=True)
        self.shifts, self.parameters = check_shifts_and_parameters(self.shifts, self.parameters)
        check_physics(self)


#: config file (relative to configs/) -> its schema, for the commands and tests/test_configs.py
COMMANDS = {"speed.yaml": SpeedConfig, "convergence.yaml": ConvergenceConfig, "calibrate.yaml": CalibrateConfig,
            "robustness.yaml": RobustnessConfig}


def register() -> None:
    cs = ConfigStore.instance()
    for path, node in COMMANDS.items():
        cs.store(name=f"{path.removesuffix('.yaml')}_schema", node=node)


register()
