"""Body geometry analysis (solver.observability): degenerate anchors are found before the
first round, and at run time a mirror twin shows in the published position_std."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from solver.body import Body, builtin_body
from solver.observability import MirrorCheck, analyse_geometry, reflect_angles


def _moved(body: Body, fn) -> Body:  # type: ignore[no-untyped-def]
    return dataclasses.replace(body, anchors=tuple(
        dataclasses.replace(a, position_m=tuple(fn(np.array(a.position_m))))
        for a in body.anchors))


@pytest.mark.parametrize("name", ["paper_arm", "full_body"])
def test_the_shipped_bodies_have_no_finding(name: str) -> None:
    r = analyse_geometry(builtin_body(name))
    assert r.findings == ()
    assert all(v == 0.0 for v in r.unobservable_share.values())
    assert all(v == 0.0 for v in r.mirror_share.values())
    assert all(0.002 < v < 0.05 for v in r.median_bound_m.values())
    assert r == analyse_geometry(builtin_body(name))  # deterministic


def test_identical_anchors_are_an_error_naming_them() -> None:
    arm = builtin_body("paper_arm")
    same = _moved(arm, lambda p: np.array(arm.anchors[0].position_m))
    r = analyse_geometry(same)
    codes = {(f.severity, f.code) for f in r.findings}
    assert ("error", "too_few_anchors") in codes and ("error", "unobservable") in codes
    assert any("anchors R1, R2, R3 and R4 are at the same point" in f.message
               for f in r.errors)
    assert r.unobservable_share == {"elbow": 1.0, "wrist": 1.0}


def test_one_duplicated_anchor_among_enough_is_a_warning() -> None:
    arm = builtin_body("paper_arm")
    anchors = list(arm.anchors)
    anchors[3] = dataclasses.replace(anchors[3], position_m=anchors[2].position_m)
    r = analyse_geometry(dataclasses.replace(arm, anchors=tuple(anchors)))
    assert [f.code for f in r.findings if f.code == "anchors_coincide"] == ["anchors_coincide"]
    assert all(f.severity == "warning" for f in r.findings if f.code == "anchors_coincide")


def test_coplanar_anchors_are_found_with_their_mirror_twins() -> None:
    """The hardening report's case: four anchors in the plane z = 0 (the shoulder in it):
    most reachable poses have a twin no noise-free range tells apart."""
    flat = _moved(builtin_body("paper_arm"), lambda p: np.array([p[0], p[1], 0.0]))
    r = analyse_geometry(flat)
    assert r.anchor_spread_m[2] < 1e-9
    assert abs(r.plane_normal[2]) == pytest.approx(1.0)
    coplanar = [f for f in r.findings if f.code == "anchors_coplanar"]
    assert coplanar and "within 0.0 mm" in coplanar[0].message
    assert r.has_mirror and min(r.mirror_share.values()) > 0.5
    assert {f.code for f in r.findings} >= {"anchors_coplanar", "mirror"}


def test_anchors_a_few_cm_out_of_plane_have_no_twin() -> None:
    arm = builtin_body("paper_arm")  # its anchors: 4.8 cm RMS out of their plane
    r = analyse_geometry(arm, n_poses=32)
    assert r.anchor_spread_m[2] > 0.04 and not r.has_mirror


def test_collinear_anchors_are_a_warning() -> None:
    line = _moved(builtin_body("paper_arm"), lambda p: np.array([p[0], 0.0, 0.0]))
    r = analyse_geometry(line, n_poses=16)
    assert "anchors_collinear" in {f.code for f in r.findings}


def test_reflection_is_an_involution_and_mirrors_the_direction() -> None:
    rng = np.random.default_rng(3)
    az, po = rng.uniform(-3, 3, 5), rng.uniform(0.1, 3.0, 5)
    n = np.array([0.0, 0.6, 0.8])
    raz, rpo = reflect_angles(az, po, n)
    baz, bpo = reflect_angles(raz, rpo, n)
    np.testing.assert_allclose(np.cos(baz), np.cos(az), atol=1e-12)
    np.testing.assert_allclose(bpo, po, atol=1e-12)


def test_a_twin_enters_the_round_error_only_when_it_fits() -> None:
    """On the flat body a pose's exact ranges fit its mirror image as well: the twin's
    extra error is half its squared distance (equal odds). Moving one anchor 30 cm out
    of the plane makes the twin fit badly: nothing is added."""
    from solver.api import Measurements
    from solver.kinematics import distances, positions

    flat = _moved(builtin_body("paper_arm"), lambda p: np.array([p[0], p[1], 0.0]))
    check = MirrorCheck(flat, analyse_geometry(flat, n_poses=8))
    az, po = np.array([0.5, 0.9]), np.array([1.1, 0.7])
    truth = positions(flat, az, po)
    extra = check.extra_mse_m2(Measurements(ranges_m=distances(flat, truth)), az, po)
    raz, rpo = reflect_angles(az, po, check.normal)
    d2 = np.sum((positions(flat, raz, rpo) - truth) ** 2, axis=1)
    np.testing.assert_allclose(extra, 0.5 * d2, rtol=1e-3)
    anchors = list(flat.anchors)
    anchors[0] = dataclasses.replace(anchors[0], position_m=(*anchors[0].position_m[:2], 0.3))
    deep = dataclasses.replace(flat, anchors=tuple(anchors))
    check = MirrorCheck(deep, analyse_geometry(flat, n_poses=8))  # the same plane
    truth = positions(deep, az, po)
    extra = check.extra_mse_m2(Measurements(ranges_m=distances(deep, truth)), az, po)
    assert np.all(extra < 1e-8)
