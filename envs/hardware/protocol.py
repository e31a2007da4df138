"""The WAM rollout protocol: versioned msgpack messages over ZeroMQ (spec: PROTOCOL.md here).

One request per rollout, never one per control tick: the 500 Hz loop runs on the robot side.
Requests and replies are msgpack maps; numpy arrays travel as maps
{"__nd__": 1, "dtype": "<f8" | "<i8" | "|b1", "shape": [...], "data": <bytes>}.
"""

from __future__ import annotations

import hashlib
import math
import re
import uuid

import msgpack
import numpy as np

PROTOCOL_VERSION = 1  # the major version: client and server must agree exactly
CALLS = ("status", "validate", "execute", "go_home", "abort", "mark_corrupted")
STATUSES = ("ok", "rejected", "aborted", "corrupted", "operator_abort", "busy", "error")
CORRUPTION_REASONS = ("operator", "mocap_lost", "release_not_detected", "ball_count")
ROLLOUT_ID_RE = re.compile(r"^[A-Za-z0-9._:\-]{1,128}$")
MAX_MESSAGE_BYTES = 1 << 20  # a request is small: anything larger is refused unparsed
ARRAY_DTYPES = ("<f8", "<i8", "|b1")


class ProtocolError(ValueError):
    """A malformed message: `field` names what is wrong."""

    def __init__(self, field: str, message: str):
        super().__init__(f"{field}: {message}")
        self.field = field


# ----------------------------------------------------------------------------- encoding
def _default(obj):
    if isinstance(obj, np.ndarray):
        arr = np.ascontiguousarray(obj)
        if arr.dtype.kind == "f":
            arr = arr.astype("<f8")
        elif arr.dtype.kind in "iu":
            arr = arr.astype("<i8")
        elif arr.dtype.kind == "b":
            arr = arr.astype("|b1")
        else:
            raise TypeError(f"cannot encode arrays of dtype {arr.dtype}")
        return {"__nd__": 1, "dtype": arr.dtype.str, "shape": list(arr.shape), "data": arr.tobytes()}
    if isinstance(obj, np.generic):
        return obj.item()
    raise TypeError(f"cannot encode {type(obj).__name__}")


def _object_hook(obj):
    if obj.get("__nd__") == 1:
        dtype, shape, data = obj.get("dtype"), obj.get("shape"), obj.get("data")
        if dtype not in ARRAY_DTYPES or not isinstance(shape, list) or not isinstance(data, bytes):
            raise ProtocolError("array", f"bad array encoding (dtype must be one of {ARRAY_DTYPES})")
        if not all(isinstance(s, int) and s >= 0 for s in shape):
            raise ProtocolError("array", "array shape must be non-negative integers")
        n = int(np.prod(shape)) if shape else 1
        if n * np.dtype(dtype).itemsize != len(data):
            raise ProtocolError("array", f"array data has {len(data)} bytes, shape {shape} needs "
                                f"{n * np.dtype(dtype).itemsize}")
        return np.frombuffer(data, dtype=dtype).reshape(shape).copy()
    return obj


def pack(msg: dict) -> bytes:
    return msgpack.packb(msg, default=_default, use_bin_type=True)


def unpack(data: bytes) -> dict:
    """Decode one message; raises ProtocolError (never anything else) on bad input."""
    if not isinstance(data, (bytes, bytearray, memoryview)):
        raise ProtocolError("message", "must be bytes")
    if len(data) > MAX_MESSAGE_BYTES:
        raise ProtocolError("message", f"{len(data)} bytes is more than the {MAX_MESSAGE_BYTES} allowed")
    try:
        msg = msgpack.unpackb(data, object_hook=_object_hook, raw=False, strict_map_key=True)
    except ProtocolError:
        raise
    except Exception as e:  # msgpack raises many types on garbage
        raise ProtocolError("message", f"not valid msgpack ({type(e).__name__})") from None
    if not isinstance(msg, dict):
        raise ProtocolError("message", f"must be a map, got {type(msg).__name__}")
    return msg


def unpack_reply(data: bytes) -> dict:
    """Replies may be large (logs); no size limit on the client side."""
    try:
        msg = msgpack.unpackb(data, object_hook=_object_hook, raw=False, strict_map_key=True)
    except Exception as e:
        raise ProtocolError("reply", f"not valid msgpack ({type(e).__name__})") from None
    if not isinstance(msg, dict):
        raise ProtocolError("reply", "must be a map")
    return msg


# ----------------------------------------------------------------------------- requests
def request(call: str, **args) -> dict:
    return {"v": PROTOCOL_VERSION, "id": uuid.uuid4().hex, "call": call, "args": args}


def _number(name, value, lo=-math.inf, hi=math.inf, integer=False):
    ok = isinstance(value, int) if integer else isinstance(value, (int, float))
    if not ok or isinstance(value, bool):
        raise ProtocolError(name, f"must be {'an integer' if integer else 'a number'}, got {type(value).__name__}")
    if not (lo <= value <= hi):
        raise ProtocolError(name, f"must be in [{lo}, {hi}], got {value}")
    return value


def check_request(msg: dict) -> tuple[str, dict]:
    """The schema check of a request (the 'schema' safety check): returns (call, args).

    The parameters are only checked for being a list here; their shape, finiteness and bounds
    are the safety checks' (safety.check_params), so that a rejection names the check.
    """
    for key in ("v", "id", "call", "args"):
        if key not in msg:
            raise ProtocolError(key, "missing")
    extra = set(msg) - {"v", "id", "call", "args"}
    if extra:
        raise ProtocolError(sorted(extra)[0], "unknown field")
    if msg["v"] != PROTOCOL_VERSION:
        raise ProtocolError("v", f"protocol version {msg['v']!r} is not supported; this server speaks "
                            f"version {PROTOCOL_VERSION}")
    if not isinstance(msg["id"], str) or not 1 <= len(msg["id"]) <= 64:
        raise ProtocolError("id", "must be a string of 1 to 64 characters")
    call, args = msg["call"], msg["args"]
    if call not in CALLS:
        raise ProtocolError("call", f"must be one of {list(CALLS)}, got {call!r}")
    if not isinstance(args, dict):
        raise ProtocolError("args", "must be a map")
    allowed = {"status": set(), "abort": set(), "go_home": set(),
               "validate": {"params", "time_limit"},
               "execute": {"rollout_id", "params", "seed", "time_limit"},
               "mark_corrupted": {"rollout_id", "reason"}}[call]
    extra = set(args) - allowed
    if extra:
        raise ProtocolError(f"args.{sorted(extra)[0]}", f"unknown for '{call}'; allowed: {sorted(allowed)}")
    if call in ("validate", "execute"):
        if "params" not in args:
            raise ProtocolError("args.params", "missing")
        if not isinstance(args["params"], (list, np.ndarray)):
            raise ProtocolError("args.params", f"must be a list of numbers, got {type(args['params']).__name__}")
        if "time_limit" in args and args["time_limit"] is not None:
            _number("args.time_limit", args["time_limit"], 1e-3, 1e4)
    if call == "mark_corrupted":
        reason = args.get("reason")
        if not isinstance(reason, str) or not 1 <= len(reason) <= 500:
            raise ProtocolError("args.reason", f"must be a string of 1 to 500 characters, got {reason!r}")
    if call in ("execute", "mark_corrupted"):
        rid = args.get("rollout_id")
        if not isinstance(rid, str) or not ROLLOUT_ID_RE.match(rid):
            raise ProtocolError("args.rollout_id", f"must match {ROLLOUT_ID_RE.pattern}, got {rid!r}")
    if call == "execute":
        if "seed" not in args:
            raise ProtocolError("args.seed", "missing (an integer >= 0, or nil for the noise-free set-up)")
        if args["seed"] is not None:
            _number("args.seed", args["seed"], 0, 2**63 - 1, integer=True)
    return call, args


def reply(request_id: str | None, status: str, result: dict | None = None, error: dict | None = None) -> dict:
    assert status in STATUSES
    out = {"v": PROTOCOL_VERSION, "id": request_id, "status": status}
    if result is not None:
        out["result"] = result
    if error is not None:
        out["error"] = error
    return out


# ----------------------------------------------------------------------------- ids
def params_digest(params, seed, time_limit) -> str:
    """What a rollout id stands for: its parameters (float64 bits), seed and time limit."""
    h = hashlib.sha256()
    h.update(np.asarray(params, dtype="<f8").tobytes())
    h.update(repr((None if seed is None else int(seed), float(time_limit))).encode())
    return h.hexdigest()[:32]


def rollout_id(run_id: str, kind: str, seed: int | None, digest: str, attempt: int) -> str:
    """Deterministic ids: the same run, kind, rollout seed, parameters and attempt give the same id
    after a restart of either side, so a completed rollout is never executed again.

    kind: "train" for learning rollouts, "eval" for evaluations; digest: `params_digest` of the
    request (two evaluations with one seed but different parameters get different ids);
    attempt: 0, then 1, 2, ... for the repeats of a corrupted rollout.
    """
    s = "none" if seed is None else str(int(seed))
    rid = f"{run_id}:{kind}:{s}:{digest[:12]}:{attempt}"
    if not ROLLOUT_ID_RE.match(rid):
        raise ValueError(f"run_id '{run_id}' makes an invalid rollout id '{rid}'; use letters, digits and ._-")
    return rid
