"""Path geometry against closed-form answers: crosstrack sign (negative right of the path, thesis
Fig. 4.3), bearings, segment advance and done, circles in both directions, lookahead points,
and validation of Path messages with a clear reason for each kind of bad path."""

from __future__ import annotations

import math
from dataclasses import replace

import pytest

from schemas.messages import Path
from services.controller.paths import (
    PathError,
    PathTracker,
    circle,
    distance_to_path,
    path_from_message,
    path_to_message,
    polyline,
)


def test_experiment_1_line_box_right_of_the_path_has_negative_crosstrack():
    tracker = PathTracker(polyline([[-6.0, -5.0], [6.0, -5.0]]))
    pt = tracker.update(-5.0, -7.5, lookahead_m=2.0)
    assert pt.crosstrack_m == pytest.approx(-2.5)
    assert pt.bearing_rad == pytest.approx(0.0)
    assert pt.curvature_1_m == 0.0
    assert pt.closest_xy == pytest.approx((-5.0, -5.0))
    assert pt.lookahead_xy == pytest.approx((-3.0, -5.0))
    assert not pt.done and pt.segment == 0
    assert tracker.update(0.0, -4.0, 2.0).crosstrack_m == pytest.approx(1.0)  # left of the path: positive


def test_line_in_other_directions():
    # going -y (bearing -90°): -x is to the right of the direction of travel
    pt = PathTracker(polyline([[0.0, 5.0], [0.0, -5.0]])).update(-1.0, 0.0, 1.0)
    assert pt.bearing_rad == pytest.approx(-math.pi / 2) and pt.crosstrack_m == pytest.approx(-1.0)
    # going -x (bearing π): below the line is to the left
    pt = PathTracker(polyline([[5.0, 0.0], [-5.0, 0.0]])).update(0.0, -2.0, 1.0)
    assert pt.bearing_rad == pytest.approx(math.pi) and pt.crosstrack_m == pytest.approx(2.0)


def test_polyline_advances_past_each_segment_end_and_latches_done():
    tracker = PathTracker(polyline([[0.0, 0.0], [4.0, 0.0], [4.0, 4.0]]))
    assert tracker.update(1.0, -0.5, 1.0).segment == 0
    pt = tracker.update(3.5, -0.2, 1.0)
    assert pt.segment == 0 and pt.lookahead_xy == pytest.approx((4.0, 0.5))  # lookahead runs into segment 1
    assert pt.lookahead_bearing_rad == pytest.approx(math.pi / 2)
    pt = tracker.update(4.2, 0.5, 1.0)  # passed x = 4: segment 1 (going +y); x = 4.2 is to its right
    assert pt.segment == 1 and pt.bearing_rad == pytest.approx(math.pi / 2) and pt.crosstrack_m == pytest.approx(-0.2)
    assert not pt.done
    assert tracker.update(4.0, 3.5, 2.0).lookahead_xy == pytest.approx((4.0, 4.0))  # clamped at the end
    pt = tracker.update(4.0, 4.1, 1.0)
    assert pt.done and pt.segment == 1
    assert tracker.update(4.0, 2.0, 1.0).done  # latched


def test_tracker_skips_segments_the_box_is_already_past():
    tracker = PathTracker(polyline([[0.0, 0.0], [1.0, 0.0], [2.0, 0.0], [10.0, 0.0]]))
    assert tracker.update(2.5, 0.3, 1.0).segment == 2


def test_a_turn_in_radius_advances_at_a_corner_r_sin_half_its_turn_early():
    tracker = PathTracker(polyline([[0.0, 0.0], [4.0, 0.0], [4.0, 4.0]]))
    early = 2.0 * math.sin(math.pi / 4)  # R = 2 m, a 90° corner: 1.414 m before it
    assert tracker.update(4.0 - early - 0.05, 0.0, 1.0, turn_in_radius_m=2.0).segment == 0
    pt = tracker.update(4.0 - early + 0.05, 0.0, 1.0, turn_in_radius_m=2.0)
    assert pt.segment == 1 and pt.bearing_rad == pytest.approx(math.pi / 2)
    assert pt.crosstrack_m == pytest.approx(early - 0.05)  # left of segment 1 (going +y), by as much
    assert not tracker.update(4.0, 3.9, 1.0, turn_in_radius_m=2.0).done  # the path's end is not a corner
    assert tracker.update(4.0, 4.1, 1.0, turn_in_radius_m=2.0).done
    straight = PathTracker(polyline([[0.0, 0.0], [2.0, 0.0], [4.0, 0.0]]))  # no turn: no turn-in
    assert straight.update(1.99, 0.0, 1.0, turn_in_radius_m=2.0).segment == 0
    right = PathTracker(polyline([[0.0, 0.0], [4.0, 0.0], [4.0 + math.sqrt(3.0), -1.0]]))  # 30° right
    assert right.update(4.0 - 2.0 * math.sin(math.pi / 12) + 0.01, 0.0, 1.0, turn_in_radius_m=2.0).segment == 1


def test_ahead_is_update_at_another_lookahead_without_advancing():
    tracker = PathTracker(polyline([[0.0, 0.0], [4.0, 0.0], [4.0, 4.0]]))
    assert tracker.ahead(4.2, 0.5, 1.0).segment == 0  # past the corner: only update moves on
    at_08 = tracker.update(4.2, 0.5, 0.8)
    assert at_08.segment == 1
    at_06 = tracker.ahead(4.2, 0.5, 0.6)
    assert at_06 == replace(at_08, lookahead_xy=pytest.approx((4.0, 1.1)))
    assert tracker.update(4.2, 0.5, 0.6) == at_06


def test_bearing_ahead_runs_round_corners_and_advances_nothing():
    tracker = PathTracker(polyline([[0.0, 0.0], [4.0, 0.0], [4.0, 4.0]]))
    assert tracker.bearing_ahead(2.0, 0.3, 1.5) == pytest.approx(0.0)
    assert tracker.bearing_ahead(2.0, 0.3, 2.5) == pytest.approx(math.pi / 2)
    assert tracker.bearing_ahead(2.0, 0.3, 50.0) == pytest.approx(math.pi / 2)  # clamped at the end
    assert tracker.segment == 0
    ccw = PathTracker(circle([0.0, 0.0], 2.5, False))
    assert ccw.bearing_ahead(3.0, 0.0, 2.5 * math.pi / 2) == pytest.approx(math.pi)


@pytest.mark.parametrize("clockwise", [True, False])
def test_circle_bearing_crosstrack_curvature(clockwise):
    tracker = PathTracker(circle([0.0, 0.0], 2.5, clockwise))
    pt = tracker.update(3.0, 0.0, lookahead_m=2.5 * math.pi / 2)  # outside, on +x
    if clockwise:  # going -y at (2.5, 0); outside is left of travel
        assert pt.bearing_rad == pytest.approx(-math.pi / 2)
        assert pt.crosstrack_m == pytest.approx(0.5) and pt.curvature_1_m == pytest.approx(-0.4)
        assert pt.lookahead_xy == pytest.approx((0.0, -2.5), abs=1e-12)
        assert pt.lookahead_bearing_rad == pytest.approx(math.pi)
    else:
        assert pt.bearing_rad == pytest.approx(math.pi / 2)
        assert pt.crosstrack_m == pytest.approx(-0.5) and pt.curvature_1_m == pytest.approx(0.4)
        assert pt.lookahead_xy == pytest.approx((0.0, 2.5), abs=1e-12)
        assert pt.lookahead_bearing_rad == pytest.approx(math.pi)
    assert pt.closest_xy == pytest.approx((2.5, 0.0))
    assert not pt.done and pt.segment == 0
    inside = tracker.update(0.0, -2.0, 1.0)
    assert inside.crosstrack_m == pytest.approx(-0.5 if clockwise else 0.5)  # inside: right of a CW circle
    centre = tracker.update(0.0, 0.0, 1.0)  # at the centre: the last direction, |e| = R, no NaN
    assert abs(centre.crosstrack_m) == pytest.approx(2.5) and math.isfinite(centre.bearing_rad)


def test_circle_crosstrack_equals_distance_from_circle_on_random_points():
    import random
    rng = random.Random(3)
    tracker = PathTracker(circle([1.0, -2.0], 2.5, True))
    for _ in range(500):
        x, y = rng.uniform(-5, 6), rng.uniform(-7, 3)
        pt = tracker.update(x, y, 0.5)
        assert abs(pt.crosstrack_m) == pytest.approx(abs(math.hypot(x - 1.0, y + 2.0) - 2.5), abs=1e-12)
        # the tangent is perpendicular to the radius
        along = math.cos(pt.bearing_rad) * (pt.closest_xy[0] - 1.0) + math.sin(pt.bearing_rad) * (pt.closest_xy[1] + 2.0)
        assert along == pytest.approx(0.0, abs=1e-9)


def test_distance_to_a_dogleg_is_to_its_nearer_leg_and_its_ends_run_on():
    """The dog-leg's corner: (-6, -6) → (1, -6) → (1, 5), a left turn."""
    leg = polyline([[-6.0, -6.0], [1.0, -6.0], [1.0, 5.0]])
    # inside the corner before the old leg's end: 0.48 m off its line, 0.08 m from the new leg
    assert distance_to_path(leg, 0.92, -5.52) == pytest.approx(0.08)
    assert PathTracker(leg).update(0.92, -5.52, 0.0).crosstrack_m == pytest.approx(0.48)  # the steering's
    # swung wide past the new leg: to its right
    assert distance_to_path(leg, 1.45, -4.42) == pytest.approx(-0.45)
    # outside the corner the vertex is nearest: to the right of both legs
    assert distance_to_path(leg, 2.0, -7.0) == pytest.approx(-math.sqrt(2.0))
    # before the start and past the end the first and last legs run on
    assert distance_to_path(leg, -9.0, -5.0) == pytest.approx(1.0)
    assert distance_to_path(leg, 0.0, 9.0) == pytest.approx(1.0)
    # one segment: the steering's own crosstrack, everywhere
    line = polyline([[-5.0, -5.0], [5.0, -5.0]])
    for x, y in ((-8.0, -7.5), (0.0, -4.0), (9.0, -5.5)):
        assert distance_to_path(line, x, y) == pytest.approx(PathTracker(line).update(x, y, 0.0).crosstrack_m)


@pytest.mark.parametrize("clockwise", [True, False])
def test_distance_to_a_circle_is_the_steering_s_crosstrack(clockwise):
    ring = circle([1.0, -2.0], 2.5, clockwise)
    for x, y in ((1.0, 1.0), (4.0, -2.0), (-0.5, -2.5)):
        assert distance_to_path(ring, x, y) == pytest.approx(PathTracker(ring).update(x, y, 0.5).crosstrack_m, abs=1e-12)


@pytest.mark.parametrize("msg, reason", [
    (Path(t=0, kind="polyline", points=[[0.0, 0.0]]), "at least 2 points"),
    (Path(t=0, kind="polyline", points=None), "at least 2 points"),
    (Path(t=0, kind="polyline", points=[[0.0, 0.0], [0.0, 0.0]]), "zero length"),
    (Path(t=0, kind="polyline", points=[[0.0, 0.0], [1.0, 0.0], [1.0, 0.0]]), "segment 1"),
    (Path(t=0, kind="polyline", points=[[0.0, 0.0], [float("nan"), 0.0]]), "finite"),
    (Path(t=0, kind="polyline", points=[[0.0, 0.0], [float("inf"), 0.0]]), "finite"),
    (Path(t=0, kind="polyline", points=[[0.0, 0.0], [6000.0, -5000.0]]), "outside"),
    (Path(t=0, kind="polyline", points=[[0.0, 0.0], [1.0, 1.0]], radius_m=2.0), "points only"),
    (Path(t=0, kind="circle", center=[0.0, 0.0], radius_m=0.0, clockwise=True), "> 0"),
    (Path(t=0, kind="circle", center=[0.0, 0.0], radius_m=-1.0, clockwise=True), "> 0"),
    (Path(t=0, kind="circle", center=[0.0, 0.0], radius_m=0.1, clockwise=True), "below"),
    (Path(t=0, kind="circle", center=[0.0, 0.0], radius_m=float("nan"), clockwise=True), "finite radius"),
    (Path(t=0, kind="circle", center=[0.0, 0.0], radius_m=None, clockwise=True), "finite radius"),
    (Path(t=0, kind="circle", center=None, radius_m=2.5, clockwise=True), "center"),
    (Path(t=0, kind="circle", center=[0.0, 0.0], radius_m=2.5, clockwise=None), "clockwise"),
    (Path(t=0, kind="circle", center=[0.0, 0.0], radius_m=500.0, clockwise=False), "outside"),
    (Path(t=0, kind="circle", center=[0.0, 0.0], radius_m=2.5, clockwise=False, points=[[0, 0], [1, 1]]), "not points"),
    (Path(t=0, kind="spiral"), "unknown path kind"),
])
def test_bad_paths_are_rejected_with_a_reason(msg, reason):
    with pytest.raises(PathError, match=reason):
        path_from_message(msg)


def test_good_paths_round_trip_through_the_message():
    for msg in (Path(t=1.0, kind="polyline", points=[[-6.0, -5.0], [6.0, -5.0], [6.0, 5.0]]),
                Path(t=1.0, kind="circle", center=[0.0, 0.0], radius_m=2.5, clockwise=True)):
        assert path_to_message(path_from_message(msg), 1.0) == msg
    # a line drawn a few metres past the workspace edges is fine
    path_from_message(Path(t=0, kind="polyline", points=[[-10.0, -5.0], [10.0, -5.0]]))
