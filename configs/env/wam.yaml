# The real WAM through the protocol (envs.hardware.WamEpisodicEnv); start the server first:
#   python -m envs.hardware.server backend=sim        (the twin)   or   backend=wam (the robot)
# The runner adds population, noise (the noise group) and seed.
_target_: envs.hardware.WamEpisodicEnv
address: tcp://127.0.0.1:5555
heartbeat_address: tcp://127.0.0.1:5556   # null: do not check the heartbeat at start
time_limit: 10.0              # s ([thesis] 6.2); the server must allow it
reward_threshold: 0.6         # m ([thesis] 5.3); must equal the server's
request_timeout: 60.0         # s per try (a rollout plus the move to its start)
retries: 5                    # tries after a timeout (a new socket each), then fail
server_public_key: null       # CURVE: the server's .key file (needed off loopback)
client_secret_key: null       # CURVE: this client's .key_secret file
operator: terminal            # terminal | scripted | auto (auto: the sim twin only)
operator_script: null         # scripted: a list of answers (y, a, ok, c <reason>)
operator_script_file: null    # scripted: a file with one answer per line
operator_review: false        # ask after each rollout whether to mark it corrupted
journal_dir: ${hydra:runtime.output_dir}/wam_journal   # results, so a resumed run re-executes nothing
run_id: null                  # prefix of rollout ids; null: from the journal's path
max_corrupted_repeats: 3      # repeats of a corrupted rollout with the same params ([thesis] 6.2)
safety: {}                    # client-side SafetyConfig overrides (the server checks with its own)
check_noise: true             # the sim twin's noise must equal the noise group
