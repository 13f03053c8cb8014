"""The body's optional [torso] table: parsed, validated, round-tripped (docs/body.md)."""

from __future__ import annotations

import pytest

from solver.body import Body, body_from_dict, builtin_body
from solver.errors import BodyError


def test_builtin_bodies_have_a_torso_that_round_trips() -> None:
    for name in ("paper_arm", "full_body"):
        body = builtin_body(name)
        assert body.torso is not None
        assert body.torso.cuts, "the upper chest is cut"
        again = body_from_dict(body.to_dict(), where=name)
        assert again == body and again.torso == body.torso


def _arm_with_torso(torso: dict[str, object]) -> dict[str, object]:
    d = builtin_body("paper_arm").to_dict()
    d["torso"] = torso
    return d


GOOD_TORSO = {"center_xz_m": [-0.15, 0.0], "half_width_m": 0.1, "half_depth_m": 0.1,
              "top_y_m": 0.0, "bottom_y_m": 0.5}


@pytest.mark.parametrize(("change", "message"), [
    ({"half_width_m": -0.1}, r"^b\.torso\.half_width_m: -0\.1 must be a positive length"),
    ({"half_depth_m": 0}, r"^b\.torso\.half_depth_m: 0\.0 must be a positive length"),
    ({"bottom_y_m": -0.2}, r"^b\.torso\.bottom_y_m: -0\.2 must be below top_y_m"),
    ({"center_xz_m": [0.0, 0.0, 0.0]}, r"^b\.torso\.center_xz_m: .* two numbers"),
    ({"center_xz_m": [0.0, "x"]}, r"^b\.torso\.center_xz_m: 'x' must be a number"),
    ({"anchor_margin_m": 0.5}, r"^b\.torso\.anchor_margin_m: 0\.5 must be in 0\.\.0\.2 m"),
    ({"height_m": 1.0}, r"^b\.torso\.height_m: unknown key"),
    ({"cuts": [{"point_m": [0, 0, 0], "normal": [0, 0, 0]}]},
     r"^b\.torso\.cuts\[0\]\.normal: must not be the zero vector"),
    ({"cuts": [{"point_m": [0, 0, 0]}]}, r"^b\.torso\.cuts\[0\]\.normal: missing"),
    ({"cuts": [{"point_m": [0, 0, 0], "normal": [0, 0, 1], "side": 1}]},
     r"^b\.torso\.cuts\[0\]\.side: unknown key"),
])
def test_torso_errors_name_the_key(change: dict[str, object], message: str) -> None:
    with pytest.raises(BodyError, match=message):
        body_from_dict(_arm_with_torso({**GOOD_TORSO, **change}), where="b")


def test_torso_keys_are_required_and_the_margin_defaults_to_3_cm() -> None:
    t = dict(GOOD_TORSO)
    del t["top_y_m"]
    with pytest.raises(BodyError, match=r"^b\.torso\.top_y_m: missing"):
        body_from_dict(_arm_with_torso(t), where="b")
    body = body_from_dict(_arm_with_torso(GOOD_TORSO), where="b")
    assert body.torso is not None and body.torso.anchor_margin_m == 0.03
    assert body.torso.cuts == ()
    no_torso = builtin_body("paper_arm").to_dict()
    del no_torso["torso"]
    assert body_from_dict(no_torso).torso is None



def test_the_torso_is_part_of_the_bodys_value() -> None:
    # the torso is part of the body's value: two bodies that differ only there differ
    a = builtin_body("paper_arm")
    d = a.to_dict()
    d["torso"]["half_width_m"] = 0.12
    b = body_from_dict(d)
    assert isinstance(b, Body) and a != b and a.anchors == b.anchors
