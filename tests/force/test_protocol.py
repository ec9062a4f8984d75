"""services.force.protocol: the thesis firmware's lines parse to the right robot and newtons,
raw counts go through F = 12.4·counts − 182.48, and the encoder writes what the firmware does."""

from __future__ import annotations

import pytest

from services.force.protocol import (
    LineFormat,
    LineRejected,
    counts_to_newtons,
    encode_reading,
    encode_value,
    newtons_to_counts,
    parse_line,
)


def test_thesis_lines():
    r = parse_line(b"!55.20")
    assert (r.robot, r.tag, r.force_n, r.counts, r.line) == ("robot1", "!", 55.2, None, "!55.20")
    assert parse_line(b"_-182.48\r").force_n == -182.48
    assert parse_line(b"_0.00").robot == "robot2"


def test_calibration_curve():
    assert counts_to_newtons(0.0) == pytest.approx(-182.48)
    assert counts_to_newtons(19.17) == pytest.approx(55.228)
    assert newtons_to_counts(counts_to_newtons(42.0)) == pytest.approx(42.0)
    fmt = LineFormat(mode="counts")
    r = parse_line(b"!19.17", fmt)
    assert r.counts == 19.17 and r.force_n == pytest.approx(12.4 * 19.17 - 182.48)
    with pytest.raises(LineRejected) as err:
        parse_line(b"!-1.00", fmt)
    assert err.value.reason == "bad_counts"


def test_encoder_matches_the_firmware_and_round_trips():
    assert encode_reading("robot1", 55.2) == b"!55.20\r\n"
    assert encode_reading("robot2", -3.456) == b"_-3.46\r\n"
    assert encode_value("!", float("nan")) == b"!nan\r\n"  # Arduino's printFloat spelling
    assert encode_value("!", float("inf")) == b"!inf\r\n"
    assert encode_value("!", 1e12) == b"!ovf\r\n"
    fmt = LineFormat(mode="counts")
    line = encode_reading("robot2", 100.0, fmt)
    assert parse_line(line.rstrip(b"\r\n"), fmt).force_n == pytest.approx(100.0, abs=0.07)  # 0.01 count = 0.124 N


def test_tag_map_is_configuration():
    fmt = LineFormat(tags={"#": "left", "%": "right"})
    assert parse_line(b"%12.00", fmt).robot == "right"
    with pytest.raises(LineRejected) as err:
        parse_line(b"!12.00", fmt)
    assert err.value.reason == "unknown_tag"
    with pytest.raises(ValueError):
        LineFormat(tags={"1": "robot1"})  # a digit cannot be a tag
    with pytest.raises(ValueError):
        LineFormat(tags={"!": "robot1", "_": "robot1"})


def test_decimals_catch_truncation_unless_relaxed():
    with pytest.raises(LineRejected):
        parse_line(b"!55.2")
    assert parse_line(b"!55.2", LineFormat(decimals=None)).force_n == 55.2
    assert parse_line(b"!55", LineFormat(decimals=0)).force_n == 55.0
