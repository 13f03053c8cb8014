"""The research package stays apart from the product (issue 11).

``experiments/`` uses the solvers only through their public interface and may import
``solver``, ``sim_device`` and ``drivers`` but not ``gateway``; nothing in ``solver/``
imports ``experiments``. Checked on the source (``ast``), so nothing is imported or
compiled here.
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


def _sources(package: str) -> list[Path]:
    files = sorted((ROOT / package).rglob("*.py"))
    assert files, f"no sources under {package}/"
    return files


def _imported(path: Path) -> Iterator[tuple[str, str | None, int]]:
    """(module, name or None, line) for every import in ``path``; string arguments of
    ``importlib.import_module`` count as imports of that module."""
    tree = ast.parse(path.read_text(encoding="utf-8"), filename=str(path))
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            for alias in node.names:
                yield alias.name, None, node.lineno
        elif isinstance(node, ast.ImportFrom) and node.module and node.level == 0:
            for alias in node.names:
                yield node.module, alias.name, node.lineno
        elif isinstance(node, ast.Constant) and isinstance(node.value, str) and \
                node.value.split(".")[0] in FIRST_PARTY and "." in node.value and \
                " " not in node.value:
            yield node.value, None, node.lineno


def _private(module: str, name: str | None) -> bool:
    parts = module.split(".") + ([name] if name else [])
    return any(p.startswith("_") and not p.startswith("__") for p in parts)


def test_solver_does_not_import_experiments() -> None:
    bad = [f"{p.relative_to(ROOT)}:{line}: {module}"
           for p in _sources("solver") for module, _, line in _imported(p)
           if module.split(".")[0] == "experiments"]
    assert bad == []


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
