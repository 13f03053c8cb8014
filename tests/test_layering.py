"""The tree's layering (docs/architecture.md), checked on the source with ``ast``, so
nothing is imported or compiled here.

* ``drivers/`` and ``solver/`` are independent siblings: each imports only itself;
* ``gateway/``'s runtime modules import ``drivers``, ``solver`` and themselves, never
  the command line (``gateway/cli/``), which sits on top;
* ``sim_device/`` stands beside the product: protocol and body only;
* ``experiments/`` (research) uses the solvers only through their public interface and
  may import ``solver``, ``sim_device`` and ``drivers`` but not ``gateway``;
* no import circle between any two modules of the tree.
"""

from __future__ import annotations

import ast
from collections.abc import Iterator
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent
#: Top-level packages of this repository (first party).
FIRST_PARTY = {"gateway", "drivers", "solver", "sim_device", "experiments"}
#: What ``experiments`` may import of the first-party packages.
EXPERIMENTS_MAY_IMPORT = {"experiments", "solver", "sim_device", "drivers"}
#: What each part may import of the first-party packages ("gateway" is its runtime
#: part; "gateway.cli" the command line on top).
MAY_IMPORT = {
    "drivers": {"drivers"},
    "solver": {"solver"},
    "sim_device": {"sim_device", "drivers", "solver"},
    "gateway": {"gateway", "drivers", "solver"},
    "gateway.cli": {"gateway", "gateway.cli", "drivers", "solver", "sim_device",
                    "experiments"},
    "experiments": EXPERIMENTS_MAY_IMPORT,
}


def _sources(package: str) -> list[Path]:
    files = sorted((ROOT / package).rglob("*.py"))
    assert files, f"no sources under {package}/"
    return files


def _imported(path: Path, strings: bool = True) -> Iterator[tuple[str, str | None, int]]:
    """(module, name or None, line) for every import in ``path``; with ``strings``,
    dotted first-party names in string constants (``importlib.import_module``
    arguments, registries) count as imports of that module."""
    tree = ast.parse(path.read_text(encoding="utf-8"), filename=str(path))
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            for alias in node.names:
                yield alias.name, None, node.lineno
        elif isinstance(node, ast.ImportFrom) and node.module and node.level == 0:
            for alias in node.names:
                yield node.module, alias.name, node.lineno
        elif strings and isinstance(node, ast.Constant) and isinstance(node.value, str) and \
                node.value.split(".")[0] in FIRST_PARTY and "." in node.value and \
                " " not in node.value:
            yield node.value, None, node.lineno


def _private(module: str, name: str | None) -> bool:
    parts = module.split(".") + ([name] if name else [])
    return any(p.startswith("_") and not p.startswith("__") for p in parts)


def _part(module: str) -> str:
    return "gateway.cli" if module == "gateway.cli" or module.startswith("gateway.cli.") \
        else module.split(".")[0]


def _module_name(path: Path) -> str:
    rel = path.relative_to(ROOT).with_suffix("")
    parts = rel.parts[:-1] if rel.name == "__init__" else rel.parts
    return ".".join(parts)


def _all_sources() -> list[Path]:
    return [p for pkg in sorted(FIRST_PARTY) for p in _sources(pkg)]


@pytest.mark.parametrize("part", sorted(MAY_IMPORT))
def test_each_part_imports_only_what_its_layer_allows(part: str) -> None:
    bad = [f"{p.relative_to(ROOT)}:{line}: imports {module}"
           for p in _all_sources() if _part(_module_name(p)) == part
           for module, _, line in _imported(p)
           if module.split(".")[0] in FIRST_PARTY and _part(module) not in MAY_IMPORT[part]]
    assert bad == []


def test_no_import_circle() -> None:
    """Modules as nodes, every import statement (also inside functions) as an edge: no
    cycle. Names in strings are left out: they are imported lazily, by a registry or
    a command table, or name a module for a subprocess (``python -m gateway.cli``)."""
    paths = _all_sources()
    names = {_module_name(p) for p in paths}
    edges: dict[str, set[str]] = {}
    for p in paths:
        me = _module_name(p)
        targets = set()
        for module, name, _ in _imported(p, strings=False):
            if name is not None and f"{module}.{name}" in names:
                module = f"{module}.{name}"  # from package import submodule
            if module in names and module != me:
                targets.add(module)
        edges[me] = targets
    state: dict[str, int] = {}
    circles: list[list[str]] = []

    def visit(node: str, stack: list[str]) -> None:
        state[node] = 1
        stack.append(node)
        for nxt in sorted(edges.get(node, ())):
            if state.get(nxt) == 1:
                circles.append([*stack[stack.index(nxt):], nxt])
            elif nxt not in state:
                visit(nxt, stack)
        stack.pop()
        state[node] = 2

    for node in sorted(edges):
        if node not in state:
            visit(node, [])
    assert circles == []


@pytest.mark.parametrize("path", _sources("experiments"), ids=lambda p: p.name)
def test_experiments_import_only_public_names_of_allowed_packages(path: Path) -> None:
    bad = []
    for module, name, line in _imported(path):
        top = module.split(".")[0]
        if top in FIRST_PARTY and top not in EXPERIMENTS_MAY_IMPORT:
            bad.append(f"line {line}: imports {module} (not allowed from experiments)")
        if top == "solver" and _private(module, name):
            bad.append(f"line {line}: private solver name {module}{'.' + name if name else ''}")
    # attribute access such as ``kinematics._helper``, ``solver._kernels`` or
    # ``body._agents``: private attributes are read only on ``self``
    for node in ast.walk(ast.parse(path.read_text(encoding="utf-8"))):
        if isinstance(node, ast.Attribute) and _private(node.attr, None) and not (
                isinstance(node.value, ast.Name) and node.value.id == "self"):
            bad.append(f"line {node.lineno}: private attribute {ast.unparse(node)}")
    assert bad == []
