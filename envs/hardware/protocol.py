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
# \A...\Z: `$` would also match before a trailing newline
ROLLOUT_ID_RE = re.compile(r"\A[A-Za-z0-9._:\-]{1,128}\Z")
# A valid request is under 3 KiB (64 parameters as floats, a 500-character reason of 4-byte
# characters, the ids); parsing is linear in the bytes, and 4 KiB of the worst input (nested
# empty lists) parses in about 4 ms, so no message can hold the request loop long. Larger
# messages are answered with an error, unparsed.
MAX_MESSAGE_BYTES = 4 << 10
MAX_DEPTH = 6  # nesting of maps and lists in a request (a valid one needs 4: message, args, array map, shape)
MAX_ARRAY_DIMS = 4
ARRAY_DTYPES = ("<f8", "<i8", "|b1")
ERROR_CODES = ("malformed", "schema", "version", "id_conflict", "unknown_rollout", "backend", "internal", "busy",
               "storage", "unstored", "integrity", "refused")

# The request schema, one table: check_request enforces it and the fuzz test generates from it.
# kind: "params" (a list, or an encoded array; its contents are the safety checks'), "rollout_id",
# "int" / "number" (exact types, bool is not a number) within [lo, hi], "str" with a length range;
# nullable: nil allowed; required: must be present.
CONTROL_PERIOD = 2e-3  # s: the robot's 500 Hz tick; a trajectory is at least one tick long
RESERVED_IDS = ("go_home",)  # ids the server uses for its own jobs: never a rollout's
ARG_SPECS = {
    "params": {"kind": "params"},
    "time_limit": {"kind": "number", "lo": CONTROL_PERIOD, "hi": 1e4, "nullable": True},
    "rollout_id": {"kind": "rollout_id"},
    "seed": {"kind": "int", "lo": 0, "hi": 2**63 - 1, "nullable": True},
    "reason": {"kind": "str", "lo": 1, "hi": 500},
}
CALL_ARGS = {  # call: {arg: required}
    "status": {}, "abort": {}, "go_home": {},
    "validate": {"params": True, "time_limit": False},
    "execute": {"rollout_id": True, "params": True, "seed": True, "time_limit": False},
    "mark_corrupted": {"rollout_id": True, "reason": True},
}
MAX_PARAMS = 64  # a params list longer than this is refused by the schema (21 are needed)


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
    nd = obj.get("__nd__")
    if type(nd) is int and nd == 1:
        try:
            return _decode_array(obj)
        except ProtocolError:
            raise
        except Exception as e:  # noqa: BLE001 - any failure to decode is a malformed array
            raise ProtocolError("array", f"bad array encoding ({type(e).__name__})") from None
    return obj


def _decode_array(obj):
    if set(obj) != {"__nd__", "dtype", "shape", "data"}:
        raise ProtocolError("array", "an array map has exactly the keys __nd__, dtype, shape, data")
    dtype, shape, data = obj["dtype"], obj["shape"], obj["data"]
    if type(dtype) is not str or dtype not in ARRAY_DTYPES:
        raise ProtocolError("array", f"array dtype must be one of {list(ARRAY_DTYPES)}")
    if type(shape) is not list or len(shape) > MAX_ARRAY_DIMS or type(data) is not bytes:
        raise ProtocolError("array", f"array shape must be a list of at most {MAX_ARRAY_DIMS} integers and data bytes")
    if not all(type(s) is int and 0 <= s <= MAX_MESSAGE_BYTES for s in shape):  # data is in the message
        raise ProtocolError("array", f"array shape must be integers in [0, {MAX_MESSAGE_BYTES}]")
    n = math.prod(shape)
    if n * np.dtype(dtype).itemsize != len(data):
        raise ProtocolError("array", f"array data has {len(data)} bytes, shape {shape} needs "
                            f"{n * np.dtype(dtype).itemsize}")
    return np.frombuffer(data, dtype=dtype).reshape(shape).copy()


def _check_structure(msg) -> None:
    """Bounded nesting, string map keys: walked without recursion, so no input can overflow a stack."""
    stack = [(msg, 1, "message")]
    while stack:
        obj, depth, where = stack.pop()
        if depth > MAX_DEPTH:
            raise ProtocolError(where, f"nested deeper than {MAX_DEPTH} levels")
        if type(obj) is dict:
            for k, v in obj.items():
                if type(k) is not str:
                    raise ProtocolError(where, f"map keys must be strings, got a key of type {type(k).__name__}")
                if type(v) in (dict, list):
                    stack.append((v, depth + 1, k if where == "message" else f"{where}.{k}"[:80]))
        elif type(obj) is list:
            for v in obj:
                if type(v) in (dict, list):
                    stack.append((v, depth + 1, where))


def pack(msg: dict) -> bytes:
    return msgpack.packb(msg, default=_default, use_bin_type=True)


def unpack(data: bytes) -> dict:
    """Decode one message; raises ProtocolError (never anything else) on bad input."""
    if not isinstance(data, (bytes, bytearray, memoryview)):
        raise ProtocolError("message", "must be bytes")
    if len(data) > MAX_MESSAGE_BYTES:
        raise ProtocolError("message", f"{len(data)} bytes is more than the {MAX_MESSAGE_BYTES} allowed")
    try:
        msg = msgpack.unpackb(bytes(data), object_hook=_object_hook, raw=False, strict_map_key=False,
                              max_str_len=MAX_MESSAGE_BYTES, max_bin_len=MAX_MESSAGE_BYTES,
                              max_array_len=MAX_MESSAGE_BYTES, max_map_len=MAX_MESSAGE_BYTES, max_ext_len=0)
    except ProtocolError:
        raise
    except Exception as e:  # noqa: BLE001 - msgpack raises many types on garbage
        raise ProtocolError("message", f"not valid msgpack ({type(e).__name__})") from None
    if type(msg) is not dict:
        raise ProtocolError("message", f"must be a map, got {type(msg).__name__}")
    _check_structure(msg)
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


_CONTROLS = re.compile("[\x00-\x1f\x7f-\x9f\u2028\u2029]")


def escape_controls(text: str) -> str:
    """`text` with every control character (newlines, carriage returns, escapes, the C1 range,
    Unicode line and paragraph separators) written as \\xNN or \\uNNNN: one log record stays one
    line, whatever a client put in a key, an id or a reason."""
    return _CONTROLS.sub(lambda m: f"\\x{ord(m.group()):02x}" if ord(m.group()) < 0x100
                         else f"\\u{ord(m.group()):04x}", text)


def _short(value) -> str:
    """A bounded description of a bad value for an error message (never a deep repr)."""
    if type(value) in (int, float, bool) or value is None:
        return repr(value)
    if type(value) is str:
        return repr(value[:40] + ("..." if len(value) > 40 else ""))
    return f"a value of type {type(value).__name__}"


def _number(name, value, lo=-math.inf, hi=math.inf, integer=False):
    ok = type(value) is int if integer else type(value) in (int, float)
    if not ok:
        raise ProtocolError(name, f"must be {'an integer' if integer else 'a number'} in [{lo}, {hi}], "
                            f"got {_short(value)}")
    if not (lo <= value <= hi):  # NaN fails this too
        raise ProtocolError(name, f"must be in [{lo}, {hi}], got {_short(value)}")
    return value


def check_arg(name: str, value):
    """One argument against ARG_SPECS (exact types; raises ProtocolError naming args.<name>)."""
    spec, field = ARG_SPECS[name], f"args.{name}"
    if value is None and spec.get("nullable"):
        return
    kind = spec["kind"]
    if kind == "params":
        if type(value) is list:
            if len(value) > MAX_PARAMS:
                raise ProtocolError(field, f"must be a list of {MAX_PARAMS} numbers at most, got {len(value)}")
        elif not isinstance(value, np.ndarray):
            raise ProtocolError(field, f"must be a list of numbers, got {_short(value)}")
        elif value.size > MAX_PARAMS:
            raise ProtocolError(field, f"must have {MAX_PARAMS} entries at most, got {value.size}")
    elif kind == "rollout_id":
        if type(value) is not str or not ROLLOUT_ID_RE.fullmatch(value):
            raise ProtocolError(field, f"must match {ROLLOUT_ID_RE.pattern}, got {_short(value)}")
        if value in RESERVED_IDS:
            raise ProtocolError(field, f"{value!r} is reserved for the server's own jobs ({list(RESERVED_IDS)})")
    elif kind == "str":
        if type(value) is not str or not spec["lo"] <= len(value) <= spec["hi"]:
            raise ProtocolError(field, f"must be a string of {spec['lo']} to {spec['hi']} characters, "
                                f"got {_short(value)}")
    else:
        _number(field, value, spec["lo"], spec["hi"], integer=kind == "int")


def check_request(msg: dict) -> tuple[str, dict]:
    """The schema check of a request (the 'schema' safety check): returns (call, args).

    Exact types (bool is neither an integer nor a number, `v` is the integer 1), every field
    named in the error. The parameters' contents (shape, finiteness, bounds) are the safety
    checks' (safety.check_params), so that a rejection names the check.
    """
    if type(msg) is not dict:
        raise ProtocolError("message", f"must be a map, got {type(msg).__name__}")
    extra = [k for k in msg if k not in ("v", "id", "call", "args")]
    if extra:
        raise ProtocolError(_short(extra[0]).strip("'"), "unknown field; allowed: args, call, id, v")
    for key in ("v", "id", "call", "args"):
        if key not in msg:
            raise ProtocolError(key, "missing")
    v = msg["v"]
    if type(v) is not int or v != PROTOCOL_VERSION:
        raise ProtocolError("v", f"protocol version {_short(v)} is not supported; this server speaks "
                            f"version {PROTOCOL_VERSION} (the integer {PROTOCOL_VERSION})")
    if type(msg["id"]) is not str or not 1 <= len(msg["id"]) <= 64:
        raise ProtocolError("id", f"must be a string of 1 to 64 characters, got {_short(msg['id'])}")
    call, args = msg["call"], msg["args"]
    if type(call) is not str or call not in CALLS:
        raise ProtocolError("call", f"must be one of {list(CALLS)}, got {_short(call)}")
    if type(args) is not dict:
        raise ProtocolError("args", f"must be a map, got {_short(args)}")
    allowed = CALL_ARGS[call]
    for k in args:
        if k not in allowed:
            raise ProtocolError(f"args.{k}"[:80], f"unknown for '{call}'; allowed: {sorted(allowed)}")
    for name, required in allowed.items():
        if name not in args:
            if required:
                hint = " (an integer >= 0, or nil for the noise-free set-up)" if name == "seed" else ""
                raise ProtocolError(f"args.{name}", f"missing{hint}")
            continue
        check_arg(name, args[name])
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
