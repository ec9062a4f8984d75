"""The radio protocols' decoders (what the robot side — the simulator's emulator, a BasicX board —
runs on the radio's output), the radio's SIP parser (what a Pioneer sends back; more in
test_sip.py) and the encoders against bad input: random bytes, truncated and merged frames, very
long lines, NaN and inf, out-of-range values, unknown addresses, non-UTF-8, and a burst of 10,000
lines. Every bad frame is counted as rejected, nothing raises, the next good frame is decoded, and
memory stays flat."""

from __future__ import annotations

import math
import random
import tracemalloc

import pytest

from services.radio import aria, basicx
from services.radio.basicx import BasicxBoard, encode_frame
from services.radio.encoders import AriaEncoder, BasicxEncoder
from services.serial_link import LineFramer


def _signed(body: bytes) -> bytes:
    return b"$" + body + b"*" + f"{basicx.crc16(body):04X}".encode()


def basicx_corpus(rng: random.Random) -> list[bytes]:
    good = encode_frame(1, 5, "V", 100, 0)[:-2]
    fixed = [
        b"", good[:-1], good[:10], good[1:], b"$1,5,V,100,0*",  # truncated
        good + good, good + b"$1,6,S,0,0*0000", good[:12] + good,  # merged
        b"$" + b"1" * 5000, b"x" * 100_000, good + b"0" * basicx.MAX_LINE_BYTES,  # very long
        b"$1,5,V,nan,0*0000", _signed(b"1,5,V,nan,0"), _signed(b"1,5,V,inf,0"), _signed(b"1,5,V,1e9,0"),
        _signed(b"1,5,V,2001,0"), _signed(b"1,5,V,0,-6001"), _signed(b"1,65536,V,0,0"), _signed(b"0,5,V,0,0"),
        _signed(b"100,5,V,0,0"), _signed(b"1,5,S,5,0"), _signed(b"1,5,E,0,7"),  # out of range
        _signed(b"1,5,Q,0,0"), _signed(b"one,5,V,0,0"), _signed(b"1,5,V,0.5,0"), _signed(b"1,5,V,+5,0"),
        b"$1,5,V,100,0*" + b"%04X" % ((basicx.crc16(b"1,5,V,100,0") + 1) & 0xFFFF),  # wrong CRC
        b"\xff\xfe\xfd", "$1,5,V,100,0*€€€€".encode(), b"$1,5,V,1\x000,0*0000",  # not ASCII / UTF-8
    ]
    noise = []
    while len(noise) < 200:
        line = bytes(rng.choice([b for b in range(256) if b not in (10, 13)]) for _ in range(rng.randrange(1, 50)))
        try:
            basicx.decode_line(line)
        except basicx.FrameError:
            noise.append(line)
    return fixed + noise


def test_basicx_board_rejects_every_bad_line_and_hears_the_next_good_frame():
    rng = random.Random(11)
    framer, board = LineFramer(basicx.MAX_LINE_BYTES), BasicxBoard(1)
    bad = basicx_corpus(rng)
    other = encode_frame(2, 0, "V", 300, 0)  # a valid frame for the other robot: not acted on
    seq = 0
    t = 0.0
    for line in bad + [other[:-2]]:
        seq += 1
        t += 0.01
        good = encode_frame(1, seq, "V", 100 + seq % 50, 0)
        heard = [board.feed_line(x, t) for x in framer.feed(line + b"\r\n" + good)]
        assert heard[-1] is not None and heard[-1].seq == seq
        assert all(h is None for h in heard[:-1])
    assert sum(board.rejected.values()) + framer.overlong == len(bad)
    assert board.other_address == 1 and board.accepted == len(bad) + 1


def test_basicx_burst_of_10000_lines_keeps_memory_flat():
    rng = random.Random(3)
    framer, board = LineFramer(basicx.MAX_LINE_BYTES), BasicxBoard(1)
    bad = [x for x in basicx_corpus(rng) if len(x) < 2000]
    burst = b"".join(rng.choice(bad) + b"\r\n" for _ in range(10_000))

    def run() -> None:
        for i in range(0, len(burst), 4096):
            for line in framer.feed(burst[i : i + 4096]):
                board.feed_line(line, 0.0)

    run()
    tracemalloc.start()
    try:
        before = tracemalloc.take_snapshot()
        run()
        run()
        after = tracemalloc.take_snapshot()
    finally:
        tracemalloc.stop()
    assert sum(s.size_diff for s in after.compare_to(before, "filename")) < 64 * 1024
    assert sum(board.rejected.values()) + framer.overlong == 30_000 and board.accepted == 0
    (line,) = framer.feed(encode_frame(1, 9, "V", 250, -10))
    assert board.feed_line(line, 1.0).v_mm_s == 250


def test_aria_decoder_counts_bad_packets_and_decodes_the_next_good_one():
    rng = random.Random(8)
    dec = aria.PacketDecoder()
    good = aria.packet(aria.VEL, 321)
    bad_chk = bytearray(aria.packet(aria.RVEL, 10))
    bad_chk[-2] ^= 0x40
    cases = [
        bytes(rng.randrange(256) for _ in range(500)),  # random bytes
        good[:5],  # truncated: the decoder waits for the rest ...
        bytes(bad_chk),
        b"\xfa\xfb\x02\x00\x00",  # byte count below the minimum
        b"\xfa\xfb\xff" + b"\x00" * 300,  # byte count above the maximum
        b"\xfa" * 1000,  # a long run of half syncs
        b"\xfa\xfb" * 500,
    ]
    for case in cases:
        dec.feed(case)
        assert len(dec._buf) <= 3 + aria.COUNT_MAX
    before = dec.packets
    out = dec.feed(b"\x00" * 300 + good)  # ... and resynchronises on the next sync
    assert out and out[-1].command == aria.VEL and out[-1].arg == 321
    assert dec.packets >= before + 1 and dec.bad_checksum >= 1 and dec.skipped_bytes > 1000


def test_aria_burst_keeps_memory_flat():
    rng = random.Random(9)
    dec = aria.PacketDecoder()
    chunks = [bytes(rng.randrange(256) for _ in range(rng.randrange(1, 200))) for _ in range(10_000)]
    for c in chunks:
        dec.feed(c)
    tracemalloc.start()
    try:
        before = tracemalloc.take_snapshot()
        for c in chunks:
            dec.feed(c)
        after = tracemalloc.take_snapshot()
    finally:
        tracemalloc.stop()
    assert sum(s.size_diff for s in after.compare_to(before, "filename")) < 64 * 1024
    out = dec.feed(b"\x00" * 260 + aria.packet(aria.RVEL, -7))
    assert out[-1].command == aria.RVEL and out[-1].arg == -7


def test_sip_stream_counts_every_bad_sip_and_decodes_the_next_good_one():
    from services.radio import sip
    from tests.radio.test_sip import manual_checksum, spec_sip

    def packet(body: bytes) -> bytes:  # framed and checksummed from the spec, any body
        return b"\xfa\xfb" + bytes([len(body) + 2]) + body + manual_checksum(body).to_bytes(2, "big")

    rng = random.Random(12)
    good = spec_sip(x=4321)
    cases = [  # (bytes, counter it must move)
        (spec_sip(chk_delta=1), "sip_bad_checksum"), (spec_sip(chk_delta=0x8000), "sip_bad_checksum"),
        (packet(b"\x33"), "sip_truncated"), (packet(good[3:-10]), "sip_truncated"),
        (packet(spec_sip(sonar=((1, 2),) * 4)[3:-5]), "sip_truncated"),  # fewer sonar than counted
        (packet(b"\x90" + bytes(30)), "sip_unknown"), (aria.packet(aria.VEL, 5), "sip_unknown"),
        (b"\xfa\xfb\x02\x00\x00", "sip_skipped_bytes"), (bytes(rng.randrange(256) for _ in range(300)), "sip_skipped_bytes"),
    ]
    for case, counter in cases:
        stream = sip.SipStream()
        before = stream.counters()[counter]
        out = stream.feed(case + b"\x00" * 260 + good)  # zeros: a lying count runs out before the good one
        assert stream.counters()[counter] > before, (case, counter)
        assert out and out[-1].x_raw == 4321, case
        assert stream.sips == len(out)


@pytest.mark.parametrize("bad", [math.nan, math.inf, -math.inf])
def test_encoders_refuse_non_finite_velocities(bad):
    for enc in (AriaEncoder("robot1"), BasicxEncoder("robot1", 1)):
        with pytest.raises(ValueError):
            enc.encode(bad, 0.0, "drive")
        with pytest.raises(ValueError):
            enc.encode(0.0, bad, "drive")
        assert enc.encode(bad, bad, "stop").v_m_s == 0.0  # a stop never carries the bad value
