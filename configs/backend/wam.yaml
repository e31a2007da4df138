# The real WAM (envs.hardware.backends.wam.WamBackend): the seam where a lab's real-time controller
# receives the whole checked, sampled trajectory. Refuses to run until `controller` is set.
name: wam
controller: null        # "<module>:<Class>", a subclass of envs.hardware.backends.controller.WamController
controller_args: {}     # keyword arguments of that class
time_limit: 130.0       # s: the longest rollout a client may ask for (thesis evaluation: 120 s)
release_timeout: 30.0   # s: wait this long for the mocap to see the launcher ball fall (it starts the rollout)
release_drop: 0.02      # m it must fall to count as released
call_timeout: 1.0       # s: a controller call (or run() past its duration, or after a stop) that does not
                        # return by then marks the controller lost: the motion ends aborted, no motion
                        # starts until it answers again (status and heartbeat: controller_fault)
noise: none             # not used on the robot (its noise is reality); kept for the status reply
tracking:
  source: natnet        # natnet (OptiTrack Motive) | replay (recorded frames) | none
  server_ip: 127.0.0.1  # Motive's address
  local_ip: 127.0.0.1
  use_multicast: true
  ball_ids: [1, 2]      # Motive rigid-body ids of ball 1 (in the funnel) and ball 2 (launcher)
