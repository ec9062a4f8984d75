"""SIP decoding, the stream parser and the odometry unwrapper. The SIPs here are built from the
protocol's definition in this file — struct fields as the Pioneer 3 Operations Manual lists them
and the manual's checksum written out again — not by the project's own encoder; the encoder is
then checked against them. Bad input: random bytes, wrong checksums, short and lying byte counts,
other packet types, a flood; and the wrap of the 15-bit positions and the 12-bit heading."""

from __future__ import annotations

import math
import random
import struct
import tracemalloc

import pytest

from services.radio import aria, sip


def manual_checksum(body: bytes) -> int:
    """The operations manual's C routine: bytes taken in pairs as (hi << 8 | lo), summed into a
    16-bit int; an odd last byte XORed in."""
    c = 0
    i = 0
    while len(body) - i > 1:
        c += (body[i] << 8) | body[i + 1]
        c &= 0xFFFF
        i += 2
    if len(body) - i == 1:
        c ^= body[i]
    return c


def spec_sip(x=1000, y=2000, th=1024, lvel=250, rvel=-250, battery=129, stall=0, control=0, flags=1,
             compass=45, sonar=(), kind=0x33, tail=b"", chk_delta=0, count_delta=0) -> bytes:
    """A standard SIP from the field list: little-endian ints, FA FB, count = bytes after it."""
    payload = struct.pack("<HHhhhBHhHBB", x, y, th, lvel, rvel, battery, stall, control, flags, compass, len(sonar))
    payload += b"".join(struct.pack("<BH", n, r) for n, r in sonar) + tail
    body = bytes([kind]) + payload
    chk = (manual_checksum(body) + chk_delta) & 0xFFFF
    return b"\xfa\xfb" + bytes([len(body) + 2 + count_delta]) + body + struct.pack(">H", chk)


def decode_one(raw: bytes) -> sip.Sip:
    stream = sip.SipStream()
    out = stream.feed(raw)
    assert len(out) == 1, stream.counters()
    return out[0]


# --- the fields ---------------------------------------------------------------------------------


def test_fields_of_a_spec_sip():
    s = decode_one(spec_sip(x=1000, y=2000, th=1024, lvel=250, rvel=-240, battery=129,
                            stall=0x0001 | (0b101 << 1) | 0x0100 | (1 << 9), flags=0x0001, compass=45,
                            sonar=((0, 500), (3, 5000))))
    assert s.moving and (s.x_raw, s.y_raw, s.th_raw) == (1000, 2000, 1024)
    assert (s.left_mm_s, s.right_mm_s) == (250, -240) and s.v_m_s == pytest.approx(0.005)
    assert s.battery_v == pytest.approx(12.9)
    assert s.stall_left and s.stall_right and s.bumpers_left == 0b101 and s.bumpers_right == 1
    assert s.motors_enabled and s.compass_deg == 90 and s.sonar == ((0, 500), (3, 5000))
    assert 1024 * sip.ANGLE_CONV_RAD == pytest.approx(math.pi / 2) and sip.ANGLE_CONV_RAD == pytest.approx(0.001534, abs=1e-6)


def test_stopped_type_and_no_stall_and_later_fields_ignored():
    s = decode_one(spec_sip(kind=0x32, lvel=0, rvel=0, stall=0, flags=0, tail=bytes(range(20))))
    assert not s.moving and not s.stall_left and not s.stall_right and not s.motors_enabled


def test_positions_keep_15_bits_as_aria_does_and_16_when_asked():
    raw = spec_sip(x=0xFFFF, y=0x8001)
    s = decode_one(raw)
    assert (s.x_raw, s.y_raw) == (0x7FFF, 0x0001)
    s16 = sip.SipStream(position_bits=16).feed(raw)[0]
    assert (s16.x_raw, s16.y_raw) == (0xFFFF, 0x8001)


def test_negative_heading_units_are_taken_modulo_a_revolution():
    assert decode_one(spec_sip(th=-1)).th_raw == 4095


def test_the_shared_checksum_is_the_manuals_and_the_encoder_matches_the_spec():
    rng = random.Random(5)
    for n in range(0, 60):
        body = bytes(rng.randrange(256) for _ in range(n))
        assert aria.checksum(body) == manual_checksum(body)
    ours = sip.encode_sip(1000, 2000, 1024, 250, -250, battery_dv=129)
    assert ours == spec_sip(x=1000, y=2000, th=1024, lvel=250, rvel=-250, battery=129, stall=0, flags=1, compass=0)


# --- the stream -------------------------------------------------------------------------------


def test_any_chunking_gives_the_same_sips():
    stream_bytes = b"".join(spec_sip(x=i, th=i * 7) for i in range(50))
    rng = random.Random(1)
    parser = sip.SipStream()
    got, i = [], 0
    while i < len(stream_bytes):
        n = rng.randint(1, 9)
        got += parser.feed(stream_bytes[i:i + n])
        i += n
    assert [s.x_raw for s in got] == list(range(50)) and parser.counters()["sip_bad_checksum"] == 0


def test_wrong_checksums_are_counted_and_the_next_good_sip_is_decoded():
    parser = sip.SipStream()
    out = parser.feed(spec_sip(x=1, chk_delta=1) + spec_sip(x=2, chk_delta=0x100) + spec_sip(x=3))
    assert [s.x_raw for s in out] == [3]
    assert parser.counters()["sip_bad_checksum"] == 2 and parser.sips == 1


def test_short_payloads_and_short_sonar_are_truncated_not_decoded():
    parser = sip.SipStream()
    short = b"\x33" + bytes(10)
    raw_short = b"\xfa\xfb" + bytes([len(short) + 2]) + short + struct.pack(">H", manual_checksum(short))
    lying_sonar = spec_sip(sonar=((0, 100), (1, 200)))
    body = lying_sonar[3:-2]
    body = body[:-3]  # one sonar triple fewer than its count says
    raw_sonar = b"\xfa\xfb" + bytes([len(body) + 2]) + body + struct.pack(">H", manual_checksum(body))
    out = parser.feed(raw_short + raw_sonar + spec_sip(x=9))
    assert [s.x_raw for s in out] == [9]
    assert parser.counters()["sip_truncated"] == 2


def test_a_byte_count_that_lies_costs_only_that_packet():
    parser = sip.SipStream()
    # too long a count swallows the next packet's header: checksum fails, resync finds it
    out = parser.feed(spec_sip(x=1, count_delta=+4) + spec_sip(x=2) + spec_sip(x=3))
    assert [s.x_raw for s in out][-2:] == [2, 3]
    out = parser.feed(spec_sip(x=4, count_delta=-4) + spec_sip(x=5))
    assert [s.x_raw for s in out] == [5]
    assert parser.counters()["sip_bad_checksum"] >= 2


def test_other_packet_types_are_counted_as_unknown():
    parser = sip.SipStream()
    config = aria.packet(0x20, 7)  # a config packet's type, checksum good
    out = parser.feed(config + aria.packet(aria.VEL, 100) + spec_sip(x=7))
    assert [s.x_raw for s in out] == [7] and parser.unknown == 2


def test_random_bytes_never_raise_and_a_sip_after_them_is_found():
    rng = random.Random(21)
    for trial in range(200):
        parser = sip.SipStream()
        junk = bytes(rng.randrange(256) for _ in range(rng.randint(0, 400)))
        parser.feed(junk)
        # a bad count may hold up to one maximal packet; a second SIP always comes through
        out = parser.feed(spec_sip(x=trial) + spec_sip(x=trial) * 10)
        assert out and out[-1].x_raw == trial


def test_a_flood_keeps_memory_flat_and_counts_everything():
    parser = sip.SipStream()
    good = spec_sip(x=5)
    bad = spec_sip(x=6, chk_delta=3)
    rng = random.Random(3)
    chunk = (good + bad + bytes(rng.randrange(256) for _ in range(40))) * 100
    parser.feed(chunk)  # warm up
    tracemalloc.start()
    before = tracemalloc.get_traced_memory()[0]
    for _ in range(100):
        parser.feed(chunk)
    grown = tracemalloc.get_traced_memory()[0] - before
    tracemalloc.stop()
    assert grown < 64 * 1024, f"{grown} B kept after a flood of 10,000 packets"
    c = parser.counters()
    assert parser.sips >= 101 * 100 and c["sip_bad_checksum"] >= 101 * 100


def test_reset_forgets_a_partial_packet_and_keeps_the_counts():
    parser = sip.SipStream()
    parser.feed(spec_sip(x=1, chk_delta=1))
    parser.feed(spec_sip(x=2)[:10])
    parser.reset()
    assert [s.x_raw for s in parser.feed(spec_sip(x=3))] == [3]
    assert parser.counters()["sip_bad_checksum"] == 1


# --- unwrapping ---------------------------------------------------------------------------------


def test_positions_wrap_at_15_bits_into_continuous_metres():
    u = sip.OdomUnwrapper()
    xs = []
    x = 32700
    t = 0.0
    for _ in range(20):  # 70 mm a SIP at 10 Hz: 0.7 m/s, crossing 32767 → 0
        xs.append(u.update(t, x % 32768, 0, 0))
        x += 70
        t += 0.1
    assert all(s.jump is None for s in xs[1:]) and xs[0].jump == sip.START
    assert xs[-1].x_m - xs[0].x_m == pytest.approx(19 * 0.070)
    assert xs[0].x_m == pytest.approx((32700 - 32768) / 1000.0)  # the raw value, signed


def test_positions_wrap_at_16_bits_when_told():
    u = sip.OdomUnwrapper(position_bits=16)
    a = u.update(0.0, 65500, 0, 0)
    b = u.update(0.1, 30, 0, 0)
    assert b.jump is None and b.x_m - a.x_m == pytest.approx(0.066)


def test_heading_wraps_at_4096_units_both_ways():
    u = sip.OdomUnwrapper()
    th, t, out = 4000, 0.0, []
    for _ in range(30):  # +40 units a SIP: 61 mrad / 0.1 s
        out.append(u.update(t, 0, 0, th % 4096))
        th += 40
        t += 0.1
    assert out[-1].theta_rad - out[0].theta_rad == pytest.approx(29 * 40 * sip.ANGLE_CONV_RAD)
    for _ in range(60):  # and back through zero
        out.append(u.update(t, 0, 0, th % 4096))
        th -= 40
        t += 0.1
    assert all(s.jump is None for s in out[1:])
    assert out[-1].theta_rad - out[0].theta_rad == pytest.approx((29 * 40 - 59 * 40 + 40) * sip.ANGLE_CONV_RAD)


def test_a_reset_is_a_jump_that_starts_a_new_segment_at_the_raw_pose():
    u = sip.OdomUnwrapper()
    u.update(0.0, 5000, 3000, 500)
    u.update(0.1, 5050, 3000, 500)
    reset = u.update(0.2, 0, 0, 0)  # ARCOS reset its odometry (a reconnect, SETO)
    assert reset.jump == sip.STEP and reset.segment == 1 and (reset.x_m, reset.y_m, reset.theta_rad) == (0, 0, 0)
    after = u.update(0.3, 40, 0, 0)
    assert after.jump is None and after.segment == 1 and after.x_m == pytest.approx(0.040) and u.jumps == 1


def test_an_implausible_heading_step_and_a_long_gap_are_jumps():
    u = sip.OdomUnwrapper()
    u.update(0.0, 0, 0, 0)
    assert u.update(0.1, 0, 0, 1000).jump == sip.STEP  # 147° in 0.1 s
    assert u.update(1.0, 0, 0, 1000).jump == sip.GAP  # 0.9 s: the heading could have gone round
    assert u.update(0.9, 0, 0, 1000).jump == sip.GAP  # time went back
    assert u.jumps == 3


def test_full_speed_steps_are_not_jumps():
    u = sip.OdomUnwrapper()
    u.update(0.0, 0, 0, 0)
    step = u.update(0.1, 120, 0, int(math.radians(30) / sip.ANGLE_CONV_RAD))  # 1.2 m/s, 300°/s
    assert step.jump is None


def test_sips_read_together_each_cover_one_arcos_cycle():
    u = sip.OdomUnwrapper()
    u.update(0.0, 0, 0, 0)
    assert u.update(0.0, 70, 0, 0).jump is None  # two SIPs in one read, 0.7 m/s apart
    assert u.update(0.0, 400, 0, 0).jump == sip.STEP  # 0.33 m in one cycle: no


def test_a_reopened_link_starts_a_new_segment_and_keeps_the_counts():
    odo = sip.RobotOdometry()
    odo.feed(spec_sip(x=100) + spec_sip(x=150, chk_delta=1), 0.0)
    odo.link_reopened()
    (s, sample), = odo.feed(spec_sip(x=0), 0.1)
    assert sample.jump == sip.START and sample.segment == 1 and odo.bad == 1
    assert odo.counters()["odom_jumps"] == 0  # a restart is not a jump of the robot's odometry
