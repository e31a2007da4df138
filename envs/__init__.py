"""The juggling world: MuJoCo model, dm_control task, via-point policy, TorchRL/Gymnasium envs.

Nothing here imports the learners (`algos`) or the runner (`benchmark`).
"""

import os as _os

# headless rendering by default (dm_control and mujoco.Renderer read this at import)
_os.environ.setdefault("MUJOCO_GL", "egl")
