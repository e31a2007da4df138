"""The one training contract: what every learner kind implements, and the one summary it yields.

benchmark.train runs one loop for every learner (Brax's one `train` signature is the model):

    trainer = TrainerClass(run)                  # run: RunSpec, the checked config
    trainer.load_state_dict(state)               # on resume (after the fingerprint check)
    trainer.evaluate(0)                          # the initial policy
    for update in 1..updates:
        trainer.learn(update, log)               # one update's learning rollouts, logged
        trainer.evaluate(update)                 # on the cadence eval_every
        checkpoint(trainer.state_dict())
    TrainSummary(...)                            # summary.json, the same keys for every learner

The loop owns the seeds (benchmark.seeds), resume, the config fingerprint, the evaluation
cadence, the counters and the summary; a Trainer owns only its env(s) and its learner. The
episodic (ask/tell) learners share one Trainer (benchmark.trainers.EpisodicTrainer); a step-based
learner registers its own with `algos.register_stepwise(name, Config, trainer="module:Class")`.
"""

from __future__ import annotations

import abc
import dataclasses
from dataclasses import dataclass, field
from typing import Any, ClassVar, Optional

import numpy as np

from benchmark.cli import ConfigError


class TrainConfigError(ConfigError):
    """The run config is wrong; the message names the key and what it allows."""


@dataclass
class RunSpec:
    """A checked run config, as a Trainer receives it."""

    algo: str  # the registered learner name
    algo_config: dict[str, Any]  # its config dataclass's fields (seed and popsize set by the run)
    seed: int
    updates: int
    eval_rollouts: int
    rollouts_per_update: Optional[int]  # None: not set (a step-based learner sizes its own batch)
    init: dict[str, Any]  # init.* as given (None where not set)
    out_of_bounds: Optional[str]
    noise: dict[str, float]
    env: dict[str, Any]  # the env group, `_target_` included


@dataclass
class UpdateResult:
    """What one update's learning rollouts were (they are logged by the Trainer)."""

    rollouts: int  # learning rollouts (episodes) that ended in this update
    experience_seconds: float  # simulated robot motion of this update
    scalars: dict[str, float] = field(default_factory=dict)  # TensorBoard, e.g. charts/mean_duration
    progress: dict[str, str] = field(default_factory=dict)  # the progress bar's postfix


class Trainer(abc.ABC):
    """One learner kind behind the loop of benchmark.train (see the module docstring).

    `unsupported`: run keys (top-level, dotted for init.*) this kind cannot honour; the runner
    refuses a run that sets one of them, naming it, before anything is built. `defaults`: the
    values this kind gives the run keys left null (they enter the config fingerprint).
    """

    unsupported: ClassVar[dict[str, str]] = {}  # key -> why / what to set instead
    defaults: ClassVar[dict[str, Any]] = {}  # key -> value for run keys left null (e.g. rollouts_per_update)
    time_limit: float  # s, a rollout's cut (success = every evaluation reaches it)

    @abc.abstractmethod
    def __init__(self, run: RunSpec):
        """Build the env(s) and the learner; draw nothing yet that a resume would not repeat."""

    @abc.abstractmethod
    def learn(self, update: int, log) -> UpdateResult:
        """Run update `update`'s learning rollouts (seeds from benchmark.seeds), log them with
        log.rollouts(...), and update the learner."""

    @abc.abstractmethod
    def evaluate(self, update: int) -> np.ndarray:
        """Durations (s) of the current policy's `eval_rollouts` evaluations, seeds from
        benchmark.seeds.eval_seed(seed, update); not told to the learner."""

    @abc.abstractmethod
    def state_dict(self) -> dict[str, Any]:
        """Everything that makes a resumed run continue bit-identically."""

    @abc.abstractmethod
    def load_state_dict(self, state: dict[str, Any]) -> None: ...

    def summary_fields(self) -> dict[str, Any]:
        """The kind's values of TrainSummary's kind-dependent fields (init, final_mean, ...)."""
        return {}

    def close(self) -> None:
        """Release env threads and collectors."""


@dataclass
class TrainSummary:
    """summary.json of every run, episodic or step-based: the schema benchmark.study,
    benchmark.figures and the README tables read. Fields that do not apply to a learner kind are
    None (never absent)."""

    algo: str
    kind: str  # "episodic" (ask/tell) | "stepwise"
    seed: int
    updates: int
    rollouts_per_update: Optional[int]  # None: a step-based learner's episodes per update vary
    rollouts_used: int  # learning rollouts (episodes); evaluations are not counted
    experience_seconds: float  # simulated robot motion of the learning rollouts
    eval_rollouts: int
    eval_every: int
    eval_rollouts_used: int
    evaluated_updates: list[int]  # 0 (the initial policy), every eval_every-th update, the last
    mean_policy_duration_per_update: list[float]  # one per evaluated update
    mean_policy_success_per_update: list[float]  # fraction of its evaluations at the time limit
    rollouts_used_per_evaluated_update: list[int]  # learning rollouts before that evaluation
    experience_seconds_per_evaluated_update: list[float]  # experience before that evaluation
    first_success_update: Optional[int]  # first evaluated update whose evaluations all reached the limit
    rollouts_to_first_success: Optional[int]
    experience_seconds_to_first_success: Optional[float]
    final_mean_duration: float  # the last evaluation's mean
    final_success: bool
    final_success_fraction: float
    time_limit: float
    noise: dict[str, float]
    algo_config: dict[str, Any]
    init_policy: Optional[str]  # the named initial mean; None: a step-based learner (see algo_config)
    init: Optional[dict[str, Any]]
    clipped_samples: int  # learning samples projected into the parameter box
    final_mean: Optional[list[float]]  # the episodic learner's final mean theta; None: step-based
    learner_metrics: dict[str, Any] = field(default_factory=dict)  # the kind's own extras (PPO: curves)
    physics: Optional[str] = None  # the physics version the run ran (envs.config); a file without it ran v0

    KEYS: ClassVar[tuple[str, ...]]

    def to_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> "TrainSummary":
        """Read a summary.json, also a committed one without some of this schema's keys:
        missing keys are derived where the file allows it, else None; unknown keys go into
        learner_metrics."""
        d = dict(d)
        if "kind" not in d:
            d = _legacy(d)
        known = {k: d.pop(k) for k in cls.KEYS if k in d}
        known.setdefault("physics", "v0")  # a summary without `physics` ran v0
        extra = known.setdefault("learner_metrics", {})
        known["learner_metrics"] = {**extra, **d}
        for k in cls.KEYS:
            known.setdefault(k, None)
        return cls(**known)


TrainSummary.KEYS = tuple(f.name for f in dataclasses.fields(TrainSummary))

# the TrainSummary fields that make two runs comparable: a study records them per learner, and
# benchmark.report refuses to compare runs that differ in them (unless told to)
PROTOCOL = ("updates", "rollouts_per_update", "eval_rollouts", "eval_every", "init", "time_limit", "init_policy",
            "noise")


def _legacy(d: dict[str, Any]) -> dict[str, Any]:
    """A summary without `kind`: an episodic run's, or one in the PPO command's first format."""
    if "eval_curve" in d and "mean_policy_duration_per_update" not in d:  # benchmark.train_ppo's
        ev = d["eval_curve"]
        limit_frac = [e["success_fraction"] for e in ev]
        first = d.get("first_success_update")
        return {**{k: v for k, v in d.items() if k not in ("config", "eval_curve", "envs_sha256")},
                # train_ppo hashed every file under envs/ (hardware and .xml too): not envs_sha256
                "envs_sha256_train_ppo": d.get("envs_sha256"),
                "kind": "stepwise", "algo_config": d.get("config"), "rollouts_per_update": None,
                "eval_every": (d.get("config") or {}).get("eval_every"),
                "eval_rollouts_used": len(ev) * d["eval_rollouts"],
                "evaluated_updates": [e["update"] for e in ev],
                "mean_policy_duration_per_update": [e["mean_duration"] for e in ev],
                "mean_policy_success_per_update": limit_frac,
                "experience_seconds_per_evaluated_update": [e["experience_seconds"] for e in ev],
                "final_success": bool(limit_frac and limit_frac[-1] == 1.0),
                "experience_seconds_to_first_success": next(
                    (e["experience_seconds"] for e in ev if e["update"] == first), None),
                "clipped_samples": 0, "eval_curve": ev}
    n = d.get("rollouts_per_update")
    ups = d.get("evaluated_updates") or list(range(len(d.get("mean_policy_duration_per_update", []))))
    return {**d, "kind": "episodic", "evaluated_updates": ups,
            "rollouts_used_per_evaluated_update": [u * n for u in ups] if n else None}
