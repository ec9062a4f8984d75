"""The schemas, the topic list and the message dataclasses agree; the compiled validator accepts
exactly what a reference JSON Schema validator accepts."""

from __future__ import annotations

import copy
import dataclasses
import json
import random

import jsonschema
import msgspec
import pytest

import schemas
from schemas import codec
from schemas.messages import Pose2D
from tests.examples import EXAMPLES

TYPES = codec.message_types()

# One deliberate strictness: JSON Schema lets 5.0 pass as an integer; the codec does not (no
# producer of ours writes one, and a float seq is a sign of a broken peer). The reference
# validator below is told the same, so the comparison checks everything else.
_STRICT_INTEGERS = jsonschema.validators.extend(
    jsonschema.Draft202012Validator,
    type_checker=jsonschema.Draft202012Validator.TYPE_CHECKER.redefine(
        "integer", lambda _checker, v: type(v) is int
    ),
)


def test_every_schema_is_valid_2020_12_and_versioned():
    assert schemas.schema_names(), "no schemas found"
    for name in schemas.schema_names():
        schema = schemas.load_schema(name)
        jsonschema.Draft202012Validator.check_schema(schema)
        assert schema["$schema"] == "https://json-schema.org/draft/2020-12/schema"
        assert schema["title"] == name
        assert name.startswith("clusterbus.") and name.rsplit(".", 1)[-1].startswith("v")


def test_every_schema_has_a_message_type_and_an_example():
    assert set(TYPES) == set(schemas.schema_names())
    assert {type(e).SCHEMA for e in EXAMPLES} == set(schemas.schema_names())


@pytest.mark.parametrize("example", EXAMPLES, ids=lambda e: f"{type(e).__name__}")
def test_example_validates_and_round_trips(example):
    schema = schemas.load_schema(type(example).SCHEMA)
    as_json = json.loads(codec.encode(example))
    jsonschema.Draft202012Validator(schema).validate(as_json)
    assert codec.decode(type(example), codec.encode(example)) == example


@pytest.mark.parametrize("name", sorted(TYPES))
def test_dataclass_mirrors_schema(name):
    cls, schema = TYPES[name], schemas.load_schema(name)
    fields = {f.name: f for f in dataclasses.fields(cls)}
    assert set(fields) == set(schema["properties"]), "field names differ from schema properties"
    defaulted = {n for n, f in fields.items() if f.default is not dataclasses.MISSING
                 or f.default_factory is not dataclasses.MISSING}
    # seq has a default only because the Publisher stamps it; it is still required on the wire.
    assert set(schema["required"]) == (set(fields) - defaulted) | ({"seq"} & set(fields))


def test_every_topic_has_a_schema_and_every_schema_a_topic():
    topics = schemas.topics()
    used = {t.schema for t in topics if t.schema}
    for t in topics:
        if t.kind == "liveliness":
            assert t.schema is None
        else:
            assert t.schema in schemas.schema_names(), f"{t.key}: unknown schema {t.schema}"
        assert t.rate_hz >= 0 and t.description
    assert used == set(schemas.schema_names()), f"schemas without a key: {set(schemas.schema_names()) - used}"
    assert len({t.key for t in topics}) == len(topics), "a key is listed twice"


def test_a_varying_rate_s_ceiling_is_above_its_floor():
    base = {"key": "cmd/*", "schema": "clusterbus.VelocityCommand.v1", "kind": "stream", "rate_hz": 10.0,
            "record": True, "description": "v, omega", "writers": ["controller"]}
    [cmd] = schemas.parse_topics({"services": ["controller"], "topic": [{**base, "rate_max_hz": 24.0}]})
    assert (cmd.rate_hz, cmd.rate_max_hz) == (10.0, 24.0)
    with pytest.raises(ValueError, match=r"entry 0 \(cmd/\*\): rate_max_hz 10 must be above rate_hz 10"):
        schemas.parse_topics({"services": ["controller"], "topic": [{**base, "rate_max_hz": 10.0}]})


def test_design_keys_are_all_listed():
    for key in ["uwb/tag/0021F7B1/raw", "uwb/tag/0021F7B1/est", "pose/robot1", "pose/box", "force/robot1/raw",
                "force/robot2", "cluster/state", "control/status", "control/path", "control/params",
                "cmd/robot1", "radio/robot2/sent", "estop", "sim/truth/box", "service/uwb/status", "alive/uwb"]:
        assert schemas.topic_for_key(key) is not None, key
    assert schemas.topic_for_key("sim/truth/contact/robot1").schema == "clusterbus.Contact.v1"
    assert schemas.topic_for_key("sim/truth/box").schema == "clusterbus.Pose2D.v1"
    assert schemas.topic_for_key("nowhere/else") is None


def _mutations(value, rng: random.Random, depth=0):
    """Random edits of a valid JSON value: wrong types, removed and added fields, odd numbers."""
    odd = [None, True, 0, -1, 1.5, 1e308, "", "x" * 600, [], {}, [1, 2], "robot 1", -1e9]
    if isinstance(value, dict) and value:
        key = rng.choice(sorted(value))
        choice = rng.random()
        out = copy.deepcopy(value)
        if choice < 0.3:
            del out[key]
        elif choice < 0.45:
            out["extra_field"] = rng.choice(odd)
        elif choice < 0.75 or depth > 2:
            out[key] = rng.choice(odd)
        else:
            out[key] = _mutations(value[key], rng, depth + 1)
        return out
    if isinstance(value, list) and value:
        out = copy.deepcopy(value)
        i = rng.randrange(len(out))
        r = rng.random()
        if r < 0.3:
            out.pop(i)
        elif r < 0.5:
            out.append(rng.choice(odd))
        else:
            out[i] = rng.choice(odd) if depth > 2 else _mutations(out[i], rng, depth + 1)
        return out
    return rng.choice(odd)


@pytest.mark.parametrize("example", EXAMPLES, ids=lambda e: f"{type(e).__name__}")
def test_compiled_validator_agrees_with_jsonschema(example):
    cls = type(example)
    reference = _STRICT_INTEGERS(schemas.load_schema(cls.SCHEMA))
    base = json.loads(codec.encode(example))
    rng = random.Random(cls.SCHEMA)
    accepted = rejected = 0
    for _ in range(400):
        candidate = _mutations(base, rng)
        ok_reference = reference.is_valid(candidate)
        try:
            codec.from_dict(cls, candidate)
            ok_ours = True
        except codec.MessageError:
            ok_ours = False
        assert ok_ours == ok_reference, f"disagree on {candidate}"
        accepted += ok_ours
        rejected += not ok_ours
    assert rejected > 50, "the mutations hardly ever produced invalid messages"


def test_decode_rejects_garbage_with_a_reason():
    good = codec.encode(EXAMPLES[2])
    cases = {
        b"not json": "not JSON",
        b"\xff\xfe\x00": "not UTF-8",
        b'{"t": NaN}': "NaN",
        b"[1, 2]": "expected object",
        good.replace(b'"x_m":-4.0', b'"x_m":"-4"'): "$.x_m: expected number",
        good.replace(b'"theta_rad":0.0', b'"theta_rad":1e999'): "$.theta_rad: expected number",
        good.replace(b',"stale":false', b""): "$.stale: required field missing",
        b" " * (codec.MAX_PAYLOAD_BYTES + 1): "exceeds",
        b"[" * 100_000: "",
    }
    for payload, reason in cases.items():
        with pytest.raises(codec.MessageError, match=None) as info:
            codec.decode(Pose2D, payload)
        assert reason in str(info.value), (payload[:40], str(info.value))


def test_encode_refuses_nan_and_infinity():
    bad = dataclasses.replace(EXAMPLES[2], x_m=float("nan"))
    with pytest.raises(codec.MessageError):
        codec.encode(bad)


@pytest.mark.parametrize("example", EXAMPLES, ids=lambda e: f"{type(e).__name__}")
def test_fast_json_path_agrees_with_the_reference(example):
    """encode/decode take orjson where it agrees with the standard library; the two must give
    the same bytes' meaning and the same verdicts, NaN and inf included."""
    cls = type(example)
    ours = codec.encode(example, 7)
    assert json.loads(ours) == json.loads(codec._dumps({**codec.to_dict(example), "seq": 7}))
    assert codec.decode(cls, ours) == codec.from_dict(cls, codec._loads(ours.decode()))
    floats = [f.name for f in dataclasses.fields(example) if isinstance(getattr(example, f.name), float)]
    for name in floats:
        for bad in (float("nan"), float("inf"), -float("inf")):
            with pytest.raises(codec.MessageError):
                codec.encode(dataclasses.replace(example, **{name: bad}))
    rng = random.Random("fast " + cls.SCHEMA)
    base = json.loads(ours)
    for _ in range(200):
        payload = json.dumps(_mutations(base, rng)).encode()
        try:
            reference = codec.from_dict(cls, codec._loads(payload.decode()))
        except codec.MessageError:
            reference = "rejected"
        try:
            fast = codec.decode(cls, payload)
        except codec.MessageError:
            fast = "rejected"
        assert fast == reference, payload


def test_encode_of_a_null_or_the_word_null_goes_the_reference_way():
    from schemas.messages import TagFix

    fix = TagFix(t=1.0, tag="null", x_m=1.0, y_m=2.0, z_m=0.0, header="R", hub_time_s=None, line="null,1,2")
    assert codec.decode(TagFix, codec.encode(fix)) == fix
    with pytest.raises(codec.MessageError):
        codec.encode(dataclasses.replace(fix, hub_time_s=float("nan")))


def test_every_stream_type_decodes_in_one_pass():
    """The bus layer's hot path: a type it cannot mirror exactly takes the reference path,
    correct but about three times slower per message; no streamed type may fall back."""
    streamed = [cls for cls in TYPES.values() if codec.type_of(cls).has_seq]
    assert streamed
    assert [cls.__name__ for cls in streamed if codec.type_of(cls).fast is None] == []


@pytest.mark.parametrize("example", EXAMPLES, ids=lambda e: f"{type(e).__name__}")
def test_one_pass_decoder_agrees_with_the_reference(example):
    """What a subscriber's decoder accepts, the compiled check accepts, with the same values;
    what it rejects, it rejects with the reference's reason. Twice over, so that the second round
    meets the patterns' memory of the strings the first one passed."""
    cls = type(example)
    decode = codec.decoder(cls)
    base = json.loads(codec.encode(example, 7))
    payloads = [json.dumps(_mutations(base, random.Random(f"one pass {cls.SCHEMA} {i}"))).encode() for i in range(300)]
    for payload in payloads + payloads:
        try:
            reference = codec.from_dict(cls, codec._loads(payload.decode()))
        except codec.MessageError as exc:
            reference = str(exc)
        try:
            ours = decode(payload)
        except codec.MessageError as exc:
            ours = str(exc)
        assert ours == reference, payload
        if not isinstance(ours, str):  # the same types too: an integer stays one, as it came
            assert codec.encode(ours) == codec.encode(reference), payload


def test_a_pattern_remembers_only_short_strings_it_passed_and_only_so_many():
    decode = codec.decoder(Pose2D)
    good = codec.encode(EXAMPLES[2], 1)
    body = f'"body":"{EXAMPLES[2].body}"'.encode()
    assert decode(good).body == decode(good).body == EXAMPLES[2].body
    with pytest.raises(codec.MessageError, match=r"\$.body: 'robot 1' does not match"):
        decode(good.replace(body, b'"body":"robot 1"'))
    matched = codec._Matched("^r[r0-9]*$")
    with pytest.raises(msgspec.ValidationError):
        matched("x")
    matched("r" * (codec._Matched.MEMO_LENGTH + 1))
    for i in range(codec._Matched.MEMO_SIZE + 10):
        matched(f"r{i}")
    assert "x" not in matched.seen and "r" * (codec._Matched.MEMO_LENGTH + 1) not in matched.seen
    assert "r0" in matched.seen and len(matched.seen) == codec._Matched.MEMO_SIZE
