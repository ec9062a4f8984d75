"""The simulated Pioneers' odometry: exact without errors, each error shaping the drift the way a
skid-steer robot's does (scale on distance, track error on turns, slip with push force), seeded;
and in the world, SIPs every 100 ms on each ARIA link once the radio opened it, decoded back by
the radio's own parser."""

from __future__ import annotations

import math
from dataclasses import replace

import numpy as np
import pytest

from services.radio import aria
from services.radio.encoders import AriaEncoder
from services.radio.sip import ANGLE_CONV_RAD, OdomUnwrapper, SipStream
from sim.odometry import EFFECTIVE_TRACK_M, OdometryParams, SkidSteerOdometry
from sim.scenario import builtin
from sim.world import SimWorld

EXACT = OdometryParams(scale_sigma=0.0, mismatch_sigma=0.0, track_sigma=0.0, slip_per_n=0.0,
                       distance_noise_m=0.0, heading_noise_rad=0.0)


def run(odo: SkidSteerOdometry, seconds: float, v: float, omega: float, force_n: float = 0.0, dt: float = 0.01):
    for _ in range(round(seconds / dt)):
        odo.advance(dt, v, omega, force_n)


def test_without_errors_it_integrates_the_true_motion():
    odo = SkidSteerOdometry(EXACT, np.random.default_rng(0))
    run(odo, 10.0, 0.3, 0.0)
    assert (odo.x_m, odo.y_m, odo.theta_rad) == pytest.approx((3.0, 0.0, 0.0), abs=1e-9)
    odo.reset()
    run(odo, 16.0, math.pi / 16, math.pi / 16)  # half a circle of radius 1 m
    assert odo.theta_rad == pytest.approx(math.pi, abs=1e-9)
    assert (odo.x_m, odo.y_m) == pytest.approx((0.0, 2.0), abs=1e-3)


def test_a_scale_error_stretches_distance_only():
    odo = SkidSteerOdometry(EXACT, np.random.default_rng(0))
    odo.left_scale = odo.right_scale = 1.02
    run(odo, 10.0, 0.3, 0.0)
    assert odo.x_m == pytest.approx(3.06) and odo.theta_rad == pytest.approx(0.0)


def test_the_heading_error_grows_with_turning_not_with_driving_straight():
    odo = SkidSteerOdometry(EXACT, np.random.default_rng(0))
    odo.track_m = EFFECTIVE_TRACK_M * 1.03  # ARCOS's calibrated track 3 % long
    run(odo, 20.0, 0.3, 0.0)
    assert odo.theta_rad == pytest.approx(0.0, abs=1e-12)
    for turns in (1, 2):
        odo.reset()
        run(odo, turns * 16.0, 0.0, math.pi / 8)  # a turn in 16 s, on the spot
        assert odo.theta_rad - turns * 2 * math.pi == pytest.approx(turns * 2 * math.pi * (1 / 1.03 - 1), rel=1e-6)


def test_pushing_slips_the_wheels_in_proportion_to_the_force():
    params = replace(EXACT, slip_per_n=1.5e-4)
    free, pushing = (SkidSteerOdometry(params, np.random.default_rng(0)) for _ in range(2))
    run(free, 10.0, 0.3, 0.0, force_n=0.0)
    run(pushing, 10.0, 0.3, 0.0, force_n=60.0)
    assert free.x_m == pytest.approx(3.0) and pushing.x_m == pytest.approx(3.0 * (1 + 60 * 1.5e-4))


def test_the_drift_is_seeded_and_differs_between_robots():
    def drift(seed: int) -> tuple[float, float, float]:
        odo = SkidSteerOdometry(OdometryParams(), np.random.default_rng(seed))
        run(odo, 30.0, 0.3, 0.05, force_n=50.0)
        return odo.x_m, odo.y_m, odo.theta_rad

    assert drift(4) == drift(4) and drift(4) != drift(5)
    odo = SkidSteerOdometry(OdometryParams(), np.random.default_rng(4))
    assert odo.left_scale != odo.right_scale and odo.track_m != EFFECTIVE_TRACK_M


def test_the_defaults_drift_by_centimetres_over_an_experiment():
    errors = []
    for seed in range(20):
        odo = SkidSteerOdometry(OdometryParams(), np.random.default_rng(seed))
        run(odo, 40.0, 0.3, 0.0, force_n=60.0)  # the line: 12 m of pushing
        errors.append(math.hypot(odo.x_m - 12.0, odo.y_m))
    rms = math.sqrt(sum(e * e for e in errors) / len(errors))
    assert 0.05 < rms < 0.5, f"{rms:.3f} m after 12 m"  # ~1 % of the distance, as uncalibrated wheels give


def test_bad_parameters_are_refused():
    with pytest.raises(ValueError, match="sip_period_s"):
        OdometryParams(sip_period_s=0.0)
    with pytest.raises(ValueError, match="track_sigma"):
        OdometryParams(track_sigma=-0.1)


def test_a_sip_carries_the_pose_in_the_radios_units():
    odo = SkidSteerOdometry(EXACT, np.random.default_rng(0))
    odo.x_m, odo.y_m, odo.theta_rad = 40.0, -1.5, -0.5
    odo.left_m_s, odo.right_m_s = 0.25, 0.3
    (s,) = SipStream().feed(odo.sip())
    assert s.x_raw == 40000 % 32768 and s.y_raw == (-1500) % 32768
    assert s.th_raw == round(-0.5 / ANGLE_CONV_RAD) % 4096 and (s.left_mm_s, s.right_mm_s) == (250, 300)
    assert s.battery_v == pytest.approx(12.9) and s.moving


def test_the_world_sends_sips_every_100_ms_on_an_opened_aria_link():
    world = SimWorld(builtin("line"), radio_protocol="aria", odometry=OdometryParams())
    world.advance(1.0)
    assert world.take_radio_out() == []  # no client has opened the connection
    enc = {r: AriaEncoder(r) for r in ("robot1", "robot2")}
    for r, e in enc.items():
        world.receive_radio(r, e.hello())
    streams = {r: SipStream() for r in enc}
    unwrap = {r: OdomUnwrapper() for r in enc}
    samples: dict[str, list] = {r: [] for r in enc}
    for _ in range(60):  # 6 s at 0.25 m/s
        for r, e in enc.items():
            world.receive_radio(r, e.encode(0.25, 0.0, "drive").data)
        world.advance(0.1)
        for robot, data in world.take_radio_out():
            for s in streams[robot].feed(data):
                samples[robot].append(unwrap[robot].update(world.time_s, s.x_raw, s.y_raw, s.th_raw))
    for r in enc:
        assert len(samples[r]) == pytest.approx(59, abs=2)
        assert streams[r].counters()["sip_bad_checksum"] == 0 and unwrap[r].jumps == 0
        travelled = samples[r][-1].x_m - samples[r][0].x_m
        assert travelled == pytest.approx(world.truth(r).x_m - world.start[r].x_m, rel=0.1, abs=0.05)
    assert world.sips_dropped == 0


def test_a_reopened_link_zeroes_the_robots_pose():
    world = SimWorld(builtin("line"), radio_protocol="aria", odometry=OdometryParams())
    enc = AriaEncoder("robot1")
    world.receive_radio("robot1", enc.hello())
    for _ in range(30):
        world.receive_radio("robot1", enc.encode(0.3, 0.0, "drive").data)
        world.advance(0.1)
    assert world.odometers["robot1"].x_m > 0.3
    world.receive_radio("robot1", aria.connect_sequence())
    world.advance(0.2)
    assert abs(world.odometers["robot1"].x_m) < 0.1


def test_basicx_worlds_and_worlds_without_odometry_send_nothing_back():
    for world in (SimWorld(builtin("line"), odometry=OdometryParams()), SimWorld(builtin("line"), radio_protocol="aria")):
        for r in ("robot1", "robot2"):
            if world.radio_protocol == "aria":
                world.receive_radio(r, AriaEncoder(r).hello())
        world.advance(1.0)
        assert world.take_radio_out() == [] and world.odometers == {}


def test_a_scenario_file_sets_the_odometry_and_refuses_a_bad_value():
    from sim.scenario import ScenarioError, parse_scenario

    s = parse_scenario({"base": "line", "odometry": {"track_sigma": 0.05, "slip_per_n": 0.0}})
    assert s.odometry.track_sigma == 0.05 and s.odometry.slip_per_n == 0.0 and s.odometry.scale_sigma == 0.01
    with pytest.raises(ScenarioError, match="odometry.'wheel_sigma'"):
        parse_scenario({"base": "line", "odometry": {"wheel_sigma": 0.1}})
    with pytest.raises(ScenarioError, match="odometry"):
        parse_scenario({"base": "line", "odometry": {"sip_period_s": 0.0}})
