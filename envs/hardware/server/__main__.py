"""`python -m envs.hardware.server [Hydra overrides]`: the robot-side server (server.main)."""

from envs.hardware.server.server import main

main()
