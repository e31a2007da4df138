"""The packages' import directions, read from the source with `ast` (nothing is imported or run).

- envs (the simulated world and the robot) imports neither algos nor benchmark;
- the simulated world (envs outside envs/hardware) does not import envs.hardware;
- algos imports neither envs, benchmark nor mujoco: a learner sees vectors and returns only;
- the product (benchmark outside benchmark/analysis) does not import benchmark.analysis, the
  investigations, which import the product.

Every import counts: at module level and inside functions, `from . import x` resolved against the
file's package, `from benchmark import analysis` as benchmark.analysis, and `importlib.import_module`
or `__import__` called with a string literal. A module name held in a variable or a config is
data, not an import, and is not seen here.
"""

from __future__ import annotations

import ast
from pathlib import Path
from typing import Iterator, NamedTuple

import pytest

REPO = Path(__file__).resolve().parents[1]
PACKAGES = ("envs", "algos", "benchmark")


class Rule(NamedTuple):
    name: str
    inside: str  # the files the rule reads: this folder (relative to the root) ...
    outside: str | None  # ... except this one
    forbidden: tuple[str, ...]  # modules (and their submodules) those files may not import

    def reads(self, path: Path, root: Path) -> bool:
        return (root / self.inside) in path.parents and not (self.outside and (root / self.outside) in path.parents)


RULES = (
    Rule("envs imports neither algos nor benchmark", "envs", None, ("algos", "benchmark")),
    Rule("the simulated world does not import envs.hardware", "envs", "envs/hardware", ("envs.hardware",)),
    Rule("algos imports neither envs, benchmark nor mujoco", "algos", None, ("envs", "benchmark", "mujoco")),
    Rule("the product does not import benchmark.analysis", "benchmark", "benchmark/analysis", ("benchmark.analysis",)),
)


def module_of(path: Path, root: Path) -> str:
    parts = list(path.relative_to(root).with_suffix("").parts)
    return ".".join(parts[:-1] if parts[-1] == "__init__" else parts)


def _is_import_call(func: ast.expr) -> bool:
    if isinstance(func, ast.Attribute):
        return func.attr == "import_module"
    return isinstance(func, ast.Name) and func.id in ("import_module", "__import__")


def imports(path: Path, root: Path) -> Iterator[tuple[int, str]]:
    """(line, module) for every module the file imports, wherever the statement stands."""
    module = module_of(path, root)
    package = module if path.name == "__init__.py" else module.rpartition(".")[0]
    for node in ast.walk(ast.parse(path.read_text(), filename=str(path))):
        if isinstance(node, ast.Import):
            for alias in node.names:
                yield node.lineno, alias.name
        elif isinstance(node, ast.ImportFrom):
            if node.level:  # relative: up (level - 1) packages from the file's own
                base = package.split(".")[:len(package.split(".")) - (node.level - 1)]
                target = ".".join(base + ([node.module] if node.module else []))
            else:
                target = node.module or ""
            yield node.lineno, target
            for alias in node.names:  # `from benchmark import analysis` imports a submodule
                if alias.name != "*":
                    yield node.lineno, f"{target}.{alias.name}"
        elif (isinstance(node, ast.Call) and _is_import_call(node.func) and node.args
              and isinstance(node.args[0], ast.Constant) and isinstance(node.args[0].value, str)):
            yield node.lineno, node.args[0].value


def violations(root: Path, rules=RULES) -> dict[str, list[str]]:
    """Per rule, `file:line: imports module` for each import statement it forbids (the file
    relative to root; a statement naming several forbidden modules is listed once)."""
    found: dict[str, list[str]] = {rule.name: [] for rule in rules}
    files = sorted(p for pkg in PACKAGES if (root / pkg).is_dir() for p in (root / pkg).rglob("*.py"))
    for path in files:
        rel = path.relative_to(root)
        applying = [r for r in rules if r.reads(path, root)]
        for line, target in imports(path, root):
            for rule in applying:
                entry = f"{rel}:{line}: imports {target}"
                if (any(target == f or target.startswith(f + ".") for f in rule.forbidden)
                        and not any(e.startswith(f"{rel}:{line}: ") for e in found[rule.name])):
                    found[rule.name].append(entry)
    return found


@pytest.mark.parametrize("rule", RULES, ids=[r.name for r in RULES])
def test_the_packages_import_only_downwards(rule):
    assert violations(REPO, [rule])[rule.name] == [], rule.name


def test_the_checker_finds_each_kind_of_import(tmp_path):
    """A small tree with one forbidden import of each form, beside allowed ones: each is reported
    with its file and line, nothing else is."""
    files = {
        "envs/__init__.py": "",
        "envs/world.py": "import numpy\n\ndef f():\n    import algos.base\n",  # a function-level import
        "envs/near.py": "from .hardware import client\n",  # relative, into envs.hardware
        "envs/hardware/__init__.py": "",
        "envs/hardware/client.py": "from envs import config\nfrom ..config import ModelConfig\n",  # allowed
        "algos/__init__.py": "",
        "algos/learner.py": "import importlib\nimportlib.import_module('mujoco.rollout')\n",
        "benchmark/__init__.py": "",
        "benchmark/train.py": "from benchmark import analysis, cli\n",
        "benchmark/figures.py": "\n\ndef g():\n    from .analysis.speed import main\n",
        # the second line: another package whose name starts alike
        "benchmark/report.py": "__import__('benchmark.analysis')\nimport benchmark.analysisx\n",
        "benchmark/analysis/__init__.py": "",
        "benchmark/analysis/speed.py": "import benchmark.train\nfrom benchmark import analysis\n",  # allowed
    }
    for rel, text in files.items():
        (tmp_path / rel).parent.mkdir(parents=True, exist_ok=True)
        (tmp_path / rel).write_text(text)
    found = violations(tmp_path)
    assert found == {
        "envs imports neither algos nor benchmark": ["envs/world.py:4: imports algos.base"],
        "the simulated world does not import envs.hardware": ["envs/near.py:1: imports envs.hardware"],
        "algos imports neither envs, benchmark nor mujoco": ["algos/learner.py:2: imports mujoco.rollout"],
        "the product does not import benchmark.analysis": ["benchmark/figures.py:4: imports benchmark.analysis.speed",
                                                          "benchmark/report.py:1: imports benchmark.analysis",
                                                          "benchmark/train.py:1: imports benchmark.analysis"],
    }, found
