"""Registry, batch, lost-track threshold, laziness of imports."""

from __future__ import annotations

import subprocess
import sys
import time

import numpy as np
import pytest
from solver_prod_helpers import frame, perturb, random_pose

from solver.api import Angles, Measurements
from solver.body import builtin_body
from solver.errors import OptionError, ShapeError, SolverError, UnknownSolverError
from solver.production import STATUS_NAMES, ProductionSolver


def test_registry_names_and_errors(monkeypatch: pytest.MonkeyPatch) -> None:
    from solver import registry

    body = builtin_body("paper_arm")
    assert set(registry.SOLVERS) >= {"production", "paper", "ml"}
    s = registry.make_solver("production", body, max_iterations=7)
    assert isinstance(s, ProductionSolver) and s.max_iterations == 7 and s.name == "production"
    with pytest.raises(UnknownSolverError, match=r"choose one of .*production"):
        registry.make_solver("newton", body)
    with pytest.raises(ValueError, match="no option 'max_iter'"):
        registry.make_solver("production", body, max_iter=3)
    with pytest.raises(ValueError, match="robust"):
        registry.make_solver("production", body, robust="cauchy")
    monkeypatch.setitem(registry.SOLVERS, "ghost", "solver.ghost_solver_module:Ghost")
    with pytest.raises(UnknownSolverError, match=r"solver\.ghost_solver_module"):
        registry.make_solver("ghost", body)
    monkeypatch.setitem(registry.SOLVERS, "noclass", "solver.production:NoSuchSolver")
    with pytest.raises(UnknownSolverError, match="NoSuchSolver"):
        registry.make_solver("noclass", body)


@pytest.mark.parametrize("name", ["paper", "ml"])
def test_registry_resolves_the_reference_solvers_lazily(name: str) -> None:
    from solver import registry

    cls = registry.solver_class(name)
    assert cls.__name__ == {"paper": "PaperSolver", "ml": "MlSolver"}[name]


def test_importing_the_package_compiles_nothing() -> None:
    code = ("import sys, solver.registry, solver.production, solver.batch, solver.init;"
            "s = solver.production.ProductionSolver(solver.body.builtin_body('full_body'));"
            "print('numba' in sys.modules)")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                         check=True, timeout=60)
    assert out.stdout.strip() == "False"


@pytest.mark.parametrize(("option", "value"), [
    ("max_iterations", 0), ("step_tol_rad", -1.0), ("robust", "cauchy"),
    ("quality_power", float("nan")), ("chi2_lost", 1.0), ("rank_rtol", 0.0),
    ("init_directions", 4), ("deadline_chunk", True),
])
def test_bad_options_raise_the_solver_error_tree(option: str, value: object) -> None:
    """Like paper and ml, the production solver raises SolverError for a bad option; the
    class is also a ValueError, so ``except ValueError`` callers keep working."""
    with pytest.raises(OptionError, match=option) as info:
        ProductionSolver(builtin_body("paper_arm"), **{option: value})  # type: ignore[arg-type]
    assert isinstance(info.value, SolverError) and isinstance(info.value, ValueError)


def test_chi2_quantile_matches_scipy() -> None:
    from scipy.stats import chi2

    from solver.init import chi2_quantile, lost_threshold_table

    for p in (0.5, 0.9, 0.999, 0.999999):
        for k in (1, 2, 3, 5, 10, 31, 100, 400):
            assert chi2_quantile(p, k) == pytest.approx(chi2.ppf(p, k), rel=1e-9)
    t = lost_threshold_table(0.999, 8)
    assert np.isinf(t[0]) and t[2] == pytest.approx(chi2.ppf(0.999, 2) / 2, rel=1e-9)
    with pytest.raises(ValueError, match="probability"):
        chi2_quantile(1.0, 3)


def test_fibonacci_sphere_is_unit_and_spread() -> None:
    from solver.init import fibonacci_sphere, grid_spacing_rad

    d = fibonacci_sphere(128)
    assert d.shape == (128, 3)
    np.testing.assert_allclose(np.linalg.norm(d, axis=1), 1.0)
    cos = d @ d.T - 2 * np.eye(128)
    nearest = np.arccos(np.clip(cos.max(axis=1), -1, 1))
    assert nearest.max() < 1.2 * grid_spacing_rad(128)
    assert nearest.min() > 0.5 * grid_spacing_rad(128)


@pytest.mark.parametrize("name", ["paper_arm", "full_body"])
def test_batch_equals_per_frame(name: str) -> None:
    from solver.batch import solve_batch

    body = builtin_body(name)
    rng = np.random.default_rng(17)
    frames, starts = [], []
    for _ in range(12):
        az, po = random_pose(body, rng)
        frames.append(frame(body, az, po, rng)[0])
        starts.append(perturb(az, po, rng, 0.05))
    frames[3][1, :] = np.nan  # an agent missing in one frame
    ranges = np.stack(frames)
    init = Angles(np.stack([s.azimuth for s in starts]), np.stack([s.polar for s in starts]))
    b = solve_batch(body, ranges, init)
    s = ProductionSolver(body)
    for f in range(len(frames)):
        res = s.solve(Measurements(ranges[f]), starts[f])
        np.testing.assert_array_equal(b.azimuth[f], res.angles.azimuth)
        np.testing.assert_array_equal(b.polar[f], res.angles.polar)
        np.testing.assert_array_equal(b.positions_m[f], res.positions_m)
        np.testing.assert_array_equal(b.valid[f], res.valid)
        assert b.iterations[f] == res.iterations
        assert b.converged[f] == res.converged
        assert b.status_name(f) == res.status
        assert b.residual_rms_m[f] == pytest.approx(res.residual_rms_m, rel=1e-12, nan_ok=True)
        for i, g in enumerate(body.groups):
            assert b.offsets_m[f, i] == pytest.approx(res.offsets_m[g], rel=1e-12, nan_ok=True)
    # cold starts in a batch are the solver's cold starts
    bc = solve_batch(body, ranges[:2], None)
    for f in range(2):
        res = s.solve(Measurements(ranges[f]), None)
        np.testing.assert_array_equal(bc.positions_m[f], res.positions_m)


@pytest.mark.slow
def test_threaded_batch_is_bit_identical() -> None:
    """Marked slow: the first run compiles the parallel kernel (~40 s without a cache)."""
    from solver.batch import solve_batch

    body = builtin_body("paper_arm")
    rng = np.random.default_rng(23)
    frames, az0, po0 = [], [], []
    for _ in range(40):
        az, po = random_pose(body, rng)
        frames.append(frame(body, az, po, rng)[0])
        st = perturb(az, po, rng, 0.05)
        az0.append(st.azimuth)
        po0.append(st.polar)
    init = Angles(np.stack(az0), np.stack(po0))
    b1 = solve_batch(body, np.stack(frames), init)
    b2 = solve_batch(body, np.stack(frames), init, threads=2)
    np.testing.assert_array_equal(b2.azimuth, b1.azimuth)
    np.testing.assert_array_equal(b2.positions_m, b1.positions_m)
    np.testing.assert_array_equal(b2.iterations, b1.iterations)
    with pytest.raises(OptionError, match="threads"):
        solve_batch(body, np.stack(frames), init, threads=0)


def test_batch_tracking_follows_a_trajectory() -> None:
    from solver.batch import solve_batch

    body = builtin_body("paper_arm")
    rng = np.random.default_rng(2)
    n = 200
    t = np.arange(n) * 0.01
    az = np.stack([0.5 + 0.8 * np.sin(t), -1.0 + 1.2 * np.sin(0.7 * t)], axis=1)
    po = np.stack([1.2 + 0.3 * np.cos(t), 1.6 + 0.5 * np.cos(1.3 * t)], axis=1)
    ranges = np.stack([frame(body, az[i], po[i], rng)[0] for i in range(n)])
    b = solve_batch(body, ranges, None, tracking=True)
    assert STATUS_NAMES[int(b.status[0])] in ("ok", "max_iterations")
    from solver.kinematics import positions

    truth = np.stack([positions(body, az[i], po[i]) for i in range(n)])
    err = np.linalg.norm(b.positions_m - truth, axis=2)
    assert np.median(err[:, 0]) < 0.02 and np.median(err[:, 1]) < 0.05
    assert np.median(b.iterations[1:]) <= 4  # warm from the previous frame
    # tracking equals solving each frame from the previous frame's solution (up to the
    # round trip of the start through azimuth/polar, which tracking skips: starts 1e-16
    # apart may stop at different last steps below the 1e-6 rad tolerance, i.e. within
    # ~1e-8 rad of the same minimum)
    s = ProductionSolver(body)
    prev = Angles(b.azimuth[0], b.polar[0])
    for f in range(1, 20):
        res = s.solve(Measurements(ranges[f]), prev)
        np.testing.assert_allclose(res.angles.azimuth, b.azimuth[f], rtol=0, atol=1e-7)
        prev = res.angles
    with pytest.raises(OptionError, match="tracking"):
        solve_batch(body, ranges, None, tracking=True, threads=2)
    with pytest.raises(ShapeError, match="ranges: shape"):
        solve_batch(body, ranges[:, :, :3], None)


def test_warmup_runs_every_entry_point() -> None:
    """After warmup, the solves the daemon and the batch path make (cold, warm, with a
    deadline, with quality bytes, batched) add no compiled specialisation: nothing is
    left to compile in the middle of a stream."""
    import importlib
    import pkgutil

    from numba.core.registry import CPUDispatcher

    import solver.kernels
    from solver.batch import solve_batch
    from solver.production import warmup

    body = builtin_body("paper_arm")
    assert warmup(body) >= 0.0
    modules = [importlib.import_module(f"solver.kernels.{m.name}")
               for m in pkgutil.iter_modules(solver.kernels.__path__)]

    def specialisations() -> dict[str, int]:
        return {f"{mod.__name__}.{name}": len(f.signatures) for mod in modules
                for name, f in vars(mod).items() if isinstance(f, CPUDispatcher)}

    before = specialisations()
    assert sum(before.values()) > 0
    # every kernel's cache entry is keyed on the whole package (solver.kernels.jit): an
    # edit of any kernel module invalidates the entry points that inlined its code
    from solver.kernels.jit import SOURCE_STAMP

    stamps = {f"{mod.__name__}.{name}": f._cache._cache_file._source_stamp for mod in modules
              for name, f in vars(mod).items() if isinstance(f, CPUDispatcher)}
    assert len(SOURCE_STAMP) == len(modules) + 1  # the modules and __init__.py
    assert all(s == SOURCE_STAMP for s in stamps.values()), stamps
    s = ProductionSolver(body)
    rng = np.random.default_rng(8)
    az, po = random_pose(body, rng)
    ranges, _ = frame(body, az, po, rng)
    cold = s.solve(Measurements(ranges))
    s.solve(Measurements(ranges), cold.angles)
    s.solve(Measurements(ranges), cold.angles, deadline=time.perf_counter() + 1.0)
    s.solve(Measurements(ranges), None, deadline=time.perf_counter() + 1.0)
    s.solve(Measurements(ranges, quality=np.full(ranges.shape, 90, dtype=np.uint8)),
            cold.angles)
    solve_batch(body, np.stack([ranges] * 3), None)
    assert specialisations() == before


def test_the_kernels_clock_is_perf_counters() -> None:
    """The deadline is a time.perf_counter() value checked inside the compiled call."""
    from solver.kernels.clock import monotonic_s

    for _ in range(5):
        t0 = time.perf_counter()
        t = monotonic_s()
        t1 = time.perf_counter()
        assert t0 <= t <= t1


def _same_result(a: object, b: object) -> None:
    import dataclasses

    for f in dataclasses.fields(a):  # type: ignore[arg-type]
        va, vb = getattr(a, f.name), getattr(b, f.name)
        if f.name == "angles":
            np.testing.assert_array_equal(va.azimuth, vb.azimuth)
            np.testing.assert_array_equal(va.polar, vb.polar)
        elif isinstance(va, np.ndarray):
            np.testing.assert_array_equal(va, vb)
        else:
            assert va == vb or (va != va and vb != vb), f.name  # NaN equals NaN here


def test_direct_compiled_call_equals_the_dispatcher_and_results_are_complete() -> None:
    import dataclasses

    from solver.api import SolveResult

    body = builtin_body("paper_arm").with_clock_case("group")
    rng = np.random.default_rng(11)
    s = ProductionSolver(body)
    for _ in range(3):
        az, po = random_pose(body, rng)
        ranges, _ = frame(body, az, po, rng)
        start = perturb(az, po, rng, 0.05)
        first = s.solve(Measurements(ranges), start)  # fast path after the first call
        assert s._entries.get("solve_frame") is not None
        ro = ranges.copy()
        ro.flags.writeable = False  # another numba type: always the dispatcher
        other = s.solve(Measurements(ro), start)
        _same_result(first, other)
        # a deadline and quality bytes go through the same compiled entry point
        far = time.perf_counter() + 60.0
        timed = s.solve(Measurements(ranges), start, deadline=far)
        q = np.full(ranges.shape, 255, dtype=np.uint8)
        with_q = s.solve(Measurements(ranges, quality=q), start)
        assert set(s._entries) == {"solve_frame"}
        _same_result(timed, s.solve(Measurements(ro), start, deadline=far))
        _same_result(with_q, s.solve(Measurements(ro, quality=q), start))
        # the result is the complete frozen dataclass __init__ would build
        assert set(vars(first)) == {f.name for f in dataclasses.fields(SolveResult)}
        rebuilt = dataclasses.replace(first)
        _same_result(first, rebuilt)
        assert set(vars(first.angles)) == {"azimuth", "polar"}
        with pytest.raises(dataclasses.FrozenInstanceError):
            first.status = "x"  # type: ignore[misc]
