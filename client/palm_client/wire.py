"""One message form for both transports: plain dicts with the proto's field names.

gRPC messages become these dicts with `to_dict` and are built from them with `from_dict`; ZeroMQ
carries them as msgpack maps and checks them with `normalize`, so both transports hand the server
core (and the client) the very same structure:

- scalars as Python values, with proto3 defaults filled in; `optional` fields absent when unset;
- bytes as bytes, enums as their names ("RAW", "JPEG"), repeated fields as lists;
- nested messages as nested dicts (absent when unset).

`normalize` is the ZeroMQ side's shape check: an unknown key, a wrong type or a negative uint is an
`InvalidArgument` that names the field path, e.g. `params.observation.state.shape[0]`.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

from google.protobuf.descriptor import Descriptor, FieldDescriptor

from palm_client.errors import InvalidArgument, clipped, shown

_F = FieldDescriptor
_INTS = {_F.TYPE_INT32, _F.TYPE_INT64, _F.TYPE_SINT32, _F.TYPE_SINT64, _F.TYPE_SFIXED32, _F.TYPE_SFIXED64}
_UINTS = {_F.TYPE_UINT32, _F.TYPE_UINT64, _F.TYPE_FIXED32, _F.TYPE_FIXED64}
_FLOATS = {_F.TYPE_DOUBLE, _F.TYPE_FLOAT}
_TYPE_NAMES = {**{t: "int" for t in _INTS}, **{t: "non-negative int" for t in _UINTS},
               **{t: "float" for t in _FLOATS}, _F.TYPE_BOOL: "bool", _F.TYPE_STRING: "str",
               _F.TYPE_BYTES: "bytes", _F.TYPE_ENUM: "enum name", _F.TYPE_MESSAGE: "map"}


# ---------------------------------------------------------------- each message's fields, read once

@dataclass(frozen=True)
class _Field:
    """What `to_dict` and `normalize` need of one field, read from its descriptor once (the
    descriptor's properties are slow to read on every message)."""

    name: str
    type: int
    repeated: bool
    presence: bool
    default: Any             # the proto3 default of a singular field without presence (immutable)
    message: Descriptor | None
    enum_names: Any          # the enum's values_by_name, or None
    enum_numbers: Any        # the enum's values_by_number, or None


_PLANS: dict[str, tuple[dict[str, _Field], tuple[_Field, ...]]] = {}


def _plan(descriptor: Descriptor) -> tuple[dict[str, _Field], tuple[_Field, ...]]:
    """(fields by name, fields in order) of a message type, built on first use."""
    plan = _PLANS.get(descriptor.full_name)
    if plan is None:
        fields = []
        for f in descriptor.fields:
            enum = f.enum_type if f.type == _F.TYPE_ENUM else None
            default = None if f.is_repeated or f.has_presence else _default(f)
            fields.append(_Field(f.name, f.type, f.is_repeated, f.has_presence, default,
                                 f.message_type if f.type == _F.TYPE_MESSAGE else None,
                                 enum.values_by_name if enum else None, enum.values_by_number if enum else None))
        plan = {f.name: f for f in fields}, tuple(fields)
        _PLANS[descriptor.full_name] = plan
    return plan


def _default(field: FieldDescriptor):
    if field.type == _F.TYPE_ENUM:
        return field.enum_type.values_by_number[0].name
    return field.default_value


# ---------------------------------------------------------------- protobuf -> dict -> protobuf

def to_dict(msg) -> dict[str, Any]:
    """A protobuf message as the transport-neutral dict."""
    out: dict[str, Any] = {}
    for field in _plan(msg.DESCRIPTOR)[1]:
        value = getattr(msg, field.name)
        if field.repeated:
            out[field.name] = [_scalar_out(field, v) for v in value]
        elif field.presence and not msg.HasField(field.name):
            continue
        else:
            out[field.name] = _scalar_out(field, value)
    return out


def _scalar_out(field: _Field, value):
    if field.message is not None:
        return to_dict(value)
    if field.enum_numbers is not None:
        return field.enum_numbers[value].name if value in field.enum_numbers else value
    return value


def from_dict(d: dict[str, Any], cls):
    """Build a protobuf message of type `cls` from a (normalized) dict."""
    msg = cls()
    _fill(msg, d)
    return msg


def _fill(msg, d: dict[str, Any]) -> None:
    fields = msg.DESCRIPTOR.fields_by_name
    for name, value in d.items():
        field = fields[name]
        if field.type == _F.TYPE_MESSAGE:
            if field.is_repeated:
                container = getattr(msg, name)
                for item in value:
                    _fill(container.add(), item)
            else:
                _fill(getattr(msg, name), value)
                if not value:
                    getattr(msg, name).SetInParent()
        elif field.is_repeated:
            getattr(msg, name).extend(_enum_in(field, v) for v in value)
        else:
            setattr(msg, name, _enum_in(field, value))


def _enum_in(field: FieldDescriptor, value):
    if field.type == _F.TYPE_ENUM and isinstance(value, str):
        return field.enum_type.values_by_name[value].number
    return value


# ---------------------------------------------------------------- dict (from msgpack) -> checked dict

def normalize(d: Any, descriptor: Descriptor, path: str) -> dict[str, Any]:
    """Check a msgpack-decoded map against a message descriptor; return it in `to_dict` form."""
    if not isinstance(d, dict):
        raise InvalidArgument(f"{path}: expected a map (message {descriptor.name}), got {type(d).__name__}")
    by_name, fields = _plan(descriptor)
    for key in d:
        if key not in by_name:
            expected = ", ".join(by_name)
            raise InvalidArgument(f"{path}.{clipped(key)}: unknown field of {descriptor.name}; expected one of: "
                                  f"{expected}")
    out: dict[str, Any] = {}
    for field in fields:
        value = d.get(field.name)
        if value is None:
            if field.repeated:
                out[field.name] = []
            elif not field.presence:
                out[field.name] = field.default
            continue
        if field.repeated:
            if not isinstance(value, (list, tuple)):
                raise InvalidArgument(f"{path}.{field.name}: expected a list of {_TYPE_NAMES[field.type]}, got "
                                      f"{type(value).__name__}")
            out[field.name] = [_check_scalar(field, v, path, i) for i, v in enumerate(value)]
        else:
            out[field.name] = _check_scalar(field, value, path)
    return out


def _check_scalar(field: _Field, value, parent: str, index: int | None = None):
    """`value` of `field` (item `index` of a repeated one) checked; `parent`: the enclosing map's path
    (the field's own path is only built for a nested message or an error)."""
    t = field.type
    if field.message is not None:
        return normalize(value, field.message, _path(parent, field, index))
    ok = False
    if t in _INTS or t in _UINTS:
        ok = isinstance(value, int) and not isinstance(value, bool) and (t in _INTS or value >= 0)
    elif t in _FLOATS:
        ok = isinstance(value, (int, float)) and not isinstance(value, bool)
        value = float(value) if ok else value
    elif t == _F.TYPE_BOOL:
        ok = isinstance(value, bool)
    elif t == _F.TYPE_STRING:
        ok = isinstance(value, str)
    elif t == _F.TYPE_BYTES:
        ok = isinstance(value, (bytes, bytearray, memoryview))
        value = bytes(value) if ok and not isinstance(value, bytes) else value
    elif field.enum_names is not None:
        if isinstance(value, str) and value in field.enum_names:
            return value
        if isinstance(value, int) and not isinstance(value, bool) and value in field.enum_numbers:
            return field.enum_numbers[value].name
        raise InvalidArgument(f"{_path(parent, field, index)}: expected one of {list(field.enum_names)}, got "
                              f"{shown(value)}")
    if not ok:
        raise InvalidArgument(f"{_path(parent, field, index)}: expected {_TYPE_NAMES[t]}, got {type(value).__name__} "
                              f"{shown(value)}")
    return value


def _path(parent: str, field: _Field, index: int | None) -> str:
    return f"{parent}.{field.name}" if index is None else f"{parent}.{field.name}[{index}]"
