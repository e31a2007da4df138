"""The juggling world: MuJoCo model, dm_control task, via-point policy, TorchRL/Gymnasium envs.

Nothing here imports the learners (`algos`) or the runner (`benchmark`).

    from envs import JugglingEpisodicEnv          # TorchRL, one rollout per batch element and step
    gymnasium.make("envs:JugglingEpisodic-v3")    # Gymnasium, one step per episode (physics v3)
    gymnasium.make("envs:JugglingContextualEpisodic-v3")  # the same, reset reports the measured release
    gymnasium.make("envs:Juggling-v3")            # Gymnasium, step-based (envs.stepwise)

The TorchRL classes are imported lazily, so `import envs.config` stays light.
"""

import os as _os

# headless rendering by default (dm_control and mujoco.Renderer read this at import)
_os.environ.setdefault("MUJOCO_GL", "egl")

import gymnasium as _gym  # noqa: E402

_LAZY = {
    "JugglingEpisodicEnv": ("envs.episodic", "JugglingEpisodicEnv"),
    "JugglingContextualEpisodicEnv": ("envs.contextual", "JugglingContextualEpisodicEnv"),
    "JugglingStepEnv": ("envs.stepwise", "JugglingStepEnv"),
    "expert_init": ("envs.policies", "expert_init"),
    "hand_tuned": ("envs.policies", "hand_tuned"),
}


def __getattr__(name):
    if name in _LAZY:
        import importlib

        module, attr = _LAZY[name]
        return getattr(importlib.import_module(module), attr)
    raise AttributeError(f"module 'envs' has no attribute {name!r}")


def _register(env_id: str, entry_point: str, **kwargs) -> None:
    if env_id not in _gym.registry:
        _gym.register(id=env_id, entry_point=entry_point, **kwargs)


# one step per episode: the action is theta, the reward the juggling duration (s); the id's
# version is the physics version (envs.config.PHYSICS_VERSIONS): -v3 the WAM's held 500 Hz
# torque integrated by RK4 at the 2 ms tick (the default), -v2 the same by Euler at 0.5 ms, -v1
# the PD inside the physics step, -v0 the first model; v2, v1 and v0 stay to reproduce their results
_register("JugglingEpisodic-v3", "envs.gym_episodic:JugglingEpisodicGymEnv", kwargs={"physics": "v3"})
_register("JugglingEpisodic-v2", "envs.gym_episodic:JugglingEpisodicGymEnv", kwargs={"physics": "v2"})
_register("JugglingEpisodic-v1", "envs.gym_episodic:JugglingEpisodicGymEnv", kwargs={"physics": "v1"})
_register("JugglingEpisodic-v0", "envs.gym_episodic:JugglingEpisodicGymEnv", kwargs={"physics": "v0"})
# the same task with the set-up as the robot measures it: reset's observation is ball 2's measured
# release (envs.contextual), the action theta for it
_register("JugglingContextualEpisodic-v3", "envs.contextual:JugglingContextualEpisodicGymEnv", kwargs={"physics": "v3"})
_register("JugglingContextualEpisodic-v2", "envs.contextual:JugglingContextualEpisodicGymEnv", kwargs={"physics": "v2"})
_register("JugglingContextualEpisodic-v1", "envs.contextual:JugglingContextualEpisodicGymEnv", kwargs={"physics": "v1"})
_register("JugglingContextualEpisodic-v0", "envs.contextual:JugglingContextualEpisodicGymEnv", kwargs={"physics": "v0"})
# step-based: joint targets or residuals at a control rate, the binary step reward
_register("Juggling-v3", "envs.stepwise:JugglingStepGymEnv", kwargs={"physics": "v3"})
_register("Juggling-v2", "envs.stepwise:JugglingStepGymEnv", kwargs={"physics": "v2"})
_register("Juggling-v1", "envs.stepwise:JugglingStepGymEnv", kwargs={"physics": "v1"})
_register("Juggling-v0", "envs.stepwise:JugglingStepGymEnv", kwargs={"physics": "v0"})

__all__ = sorted(_LAZY)
