"""Episodic learners behind one ask/tell interface.

    learner = algos.make("ereps", x0, sigma0, epsilon=2.0, popsize=25, seed=0)
    for update in range(20):
        params = learner.ask()                 # float64 [popsize, d], theta ~ search distribution
        returns = evaluate(params)             # float64 [popsize], higher is better
        learner.tell(params, returns)          # learner.diagnostics(): dict[str, float] of the last tell
    learner.mean, learner.covariance           # [d] best guess; [d, d] or None
    state = learner.state_dict()               # restore with make(...) + load_state_dict(state)

x0 is the initial mean [d], sigma0 the initial std (a scalar or [d]), float64 torch tensors
throughout; each learner draws from its own generator seeded by `seed`, and sees vectors and
returns only. Every learner has a config dataclass that checks itself in __post_init__
(`algos.config_class(name)`; `algos.registered_names()` lists them). Your own: subclass
EpisodicLearner, implement `_ask`, `_tell` and `mean`, and decorate it with
`@algos.register("name", Config)`; a step-based one (PPO) uses `algos.register_stepwise`.
"""

from algos.base import DTYPE, CovarianceCollapseError, EpisodicLearner
from algos.registry import (REGISTRY, REGISTRY_STEPWISE, config_class, is_stepwise, make, make_config,
                            register, register_stepwise, registered_names)
from algos.validation import ConfigError

# importing the learner modules registers them
from algos import cmaes, ereps, random_search, turbo  # noqa: E402,F401  isort: skip
from algos import lra_cmaes, pgpe  # noqa: E402,F401  isort: skip  (the `cmaes` package; EvoTorch, imported when made)
from algos import creps  # noqa: E402,F401  isort: skip  (contextual: ask_contexts / tell_contexts)
from algos import ppo  # noqa: E402,F401  isort: skip  (step-based: registers with register_stepwise)

__all__ = [
    "DTYPE", "REGISTRY", "REGISTRY_STEPWISE", "ConfigError", "CovarianceCollapseError", "EpisodicLearner",
    "config_class", "is_stepwise", "make", "make_config", "register", "register_stepwise", "registered_names",
]
