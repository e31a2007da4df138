"""CURVE keys for the WAM protocol (ZeroMQ CurveZMQ, zmq.auth certificate files).

    python -m envs.hardware.keys DIR NAME     writes DIR/NAME.key (public) and DIR/NAME.key_secret

The server needs its own secret file (server.curve.server_secret_file) and a directory holding
the public files of the clients it admits (server.curve.clients_dir: the allow-list). A client
needs the server's public file and its own secret file (env.server_public_key,
env.client_secret_key). Secret files never leave the machine they were made for.
"""

from __future__ import annotations

import argparse
import ipaddress
from pathlib import Path
from urllib.parse import urlparse

import zmq.auth


def create(directory: str | Path, name: str) -> tuple[Path, Path]:
    d = Path(directory)
    d.mkdir(parents=True, exist_ok=True)
    pub, sec = zmq.auth.create_certificates(str(d), name)
    return Path(pub), Path(sec)


def load_secret(path: str | Path) -> tuple[bytes, bytes]:
    """(public, secret) z85 keys from a .key_secret file; a clear error if it is not one."""
    p = Path(path)
    if not p.is_file():
        raise FileNotFoundError(f"CURVE secret key file '{p}' does not exist")
    pub, sec = zmq.auth.load_certificate(str(p))
    if sec is None:
        raise ValueError(f"'{p}' holds no secret key (use the .key_secret file)")
    return pub, sec


def load_public(path: str | Path) -> bytes:
    p = Path(path)
    if not p.is_file():
        raise FileNotFoundError(f"CURVE public key file '{p}' does not exist")
    pub, _ = zmq.auth.load_certificate(str(p))
    return pub


def load_allow_list(directory: str | Path) -> set[bytes]:
    d = Path(directory)
    if not d.is_dir():
        raise FileNotFoundError(f"CURVE clients_dir '{d}' is not a directory")
    keys = set()
    for f in sorted(d.glob("*.key")):
        keys.add(load_public(f))
    if not keys:
        raise ValueError(f"CURVE clients_dir '{d}' holds no client public keys (*.key): nobody could connect")
    return keys


def is_loopback(endpoint: str) -> bool:
    """True for tcp://127.x.x.x, tcp://localhost, tcp://[::1] and ipc:// or inproc:// endpoints."""
    if endpoint.startswith(("ipc://", "inproc://")):
        return True
    u = urlparse(endpoint)
    if u.scheme != "tcp" or not u.hostname:
        return False
    if u.hostname == "localhost":
        return True
    try:
        return ipaddress.ip_address(u.hostname).is_loopback
    except ValueError:
        return False  # an interface name or '*': not loopback


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(prog="python -m envs.hardware.keys", description=__doc__.splitlines()[0])
    ap.add_argument("directory")
    ap.add_argument("name")
    a = ap.parse_args(argv)
    pub, sec = create(a.directory, a.name)
    print(f"public: {pub}\nsecret: {sec}")


if __name__ == "__main__":
    main()
