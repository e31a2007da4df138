"""Every seed a training run uses, as a function of (run seed, update, index) only.

So a resumed run repeats exactly the rollouts the killed one would have made, and no two
rollouts of the suite share a seed:

- learning rollout `index` of update `update` (1-based) of an episodic learner:
  `(seed * 10000 + update) * 1000 + index` (index < 500, the largest batch);
- evaluation j after update u (u = 0: the initial policy), every learner: the same base + 500 + j;
- rollout j of the end-of-run robustness evaluation (train's `robustness`): the learning slots
  of update 0, which has no learning rollouts: rollout_seed(seed, 0, j), j < 500;
- learning episode `index` (in start order) of update u of a step-based learner:
  10^12 + seed * 10^9 + u * 10^5 + index, past every seed above (an update may start up to
  10^5 episodes);
- fresh rollout j of a final mean policy (benchmark.analysis.reliability): 5 * 10^11 + seed * 10^5 + j,
  j < 10^5: past every episodic seed of run seeds below 5 * 10^4, below every step-based one.
"""

from __future__ import annotations

MAX_BATCH = 500  # rollouts per update at most; evaluations start at this index
_STEP_OFFSET = 10**12
_STEP_STRIDE_RUN = 10**9
_STEP_STRIDE_UPDATE = 10**5


def rollout_seed(seed: int, update: int, index: int) -> int:
    """Seed of learning rollout `index` of update `update` (1-based) in run `seed` (episodic)."""
    return (int(seed) * 10_000 + int(update)) * 1_000 + int(index)


def robustness_seed(seed: int, index: int) -> int:
    """Seed of rollout `index` of the end-of-run robustness evaluation (update 0's unused slots)."""
    return rollout_seed(seed, 0, index)


def eval_seed(seed: int, update: int) -> int:
    """First seed of the evaluations after update `update` (0: the initial policy)."""
    return rollout_seed(seed, update, MAX_BATCH)


RELIABILITY_ROLLOUTS_MAX = 10**5
_RELIABILITY_OFFSET = 5 * 10**11


def reliability_seed(seed: int, index: int) -> int:
    """Seed of fresh rollout `index` of run `seed`'s final mean policy (benchmark.analysis.reliability)."""
    if not 0 <= int(index) < RELIABILITY_ROLLOUTS_MAX:
        raise ValueError(f"reliability rollout index must lie in [0, {RELIABILITY_ROLLOUTS_MAX}), got {index}")
    return _RELIABILITY_OFFSET + int(seed) * RELIABILITY_ROLLOUTS_MAX + int(index)


def episode_seed(seed: int, update: int, index: int) -> int:
    """Seed of learning episode `index` (in start order) of update `update` of a step-based learner."""
    return _STEP_OFFSET + int(seed) * _STEP_STRIDE_RUN + int(update) * _STEP_STRIDE_UPDATE + int(index)
