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
store_dir: wam_server_store       # every executed rollout's reply, fsynced before it is sent (made 0700)
fallback_dir: null                # where a result goes if store_dir cannot take it (read-only, full); null:
                                  # $TMPDIR/juggling-wam-fallback-<uid>; moved into the store at the next start
heartbeat_interval: 0.25          # s
reward_threshold: 0.6             # m ([thesis] 5.3): the one threshold; the backend stops and the server scores at it
                                  # (with backend.time_limit, the longest rollout, the server's one task config)
watchdog:                         # the robot-side watchdog (PROTOCOL.md section 7), seconds
  timeout: 0.5                    # no kick for this long while the arm moves: the robot side stops and holds it
  link_timeout: 2.0               # the executing client's connection gone this long: the arm is stopped
  worker_grace: 5.0               # a motion overrunning its duration x pace by this much: the arm is stopped
bounds:                           # state the request thread keeps (PROTOCOL.md section 4, 9)
  final_reply_max: 1000           # retry cache of aborted / rejected / failed outcomes: entries (oldest dropped)
  final_reply_ttl: 300.0          # s each of them is answered from the cache
  refused_keys_max: 256           # refused CURVE keys remembered (each logged once while remembered)
  validate_queue_max: 16          # validates queued or running, all clients (more: busy); executes have their own checker
  validate_per_client: 4          # of them from one client (its CURVE key, or its connection without CURVE)
  operator_reasons_max: 16        # operator reasons (mark_corrupted) on one rollout
home_q: null                      # go_home target (rad); null: the policy's start pose
curve:
  server_secret_file: null        # this server's .key_secret (python -m envs.hardware.keys DIR server)
  clients_dir: null               # directory of admitted client public keys (*.key): the allow-list
  required: false                 # true: CURVE even on loopback
  operators_dir: null             # public keys (*.key) that may mark any rollout corrupted; admitted like clients_dir's
safety:                           # envs.hardware.safety.SafetyConfig (how the defaults were chosen: its docstring)
  joint_margin: 0.05              # rad inside every joint limit
  velocity_limit: [10.0, 10.0, 10.0, 10.0]          # rad/s
  acceleration_limit: [600.0, 600.0, 600.0, 600.0]  # rad/s^2
  torque_limit: null              # N m; null: the controller's clip limits (150, 125, 40, 60)
  torque_fraction: 3.0            # inverse-dynamics torque of the reference <= fraction x torque_limit
  workspace_low: [0.55, -0.45, 0.85]   # m, funnel box during a rollout
  workspace_high: [1.25, 0.45, 1.75]
  cell_low: [-1.2, -1.2, 0.25]    # m, funnel box during any motion (moves to the start, go_home)
  cell_high: [1.4, 1.2, 2.2]
  start_tolerance: 0.02           # rad, measured joints vs the trajectory's first sample
  move_velocity: 0.3              # rad/s, peak speed of a move to the start
  move_min_duration: 1.0          # s
  auto_move_to_start: true        # false: a start mismatch is rejected instead
  max_duration: 130.0             # s, longest trajectory
physics: v3                       # the physics version (envs.config.PHYSICS_VERSIONS) of the twin and the checker's model
model: {}                         # envs.config.ModelConfig overrides on that version (must match the robot)
tracking_checks: {}               # envs.hardware.tracking.TrackingConfig overrides (corruption checks)
log_level: INFO

hydra:
  run:
    dir: ${store_dir}/hydra/${now:%Y-%m-%d_%H-%M-%S}
  job:
    chdir: false
