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
import re
import stat
from pathlib import Path

import zmq.auth


SECRET_MODE = 0o600  # owner read/write only; a secret readable by group or others is refused
DIR_MODE = 0o700  # a key directory the server or the key tool creates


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


def make_private_dir(directory: str | Path) -> Path:
    """Create `directory` (and missing parents) 0700 whatever the umask; an existing one is
    checked (check_dir), never loosened or tightened behind the owner's back."""
    d = Path(directory)
    missing = []
    p = d
    while not p.exists():
        missing.append(p)
        p = p.parent
    for q in reversed(missing):
        try:
            os.mkdir(q, DIR_MODE)
        except FileExistsError:
            continue
        os.chmod(q, DIR_MODE)  # the umask may have removed bits; chmod sets exactly 0700
    check_dir(d)
    return d


def check_dir(directory: str | Path, what: str = "directory") -> None:
    """Raise PermissionError if `directory` is writable by group or others, or owned by
    another user (root excepted): anyone who can write it can add or swap a key or a result."""
    d = Path(directory)
    st = os.stat(d)
    if not stat.S_ISDIR(st.st_mode):
        raise NotADirectoryError(f"{what} '{d}' is not a directory")
    mode = stat.S_IMODE(st.st_mode)
    if mode & 0o022:
        raise PermissionError(f"{what} '{d}' has mode {mode:04o}: group or others can write it, refusing to "
                              f"use it (chmod 700 '{d}')")
    if st.st_uid not in (os.getuid(), 0):
        raise PermissionError(f"{what} '{d}' is owned by uid {st.st_uid}, not by this user ({os.getuid()}) or "
                              "root: refusing to use it")


def create(directory: str | Path, name: str) -> tuple[Path, Path]:
    """DIR/NAME.key (public, 0644) and DIR/NAME.key_secret (0600) in a directory that is made
    0700 if it does not exist; refuses to overwrite either, or to write into a directory that
    group or others can write."""
    d = make_private_dir(directory)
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
    check_dir(p.parent, "the directory of CURVE secret key file")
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


def _check_key_file(f: Path) -> None:
    mode = stat.S_IMODE(os.lstat(f).st_mode)
    if not stat.S_ISREG(os.lstat(f).st_mode):
        raise PermissionError(f"CURVE key '{f}' is not a regular file (a symlink or device): refused")
    if mode & 0o022:
        raise PermissionError(f"CURVE key '{f}' has mode {mode:04o}: group or others can write it, refused")


def allow_list_signature(directory: str | Path) -> tuple:
    """What changes when a key in clients_dir is added, removed or edited (names, inodes,
    sizes, mtimes, and the directory's own mode): cheap enough to take several times a second."""
    d = Path(directory)
    st = os.stat(d)
    entries = []
    with os.scandir(d) as it:
        for e in it:
            if e.name.endswith(".key"):
                s = e.stat(follow_symlinks=False)
                entries.append((e.name, s.st_ino, s.st_size, s.st_mtime_ns, s.st_mode))
    return (st.st_mode, st.st_uid, st.st_mtime_ns, tuple(sorted(entries)))


def load_allow_list(directory: str | Path, allow_empty: bool = False) -> set[bytes]:
    """The public keys in clients_dir (*.key). Refused: a directory that group or others can
    write, a key file that they can write or that is not a regular file."""
    d = Path(directory)
    if not d.is_dir():
        raise FileNotFoundError(f"CURVE clients_dir '{d}' is not a directory")
    check_dir(d, "CURVE clients_dir")
    keys = set()
    for f in sorted(d.glob("*.key")):
        _check_key_file(f)
        keys.add(load_public(f))
    if not keys and not allow_empty:
        raise ValueError(f"CURVE clients_dir '{d}' holds no client public keys (*.key): nobody could connect")
    return keys


# The endpoint forms the server binds. ZeroMQ itself accepts more (a source address before ';',
# anything after the port digits, '@...', hex and decimal IPv4, interface names) and binds what
# its own parser reads; a check that parses differently can be bypassed. So a bind address must
# match one of these exactly, and the endpoint ZeroMQ reports after binding is checked again.
# An ipc path must be absolute: ZeroMQ creates the socket file relative to the server's working
# directory otherwise, so a typo (ipc://127.0.0.1:5555 for tcp://) would create a file there.
_PORT = r"(?P<port>\*|[0-9]{1,5})"
_TCP_RE = re.compile(r"\Atcp://(?:(?P<v4>[0-9]{1,3}(?:\.[0-9]{1,3}){3})|\[(?P<v6>[0-9A-Fa-f:.]+)\]|(?P<star>\*)"
                     r"|(?P<name>[A-Za-z0-9](?:[A-Za-z0-9-]{0,62})(?:\.[A-Za-z0-9](?:[A-Za-z0-9-]{0,62}))*))"
                     r":" + _PORT + r"\Z")
_IPC_RE = re.compile(r"\Aipc://(?=/)[\x21-\x7e]{1,100}\Z")
_INPROC_RE = re.compile(r"\Ainproc://[A-Za-z0-9._:-]{1,100}\Z")


def parse_endpoint(endpoint) -> dict:
    """{"transport", "host", "kind", "port"} of a bind address this server accepts; ValueError
    for anything else. kind: "v4", "v6", "star", "name" (a host or interface name), "ipc",
    "inproc"."""
    if type(endpoint) is not str:
        raise ValueError(f"a bind address is a string, got {type(endpoint).__name__}")
    if _IPC_RE.fullmatch(endpoint):
        return {"transport": "ipc", "host": None, "kind": "ipc", "port": None}
    if _INPROC_RE.fullmatch(endpoint):
        return {"transport": "inproc", "host": None, "kind": "inproc", "port": None}
    m = _TCP_RE.fullmatch(endpoint)
    if m is None:
        raise ValueError(f"bind address {endpoint!r} is not one this server accepts: tcp://<IPv4>:<port>, "
                         "tcp://[<IPv6>]:<port>, tcp://<host or interface name>:<port>, tcp://*:<port> (port "
                         "digits or *), ipc://<absolute path> or inproc://<name>; nothing after the port, "
                         "no ';' or '@'")
    port = m.group("port")
    if port != "*" and not 0 <= int(port) <= 65535:
        raise ValueError(f"bind address {endpoint!r}: port {port} is not in 0..65535")
    for kind in ("v4", "v6", "star", "name"):
        host = m.group(kind)
        if host is not None:
            break
    if kind in ("v4", "v6"):
        try:
            addr = ipaddress.IPv4Address(host) if kind == "v4" else ipaddress.IPv6Address(host)
        except ValueError:
            raise ValueError(f"bind address {endpoint!r}: {host!r} is not an IP{kind} address") from None
        host = str(addr)
    return {"transport": "tcp", "host": host, "kind": kind, "port": port}


def is_loopback(endpoint) -> bool:
    """True only for an address of parse_endpoint's forms that can reach nothing beyond this
    machine: tcp to a 127.0.0.0/8 or ::1 literal (or ::ffff:127.x.x.x), tcp://localhost,
    ipc://<absolute path> and inproc://.
    Everything else (a wildcard, another address, an interface name, a form this server does
    not accept) is False, so it needs CURVE. The server checks the bound endpoint too."""
    try:
        ep = parse_endpoint(endpoint)
    except ValueError:
        return False
    if ep["transport"] in ("ipc", "inproc"):
        return True
    if ep["kind"] == "name":
        return ep["host"] == "localhost"
    if ep["kind"] in ("v4", "v6"):
        addr = ipaddress.ip_address(ep["host"])
        mapped = getattr(addr, "ipv4_mapped", None)  # ::ffff:127.0.0.1 reaches only 127.0.0.1
        return (mapped or addr).is_loopback
    return False


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(prog="python -m envs.hardware.keys", description=__doc__.splitlines()[0])
    ap.add_argument("directory")
    ap.add_argument("name")
    a = ap.parse_args(argv)
    pub, sec = create(a.directory, a.name)
    print(f"public: {pub}\nsecret: {sec}")


if __name__ == "__main__":
    main()
