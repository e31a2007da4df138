"""The one error path of every command, and the checks every command shares.

A checked error (a bad config value, an unknown key, an output path that cannot be written, a
resume without a checkpoint) is printed as ONE line on stderr,

    error: rollouts_per_update must be an int in [2, 1000] (got 0)

naming the field, its value and what it allows; the command exits with status 2 and leaves no
half-made run directory (a Hydra run directory that holds only Hydra's own files is removed).
HYDRA_FULL_ERROR=1 shows the full traceback instead. Any other exception is a bug and keeps
Hydra's report (its traceback).

    @hydra_command("evaluate")          # instead of @hydra.main(config_path=..., config_name=...)
    def main(cfg): ...

The configs ship inside the package (`configs` is an importable package, Hydra reads it with
`pkg://configs`), so the commands work from any directory, also from a non-editable install.
"""

from __future__ import annotations

import dataclasses
import functools
import os
import shutil
import sys
import tempfile
from pathlib import Path
from typing import Any, Callable, NoReturn, Optional, get_type_hints

CONFIG_PATH = "pkg://configs"
EXIT_CONFIG = 2
FULL_ERROR_ENV = "HYDRA_FULL_ERROR"


class ConfigError(ValueError):
    """A checked user error: the message names the field, its value and what it allows."""


def full_error() -> bool:
    return os.environ.get(FULL_ERROR_ENV, "") not in ("", "0")


def one_line(exc: BaseException) -> str:
    """The exception as one line (Hydra's composition errors span several lines)."""
    cause = exc.__cause__
    if isinstance(cause, (ValueError, TypeError)) and str(cause):  # e.g. hydra.utils.instantiate's wrapper
        return one_line(cause)
    text = str(exc).split("Config search path:")[0]
    if "Available options in" in text:  # Hydra's group options, minus the ConfigStore schemas
        head, _, opts = text.partition("Available options in")
        group, _, names = opts.partition(":")
        names = [n.strip() for n in names.splitlines() if n.strip() and not n.strip().startswith("schema")]
        text = f"{head.strip()} Available options in{group}: {', '.join(names)}"
    parts = [text]
    if cause is not None and str(cause) and str(cause) not in parts[0]:
        parts.append(str(cause))
    lines = []
    for p in parts:
        for line in p.splitlines():
            line = line.strip()
            # OmegaConf's location lines ("full_key: x", "object_type=dict") repeat the field
            if line and not line.startswith(("full_key:", "object_type=", "reference_type=")):
                lines.append(line)
    return "; ".join(dict.fromkeys(lines)) or type(exc).__name__


class CheckedExit(SystemExit):
    """Exit status 2 (nothing more printed by Python); str() is the message, for in-process callers."""

    def __init__(self, message: str):
        super().__init__(EXIT_CONFIG)
        self.message = message

    def __str__(self) -> str:
        return self.message


def fail(message: str) -> NoReturn:
    sys.stderr.write(f"error: {message}\n")
    sys.stderr.flush()
    raise CheckedExit(message)


def is_checked(exc: BaseException) -> bool:
    """Errors a user can fix from the message alone: ours, and Hydra's / OmegaConf's config errors."""
    from hydra.errors import CompactHydraException, ConfigCompositionException, MissingConfigException
    from omegaconf.errors import OmegaConfBaseException

    from algos.validation import ConfigError as LearnerConfigError

    return isinstance(exc, (ConfigError, LearnerConfigError, CompactHydraException, ConfigCompositionException,
                            MissingConfigException, OmegaConfBaseException))


def _report(func: Callable[[], Any]) -> Any:
    """hydra._internal.utils.run_and_report, with checked errors on one line."""
    try:
        return func()
    except Exception as exc:  # noqa: BLE001
        if full_error() or not is_checked(exc):
            def again() -> Any:
                raise exc
            return _hydra_report(again)
        fail(one_line(exc))


_hydra_report: Callable[[Callable[[], Any]], Any]


def _install_reporter() -> None:
    global _hydra_report
    import hydra._internal.utils as hu

    if hu.run_and_report is not _report:
        _hydra_report = hu.run_and_report
        hu.run_and_report = _report


def _remove_half_made_run_dir() -> None:
    """The Hydra run directory, if it holds nothing but what Hydra wrote (.hydra/, <job>.log)."""
    try:
        from hydra.core.hydra_config import HydraConfig

        hc = HydraConfig.get()
        run_dir = Path(hc.runtime.output_dir)
        job_log = f"{hc.job.name}.log"
    except Exception:  # noqa: BLE001  (no Hydra context: nothing to remove)
        return
    if not run_dir.is_dir() or run_dir.resolve() == Path.cwd().resolve():
        return
    own = {".hydra", job_log}
    if all(p.name in own for p in run_dir.iterdir()):
        import logging

        logging.shutdown()  # close the job log before removing it
        shutil.rmtree(run_dir, ignore_errors=True)
        cwd = Path.cwd().resolve()
        parent = run_dir.resolve().parent  # outputs/evaluate/ made for it: removed while empty, up to cwd
        while parent != cwd and cwd in parent.parents:
            try:
                parent.rmdir()
            except OSError:
                break
            parent = parent.parent


def hydra_command(config_name: str) -> Callable[[Callable], Callable[[], Any]]:
    """@hydra.main for a benchmark command: configs from the package, the one error path."""

    def deco(task: Callable) -> Callable[[], Any]:
        import hydra

        @functools.wraps(task)
        def guarded(cfg):
            try:
                return task(cfg)
            except Exception as exc:
                if not is_checked(exc):
                    raise
                _remove_half_made_run_dir()
                if full_error():
                    raise
                fail(one_line(exc))  # SystemExit passes Hydra's job runner: no "Error executing job"

        hydra_main = hydra.main(config_path=CONFIG_PATH, config_name=config_name, version_base="1.3")(guarded)

        @functools.wraps(task)
        def entry() -> Any:
            _install_reporter()
            sys.argv[1:] = preset_shorthand(sys.argv[1:])
            return hydra_main()

        entry.task = task  # the undecorated function, for in-process callers
        return entry

    return deco


#: config nodes that take a preset name as their value: `<key>=<name>` is `<key>.preset=<name>`
PRESET_NODES = ("model_noise",)


def preset_shorthand(args: list[str]) -> list[str]:
    """`env.model_noise=small` (or `model_noise=small,large` in a sweep) is short for
    `env.model_noise.preset=small`: the node is a schema (typos in its fields fail at compose),
    and a schema node cannot be replaced by a string."""
    import re

    out = []
    for a in args:
        m = re.fullmatch(r"((?:[\w.]+\.)?(?:%s))=([A-Za-z_][\w,]*)" % "|".join(PRESET_NODES), a)
        out.append(f"{m.group(1)}.preset={m.group(2)}" if m else a)
    return out


def argparse_command(main: Callable[..., Any]) -> Callable[..., Any]:
    """The one error path for the argparse commands (figures, study, ...)."""

    @functools.wraps(main)
    def entry(*args, **kwargs):
        try:
            return main(*args, **kwargs)
        except ConfigError as exc:
            if full_error():
                raise
            fail(one_line(exc))
        except SystemExit as exc:  # the commands' own SystemExit("message"): the same one line
            if isinstance(exc.code, str) and not isinstance(exc, CheckedExit):
                fail(exc.code)
            raise

    return entry


# --- shared checks ----------------------------------------------------------------------------


def check_writable(path: str | os.PathLike, field: str = "out", suffixes: Optional[tuple[str, ...]] = None) -> Path:
    """Raise ConfigError unless `path` can be written (checked before any simulation): the
    nearest existing ancestor must be a writable directory and `path` not a directory."""
    p = Path(path)
    if suffixes is not None and p.suffix.lower() not in suffixes:
        raise ConfigError(f"{field} = {str(p)!r} must end in one of {list(suffixes)}")
    if p.is_dir():
        raise ConfigError(f"{field} = {str(p)!r} is a directory; give a file name")
    if p.exists() and not os.access(p, os.W_OK):
        raise ConfigError(f"{field} = {str(p)!r} cannot be written (no write permission)")
    anc = p.parent
    while not anc.exists():
        if anc.parent == anc:
            break
        anc = anc.parent
    if not anc.is_dir():
        raise ConfigError(f"{field} = {str(p)!r} cannot be written: {str(anc)!r} is a file, not a directory")
    try:  # os.access is not enough (root, read-only file systems)
        fd, probe = tempfile.mkstemp(dir=anc, prefix=".write_probe_")
        os.close(fd)
        os.unlink(probe)
    except OSError as exc:
        raise ConfigError(f"{field} = {str(p)!r} cannot be written: {exc.strerror} in {str(anc)!r}") from exc
    return p


def check_keys(cfg: Any, schema: type, prefix: str = "", free: tuple[str, ...] = ()) -> None:
    """Unknown keys (e.g. a `+key=` override) raise ConfigError naming them and the allowed
    ones. Dict-typed fields (model, task: checked by envs.config) and `free` fields are not
    descended into; dataclass-typed fields are."""
    from omegaconf import DictConfig

    fields = {f.name: f for f in dataclasses.fields(schema)}
    hints = get_type_hints(schema)
    unknown = sorted(str(k) for k in cfg.keys() if k not in fields and k != "hydra")
    if unknown:
        raise ConfigError(f"unknown key(s) {[prefix + k for k in unknown]}; allowed: "
                          f"{[prefix + k for k in fields]}")
    for name in fields:
        sub = cfg.get(name) if name in cfg else None
        t = hints.get(name)
        if name in free or not isinstance(sub, DictConfig):
            continue
        if isinstance(t, type) and dataclasses.is_dataclass(t):
            check_keys(sub, t, prefix=f"{prefix}{name}.")


def check_noise(cfg: Any) -> None:
    """The noise group's keys must be envs.config.NoiseConfig fields, each a finite float >= 0."""
    import math

    from omegaconf import OmegaConf

    from envs.config import NoiseConfig

    noise = OmegaConf.to_container(cfg.noise, resolve=True) if cfg.get("noise") is not None else {}
    allowed = [f.name for f in dataclasses.fields(NoiseConfig)]
    unknown = sorted(k for k in noise if k not in allowed)
    if unknown:
        raise ConfigError(f"unknown noise key(s) {['noise.' + k for k in unknown]}; allowed: "
                          f"{['noise.' + k for k in allowed]}")
    for k, v in noise.items():
        if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v) or v < 0:
            raise ConfigError(f"noise.{k} must be a finite float >= 0 (got {v!r})")


def check_command(cfg: Any, schema: type) -> None:
    """Every key of a Hydra command's config is a field of its schema (noise: NoiseConfig)."""
    check_keys(cfg, schema, free=("noise",))
    if "noise" in cfg:
        check_noise(cfg)


class as_config_error:
    """`with as_config_error():` turns a ValueError of a check (envs.config's field overrides,
    envs.policy.validate, a learner config's __post_init__) into a ConfigError, message kept."""

    def __init__(self, *types: type):
        self.types = types or (ValueError, TypeError, KeyError)

    def __enter__(self):
        return self

    def __exit__(self, et, exc, tb):
        from algos.validation import ConfigError as LearnerConfigError  # already checked: kept as it is

        if exc is not None and isinstance(exc, self.types) and not isinstance(exc, (ConfigError, LearnerConfigError)):
            msg = exc.args[0] if isinstance(exc, KeyError) and exc.args else str(exc)
            raise ConfigError(str(msg)) from exc
        return False
