"""The body map: the default layout, tag positions from a pose, and the JSON
form with its errors."""

from __future__ import annotations

import math

import pytest

from services.uwb.bodies import DEFAULT_BODY_MAP, RIGID, ROBOT, parse_body_map


def test_default_layout_is_the_shared_convention():
    m = DEFAULT_BODY_MAP
    assert [b.name for b in m.bodies] == ["robot1", "robot2", "box"]
    assert m.robots == ("robot1", "robot2") and m.body("box").kind == RIGID
    for name in ("robot1", "robot2"):
        assert sorted((mt.x_m, mt.y_m) for mt in m.body(name).mounts) == [(0.0, -0.25), (0.0, 0.25)]
    assert sorted((mt.x_m, mt.y_m) for mt in m.body("box").mounts) == [(0.0, -2.0), (0.0, 2.0)]
    assert len(m.references) == 2
    assert len(set(m.tags)) == 8 and all(len(t) == 8 and int(t, 16) >= 0 for t in m.tags)


def test_tag_positions_rotate_the_body_offsets():
    # heading +y (pi/2): the left tag (y = +0.25) lies towards -x
    pos = DEFAULT_BODY_MAP.tag_positions("robot1", 1.0, 2.0, math.pi / 2)
    left, right = DEFAULT_BODY_MAP.body("robot1").tags
    assert pos[left] == pytest.approx((0.75, 2.0))
    assert pos[right] == pytest.approx((1.25, 2.0))


def test_json_round_trip_and_lookup():
    m = parse_body_map(DEFAULT_BODY_MAP.to_json())
    assert m == DEFAULT_BODY_MAP
    body, mount = m.owner("0021B001")
    assert body.name == "box" and mount.y_m == 2.0
    assert m.owner("0021F001")[0] is None  # a reference tag
    assert m.owner("DEADBEEF") is None


def test_kind_defaults_from_the_name_and_ids_are_upper_cased():
    m = parse_body_map({"robotA": {"tags": {"0000000a": [0, 0.2], "0000000b": [0, -0.2]}},
                        "crate": {"tags": {"0000000c": [0.5, 0], "0000000d": [-0.5, 0]}}})
    assert m.body("robotA").kind == ROBOT and m.body("crate").kind == RIGID
    assert m.body("robotA").tags == ("0000000A", "0000000B")


@pytest.mark.parametrize("value, text", [
    ([], "non-empty JSON object"),
    ({"references": {}}, "no bodies"),
    ({"box": {"tags": {"0021B001": [0, 2]}}}, "at least 2"),
    ({"box": {"tags": {"21B001": [0, 2], "0021B002": [0, -2]}}}, "8 hex digits"),
    ({"box": {"tags": {"0021B001": [0, 2], "0021B002": [0, "x"]}}}, "two finite numbers"),
    ({"box": {"tags": {"0021B001": [0, 2], "0021B002": [0, 2.01]}}}, "less than"),
    ({"box": {"kind": "boat", "tags": {"0021B001": [0, 2], "0021B002": [0, -2]}}}, "kind"),
    ({"box": {"tag": {}}}, "unknown key"),
    ({"a": {"tags": {"0021B001": [0, 2], "0021B002": [0, -2]}},
      "b": {"tags": {"0021B001": [0, 1], "0021B003": [0, -1]}}}, "twice"),
    ({"bad name!": {"tags": {"0021B001": [0, 2], "0021B002": [0, -2]}}}, "body name"),
])
def test_bad_body_maps_say_what_is_wrong(value, text):
    with pytest.raises(ValueError, match=text):
        parse_body_map(value)
