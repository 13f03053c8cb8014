"""Solvers and predictors are looked up by name through one registry mechanism."""

from __future__ import annotations

from pathlib import Path

import pytest

from solver import registry
from solver.body import builtin_body
from solver.errors import SolverError, UnknownSolverError
from solver.predict import PREDICTORS, make_predictor

BODY = builtin_body("paper_arm")


@pytest.mark.parametrize("name", list(registry.PREDICTORS))
def test_every_registered_predictor_builds_under_its_own_name(name: str) -> None:
    p = make_predictor(name, BODY)
    assert p.name == name
    assert registry.PREDICTOR_REGISTRY.load(name) is type(p)


def test_predictor_names_are_the_registry_s() -> None:
    assert PREDICTORS == tuple(registry.PREDICTORS) == registry.PREDICTOR_REGISTRY.names()
    assert registry.DEFAULT_PREDICTOR in PREDICTORS
    assert registry.DEFAULT_SOLVER in registry.SOLVER_REGISTRY.names()


def test_predictor_errors_are_the_solver_errors_shape() -> None:
    with pytest.raises(UnknownSolverError, match=r"no predictor named 'particle'; choose one of "
                                                  r"alpha_beta, constant_velocity, kalman"):
        make_predictor("particle", BODY)
    # An unknown option is named (it was a bare TypeError before the shared mechanism).
    with pytest.raises(ValueError, match=r"predictor 'kalman' has no option 'alpha'; options: "
                                         r"accel_sigma_rad_s2"):
        make_predictor("kalman", BODY, alpha=0.5)
    with pytest.raises(SolverError, match="alpha"):
        make_predictor("alpha_beta", BODY, alpha=0.0)


def test_a_registered_but_missing_predictor_module_is_named(
        monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setitem(registry.PREDICTORS, "particle", "solver.particle_filter_module:PF")
    with pytest.raises(UnknownSolverError, match=r"predictor 'particle' .*"
                                                  r"'solver\.particle_filter_module' is missing"):
        make_predictor("particle", BODY)
    monkeypatch.setitem(registry.PREDICTORS, "noclass", "solver.predict:NoSuchPredictor")
    with pytest.raises(UnknownSolverError, match="NoSuchPredictor"):
        make_predictor("noclass", BODY)


def test_a_missing_dependency_inside_a_registered_module_is_not_hidden(
        monkeypatch: pytest.MonkeyPatch, tmp_path: Path) -> None:
    # The module exists but imports something absent: a bug to show, not "not available".
    (tmp_path / "probe_broken_solver.py").write_text("import probe_absent_dependency\n")
    monkeypatch.syspath_prepend(str(tmp_path))
    monkeypatch.setitem(registry.SOLVERS, "broken", "probe_broken_solver:X")
    with pytest.raises(ModuleNotFoundError, match="probe_absent_dependency"):
        registry.make_solver("broken", BODY)
