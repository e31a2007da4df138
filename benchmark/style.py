"""One name and one colour per learner, shared by benchmark.report and benchmark.figures.

A learner is (study, learner key): a key of a study config's `learners:`, read from the study's
folder (benchmark.study.read_study). Its name is the study config's `label` (study.json
learners.<key>.label; the key where the config gives none), so that what a table or a figure
calls a learner is what the study's author wrote, not a guess from its config. Its colour is
PALETTE[position], its position being its place in the study config, so that a learner has the
same colour in every table and figure of its study, whichever learners a command draws; with
several studies, each study's positions follow the previous studies'. Past len(PALETTE)
learners the colours repeat (and `linestyle` tells the repeats apart).

Inputs are `study=<name>` (results/studies/<name>), `study=<folder>` or `study=<.../study.json>`;
a bare study folder or study.json path is read the same way. Where two studies have a learner
key in common, the learner's id is `<study>:<key>`; where two learners have one label, the study
name (and, within one study, the key) is added to the label.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Optional

from benchmark.cli import ConfigError

#: seaborn's "colorblind" palette (Okabe-Ito-like), spelled out so that no figure depends on
#: the plotting library's version
PALETTE = ("#0173b2", "#de8f05", "#029e73", "#d55e00", "#cc78bc", "#ca9161", "#fbafe4", "#949494", "#ece133",
           "#56b4e9")
LINESTYLES = ("-", "--", ":", "-.")


def colour(position: int) -> str:
    """The colour of the learner at this position of its study config."""
    return PALETTE[position % len(PALETTE)]


def linestyle(position: int) -> str:
    """Solid for the first len(PALETTE) learners; another dash pattern for each repeat of the palette."""
    return LINESTYLES[(position // len(PALETTE)) % len(LINESTYLES)]


@dataclass
class Learner:
    study: str  # the study's name (study.json `study`)
    key: str  # its key in the study config
    id: str  # unique among the learners of one command: the key, or <study>:<key>
    label: str  # its name in tables and figures
    position: int  # its place in the study config (after the previous studies' learners)
    entry: dict[str, Any]  # study.json learners.<key>
    runs: list[tuple[Path, dict[str, Any]]] = field(default_factory=list)  # (per-run file, content), seed order

    @property
    def colour(self) -> str:
        return colour(self.position)

    @property
    def linestyle(self) -> str:
        return linestyle(self.position)


def study_arg(arg: str) -> str:
    """`study=X` -> X; a bare path to a study folder or study.json as it is; anything else a ConfigError."""
    if arg.startswith("study="):
        value = arg.split("=", 1)[1]
        if not value:
            raise ConfigError("study= needs a study name, a study folder or a study.json")
        return value
    p = Path(arg)
    if p.is_dir() or (p.suffix == ".json" and p.is_file()):
        return arg
    raise ConfigError(f"input {arg!r}: give study=<name> (results/studies/<name>), study=<folder> or a study folder "
                      "or study.json path")


def load(args: list[str], select: Optional[list[str]] = None) -> tuple[list[Learner], list[dict[str, Any]]]:
    """The learners of the studies `args` (study=<name>, a folder or a study.json; see study_arg),
    in study-config order, and one record per study (its path, note, command, completeness,
    learner ids). `select`: only these learners, by key or <study>:<key> (in the given order)."""
    from benchmark.study import read_study, study_path

    learners: list[Learner] = []
    sources: list[dict[str, Any]] = []
    offset = 0
    for arg in args:
        value = study_arg(arg)
        data, runs = read_study(value)
        name = str(data.get("study") or study_path(value).parent.name)
        if any(s["study"] == name for s in sources):
            raise ConfigError(f"study {name!r} is given twice ({arg})")
        prov = data.get("provenance") or {}
        sources.append({"input": arg, "study": name, "path": str(study_path(value)), "note": data.get("note"),
                        "command": prov.get("command"), "machine": prov.get("machine"), "code": prov.get("code"),
                        "complete": data.get("complete", True)})
        for i, (key, entry) in enumerate(data["learners"].items()):
            learners.append(Learner(study=name, key=key, id=key, label=str(entry.get("label") or key),
                                    position=offset + i, entry=entry, runs=runs.get(key, [])))
        offset += len(data["learners"])
    keys = [lr.key for lr in learners]
    for lr in learners:
        if keys.count(lr.key) > 1:
            lr.id = f"{lr.study}:{lr.key}"
    if select is not None:
        by = {lr.id: lr for lr in learners} | {lr.key: lr for lr in learners if keys.count(lr.key) == 1}
        unknown = [s for s in select if s not in by]
        if unknown:
            raise ConfigError(f"--learners: {unknown} not in the studies; their learners: {[lr.id for lr in learners]}")
        learners = list({by[s].id: by[s] for s in select}.values())
    labels = [lr.label for lr in learners]
    for lr in learners:
        if labels.count(lr.label) > 1:
            lr.label = f"{lr.study}: {lr.label}"
    labels = [lr.label for lr in learners]
    for lr in learners:
        if labels.count(lr.label) > 1:
            lr.label = f"{lr.label} [{lr.key}]"
    for src in sources:
        src["learners"] = [lr.id for lr in learners if lr.study == src["study"]]
        src["runs"] = sum(len(lr.runs) for lr in learners if lr.study == src["study"])
    return learners, sources
