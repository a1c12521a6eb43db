"""REST JSON = protobuf's canonical JSON mapping of the wire messages (google.protobuf.json_format).

Both directions go through the same `policy.proto` messages the gRPC side uses; there is no
second description of them. Where this API differs from the plain canonical mapping, it is on
purpose and documented in the README ("JSON bodies"):

* answers keep every field (`always_print_fields_with_no_presence`), keep the .proto's
  snake_case names (`preserving_proto_field_name`; requests may use either spelling) and print
  64-bit integers as JSON numbers when a double holds them exactly
  (`unquote_int64_if_possible`: below 2^53), as strings beyond;
* bytes fields marked `(vldrive.v1.utf8_text)` (instructions, notices) are JSON strings, not
  base64: they carry text, and a lone surrogate ("\\udc80") reaches the server as the invalid
  UTF-8 it stands for, so the error names the field;
* requests are checked (`_Checker`) before `json_format.ParseDict`, because the canonical
  parser is looser than this API has always been: integers must be JSON integers (not true,
  not "2", not 2.0) within their type's bounds; base64 must use the base64 alphabet (the
  parser reads "%%%" as empty bytes); floats may be the NaN / Infinity literals Python's json
  accepts (passed on as the mapping's "NaN" / "Infinity" strings so the server names the
  field); `(google.api.field_behavior) = REQUIRED` fields must be present; an unknown field
  names itself. Every refusal is a ServiceError INVALID_ARGUMENT naming the field.
"""
from __future__ import annotations

import base64
import json
import math
import re
from functools import lru_cache

from google.api import field_behavior_pb2
from google.protobuf import json_format
from google.protobuf.descriptor import Descriptor, FieldDescriptor
from google.protobuf.message import Message

from .errors import invalid
from .v1 import policy_pb2 as pb

_T = FieldDescriptor
_INT_BOUNDS = {
    _T.TYPE_INT32: (-(2 ** 31), 2 ** 31 - 1), _T.TYPE_SINT32: (-(2 ** 31), 2 ** 31 - 1),
    _T.TYPE_SFIXED32: (-(2 ** 31), 2 ** 31 - 1), _T.TYPE_UINT32: (0, 2 ** 32 - 1),
    _T.TYPE_FIXED32: (0, 2 ** 32 - 1), _T.TYPE_INT64: (-(2 ** 63), 2 ** 63 - 1),
    _T.TYPE_SINT64: (-(2 ** 63), 2 ** 63 - 1), _T.TYPE_SFIXED64: (-(2 ** 63), 2 ** 63 - 1),
    _T.TYPE_UINT64: (0, 2 ** 64 - 1), _T.TYPE_FIXED64: (0, 2 ** 64 - 1),
}
_FLOAT32_MAX = 3.4028234663852886e38
_NONFINITE = {"NaN", "Infinity", "-Infinity"}
# standard and URL-safe alphabets, padding optional (what the canonical parser decodes)
_BASE64 = re.compile(r"[A-Za-z0-9+/_\-]*={0,2}")

DUMP_OPTIONS = dict(preserving_proto_field_name=True, always_print_fields_with_no_presence=True,
                    unquote_int64_if_possible=True)


def is_text(field: FieldDescriptor) -> bool:
    """A bytes field that holds UTF-8 text (`[(utf8_text) = true]`)."""
    return (field.type == _T.TYPE_BYTES and field.has_options
            and field.GetOptions().Extensions[pb.utf8_text])


def is_required(field: FieldDescriptor) -> bool:
    return (field.has_options and field_behavior_pb2.REQUIRED
            in field.GetOptions().Extensions[field_behavior_pb2.field_behavior])


def _map_value(field: FieldDescriptor) -> FieldDescriptor | None:
    if field.type == _T.TYPE_MESSAGE and field.message_type.GetOptions().map_entry:
        return field.message_type.fields_by_name["value"]
    return None


@lru_cache(maxsize=None)
def _has_text(desc: Descriptor) -> bool:
    """Whether `desc` or a message inside it has a text field (answers then need a pass)."""
    for f in desc.fields:
        if is_text(f):
            return True
        if f.type == _T.TYPE_MESSAGE and not f.message_type.full_name.startswith(
                "google.protobuf.") and _has_text(f.message_type):
            return True
    return False


@lru_cache(maxsize=None)
def _fields(desc: Descriptor) -> dict[str, FieldDescriptor]:
    """Both JSON spellings of every field → the field."""
    out = {}
    for f in desc.fields:
        out[f.name] = f
        out[f.json_name] = f
    return out


def loads(raw: bytes | str):
    """json.loads with hostile input turned into a 422 naming the body."""
    try:
        return json.loads(raw)
    except (json.JSONDecodeError, UnicodeDecodeError) as e:
        raise invalid("body", f"not valid JSON: {e}") from None
    except RecursionError:
        raise invalid("body", "not valid JSON: nested too deeply") from None
    except ValueError as e:              # e.g. an integer of more than 4300 digits
        raise invalid("body", f"not valid JSON: {e}") from None


class _Checker:
    """One request's pre-check, in place: text fields → base64 of their UTF-8, NaN / ±inf
    floats → the mapping's strings. `strict=False` (answers the SDK reads) skips the checks
    and drops unknown fields, so an older client reads a newer server."""

    def __init__(self, strict: bool):
        self.strict = strict

    def message(self, desc: Descriptor, data, path: str) -> dict:
        if not isinstance(data, dict):
            raise invalid(path or "body", "Input should be an object")
        fields = _fields(desc)
        seen: dict[str, str] = {}
        for key in list(data):
            f = fields.get(key)
            where = f"{path}.{key}" if path else key
            if f is None:
                if self.strict:
                    raise invalid(where, f"unknown field of {desc.full_name}")
                del data[key]
                continue
            if f.name in seen:
                raise invalid(where, f"given twice (as {seen[f.name]!r} and {key!r})")
            seen[f.name] = key
            value = data[key]
            name = f"{path}.{f.name}" if path else f.name
            if value is None:
                if self.strict and is_required(f):
                    raise invalid(name, "Field required")
                continue
            data[key] = self.field(f, value, name)
        if self.strict:
            for f in desc.fields:
                if f.name not in seen and is_required(f):
                    raise invalid(f"{path}.{f.name}" if path else f.name, "Field required")
            for oneof in desc.oneofs:
                given = [f.name for f in oneof.fields if data.get(seen.get(f.name)) is not None]
                if len(given) > 1:
                    raise invalid(path or "body", f"at most one of {', '.join(given)}")
        return data

    def field(self, f: FieldDescriptor, value, path: str):
        mv = _map_value(f)
        if mv is not None:
            if not isinstance(value, dict):
                raise invalid(path, "Input should be an object")
            for k in value:
                if value[k] is None and self.strict:
                    raise invalid(f"{path}.{k}", "must not be null")
                value[k] = self.single(mv, value[k], f"{path}.{k}")
            return value
        if f.is_repeated:
            if not isinstance(value, list):
                raise invalid(path, "Input should be a list")
            return [self.single(f, v, f"{path}.{i}") for i, v in enumerate(value)]
        return self.single(f, value, path)

    def single(self, f: FieldDescriptor, value, path: str):
        t = f.type
        if t == _T.TYPE_MESSAGE:
            if f.message_type.full_name.startswith("google.protobuf."):
                return value                              # well-known types: the parser's
            return self.message(f.message_type, value, path)
        if is_text(f):
            if not isinstance(value, str):
                raise invalid(path, "Input should be a valid string")
            return base64.b64encode(value.encode("utf-8", "surrogatepass")).decode("ascii")
        if t in (_T.TYPE_FLOAT, _T.TYPE_DOUBLE):
            if isinstance(value, float) and not math.isfinite(value):
                return "NaN" if math.isnan(value) else ("Infinity" if value > 0 else "-Infinity")
            if not self.strict:
                return value
            if isinstance(value, bool) or not isinstance(value, (int, float, str)):
                raise invalid(path, "Input should be a valid number")
            if t == _T.TYPE_FLOAT and isinstance(value, (int, float)) and \
                    abs(value) > _FLOAT32_MAX:
                raise invalid(path, f"{value!r} is out of range for float32 "
                                    f"(|value| <= 3.4e38)")
            return value
        if not self.strict:
            return value
        bounds = _INT_BOUNDS.get(t)
        if bounds is not None:
            # JSON integers only: true, "2" and 2.0 are not integers here (the canonical
            # parser takes all three)
            if isinstance(value, bool) or not isinstance(value, int):
                raise invalid(path, "Input should be a valid integer")
            if value < bounds[0]:
                raise invalid(path, f"Input should be greater than or equal to {bounds[0]}")
            if value > bounds[1]:
                raise invalid(path, f"Input should be less than or equal to {bounds[1]}")
            return value
        if t == _T.TYPE_BOOL:
            if not isinstance(value, bool):
                raise invalid(path, "Input should be a valid boolean")
        elif t == _T.TYPE_STRING:
            if not isinstance(value, str):
                raise invalid(path, "Input should be a valid string")
        elif t == _T.TYPE_BYTES:
            if not isinstance(value, str) or not _BASE64.fullmatch(value):
                raise invalid(path, "not valid base64")
        return value


def from_dict(data, cls: type[Message], *, strict: bool = True) -> Message:
    """A decoded JSON value → a `cls` message. strict: a request (every refusal a
    ServiceError naming the field); not strict: an answer (unknown fields ignored).
    `data` is changed in place."""
    msg = cls()
    _Checker(strict).message(msg.DESCRIPTOR, data, "")
    try:
        json_format.ParseDict(data, msg, ignore_unknown_fields=not strict)
    except json_format.ParseError as e:          # what the checks above let through
        raise invalid("body", f"not a valid {msg.DESCRIPTOR.full_name}: {e}") from None
    return msg


def parse(raw: bytes | str, cls: type[Message], *, strict: bool = True) -> Message:
    """A JSON body → a `cls` message (an empty body is `{}`)."""
    return from_dict(loads(raw or b"{}"), cls, strict=strict)


def to_dict(msg: Message) -> dict:
    """A message → the JSON object this API prints (see the module docstring)."""
    d = json_format.MessageToDict(msg, **DUMP_OPTIONS)
    if _has_text(msg.DESCRIPTOR):
        _text_out(msg.DESCRIPTOR, d)
    return d


def _text_out(desc: Descriptor, d: dict) -> None:
    """Text fields back from base64 to strings (invalid UTF-8 shown with replacement marks)."""
    for f in desc.fields:
        if f.name not in d or d[f.name] is None:
            continue
        if is_text(f):
            conv = lambda v: base64.b64decode(v).decode("utf-8", "replace")  # noqa: E731
            d[f.name] = [conv(v) for v in d[f.name]] if isinstance(d[f.name], list) \
                else conv(d[f.name])
        elif f.type == _T.TYPE_MESSAGE and _has_text(f.message_type):
            mv = _map_value(f)
            if mv is not None:
                if mv.type == _T.TYPE_MESSAGE:
                    for v in d[f.name].values():
                        _text_out(mv.message_type, v)
            elif f.is_repeated:
                for v in d[f.name]:
                    _text_out(f.message_type, v)
            else:
                _text_out(f.message_type, d[f.name])


def to_json(msg: Message) -> bytes:
    return json.dumps(to_dict(msg), separators=(",", ":"), allow_nan=True).encode()
