# The MuJoCo twin behind the protocol (envs.hardware.backends.sim.SimBackend).
name: sim
noise: default          # none | default | a dict of NoiseConfig fields; must equal the client env's
time_limit: 10.0        # s: the longest rollout a client may ask for
realtime_factor: 0.0    # 0: as fast as possible; 1: paced to wall-clock like the robot
mocap_rate: null        # Hz: also report a duration from frames at this rate (e.g. 120); null: off
initial_q: null         # the twin's joints at start-up (rad); null: the policy's start pose
inject: []              # test faults: [{seed: S, reason: mocap_lost|release_not_detected|ball_count, times: k}]
process: false          # true: the twin's controller runs in its own process, as a robot's does: its
                        # watchdog stops the arm when the server is killed or frozen (the fault tests)
trip_log: null          # a file: every stop of the twin's arm as a JSON line (reason, time, joints)
call_timeout: 1.0       # s (backend.process: true): a twin process that shows no sign of life for this
                        # long, or does not answer within it after a stop, is lost: the motion ends
                        # aborted, no motion starts until it is back (controller_fault)
