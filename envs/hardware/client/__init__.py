"""The learner's side of the WAM protocol: the env a learner uses against the robot server.

    env.py        WamEpisodicEnv: the episodic TorchRL env over the protocol (env=wam)
    client.py     WamClient (a REQ socket with timeouts and retries) and HeartbeatMonitor
    journal.py    ClientJournal: every result received, on disk before it counts
    operator.py   the operator's prompts: confirm each reset, review each rollout

It imports the modules both sides share (envs/hardware/*.py), never the server or a backend.
"""
