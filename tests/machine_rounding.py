"""Which floating-point rounding this machine has, for the tests that pin committed results.

Simulated outcomes and a learner's arithmetic (LAPACK, SIMD routines) round differently in the
last bits on different CPU kinds, and the chaotic task grows those bits (benchmark.analysis.cross_machine).
A kind is two facts: the physics outcome hash of the default env config (PINNED_PHYSICS is the
Intel Xeon's that made the references in tests/data and results/evaluate; an AMD EPYC seen here
gives efc804b79225, another gives the Xeon's) and the BLAS kernel the learners' LAPACK calls run
on (OpenBLAS's detected architecture: an EPYC whose physics rounds like the Xeon's still samples
the learners' later updates a last bit apart). The Xeon's BLAS kernel was not recorded with the
references (PINNED_BLAS is None), so no machine is taken for the pinned kind: every machine
compares what a rounding difference leaves alone, seeds, durations, catches and flags exactly,
floats to a relative 1e-9 (the known kinds differ by about 1e-12), and says so in a failure.
Set PINNED_BLAS on the references' machine to compare there bit for bit.
"""

from __future__ import annotations

import functools
import math

PINNED_PHYSICS = "eca9f3652484"
PINNED_BLAS = None  # the references' OpenBLAS architecture: not recorded


@functools.lru_cache(maxsize=1)
def machine_kind() -> str:
    """This machine's physics outcome hash (12 hex digits) for the default env config."""
    from omegaconf import OmegaConf

    from benchmark import common, study, train

    cfg = train.resolve(study.compose_train(["algo=random", "seed=0", "progress=false", "env.physics=v1"]))[0]
    return common.physics_fingerprint(OmegaConf.to_container(cfg.env, resolve=True), train.noise_fields(cfg))["sha256"][:12]


@functools.lru_cache(maxsize=1)
def blas_kind() -> str:
    """The BLAS kernel numpy's LAPACK calls run on (e.g. OpenBLAS 'Haswell', 'SkylakeX', 'Zen')."""
    import threadpoolctl

    infos = [i for i in threadpoolctl.threadpool_info() if i.get("user_api") == "blas"]
    return ",".join(f"{i.get('internal_api')}:{i.get('architecture')}" for i in infos) or "unknown"


def pinned_rounding() -> bool:
    """Does this machine round like the one that made the pinned references, physics and learners?"""
    return machine_kind() == PINNED_PHYSICS and PINNED_BLAS is not None and blas_kind() == PINNED_BLAS


def mismatch(a, b, rel: float = 1e-9, path: str = "") -> str | None:
    """Where `a` and `b` differ by more than rounding (None if nowhere): ints, bools, strings and
    None exactly, floats to `rel` (relative, or absolute near 0), containers element by element."""
    if isinstance(a, dict) and isinstance(b, dict):
        if set(a) != set(b):
            return f"{path}: keys {sorted(set(a) ^ set(b))} in one only"
        for k in a:
            m = mismatch(a[k], b[k], rel, f"{path}.{k}")
            if m:
                return m
        return None
    if isinstance(a, (list, tuple)) and isinstance(b, (list, tuple)):
        if len(a) != len(b):
            return f"{path}: lengths {len(a)} != {len(b)}"
        for i, (x, y) in enumerate(zip(a, b)):
            m = mismatch(x, y, rel, f"{path}[{i}]")
            if m:
                return m
        return None
    if isinstance(a, float) or isinstance(b, float):
        if isinstance(a, (int, float)) and isinstance(b, (int, float)) and not isinstance(a, bool) \
                and not isinstance(b, bool) and math.isclose(a, b, rel_tol=rel, abs_tol=rel):
            return None
        return f"{path}: {a!r} != {b!r}"
    return None if a == b else f"{path}: {a!r} != {b!r}"


def assert_same_up_to_rounding(new, ref, exact_keys: tuple[str, ...] = ("duration", "catches")) -> None:
    """new == ref bit for bit on the pinned machine kind; elsewhere up to rounding (mismatch),
    with the outcomes (`exact_keys` of dicts, e.g. a rollout's duration) still exact."""
    if pinned_rounding():
        assert new == ref
        return
    where = f"(machine kind {machine_kind()} with BLAS {blas_kind()}, references made on {PINNED_PHYSICS})"
    m = mismatch(new, ref)
    assert m is None, f"differs from the reference beyond rounding {where}: {m}"
    m = mismatch(_outcomes(new, exact_keys), _outcomes(ref, exact_keys), rel=0.0)
    assert m is None, f"an outcome differs from the reference {where}: {m}"


def _outcomes(x, keys):
    if isinstance(x, dict):
        return {k: (v if k in keys else _outcomes(v, keys)) for k, v in x.items() if k in keys or isinstance(v, (dict, list))}
    if isinstance(x, list):
        return [_outcomes(v, keys) for v in x if isinstance(v, (dict, list))]
    return None
