"""JSON for the typed records: the one serializer, and the JSON schemas generated from the same dataclasses.

Rules, shaped for Foxglove Studio and Lichtblick (they build a channel's field list from its schema and drop
the topic when they cannot): one string ``type`` per field, ``items`` on every array, ``properties`` on every
object, no ``null``. A field whose value is ``None`` (or a non-finite number, or an array holding one) does not
exist yet and is left out of the message; such fields are the ones missing from the schema's ``required``.

Type mapping: ``bool`` boolean, ``int`` integer, ``float`` number, ``str`` string, an ``Enum`` a string with
its values (or its member names when the values are not strings, e.g. ``FirmwareState``), an ``IntFlag`` an
integer, ``tuple[X, ...]`` an array of X (``tuple[X, X, X]`` also fixes the length), a dataclass an object,
``Counts`` an object of integers keyed by reason. A field's description is its ``Annotated`` string.
"""

from __future__ import annotations

import dataclasses
import enum
import math
import types
import typing
from collections.abc import Callable, Mapping
from typing import Any

from tvc.control.status import Counts

_MISSING = object()


def to_json(record: Any, prefix: tuple[tuple[str, Any], ...] = ()) -> dict[str, Any]:
    """A record as JSON-ready data (fields in declaration order after ``prefix``; missing values left out)."""
    out: dict[str, Any] = dict(prefix)
    value = _value(record)
    if not isinstance(value, dict):
        raise TypeError(f"{type(record).__name__} is not a record")
    out.update(value)
    return out


def _value(v: Any) -> Any:
    return _MISSING if v is None else _encoder(type(v))(v)


def _same(v: Any) -> Any:
    return v


def _finite(v: float) -> Any:
    return v if math.isfinite(v) else _MISSING


def _sequence(v: Any) -> Any:
    items = [_value(x) for x in v]
    return _MISSING if _MISSING in items else items


def _mapping(v: Any) -> Any:
    return {str(k): x for k, x in ((k, _value(x)) for k, x in v.items()) if x is not _MISSING}


_ENCODERS: dict[type, Callable[[Any], Any]] = {}


def _encoder(cls: type) -> Callable[[Any], Any]:
    """How to write a value of this type (found once per type; `setdefault` keeps it safe from several threads)."""
    try:
        return _ENCODERS[cls]
    except KeyError:
        return _ENCODERS.setdefault(cls, _new_encoder(cls))


def _new_encoder(cls: type) -> Callable[[Any], Any]:
    if issubclass(cls, enum.IntFlag):
        return int
    if issubclass(cls, enum.Enum):
        return _enum
    if cls in (bool, int, str) or issubclass(cls, bool | int | str):
        return _same
    if issubclass(cls, float):
        return _finite
    if cls is Counts:
        return lambda v: dict(v.items_)
    if dataclasses.is_dataclass(cls):
        names = tuple(f.name for f in dataclasses.fields(cls))

        def record(v: Any) -> dict[str, Any]:
            out = {}
            for name in names:
                x = getattr(v, name)
                if x is not None and (j := _encoder(type(x))(x)) is not _MISSING:
                    out[name] = j
            return out

        return record
    if issubclass(cls, tuple | list):
        return _sequence
    if issubclass(cls, Mapping):
        return _mapping
    raise TypeError(f"no JSON for {cls.__name__}")


def _enum(v: enum.Enum) -> Any:
    return v.value if isinstance(v.value, str) else v.name


# ---------------------------------------------------------------------- schemas
def record_schema(
    cls: type, title: str, description: str = "", prefix: Mapping[str, dict[str, Any]] | None = None, comment: str = ""
) -> dict[str, Any]:
    """The JSON schema of one record type (or of the union of several, see ``union_schema``)."""
    props, required = _fields(cls)
    return _top(title, description or _first_line(cls.__doc__), props, required, prefix, comment)


def union_schema(
    classes: tuple[type, ...],
    title: str,
    description: str,
    tag: str,
    prefix: Mapping[str, dict[str, Any]] | None = None,
    comment: str = "",
) -> dict[str, Any]:
    """One schema for several record types on one channel, told apart by the string field ``tag``: a field is
    required when every type has it; two types may share a field only with the same schema (string enums merge)."""
    props: dict[str, dict[str, Any]] = {}
    required: set[str] | None = None
    tags = []
    for cls in classes:
        tags.append(_enum(getattr(cls, tag)))
        p, r = _fields(cls)
        for name, schema in p.items():
            if name in props and props[name] != schema:
                props[name] = _merge(name, props[name], schema)
            else:
                props.setdefault(name, schema)
        required = set(r) if required is None else required & set(r)
    tagged = {tag: {"type": "string", "enum": tags, "description": "which record: " + ", ".join(tags)}}
    req = [tag] + [n for n in props if n in (required or set())]
    return _top(title, description, {**tagged, **props}, req, prefix, comment)


def _merge(name: str, a: dict[str, Any], b: dict[str, Any]) -> dict[str, Any]:
    if a.get("type") == b.get("type") == "string" and "enum" in a and "enum" in b:
        merged = dict(a, enum=a["enum"] + [x for x in b["enum"] if x not in a["enum"]])
        descriptions = [d for d in (a.get("description"), b.get("description")) if d]
        if descriptions:
            merged["description"] = "; ".join(dict.fromkeys(descriptions))
        return merged
    if {k: v for k, v in a.items() if k != "description"} == {k: v for k, v in b.items() if k != "description"}:
        return a
    raise TypeError(f"field {name!r} has two different schemas: {a} and {b}")


def _top(
    title: str,
    description: str,
    props: dict[str, dict[str, Any]],
    required: list[str],
    prefix: Mapping[str, dict[str, Any]] | None,
    comment: str,
) -> dict[str, Any]:
    prefix = dict(prefix or {})
    out: dict[str, Any] = {"title": title}
    if description:
        out["description"] = description
    if comment:
        out["$comment"] = comment
    out.update(type="object", properties={**prefix, **props}, required=list(prefix) + required)
    return out


def _first_line(doc: str | None) -> str:
    return (doc or "").strip().split("\n")[0]


def _fields(cls: type) -> tuple[dict[str, dict[str, Any]], list[str]]:
    hints = typing.get_type_hints(cls, include_extras=True)
    props: dict[str, dict[str, Any]] = {}
    required = []
    for f in dataclasses.fields(cls):
        tp, description = hints[f.name], ""
        if typing.get_origin(tp) is typing.Annotated:
            tp, description = tp.__origin__, " ".join(str(m) for m in tp.__metadata__)
        tp, optional = _unwrap_optional(tp)
        schema = _schema(tp)
        if description:
            schema = {**schema, "description": description}
        props[f.name] = schema
        if not optional:
            required.append(f.name)
    return props, required


def _unwrap_optional(tp: Any) -> tuple[Any, bool]:
    if typing.get_origin(tp) in (typing.Union, types.UnionType):
        args = [a for a in typing.get_args(tp) if a is not type(None)]
        if len(args) != 1:
            raise TypeError(f"{tp}: a field has one type (or that type or None)")
        return args[0], True
    return tp, False


def _schema(tp: Any) -> dict[str, Any]:
    if typing.get_origin(tp) is typing.Annotated:
        return _schema(tp.__origin__)
    if tp is bool:
        return {"type": "boolean"}
    if tp is int:
        return {"type": "integer"}
    if tp is float:
        return {"type": "number"}
    if tp is str:
        return {"type": "string"}
    if isinstance(tp, type) and issubclass(tp, enum.IntFlag):
        return {"type": "integer"}
    if isinstance(tp, type) and issubclass(tp, enum.Enum):
        return {"type": "string", "enum": [_enum(m) for m in tp]}
    if tp is Counts:
        return {"type": "object", "properties": {}, "additionalProperties": {"type": "integer"}}
    if isinstance(tp, type) and dataclasses.is_dataclass(tp):
        props, required = _fields(tp)
        out: dict[str, Any] = {"type": "object", "properties": props}
        if required:
            out["required"] = required
        return out
    if typing.get_origin(tp) is tuple:
        args = typing.get_args(tp)
        if len(args) == 2 and args[1] is Ellipsis:
            return {"type": "array", "items": _schema(args[0])}
        if args and all(a == args[0] for a in args):
            return {"type": "array", "items": _schema(args[0]), "minItems": len(args), "maxItems": len(args)}
    raise TypeError(f"no JSON schema for {tp!r}")
