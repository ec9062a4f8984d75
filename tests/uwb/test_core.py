"""UwbCore, the service's logic without the bus: a hub line in, the messages to publish out —
through the frame transform (here a hub in feet with its origin at a corner), the workspace
bounds and the body map; coasting and stale outputs on the tick; commands by robot."""

from __future__ import annotations

import pytest

from schemas.messages import Pose2D, TagEstimate, VelocityCommand
from services.uwb.bodies import DEFAULT_BODY_MAP
from services.uwb.core import Bounds, UwbCore
from services.uwb.dart import DartParser, encode_line
from services.uwb.frames import FrameTransform

FT = 0.3048
FRAME = FrameTransform(units="ft", offset_m=(-6.5, -9.5, 0.0))  # hub origin at the lower-left corner
BOX_L, BOX_R = DEFAULT_BODY_MAP.body("box").tags


def hub_line(tag: str, gx: float, gy: float, t: float = 1_700_000_000.0) -> bytes:
    hx, hy, hz = FRAME.inverse(gx, gy, 0.3)
    return encode_line("R", tag, hx, hy, hz, hub_time_s=t).rstrip(b"\n")


@pytest.fixture
def core() -> UwbCore:
    return UwbCore(DartParser(), FRAME, DEFAULT_BODY_MAP, bounds=Bounds(), coast_publish_s=0.1)


def test_a_fix_comes_out_in_the_global_frame_with_its_line(core):
    out = core.on_line(hub_line(BOX_L, 1.0, -3.0), now=10.0, wall=1_700_000_000.5)
    assert out.rejected is None and out.verdict == "seeded"
    assert out.fix.x_m == pytest.approx(1.0, abs=0.01) and out.fix.y_m == pytest.approx(-3.0, abs=0.01)
    assert out.fix.z_m == pytest.approx(0.3, abs=0.01) and out.fix.t == 1_700_000_000.5
    assert out.fix.line.startswith("R,0021B001,") and out.fix.hub_time_s == 1_700_000_000.0
    assert isinstance(out.estimate, TagEstimate) and out.pose is None  # one end is not yet a box
    out = core.on_line(hub_line(BOX_R, 1.0, -7.0), now=10.01, wall=1_700_000_000.51)
    assert isinstance(out.pose, Pose2D) and out.pose.body == "box"
    assert (out.pose.x_m, out.pose.y_m, out.pose.theta_rad) == pytest.approx((1.0, -5.0, 0.0), abs=0.02)


def test_begin_line_gives_the_pose_before_the_tags_own_filter_update_with_the_same_outcome(core):
    """The service sends the pose from begin_line (the controller's latency path) and does the
    rest in finish(); splitting the line in two must not change what comes out."""
    plain = UwbCore(DartParser(), FRAME, DEFAULT_BODY_MAP, bounds=Bounds(), coast_publish_s=0.1)
    fixes = [(BOX_L, 1.0, -3.0), (BOX_R, 1.0, -7.0)] * 3 + [(BOX_L, 1.05, -3.02), (BOX_R, 1.04, -6.98)]
    poses = 0
    for i, (tag, x, y) in enumerate(fixes):
        now = 10.0 + 0.04 * i
        track = core.tracker.tracks[tag]
        step = core.begin_line(hub_line(tag, x, y), now, now)
        t_fix_then = track.t_fix
        early = step.finish()
        assert step.finish() is early  # the rest runs once
        assert early == plain.on_line(hub_line(tag, x, y), now, now)
        if early.pose is not None:
            poses += 1
            assert step.pose is early.pose
            if early.verdict == "accepted":  # the tag's update came after the pose
                assert t_fix_then < now == track.t_fix
    assert poses == 7  # every fix after the first made a box pose


def test_bad_lines_unknown_tags_and_fixes_outside_the_workspace_are_rejected_by_reason(core):
    assert core.on_line(b"\xff\xfe", 1.0, 1.0).rejected == "not_ascii"
    assert core.on_line(hub_line("DEADBEEF", 0.0, 0.0), 1.0, 1.0).rejected == "unknown_tag"
    assert core.on_line(hub_line(BOX_L, 40.0, 0.0), 1.0, 1.0).rejected == "outside_bounds"
    assert core.on_line(b"P,00210F51,18.44,-2.47,2.59,6,1433877589.646,05,P", 1.0, 1.0).ignored == "P"
    assert core.counts["rejected"] == 3 and core.counts["reject_unknown_tag"] == 1
    assert core.counts["ignored_P"] == 1 and core.counts["lines"] == 4
    assert core.unknown_tags == {"DEADBEEF": 1}
    assert core.detail(1.0)["unknown_tags"] == {"DEADBEEF": 1}


def test_unknown_tags_shown_are_bounded(core):
    for i in range(100):
        core.on_line(hub_line(f"{0xA0000000 + i:08X}", 0.0, 0.0), 1.0, 1.0)
    assert len(core.unknown_tags) == 16 and "A0000063" in core.unknown_tags  # the most recent
    assert core.counts["reject_unknown_tag"] == 100


def test_tick_coasts_then_repeats_stale_outputs_once_a_second(core):
    core.on_line(hub_line(BOX_L, 1.0, -3.0), 0.0, 0.0)
    core.on_line(hub_line(BOX_R, 1.0, -7.0), 0.0, 0.0)
    assert core.on_tick(0.05, 0.05) == []  # fixes are fresh: nothing to add
    coasting = core.on_tick(0.15, 0.15)
    assert {type(m) for m in coasting} == {TagEstimate, Pose2D} and not any(m.stale for m in coasting)
    sent = [m for t in range(2, 40) for m in core.on_tick(t * 0.1, t * 0.1)]  # 0.2 .. 3.9 s
    fresh = [m for m in sent if isinstance(m, Pose2D) and not m.stale]
    stale = [m for m in sent if isinstance(m, Pose2D) and m.stale]
    assert len(fresh) == 8  # 0.2 .. 0.9 s at 10 Hz, within the 1 s coasting limit
    assert 2 <= len(stale) <= 4  # then once a second, not at the tick rate
    assert core.bodies_fresh(3.9) is False


def test_commands_go_to_their_robot_only(core):
    cmd = VelocityCommand(t=0.0, robot="robot1", v_m_s=0.2, omega_rad_s=0.0, ttl_s=0.5)
    assert core.on_command("robot1", cmd, 1.0)
    assert not core.on_command("robot2", cmd, 1.0)  # on robot2's key but for robot1
    assert core.counts["commands_mismatched"] == 1 and core.tracker.counts["commands"] == 1
