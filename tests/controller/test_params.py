"""Controller parameters: defaults valid, every change validated as a whole with the reason, the
old value kept on rejection, and a round trip through the ControlParams message values."""

from __future__ import annotations

import math

import pytest

from services.controller.params import LAWS, ControllerParams, ParamError


def test_defaults_are_valid_and_within_the_pioneer_limits():
    p = ControllerParams()
    p.validate()
    assert p.law in LAWS and p.v_max_m_s <= 0.7 and p.omega_max_rad_s <= math.radians(140)
    assert 50.0 <= p.force_nominal_n <= 60.0  # the box's floor friction
    assert p.pose_stale_s == 0.5 and p.force_stale_s == 1.5


@pytest.mark.parametrize("values, reason", [
    ({"k_h": -1.0}, "k_h = -1 is outside"),
    ({"k_h": float("nan")}, "k_h must be finite"),
    ({"k_h": "fast"}, "k_h must be a number"),
    ({"k_h": True}, "k_h must be a number"),
    ({"law": "pid"}, "law must be one of thesis, best"),
    ({"curvature_ff": 1}, "curvature_ff must be true or false"),
    ({"v_max_m_s": 1.2}, "v_max_m_s = 1.2 is outside"),
    ({"omega_max_rad_s": 3.0}, "omega_max_rad_s"),
    ({"k_gain": 1.0}, "unknown parameter 'k_gain'"),
    ({"force_min_n": 40.0}, "force_nominal_n/2"),
    ({"force_max_n": 300.0}, "below force_limit_n"),
    ({"formation_tol_m": 1.0}, "formation_exit_m"),
    ({"v_fwd_m_s": 0.65, "v_max_m_s": 0.6}, "exceeds v_max_m_s"),
    ({"pose_stale_s": 0.0}, "pose_stale_s"),
    ({"contact_points": "sliding"}, "contact_points must be one of fixed, moving"),
    ({"contact_separation_m": 0.8}, "must be at least min_separation_m"),
    ({"contact_margin_m": 1.5}, "no room on the face"),
    ({"crab_max_rad": 0.5}, "crab_max_rad = 0.5 is outside"),  # the plate mount turns ±15°
])
def test_bad_values_are_rejected_with_the_reason(values, reason):
    p = ControllerParams()
    with pytest.raises(ParamError, match=reason):
        p.replace(values)
    assert p == ControllerParams()  # unchanged


def test_all_problems_are_reported_at_once():
    with pytest.raises(ParamError) as info:
        ControllerParams().replace({"k_h": -1, "k_ct": "x", "nope": 2})
    text = str(info.value)
    assert "k_h" in text and "k_ct" in text and "nope" in text


def test_round_trip_through_values():
    p = ControllerParams().replace({"law": "thesis", "k_ct": 0.4, "curvature_ff": False, "force_kp": 0})
    assert p.law == "thesis" and p.k_ct == 0.4 and p.force_kp == 0.0 and isinstance(p.force_kp, float)
    assert ControllerParams.from_values(p.to_values()) == p
    assert set(p.to_values()) >= {"law", "k_ct", "k_h", "psi_max_rad", "lookahead_m", "k_i_ct", "force_kp", "v_fwd_m_s"}
    with pytest.raises(ParamError, match="mapping"):
        ControllerParams().replace([("k_h", 1.0)])
