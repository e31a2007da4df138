"""Property-based fuzzing of the WAM protocol against the sim twin over loopback.

Hypothesis generates structured requests from the protocol's own schema (envs.hardware.protocol:
CALLS, CALL_ARGS, ARG_SPECS: valid values, values of every wrong type, missing and unknown fields)
and byte-level mutations of valid messages. Properties: every message gets one well-formed reply
(a known status and error code, the request's id echoed when it had a valid one), no request
reaches a catch-all (no `internal` error: every input is refused by a named check), and the
server still serves afterwards. Bounded: max_examples per test, a per-example deadline,
derandomized (the same examples on every run, no example database), well under a minute.
"""

from __future__ import annotations

from datetime import timedelta

import numpy as np
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from test_hardware_common import address, expert, make_server, raw_call, raw_send

from envs.hardware import protocol as P

BOUNDED = dict(max_examples=200, deadline=timedelta(seconds=10), derandomize=True, database=None,
               suppress_health_check=[HealthCheck.too_slow, HealthCheck.function_scoped_fixture])

scalars = st.one_of(st.none(), st.booleans(), st.integers(-2**63, 2**64 - 1), st.floats(allow_nan=True),
                    st.text(max_size=20), st.binary(max_size=20))
anything = st.recursive(scalars, lambda inner: st.one_of(st.lists(inner, max_size=4),
                                                         st.dictionaries(st.text(max_size=8), inner, max_size=4)),
                        max_leaves=12)


def encoded(arr: np.ndarray) -> dict:
    return {"__nd__": 1, "dtype": arr.dtype.str, "shape": list(arr.shape), "data": arr.tobytes()}


def valid_arg(name):
    spec = P.ARG_SPECS[name]
    kind = spec["kind"]
    if kind == "params":
        near = st.lists(st.floats(-0.002, 0.002), min_size=21, max_size=21).map(
            lambda d: (expert() + np.asarray(d)).tolist())
        return st.one_of(near, near.map(lambda p: encoded(np.asarray(p))),
                         st.lists(st.floats(allow_nan=True), max_size=P.MAX_PARAMS))
    if kind == "rollout_id":
        return st.from_regex(r"\A[A-Za-z0-9._:\-]{1,128}\Z", fullmatch=True)
    if kind == "str":
        return st.text(min_size=spec["lo"], max_size=min(spec["hi"], 60))
    if name == "time_limit":  # short rollouts: the fuzz test stays fast
        return st.one_of(st.none(), st.floats(0.05, 0.3), st.floats(spec["lo"], spec["hi"]))
    lo, hi = spec["lo"], spec["hi"]
    base = st.integers(lo, hi) if kind == "int" else st.floats(lo, hi)
    return st.one_of(st.none(), base) if spec.get("nullable") else base


@st.composite
def mostly(draw, valid, p_valid=0.8):
    """`valid` with probability p_valid, else anything at all (every wrong type)."""
    return draw(valid) if draw(st.floats(0, 1)) < p_valid else draw(anything)


@st.composite
def requests(draw):
    call = draw(mostly(st.sampled_from(P.CALLS)))
    args = {}
    if isinstance(call, str) and call in P.CALL_ARGS:
        for name, required in P.CALL_ARGS[call].items():
            if required and draw(st.integers(0, 9)) == 0:
                continue  # a missing required field
            if required or draw(st.booleans()):
                args[name] = draw(mostly(valid_arg(name), 0.85))
    if draw(st.integers(0, 7)) == 0:
        args[draw(st.text(max_size=8))] = draw(anything)  # an unknown argument
    msg = {"v": draw(mostly(st.just(1), 0.9)),
           "id": draw(mostly(st.text(min_size=1, max_size=64), 0.9)),
           "call": call, "args": args if draw(st.integers(0, 9)) else draw(anything)}
    if draw(st.integers(0, 9)) == 0:
        msg.pop(draw(st.sampled_from(sorted(msg))))
    if draw(st.integers(0, 9)) == 0:
        msg[draw(st.text(max_size=8))] = draw(anything)
    return msg


def check_reply(rep: dict, sent_id) -> None:
    assert rep["v"] == P.PROTOCOL_VERSION and rep["status"] in P.STATUSES, rep
    if rep["status"] == "error":
        err = rep["error"]
        assert err["code"] in P.ERROR_CODES and err["code"] != "internal", rep
        assert err.get("field") is None or isinstance(err["field"], str)
    if isinstance(sent_id, str) and 1 <= len(sent_id) <= 64:
        assert rep["id"] == sent_id or rep["status"] == "error", rep


def test_fuzz_structured_requests_from_the_schema(tmp_path):
    srv = make_server(tmp_path, time_limit=0.3)
    addr = address(srv)
    seen = set()
    try:
        @settings(**BOUNDED)
        @given(requests())
        def one(msg):
            try:
                payload = P.pack(msg)
            except (TypeError, ValueError, OverflowError):
                return  # not encodable as msgpack: nothing to send
            rep = raw_send(addr, payload, timeout=10)
            check_reply(rep, msg.get("id"))
            seen.add(rep["status"] if rep["status"] != "error" else rep["error"]["code"])

        one()
        assert raw_call(addr, "status")["status"] == "ok"
        assert srv.transport.internal_errors == 0 and srv.service.internal_errors == 0
        assert {"ok", "schema"} <= seen and len(seen) >= 4, seen  # the generator reaches past the schema
    finally:
        srv.stop()


VALID = [P.pack(P.request("status")),
         P.pack(P.request("validate", params=expert().tolist(), time_limit=0.2)),
         P.pack(P.request("execute", rollout_id="fz:1", params=expert().tolist(), seed=3, time_limit=0.2)),
         P.pack(P.request("mark_corrupted", rollout_id="fz:1", reason="fuzz"))]


@st.composite
def mutated(draw):
    data = bytearray(draw(st.sampled_from(VALID)))
    for _ in range(draw(st.integers(1, 6))):
        op = draw(st.integers(0, 3))
        i = draw(st.integers(0, max(0, len(data) - 1)))
        if op == 0 and data:
            data[i] = draw(st.integers(0, 255))  # overwrite a byte
        elif op == 1:
            data[i:i] = draw(st.binary(min_size=1, max_size=8))  # insert
        elif op == 2 and data:
            del data[i:i + draw(st.integers(1, 8))]  # delete
        else:
            data = data[:i] if draw(st.booleans()) else data + data[i:]  # truncate or repeat a tail
    return bytes(data)


def test_fuzz_byte_mutations_of_valid_messages(tmp_path):
    srv = make_server(tmp_path, time_limit=0.3)
    addr = address(srv)
    try:
        @settings(**BOUNDED)
        @given(mutated())
        def one(payload):
            rep = raw_send(addr, payload, timeout=10)
            check_reply(rep, None)

        one()
        assert raw_call(addr, "status")["status"] == "ok"
        assert srv.transport.internal_errors == 0 and srv.service.internal_errors == 0
    finally:
        srv.stop()
