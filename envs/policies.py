"""Named parameter vectors: the thesis's rudimentary expert initialisation and a hand-tuned policy.

Both return the 21-vector (layout: `envs.policy`) as a float64 torch tensor.
"""

from __future__ import annotations

import json
from pathlib import Path

import torch

# [facts] 'Via-point policy': the stroke and cyclic via-points of the public port of the thesis
# policy, in the Appendix A layout. Stroke via-point 4 is cyclic via-point 0 by the constraints.
_EXPERT = (
    -0.09, 1.01, 0.99,  # stroke via-point 1, joints 0 1 3
    0.08, 1.16, 1.19,  # stroke via-point 2
    0.112, 0.95, 1.09,  # stroke via-point 3
    0.095, 0.475, 0.57,  # stroke t1 t2 t3
    -0.08, 1.19, 1.22,  # cyclic via-point 0
    -0.12, 1.03, 0.95,  # cyclic via-point 1
    0.08,  # cyclic via-point 2, joint 0
    0.12,  # cyclic via-point 3, joint 0
    0.095,  # cyclic t1
)

def hand_tuned_file(physics: str | None = None) -> Path:
    """Where the hand-tuned vector of a physics version lives (v0: hand_tuned.json)."""
    from envs.config import DEFAULT_PHYSICS, PHYSICS_VERSIONS

    physics = physics or DEFAULT_PHYSICS
    if physics not in PHYSICS_VERSIONS:
        raise ValueError(f"physics must be one of {sorted(PHYSICS_VERSIONS)}, got {physics!r}")
    return Path(__file__).with_name("hand_tuned.json" if physics == "v0" else f"hand_tuned_{physics}.json")


def expert_init() -> torch.Tensor:
    """The thesis's rudimentary expert initialisation ([thesis] 4.2, 6.2): 1 to 3 catches."""
    return torch.tensor(_EXPERT, dtype=torch.float64)


def hand_tuned(physics: str | None = None) -> torch.Tensor:
    """A policy found for one physics version (default: the newest) that juggles there.

    Found offline by `python -m benchmark.analysis.tune_hand_tuned --physics P` (CMA-ES from
    `expert_init()`, a long-horizon noisy objective); the vector, the search's budget and its
    command are in envs/hand_tuned_<P>.json (v0: envs/hand_tuned.json). The physics is a
    model's, so a vector tuned on one version is a different policy on another.
    """
    data = json.loads(hand_tuned_file(physics).read_text())
    return torch.tensor(data["theta"], dtype=torch.float64)


POLICIES = {"expert_init": expert_init, "hand_tuned": hand_tuned}


def named(name: str, physics: str | None = None) -> torch.Tensor:
    """A named policy; hand_tuned is the one of `physics` (default: the newest version)."""
    if name not in POLICIES:
        raise ValueError(f"policy must be one of {sorted(POLICIES)}, got '{name}'")
    return hand_tuned(physics) if name == "hand_tuned" else POLICIES[name]()
