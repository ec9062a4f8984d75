"""The Dart RTLS parser against the guide's own example lines, a corpus of every kind of bad
line, and a 10,000-line burst of garbage (every bad line rejected with a reason, nothing
raises, the next good line parses, memory flat); and the encoder round-trips."""

from __future__ import annotations

import math
import random
import tracemalloc

import pytest

from services.uwb import dart
from services.uwb.dart import DartParser, encode_line, format_line
from services.uwb.hub import HubFix, HubParser, Ignored, Rejected, make_parser

# From the Dart RTLS User Guide's example output (wrapped lines joined).
GUIDE_LINES = [
    b"T,0021F7B1,29.53,18.38,1.52,12,1433877485.930,4,*,G0.73,S81-S42-S82,H81-HFF-H42-H82",
    b"N,00210EA1,0.00,0.00,0.00,10,1433877485.919,00,M1M2M4,HFF",
    b"R,00210E2C,24.45,15.25,2.59,5,1433877485.942,4,*,G10000.00,S81-S42-S43-S84,HFF-H81-H42-H43-H84P2",
    b"O,00200012,31.99,5.04,2.59,12,1433877589.601,2,*,G*,S05-S84,H05-H84",
    b"T,00201C40,25.85,15.67,2.59,12,1433877589.612,4,0.74,G0.42,S42-S82-S43-S84-S81,H42-H82-H43-H84-H41P2P4-H81-HFF",
    b"P,00210F51,18.44,-2.47,2.59,6,1433877589.646,05,P",
    b"T,00200007,46.2,32.2,0.0,13,1282704616.251,3,S37-S38-S43",
    b"D,0021F001,1.0,2.0,0.0,12,1433877589.646,17,'Reference tag detected'",
]
GOOD = b"T,0021A101,1.25,-3.50,0.30,12,1700000000.125,1"


@pytest.fixture
def parser() -> DartParser:
    return DartParser()


def test_it_is_the_dart_hub_parser(parser):
    assert isinstance(parser, HubParser)
    assert isinstance(make_parser("dart"), DartParser)
    with pytest.raises(KeyError, match="dart"):
        make_parser("zslmf")


def test_guide_examples(parser):
    results = [parser.parse(line) for line in GUIDE_LINES]
    t1, n, r, o, t2, p, t3, d = results
    assert isinstance(t1, HubFix) and t1.header == "T" and t1.tag == "0021F7B1"
    assert (t1.x, t1.y, t1.z) == (29.53, 18.38, 1.52)
    assert t1.battery == 12 and t1.hub_time_s == 1433877485.930 and t1.group == 4
    assert t1.dqi is None and t1.gdop == 0.73 and t1.receivers == ("81", "42", "82")
    assert t1.line == GUIDE_LINES[0].decode()
    assert isinstance(r, HubFix) and r.header == "R" and r.battery == 5 and r.gdop == 10000.0
    assert isinstance(t2, HubFix) and t2.dqi == 0.74 and t2.gdop == 0.42 and len(t2.receivers) == 5
    assert isinstance(t3, HubFix) and t3.receivers == ("37", "38", "43") and t3.dqi is None and t3.gdop is None
    assert [type(x) for x in (n, o, p, d)] == [Ignored] * 4
    assert [x.header for x in (n, o, p, d)] == ["N", "O", "P", "D"]


def test_crlf_and_lower_case_tag_ids_are_accepted(parser):
    fix = parser.parse(b"R,0021a101,1.0,2.0,3.0,15,1700000000.0,7\r\n")
    assert isinstance(fix, HubFix) and fix.tag == "0021A101" and fix.line.endswith(",7")


BAD = {
    "random bytes": (b"\x13\x9a\xff\x00garbage\xfe", dart.NOT_ASCII),
    "non-utf8 in a field": (b"T,0021A101,1.0,2.\xe9,0.3,12,1700000000.0,1", dart.NOT_ASCII),
    "valid utf-8, not ascii": ("T,0021A101,1.0,2.0,0.3,12,1700000000.0,1,µ".encode(), dart.NOT_ASCII),
    "control characters": (b"T,0021A101,1.0\x00,2.0,0.3,12,1700000000.0,1", dart.CONTROL_CHARS),
    "empty": (b"", dart.EMPTY),
    "blank": (b"   \r", dart.EMPTY),
    "text": (b"hello world", dart.BAD_HEADER),
    "long header": (b"TT,0021A101,1.0,2.0,0.3,12,1700000000.0,1", dart.BAD_HEADER),
    "unknown record": (b"X,0021A101,1.0,2.0,0.3,12,1700000000.0,1", dart.UNKNOWN_HEADER),
    "truncated in x": (b"T,0021A101,1.2", dart.TOO_FEW_FIELDS),
    "truncated before group": (b"T,0021A101,1.0,2.0,0.3,12,17000", dart.TOO_FEW_FIELDS),
    "truncated optional field": (b"T,0021A101,1.0,2.0,0.3,12,1700000000.0,1,*,G", dart.BAD_FIELD),
    "merged lines": (b"T,0021A101,1.0,2.0,0.3,12,1700000000.0,1T,0021A102,1.0,2.0,0.3,12,1700000000.1,1", dart.MERGED),
    "merged mid-field": (b"T,0021A101,1.0,2.0R,0021A102,1.0,2.0,0.3,12,1700000000.1,1", dart.MERGED),
    "too many fields": (b"T,0021A101,1.0,2.0,0.3,12,1700000000.0,1,*,G1,S01,H01,x,y", dart.TOO_MANY_FIELDS),
    "very long": (b"T,0021A101,1.0,2.0,0.3,12,1700000000.0,1," + b"9" * 600, dart.TOO_LONG),
    "short tag": (b"T,21A101,1.0,2.0,0.3,12,1700000000.0,1", dart.BAD_TAG),
    "non-hex tag": (b"T,0021A10G,1.0,2.0,0.3,12,1700000000.0,1", dart.BAD_TAG),
    "nan": (b"T,0021A101,nan,2.0,0.3,12,1700000000.0,1", dart.NOT_FINITE),
    "NaN": (b"T,0021A101,1.0,NaN,0.3,12,1700000000.0,1", dart.NOT_FINITE),
    "inf": (b"T,0021A101,1.0,2.0,-inf,12,1700000000.0,1", dart.NOT_FINITE),
    "overflow to inf": (b"T,0021A101,1e999,2.0,0.3,12,1700000000.0,1", dart.NOT_FINITE),
    "out of range": (b"T,0021A101,123456.0,2.0,0.3,12,1700000000.0,1", dart.OUT_OF_RANGE),
    "word for a number": (b"T,0021A101,one,2.0,0.3,12,1700000000.0,1", dart.BAD_NUMBER),
    "python-only float syntax": (b"T,0021A101,1_0,2.0,0.3,12,1700000000.0,1", dart.BAD_NUMBER),
    "empty number": (b"T,0021A101,,2.0,0.3,12,1700000000.0,1", dart.BAD_NUMBER),
    "battery 16": (b"T,0021A101,1.0,2.0,0.3,16,1700000000.0,1", dart.BAD_BATTERY),
    "battery negative": (b"T,0021A101,1.0,2.0,0.3,-1,1700000000.0,1", dart.BAD_BATTERY),
    "time negative": (b"T,0021A101,1.0,2.0,0.3,12,-5,1", dart.BAD_TIME),
    "time nan": (b"T,0021A101,1.0,2.0,0.3,12,nan,1", dart.BAD_TIME),
    "time far future": (b"T,0021A101,1.0,2.0,0.3,12,99999999999,1", dart.BAD_TIME),
    "group not a number": (b"T,0021A101,1.0,2.0,0.3,12,1700000000.0,x", dart.BAD_GROUP),
    "gdop garbage": (b"T,0021A101,1.0,2.0,0.3,12,1700000000.0,1,*,Gabc", dart.BAD_FIELD),
    "dqi negative": (b"T,0021A101,1.0,2.0,0.3,12,1700000000.0,1,-1", dart.BAD_FIELD),
    "two gdops": (b"T,0021A101,1.0,2.0,0.3,12,1700000000.0,1,G1,G2", dart.BAD_FIELD),
    "unknown optional": (b"T,0021A101,1.0,2.0,0.3,12,1700000000.0,1,Q17", dart.BAD_FIELD),
}


@pytest.mark.parametrize("name", sorted(BAD))
def test_every_kind_of_bad_line_is_rejected_with_its_reason(parser, name):
    raw, reason = BAD[name]
    result = parser.parse(raw)
    assert isinstance(result, Rejected), f"{name}: {result!r}"
    assert result.reason == reason, f"{name}: {result!r}"
    assert result.reason in dart.REASONS
    assert isinstance(parser.parse(GOOD), HubFix)  # and the next good line parses


def test_a_garbage_burst_of_10000_lines_is_all_rejected_and_memory_stays_flat(parser):
    rng = random.Random(4)
    kinds = [raw for raw, _ in BAD.values()]

    def garbage(i: int) -> bytes:
        k = i % 4
        if k == 0:  # random bytes without an LF (what the framer would hand over)
            return bytes(rng.randrange(256) for _ in range(rng.randrange(1, 200))).replace(b"\n", b"")
        if k == 1:  # a good line cut anywhere or spliced into another
            cut = rng.randrange(1, len(GOOD) - 1)
            return GOOD[:cut] if rng.random() < 0.5 else GOOD[:cut] + GOOD
        if k == 2:  # a good line with one character replaced
            pos = rng.randrange(len(GOOD))
            bad = bytes([rng.choice(b"\x00\xff\x80,;Ge")])
            return GOOD[:pos] + bad + GOOD[pos + 1 :]
        return kinds[i % len(kinds)]

    lines = [garbage(i) for i in range(10_000)]
    fixes = 0
    tracemalloc.start()
    try:
        for raw in lines[:1000]:  # warm up caches (regex, interned strings)
            parser.parse(raw)
        before = tracemalloc.get_traced_memory()[0]
        results = []
        for raw in lines:
            result = parser.parse(raw)
            assert isinstance(result, (HubFix, Ignored, Rejected))
            if isinstance(result, HubFix):
                fixes += 1
                # a mutated line can still be a valid record: then it must be a sane one
                assert math.isfinite(result.x) and abs(result.x) <= dart.MAX_ABS_COORD
            results.append(type(result))
            del result
        after = tracemalloc.get_traced_memory()[0]
    finally:
        tracemalloc.stop()
    assert after - before < 200_000 + 100 * len(results)  # the results list itself, nothing kept per line
    rejected = results.count(Rejected)
    assert rejected + results.count(Ignored) + fixes == 10_000
    assert fixes < 0.05 * 10_000  # only mutations that happen to leave a valid line
    assert rejected > 0.9 * 10_000
    assert isinstance(parser.parse(GOOD), HubFix)


def test_random_mutations_never_raise():
    parser = DartParser()
    rng = random.Random(9)
    for _ in range(5000):
        line = bytearray(rng.choice(GUIDE_LINES))
        for _ in range(rng.randrange(1, 4)):
            line[rng.randrange(len(line))] = rng.randrange(256)
        assert isinstance(parser.parse(bytes(line)), (HubFix, Ignored, Rejected))


def test_encoder_round_trips_through_the_parser(parser):
    line = format_line("R", "0021b002", -1.234, 5.678, 0.3, hub_time_s=1700000000.5, battery=9, group=3,
                       dqi=0.5, gdop="*", receivers=["81", "4a"])
    assert line == "R,0021B002,-1.23,5.68,0.30,9,1700000000.500,3,0.50,G*,S81-S4A"
    fix = parser.parse(line.encode())
    assert isinstance(fix, HubFix)
    assert (fix.tag, fix.x, fix.y, fix.z, fix.battery, fix.group, fix.dqi, fix.gdop, fix.receivers) == (
        "0021B002", -1.23, 5.68, 0.3, 9, 3, 0.5, None, ("81", "4A"))
    raw = encode_line("T", "0021A101", 1, 2, hub_time_s=1.0)
    assert raw == b"T,0021A101,1.00,2.00,0.00,12,1.000,1\n"
    assert isinstance(parser.parse(raw.rstrip(b"\n")), HubFix)


@pytest.mark.parametrize("kwargs", [
    dict(header="Q"), dict(tag="123"), dict(x=math.nan), dict(hub_time_s=math.inf), dict(battery=16),
])
def test_encoder_refuses_what_a_hub_could_not_send(kwargs):
    args = dict(header="T", tag="0021A101", x=0.0, y=0.0, z=0.0, hub_time_s=1.0) | kwargs
    with pytest.raises(ValueError):
        format_line(args.pop("header"), args.pop("tag"), args.pop("x"), args.pop("y"), args.pop("z"), **args)


def _plain_corpus() -> list[str]:
    """8-field lines the fast path may take, and near misses it must leave to the full parse:
    edge values, overflowing exponents, a tag ending in D followed by 8 hex digits (which the
    full parse rejects as two merged records), and random mutations of plain lines."""
    lines = [
        GOOD.decode(), "R,0021a101,1.0,2.0,3.0,15,1700000000.0,7", "T,0021A101,10000,-10000.0,0,0,0,999",
        "T,0021A101,10000.01,0,0,12,1.0,1", "T,0021A101,1e999,0,0,12,1.0,1", "T,0021A101,0,0,0,16,1.0,1",
        "T,0021A101,0,0,0,12,4102444800.5,1", "T,0021A101,0,0,0,12,-0.0,1", "T,0021B00D,00001234,0,0,12,1.0,1",
        "T,0021A101,.5,5.,+1e2,012,1.0e3,001", "T,0021A101,-0.00,0,0,12,1.0,1", "T,0021A101,1,2,3,1234,1.0,1",
        "T,0021A101,1,2,3,12,1.0,1234", "T,0021A10,1,2,3,12,1.0,1", "T,0021A101,1,2,3,12,1.0,1,*",
    ]
    rng = random.Random(11)
    alphabet = "0123456789.,-+eERTD*GS "
    for _ in range(3000):
        line = list(format_line(rng.choice("RT"), f"{rng.randrange(16**8):08X}", rng.uniform(-50, 50),
                                rng.uniform(-50, 50), rng.uniform(0, 3), hub_time_s=rng.uniform(0, 2e9),
                                battery=rng.randrange(16), group=rng.randrange(1000)))
        for _ in range(rng.randrange(0, 3)):
            line[rng.randrange(len(line))] = rng.choice(alphabet)
        lines.append("".join(line))
    return lines


def test_the_plain_line_fast_path_gives_what_the_full_parse_gives():
    taken = 0
    for text in _plain_corpus():
        full = dart._parse_fields(text)
        fast = dart._plain_fix(text)
        if fast is not None:
            taken += 1
            assert fast == full, text
        elif isinstance(full, HubFix):  # the fast path may only pass on lines with optional fields
            assert text.count(",") > 7, text
    assert taken > 1500  # it does take the common line
