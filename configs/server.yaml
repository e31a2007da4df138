# The robot-side server of the WAM protocol (envs/hardware/PROTOCOL.md).
#   python -m envs.hardware.server backend=sim                 # the MuJoCo twin on loopback
#   python -m envs.hardware.server backend=wam backend.controller=mylab.wam:Controller \
#       bind=tcp://10.0.0.5:5555 pub_bind=tcp://10.0.0.5:5556 \
#       curve.server_secret_file=keys/server.key_secret curve.clients_dir=keys/clients
defaults:
  - backend: sim
  - _self_

bind: tcp://127.0.0.1:5555        # requests (ROUTER); loopback needs no keys, anything else CURVE
pub_bind: tcp://127.0.0.1:5556    # heartbeat and state (PUB); null: none
store_dir: wam_server_store       # every executed rollout's reply, fsynced before it is sent
heartbeat_interval: 0.25          # s
reward_threshold: 0.6             # m ([thesis] 5.3), the mocap reward's threshold
home_q: null                      # go_home target (rad); null: the policy's start pose
curve:
  server_secret_file: null        # this server's .key_secret (python -m envs.hardware.keys DIR server)
  clients_dir: null               # directory of admitted client public keys (*.key): the allow-list
  required: false                 # true: CURVE even on loopback
safety: {}                        # envs.hardware.safety.SafetyConfig overrides (limits, boxes, margins)
model: {}                         # envs.config.ModelConfig overrides (must match the robot)
tracking_checks: {}               # envs.hardware.tracking.TrackingConfig overrides (corruption checks)
log_level: INFO

hydra:
  run:
    dir: ${store_dir}/hydra/${now:%Y-%m-%d_%H-%M-%S}
  job:
    chdir: false
