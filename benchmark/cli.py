"""The one error path of every command, and the checks every command shares.

A checked error (a bad config value, an unknown key, an output path that cannot be written, a
resume without a checkpoint) is printed as ONE line on stderr,

    error: rollouts_per_update must be an int in [2, 500] (got 0)
    error: unknown key 'algo.epsilonn' (= 2); allowed: algo.name, algo.module, algo.epsilon, ...

naming the dotted key, its value and what it allows, whether OmegaConf found it as Hydra
composed the config (a wrong type, an unknown key: `_omegaconf_line`) or a schema's
__post_init__ did (benchmark.schemas.build); the command exits with status 2 and leaves no
half-made run directory (a Hydra run directory that holds only Hydra's own files is removed).
HYDRA_FULL_ERROR=1 shows the full traceback instead. Any other exception is a bug and keeps
Hydra's report (its traceback).

A command is `@hydra_command("evaluate")` instead of `@hydra.main(...)`; the configs ship inside
the package (Hydra reads `pkg://configs`), so the commands work from any directory.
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


def unknown_key_message(key: str, value: Any, allowed: list[str], typed: str | None = None) -> str:
    """The one message of an unknown key, whichever layer finds it (`typed`: the value as the
    user typed it on the command line)."""
    return f"unknown key {key!r} (= {typed if typed is not None else repr(value)}); allowed: {', '.join(allowed)}"


_KINDS = {"Float": "a float", "Integer": "an int", "String": "a string", "Boolean": "true or false"}


def _omegaconf_line(exc: BaseException, override: str = "") -> Optional[str]:
    """OmegaConf's error (a composed key Hydra could not set) as one line naming the dotted key,
    the value and what the schema allows; None when it is not one of those."""
    import re

    from omegaconf import DictConfig
    from omegaconf.errors import ConfigAttributeError, ConfigKeyError, ValidationError

    key = getattr(exc, "full_key", None)
    if not key:
        return None
    if isinstance(exc, (ConfigAttributeError, ConfigKeyError)):
        m = re.search(r"use \+(\S+?)=(.*)$", override)
        typed = m.group(2) if m else None
        node = getattr(exc, "parent_node", None)
        otype = getattr(exc, "object_type", None)
        head = key.rpartition(".")[0]
        prefix = f"{head}." if head else ""
        if otype is not None and dataclasses.is_dataclass(otype):
            names = [f.name for f in dataclasses.fields(otype)]
        elif isinstance(node, DictConfig):  # a schema-less node (a plug-in's algo group): its keys
            names = [str(k) for k in node.keys()]
        else:
            return None
        return unknown_key_message(key, getattr(exc, "value", None), [prefix + n for n in names], typed)
    if isinstance(exc, ValidationError):
        text = str(exc).splitlines()[0]
        m = re.search(r"converted to (\w+)", text)
        kind = _KINDS.get(m.group(1)) if m else ("true or false" if "valid bool" in text else None)
        if kind is None:
            return f"{key}: {text}"
        otype = getattr(exc, "object_type", None)
        leaf = key.rpartition(".")[2]
        if otype is not None and dataclasses.is_dataclass(otype) and "[" not in leaf:
            hint = get_type_hints(otype).get(leaf)
            if type(None) in getattr(hint, "__args__", ()):
                kind += " or null"
        return f"{key} must be {kind} (got {exc.value!r})"
    return None


def one_line(exc: BaseException) -> str:
    """The exception as one line (Hydra's composition errors span several lines, and OmegaConf's
    name the key apart from the message)."""
    from hydra.errors import ConfigCompositionException

    from algos.validation import ConfigError as LearnerConfigError

    if isinstance(exc, (ConfigError, LearnerConfigError)):  # ours: already the one line
        return "; ".join(x.strip() for x in str(exc).splitlines() if x.strip()) or type(exc).__name__
    chain, c = [], exc
    while c is not None and len(chain) < 8:
        chain.append(c)
        c = c.__cause__ or c.__context__
    head = str(exc) if isinstance(exc, ConfigCompositionException) else ""
    for c in chain:
        line = _omegaconf_line(c, head)
        if line:
            return line
    cause = exc.__cause__
    if isinstance(cause, (ValueError, TypeError)) and str(cause):  # e.g. hydra.utils.instantiate's wrapper
        return one_line(cause)
    text = str(exc).split("Config search path:")[0]
    if "Available options in" in text:  # Hydra lists a group's options one a line
        head, _, opts = text.partition("Available options in")
        group, _, names = opts.partition(":")
        names = [n.strip() for n in names.splitlines() if n.strip()]
        text = f"{head.strip()} Available options in{group}: {', '.join(names)}"
    parts = [text]
    if cause is not None and str(cause) and str(cause) not in parts[0]:
        parts.append(str(cause))
    lines = []
    for p in parts:
        for line in p.splitlines():
            line = line.strip()
            # OmegaConf's location lines ("full_key: x", "object_type=dict") repeat the field
            if line and not line.startswith(("full_key:", "object_type=", "reference_type=", "To append")):
                lines.append(line)
    line = "; ".join(dict.fromkeys(lines)) or type(exc).__name__
    return _nested_group_hint(line)


def _nested_group_hint(line: str) -> str:
    """Hydra's "Could not override 'env/context_noise'. No match in the defaults list" for a group
    that exists only inside some options of its parent group, with the options that hold it, so
    that the line says what to select first (env=contextual)."""
    import re

    import yaml

    m = re.search(r"Could not override '([\w]+)/([\w/]+)'\. No match in the defaults list", line)
    if not m:
        return line
    parent, sub = m.groups()
    configs = Path(__file__).resolve().parents[1] / "configs"
    holders = []
    for path in sorted((configs / parent).glob("*.yaml")):
        try:
            defaults = (yaml.safe_load(path.read_text()) or {}).get("defaults") or []
        except (OSError, yaml.YAMLError, AttributeError):
            continue
        if any(isinstance(d, dict) and sub in (str(k).split("@")[0].lstrip("/") for k in d) for d in defaults):
            holders.append(f"{parent}={path.stem}")
    if not holders:
        return line
    return (f"{parent}/{sub} is a group of {' or '.join(holders)} only; select it first "
            f"({holders[0]} {parent}/{sub}=...): {line}")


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
    """Route Hydra's own error report through `_report`. Hydra reports a composition error (a
    typo'd override, a value of the wrong type) in hydra._internal.utils.run_and_report, before
    any code of the command runs, as several lines with `+key` advice and exit status 1; it has
    no public hook for that report, and composing the config beforehand with the compose API
    would not cover sweeps, --multirun or the launchers. So the private function is replaced."""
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

    def console() -> None:
        """The installed script: a console entry point exits with what it returns, so it returns
        nothing (the command's result dict is for in-process callers)."""
        entry()

    entry.console = console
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


def check_command(cfg: Any, schema: type) -> Any:
    """A Hydra command's config as its schema (benchmark.schemas.build: every key a field, every
    range its __post_init__'s), the noise group as benchmark.schemas.NoiseNode."""
    from benchmark.schemas import NoiseNode, build

    built = build(schema, cfg)
    if cfg.get("noise") is not None:
        build(NoiseNode, cfg.noise, "noise.")
    return built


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
