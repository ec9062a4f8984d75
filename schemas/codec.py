"""JSON encoding and checked decoding of bus messages, driven by the schemas in this package.

A message type is a dataclass registered with `@message("clusterbus.X.v1")`. Decoding checks
the payload against that schema with a validator compiled once from the schema file (the subset
of JSON Schema 2020-12 our schemas use), so the schema stays the single source of truth and a
payload the schema rejects never reaches service code. Unknown fields are ignored (schemas only
grow). NaN and infinities are rejected in both directions. No I/O beyond reading the schemas.
"""

from __future__ import annotations

import dataclasses
import json
import math
import re
import typing
from collections.abc import Callable
from typing import Any, TypeVar

import msgspec
import orjson

from schemas import load_schema

MAX_PAYLOAD_BYTES = 1 << 20  # a path of 1000 points is ~30 kB; anything near 1 MiB is garbage

T = TypeVar("T")


class MessageError(ValueError):
    """A payload that is not JSON or does not fit its message type."""


_REGISTRY: dict[str, type] = {}


def _reject_constant(name: str) -> float:
    raise MessageError(f"{name} is not a number the bus accepts")


# The standard library's codec is the reference: it says what is accepted and why not. orjson
# (native, ~5x fewer instructions per message) is the fast path, taken only where it provably
# agrees: it parses no NaN or infinity, and an output without "null" held no NaN or infinity.
_loads = json.JSONDecoder(parse_constant=_reject_constant).decode
_dumps = json.JSONEncoder(allow_nan=False, separators=(",", ":"), ensure_ascii=False).encode


# --- validator compiled from a schema ------------------------------------------------------
#
# The schema is turned into the source of one Python function (checking a 200-byte pose takes
# ~2 us this way, against ~7 us for a tree of closures): the bus layer's budget is to stay close
# to bare zenoh.

Check = Callable[[Any], None]

_TYPE_TESTS = {
    "number": "(type({v}) is float and _isfinite({v}) or type({v}) is int)",
    "integer": "type({v}) is int",
    "string": "type({v}) is str",
    "boolean": "type({v}) is bool",
    "null": "{v} is None",
    "array": "type({v}) is list",
    "object": "type({v}) is dict",
}

_SUPPORTED = {
    "$schema", "$id", "title", "description", "type", "enum", "minimum", "maximum",
    "exclusiveMinimum", "exclusiveMaximum", "minLength", "maxLength", "pattern", "items",
    "minItems", "maxItems", "properties", "required", "additionalProperties", "$defs", "$ref",
}


class _Gen:
    """Emits the checking code for one schema tree."""

    def __init__(self, root: dict) -> None:
        self.root = root
        self.lines: list[str] = []
        self.consts: dict[str, Any] = {}
        self.n = 0

    def fresh(self, stem: str) -> str:
        self.n += 1
        return f"{stem}_{self.n}"

    def const(self, value: Any) -> str:
        name = self.fresh("C")
        self.consts[name] = value
        return name

    def emit(self, depth: int, text: str) -> None:
        self.lines.append("    " * depth + text)

    def fail(self, depth: int, path: str, text: str) -> None:
        self.emit(depth, f'raise MessageError(f"{path}: {text}")')

    def node(self, schema: dict, v: str, path: str, depth: int) -> None:
        unknown = set(schema) - _SUPPORTED
        if unknown:
            raise ValueError(f"schema uses keywords the codec does not check: {sorted(unknown)}")
        if "$ref" in schema:
            ref = schema["$ref"]
            if not ref.startswith("#/$defs/"):
                raise ValueError(f"only local $defs references are supported, not {ref}")
            return self.node(self.root["$defs"][ref[len("#/$defs/"):]], v, path, depth)
        types = schema.get("type")
        names = [types] if isinstance(types, str) else list(types or ())
        if names:
            test = " or ".join(_TYPE_TESTS[n].format(v=v) for n in names)
            self.emit(depth, f"if not ({test}):")
            self.fail(depth + 1, path, f"expected {' or '.join(names)}, got {{_describe({v})}}")
        # With one type already tested, the keyword blocks below need no test of their own.
        known = names[0] if len(names) == 1 else None

        def guard(type_name: str) -> int:
            if known == type_name:
                return depth
            self.emit(depth, f"if {_TYPE_TESTS[type_name].format(v=v)}:")
            return depth + 1
        if "enum" in schema:
            allowed = schema["enum"]
            self.emit(depth, f"if {v} not in {self.const(allowed)}:")
            self.fail(depth + 1, path, f"{{{v}!r}} is not one of {_esc(repr(allowed))}")
        bounds = [(w, op) for w, op in (("minimum", ">="), ("maximum", "<="), ("exclusiveMinimum", ">"),
                                          ("exclusiveMaximum", "<")) if w in schema]
        if bounds:
            d = depth if known in ("number", "integer") else guard("number")
            for word, op in bounds:
                bound = schema[word]
                self.emit(d, f"if not {v} {op} {bound!r}:")
                self.fail(d + 1, path, f"{{{v}}} is not {op} {bound}")
        if "minLength" in schema or "maxLength" in schema or "pattern" in schema:
            lo, hi = schema.get("minLength", 0), schema.get("maxLength")
            d = guard("string")
            cond = f"len({v}) < {lo}" + (f" or len({v}) > {hi}" if hi is not None else "")
            self.emit(d, f"if {cond}:")
            self.fail(d + 1, path, f"length {{len({v})}} outside [{lo}, {hi if hi is not None else 'inf'}]")
            if "pattern" in schema:
                rx = self.const(re.compile(schema["pattern"]))
                self.emit(d, f"if not {rx}.search({v}):")
                self.fail(d + 1, path, f"{{{v}[:40]!r}} does not match {_esc(schema['pattern'])}")
        if "items" in schema or "minItems" in schema or "maxItems" in schema:
            lo, hi = schema.get("minItems", 0), schema.get("maxItems")
            d = guard("array")
            cond = f"len({v}) < {lo}" + (f" or len({v}) > {hi}" if hi is not None else "")
            self.emit(d, f"if {cond}:")
            self.fail(d + 1, path, f"{{len({v})}} items, expected between {lo} and {hi if hi is not None else 'inf'}")
            if "items" in schema:
                i, x = self.fresh("i"), self.fresh("x")
                self.emit(d, f"for {i}, {x} in enumerate({v}):")
                self.node(schema["items"], x, f"{path}[{{{i}}}]", d + 1)
                self.emit(d + 1, "pass")
        if "properties" in schema or "required" in schema or "additionalProperties" in schema:
            props = schema.get("properties", {})
            required = schema.get("required", ())
            extra = schema.get("additionalProperties", True)
            d = guard("object")
            self.emit(d, "pass")
            for name in required:
                if name not in props:
                    self.emit(d, f"if {name!r} not in {v}:")
                    self.fail(d + 1, f"{path}.{_esc(name)}", "required field missing")
            for name, sub in props.items():
                x = self.fresh("x")
                self.emit(d, f"{x} = {v}.get({name!r}, _MISSING)")
                if name in required:
                    self.emit(d, f"if {x} is _MISSING:")
                    self.fail(d + 1, f"{path}.{_esc(name)}", "required field missing")
                    self.node(sub, x, f"{path}.{_esc(name)}", d)
                else:
                    self.emit(d, f"if {x} is not _MISSING:")
                    self.node(sub, x, f"{path}.{_esc(name)}", d + 1)
                    self.emit(d + 1, "pass")
            if extra is not True:
                k, x = self.fresh("k"), self.fresh("x")
                names_known = self.const(frozenset(props))
                self.emit(d, f"for {k}, {x} in {v}.items():")
                self.emit(d + 1, f"if {k} in {names_known}:")
                self.emit(d + 2, "continue")
                if extra is False:
                    self.fail(d + 1, f"{path}.{{{k}}}", "unexpected field")
                else:
                    self.node(extra, x, f"{path}.{{{k}}}", d + 1)
                    self.emit(d + 1, "pass")


def _esc(text: str) -> str:
    """Make literal text safe inside a generated f-string in double quotes."""
    return text.replace("\\", "\\\\").replace('"', '\\"').replace("{", "{{").replace("}", "}}")


def compile_schema(schema: dict) -> Check:
    """Build ``check(value)``, raising MessageError that names the offending field."""
    gen = _Gen(schema)
    gen.emit(0, "def check(v):")
    gen.node(schema, "v", "$", 1)
    gen.emit(1, "return None")
    namespace = {"MessageError": MessageError, "_isfinite": math.isfinite, "_describe": _describe,
                 "_MISSING": _MISSING, **gen.consts}
    exec(compile("\n".join(gen.lines), f"<schema {schema.get('title', '?')}>", "exec"), namespace)
    return namespace["check"]


_MISSING = object()


def _describe(v: Any) -> str:
    if isinstance(v, float) and not math.isfinite(v):
        return repr(v)
    if isinstance(v, dict):
        return "object"
    if isinstance(v, list):
        return "array"
    return type(v).__name__


# --- message types ---------------------------------------------------------------------------


@dataclasses.dataclass(frozen=True)
class _Field:
    name: str
    nested: type | None  # a dataclass to build from a dict
    omit_if_none: bool  # None means "absent" (the schema does not allow null)


@dataclasses.dataclass(frozen=True)
class MessageType:
    """What the codec knows about one registered dataclass."""

    schema_name: str
    cls: type
    fields: tuple[_Field, ...]
    check: Check
    has_seq: bool
    build: Callable[[dict], Any]  # a checked dict -> the message
    fast: Callable[[Any], Any] | None  # payload -> the message in one pass (msgspec), or None: see _fast_decoder


def _compile_build(cls: type, fields: tuple[_Field, ...], required: frozenset[str]) -> Callable[[dict], Any]:
    """``build(d)`` for a dict that passed the check: one generated function per type, because
    the generic loop over fields costs a bus message as much as the check does."""
    lines = ["def build(d):", "    kw = {" + ", ".join(
        f"{f.name!r}: d[{f.name!r}]" for f in fields if f.name in required and f.nested is None) + "}"]
    namespace: dict[str, Any] = {"cls": cls, "_nested": _nested}
    for f in fields:
        if f.nested is not None:
            namespace[f"N_{f.name}"] = f.nested
            lines += [f"    v = d.get({f.name!r})",
                      f"    if v is not None: kw[{f.name!r}] = _nested(N_{f.name}, v)",
                      f"    elif {f.name!r} in d: kw[{f.name!r}] = None"]
        elif f.name not in required:
            lines.append(f"    if {f.name!r} in d: kw[{f.name!r}] = d[{f.name!r}]")
    lines.append("    return cls(**kw)")
    exec(compile("\n".join(lines), f"<build {cls.__name__}>", "exec"), namespace)
    return namespace["build"]


def _nested(cls: type, v: dict) -> Any:
    return cls(**{k: v[k] for k in (x.name for x in dataclasses.fields(cls))})


# --- one-pass decoding (msgspec) --------------------------------------------------------------
#
# msgspec parses and validates in one pass in C: the schema becomes a msgspec.Struct whose
# field types carry its constraints, and a generated function copies the Struct into the
# dataclass (a 200-byte pose: ~2 us against ~5 us for orjson, the check and the build). It is a
# fast path only: what it accepts the schema accepts, with the same values and types; anything
# it rejects or cannot express goes to the reference path above, which gives the verdict and
# its reason.


class _Inexpressible(Exception):
    """A schema construct the one-pass decoder does not mirror exactly."""


_BOUNDS = {"minimum": "ge", "maximum": "le", "exclusiveMinimum": "gt", "exclusiveMaximum": "lt"}
_MERE_WORDS = {"description", "title", "$schema", "$id", "$defs"}


class _FastGen:
    """Builds the msgspec type of a schema and the function that turns it into the dataclass."""

    def __init__(self, root: dict) -> None:
        self.root = root
        self.n = 0
        self.namespace: dict[str, Any] = {"new": object.__new__}
        self.lines: list[str] = []

    def resolve(self, node: dict) -> dict:
        while "$ref" in node:
            node = self.root["$defs"][node["$ref"][len("#/$defs/"):]]
        return node

    def struct(self, node: dict, cls: type, name: str, top: bool = False) -> tuple[type, str]:
        """A Struct for an object schema ``node`` that becomes a ``cls``; returns it and the name
        of the generated function building a ``cls`` from it (``top``: from the payload, parsed
        by ``parse`` in the namespace, which saves a call per message)."""
        if not dataclasses.is_dataclass(cls) or cls.__dataclass_params__.frozen or hasattr(cls, "__post_init__"):
            raise _Inexpressible(f"{cls.__name__}: not a plain dataclass")
        extra = node.get("additionalProperties", True)
        if extra is not True and extra is not False:
            raise _Inexpressible(f"{name}: properties beside typed additionalProperties")
        props, required = node.get("properties", {}), set(node.get("required", ()))
        if not required <= set(props):
            raise _Inexpressible(f"{name}: a required field without a property")
        hints = typing.get_type_hints(cls)
        by_name = {f.name: f for f in dataclasses.fields(cls)}
        if not set(by_name) <= set(props):
            raise _Inexpressible(f"{name}: a field without a property")
        specs, copies, patterns = [], [], []
        for prop, sub in props.items():
            f = by_name.get(prop)
            nested = _nested_class(hints[prop]) if f is not None else None
            sub = self.resolve(sub)
            if "pattern" in sub and "enum" not in sub and sub.get("type") in ("string", ["string", "null"], ["null", "string"]):
                patterns.append((prop, sub["pattern"]))  # matched in the build below, once per distinct value
                sub = {k: v for k, v in sub.items() if k != "pattern"}
            annotation, convert = self.annotation(sub, nested, f"{name}_{prop}")
            if prop in required or (f is not None and f.default is dataclasses.MISSING
                                    and f.default_factory is dataclasses.MISSING):
                specs.append((prop, annotation))  # the dataclass cannot do without it either
            elif f is not None and f.default_factory is not dataclasses.MISSING:
                specs.append((prop, annotation, msgspec.field(default_factory=f.default_factory)))
            else:
                specs.append((prop, annotation, None if f is None else f.default))
            if f is not None:
                copies.append((prop, convert))
        struct = msgspec.defstruct(name, specs, kw_only=True, forbid_unknown_fields=extra is False, gc=False)
        self.n += 1
        fn, self.namespace[f"cls_{self.n}"] = f"build_{self.n}", cls
        body = [f"def {fn}(payload):", "    s = parse(payload)"] if top else [f"def {fn}(s):"]
        for prop, pattern in patterns:
            self.namespace[f"match_{self.n}_{prop}"] = _Matched(pattern)
            body += [f"    if s.{prop} not in match_{self.n}_{prop}.seen:", f"        match_{self.n}_{prop}(s.{prop})"]
        body.append(f"    o = new(cls_{self.n})")
        for prop, convert in copies:
            if convert is None:
                body.append(f"    o.{prop} = s.{prop}")
            else:
                body += [f"    v = s.{prop}", f"    o.{prop} = None if v is None else {convert}(v)"]
        self.lines += [*body, "    return o"]
        return struct, fn

    def annotation(self, node: dict, nested: type | None, name: str) -> tuple[Any, str | None]:
        """The msgspec type of a property, and the builder its value needs (a nested message)."""
        node = self.resolve(node)
        types = node.get("type")
        names = [types] if isinstance(types, str) else list(types or ())
        if not names:
            if set(node) - _MERE_WORDS:
                raise _Inexpressible(f"{name}: keywords without a type")
            return Any, None
        nullable = "null" in names
        kinds = [n for n in names if n != "null"]
        if "enum" in node:
            allowed = node["enum"]
            strings = tuple(v for v in allowed if isinstance(v, str))
            if kinds != ["string"] or set(node) - _MERE_WORDS - {"type", "enum"} or len(strings) + allowed.count(None) != len(allowed):
                raise _Inexpressible(f"{name}: an enum of more than strings")
            nullable = nullable and None in allowed
            out: Any = typing.Literal[strings]
        elif len(kinds) == 1:
            out, convert = self.one_kind(node, kinds[0], nested, name)
            return (out | None if nullable else out), convert
        elif set(kinds) == {"number", "string", "boolean"} and not set(node) - _MERE_WORDS - {"type"}:
            out = int | float | str | bool
        else:
            raise _Inexpressible(f"{name}: type {names}")
        return (out | None if nullable else out), None

    def one_kind(self, node: dict, kind: str, nested: type | None, name: str) -> tuple[Any, str | None]:
        meta: dict[str, Any] = {}
        if kind == "object":
            if nested is not None:
                if "properties" not in node:
                    raise _Inexpressible(f"{name}: a nested message without properties")
                struct, fn = self.struct(node, nested, name)
                return struct, fn
            if "properties" in node or node.get("additionalProperties", True) is False:
                raise _Inexpressible(f"{name}: an object with properties held as a dict")
            extra = node.get("additionalProperties", True)
            value = Any if extra is True else self.annotation(extra, None, f"{name}_value")[0]
            return dict[str, value], None  # type: ignore[valid-type]
        if nested is not None:
            raise _Inexpressible(f"{name}: a nested message that is not an object")
        if kind in ("number", "integer"):
            for word, key in _BOUNDS.items():
                if word in node:
                    if kind == "integer" and type(node[word]) is not int:
                        raise _Inexpressible(f"{name}: a fractional bound on an integer")
                    meta[key] = node[word]
            if kind == "number":  # an int stays an int, as the reference parser leaves it
                m = msgspec.Meta(**meta)
                return (typing.Annotated[int, m] | typing.Annotated[float, m] if meta else int | float), None
            base: Any = int
        elif kind == "string":
            for word, key in (("minLength", "min_length"), ("maxLength", "max_length"), ("pattern", "pattern")):
                if word in node:
                    meta[key] = node[word]
            base = str
        elif kind == "array":
            for word, key in (("minItems", "min_length"), ("maxItems", "max_length")):
                if word in node:
                    meta[key] = node[word]
            item = self.annotation(node["items"], None, f"{name}_item")[0] if "items" in node else Any
            base = list[item]  # type: ignore[valid-type]
        elif kind == "boolean":
            base = bool
        else:
            raise _Inexpressible(f"{name}: type {kind}")
        return (typing.Annotated[base, msgspec.Meta(**meta)] if meta else base), None


class _Matched:
    """A pattern check that remembers the short strings it passed: msgspec's own pattern check
    runs the regex on every message (1.4 us of a pose's 2.8 us), and a field with a pattern
    holds a name (a robot, a tag) from a small set."""

    MEMO_SIZE, MEMO_LENGTH = 1024, 64

    def __init__(self, pattern: str) -> None:
        self.rx, self.seen = re.compile(pattern), {None}  # None: a nullable field's null

    def __call__(self, value: str) -> None:
        if not self.rx.search(value):
            raise msgspec.ValidationError(f"{value[:40]!r} does not match {self.rx.pattern}")
        if len(value) <= self.MEMO_LENGTH and len(self.seen) < self.MEMO_SIZE:
            self.seen.add(value)


def _nested_class(hint: Any) -> type | None:
    """The dataclass a field holds (``ClusterPose | None``), if any; a list of them is not one."""
    for a in (hint, *typing.get_args(hint)):
        if isinstance(a, type) and dataclasses.is_dataclass(a):
            return a
        if typing.get_origin(a) in (list, dict) and any(_nested_class(x) for x in typing.get_args(a)):
            raise _Inexpressible(f"{hint}: messages inside a container")
    return None


def _fast_decoder(cls: type, schema: dict) -> Callable[[Any], Any] | None:
    """``payload -> message`` in one pass, or None where the schema uses what msgspec would
    check differently (`decode` then takes the reference path only)."""
    gen = _FastGen(schema)
    try:
        if schema.get("type") != "object":
            raise _Inexpressible("not an object")
        struct, fn = gen.struct(schema, cls, cls.__name__, top=True)
    except _Inexpressible:
        return None
    exec(compile("\n".join(gen.lines), f"<fast build {cls.__name__}>", "exec"), gen.namespace)
    gen.namespace["parse"] = msgspec.json.Decoder(struct).decode
    return gen.namespace[fn]


def message(schema_name: str) -> Callable[[type[T]], type[T]]:
    """Class decorator: register a dataclass as the code mirror of ``schema_name``."""

    def register(cls: type[T]) -> type[T]:
        schema = load_schema(schema_name)
        cls.SCHEMA = schema_name  # type: ignore[attr-defined]
        fields = _fields_of(cls, schema)
        cls.__message_type__ = MessageType(  # type: ignore[attr-defined]
            schema_name, cls, fields, compile_schema(schema), "seq" in schema["properties"],
            _compile_build(cls, fields, frozenset(schema.get("required", ()))), _fast_decoder(cls, schema),
        )
        _REGISTRY[schema_name] = cls
        return cls

    return register


def _fields_of(cls: type, schema: dict) -> tuple[_Field, ...]:
    hints = typing.get_type_hints(cls)
    out = []
    for f in dataclasses.fields(cls):
        prop = schema["properties"].get(f.name)
        if prop is None:
            raise TypeError(f"{cls.__name__}.{f.name} is not in schema {schema['title']}")
        allowed = prop.get("type", [])
        allows_null = "null" in (allowed if isinstance(allowed, list) else [allowed])
        nested = next(
            (a for a in typing.get_args(hints[f.name]) + (hints[f.name],)
             if isinstance(a, type) and dataclasses.is_dataclass(a)),
            None,
        )
        out.append(_Field(f.name, nested, not allows_null))
    return tuple(out)


def message_types() -> dict[str, type]:
    """Every registered message dataclass by schema name."""
    return dict(_REGISTRY)


def type_of(msg_cls: type) -> MessageType:
    try:
        return msg_cls.__message_type__  # type: ignore[attr-defined]
    except AttributeError:
        raise TypeError(f"{msg_cls.__name__} is not a registered message type") from None


def to_dict(msg: Any) -> dict:
    """A message as the JSON object its schema describes."""
    out = {}
    for f in type_of(type(msg)).fields:
        v = getattr(msg, f.name)
        if v is None:
            if f.omit_if_none:
                continue
        elif f.nested is not None:
            v = _plain(v)
        out[f.name] = v
    return out


def _plain(v: Any) -> Any:
    return {f.name: getattr(v, f.name) for f in dataclasses.fields(v)}


def encode(msg: Any, seq: int | None = None) -> bytes:
    """JSON bytes of ``msg``; ``seq`` overrides the message's own sequence number."""
    d = to_dict(msg)
    if seq is not None:
        d["seq"] = seq
    try:
        fast = orjson.dumps(d)
        if b"null" not in fast:  # orjson writes NaN and inf as null: only then ask the reference
            return fast
    except (orjson.JSONEncodeError, TypeError):  # e.g. an int beyond 64 bits: the reference decides
        pass
    try:
        return _dumps(d).encode("utf-8")
    except ValueError as exc:  # NaN or inf in a field: a bug in the producer, not bus noise
        raise MessageError(f"{type(msg).__name__}: {exc}") from None


def from_dict(msg_cls: type[T], d: Any) -> T:
    """Check ``d`` against the schema of ``msg_cls`` and build the message."""
    mt = type_of(msg_cls)
    mt.check(d)
    try:
        return mt.build(d)
    except TypeError as exc:  # a required dataclass field the schema lets go missing
        raise MessageError(f"{msg_cls.__name__}: {exc}") from None


def decode(msg_cls: type[T], payload: bytes | bytearray | memoryview | str) -> T:
    """Parse and check one payload; raises MessageError with the reason."""
    if len(payload) > MAX_PAYLOAD_BYTES:
        raise MessageError(f"payload of {len(payload)} bytes exceeds {MAX_PAYLOAD_BYTES}")
    fast = type_of(msg_cls).fast
    if fast is not None:
        try:
            return fast(payload)
        except (msgspec.DecodeError, msgspec.ValidationError):  # the reference path says why
            pass
    return _decode_reference(msg_cls, payload)


def _decode_reference(msg_cls: type[T], payload: bytes | bytearray | memoryview | str) -> T:
    try:
        d = orjson.loads(payload)
    except orjson.JSONDecodeError:  # not ours to explain: the reference parser says what is wrong
        pass
    else:
        return from_dict(msg_cls, d)
    if not isinstance(payload, str):
        try:
            payload = bytes(payload).decode("utf-8")
        except UnicodeDecodeError as exc:
            raise MessageError(f"payload is not UTF-8: {exc.reason} at byte {exc.start}") from None
    try:
        d = _loads(payload)
    except json.JSONDecodeError as exc:
        raise MessageError(f"payload is not JSON: {exc.msg} at char {exc.pos}") from None
    except RecursionError:
        raise MessageError("payload nests too deeply") from None
    return from_dict(msg_cls, d)


def encoder(msg_cls: type) -> Callable[[Any, int | None], bytes]:
    """``encode(msg, seq)`` for one type, giving `encode`'s bytes at a third of its cost (the bus
    layer's publishers call it for every message): the message's dict is built by one function
    generated for the type (the field loop of `to_dict` cost 2.5 of its 3-5 us). What it would
    write differently — a None field (omitted or null) or a NaN, both of which orjson writes as
    null, an int beyond 64 bits — goes to `encode`; so do types with nested messages."""
    mt = type_of(msg_cls)
    if not mt.has_seq or any(f.nested is not None for f in mt.fields):
        return encode
    items = ", ".join(f"{f.name!r}: {'seq' if f.name == 'seq' else 'msg.' + f.name}" for f in mt.fields)
    # one generated function, no call inside it but orjson's: the publisher's cost per message
    # decides whether zenoh gets to batch a flood at all
    namespace: dict[str, Any] = {"dumps": orjson.dumps, "encode": encode, "JSONEncodeError": orjson.JSONEncodeError}
    exec(compile(f"""def encode_one(msg, seq):
    if seq is not None:
        try:
            fast = dumps({{{items}}})
        except (JSONEncodeError, TypeError):
            return encode(msg, seq)
        if b"null" not in fast:
            return fast
    return encode(msg, seq)""", f"<encode {msg_cls.__name__}>", "exec"), namespace)
    return namespace["encode_one"]


def decoder(msg_cls: type[T]) -> Callable[[bytes], T]:
    """`decode` for one type, its lookups done once (the bus layer's subscribers call it for
    every sample): a payload it accepts takes the short path; anything else goes to `decode`
    itself, which gives the same verdict and says why."""
    mt = type_of(msg_cls)
    if mt.fast is not None:
        fast = mt.fast

        def decode_fast(payload: bytes) -> T:
            if len(payload) > MAX_PAYLOAD_BYTES:
                return decode(msg_cls, payload)
            try:
                return fast(payload)
            except Exception:
                pass
            return _decode_reference(msg_cls, payload)
        return decode_fast
    loads, check, build = orjson.loads, mt.check, mt.build

    def decode_one(payload: bytes) -> T:
        if len(payload) <= MAX_PAYLOAD_BYTES:
            try:
                d = loads(payload)
                check(d)
                return build(d)
            except Exception:
                pass
        return decode(msg_cls, payload)
    return decode_one


def is_message(obj: Any) -> bool:
    """True for an instance of a registered message type."""
    return hasattr(type(obj), "__message_type__")


def error_payload(text: str) -> bytes:
    """The JSON body of an error reply: ``{"error": text}``."""
    return _dumps({"error": text}).encode("utf-8")


def error_text(payload: bytes) -> str:
    """The text of an error reply, whatever shape it came in."""
    try:
        body = _loads(payload.decode("utf-8", errors="replace"))
        return str(body["error"]) if isinstance(body, dict) and "error" in body else str(body)
    except (ValueError, MessageError):
        return payload.decode("utf-8", errors="replace")
