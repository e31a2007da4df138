"""The robot side of the WAM protocol: the server and its parts.

    python -m envs.hardware.server backend=sim     # __main__.py: server.main (configs/server.yaml)

    server.py      WamServer (joins the parts below), build_server, the command's main
    transport.py   sockets, CURVE, framing, the heartbeat, link probes
    service.py     requests, the store, retries, de-duplication, the shared state
    executor.py    safety checks, the backend on its worker, the watchdog's supervisor
    journal.py     the durable store of results and events; `seal`, an operator's tool

It imports the backends (envs.hardware.backends) and the modules both sides share
(envs/hardware/*.py), never the client side.
"""
