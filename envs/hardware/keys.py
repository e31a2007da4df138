"""CURVE keys for the WAM protocol (ZeroMQ CurveZMQ, zmq.auth certificate files).

    python -m envs.hardware.keys DIR NAME     writes DIR/NAME.key (public) and DIR/NAME.key_secret

The server needs its own secret file (server.curve.server_secret_file) and a directory holding
the public files of the clients it admits (server.curve.clients_dir: the allow-list). A client
needs the server's public file and its own secret file (env.server_public_key,
env.client_secret_key). Secret files never leave the machine they were made for.
"""

from __future__ import annotations

import argparse
import datetime
import ipaddress
import os
import stat
from pathlib import Path
from urllib.parse import urlparse

import zmq.auth


SECRET_MODE = 0o600  # owner read/write only; a secret readable by group or others is refused


def _cert_text(public: bytes, secret: bytes | None) -> str:
    kind = "Secret" if secret is not None else "Public"
    lines = [f"#   ****  Generated on {datetime.datetime.now()} by envs.hardware.keys  ****",
             f"#   ZeroMQ CURVE **{kind}** Certificate",
             "#   DO NOT PROVIDE THIS FILE TO OTHER USERS nor change its permissions." if secret else
             "#   Exchange securely, or use a secure mechanism to verify the contents", "",
             "metadata", "curve", f'    public-key = "{public.decode()}"']
    if secret is not None:
        lines.append(f'    secret-key = "{secret.decode()}"')
    return "\n".join(lines) + "\n"


def _write_new(path: Path, text: str, mode: int) -> None:
    """Create the file with `mode` from the first byte on (never world-readable in between)."""
    fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_EXCL, mode)
    try:
        os.fchmod(fd, mode)  # the umask may have removed bits we asked for; it never adds any
        os.write(fd, text.encode())
        os.fsync(fd)
    finally:
        os.close(fd)


def create(directory: str | Path, name: str) -> tuple[Path, Path]:
    """DIR/NAME.key (public, 0644) and DIR/NAME.key_secret (0600); refuses to overwrite either."""
    d = Path(directory)
    d.mkdir(parents=True, exist_ok=True)
    pub_path, sec_path = d / f"{name}.key", d / f"{name}.key_secret"
    for p in (pub_path, sec_path):
        if p.exists():
            raise FileExistsError(f"'{p}' exists: refusing to overwrite a key")
    public, secret = zmq.curve_keypair()
    _write_new(sec_path, _cert_text(public, secret), SECRET_MODE)
    _write_new(pub_path, _cert_text(public, None), 0o644)
    return pub_path, sec_path


def check_private(path: str | Path) -> None:
    """Raise PermissionError if a secret key file is readable or writable by group or others."""
    mode = stat.S_IMODE(os.stat(path).st_mode)
    if mode & 0o077:
        raise PermissionError(f"CURVE secret key file '{path}' has mode {mode:04o}: group or others can read "
                              f"or write it, refusing to use it (chmod 600 '{path}', and make a new key pair if "
                              "others may have read it)")


def load_secret(path: str | Path) -> tuple[bytes, bytes]:
    """(public, secret) z85 keys from a .key_secret file; a clear error if it is not one or if
    it is readable by anyone but its owner."""
    p = Path(path)
    if not p.is_file():
        raise FileNotFoundError(f"CURVE secret key file '{p}' does not exist")
    check_private(p)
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
