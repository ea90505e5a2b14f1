"""The one msgpack codec: the only module that imports msgpack.

Wire format: a msgpack map ``{"type": <class name>, "v": <schema>, "f": {field: value}}``; numpy
arrays become ``{"nd": [dtype, shape, raw bytes]}``. :func:`decode` validates the type, the
schema version, the field set and the field types (an array's number of dimensions too), and raises :class:`CodecError` (never anything
else) for anything malformed, truncated or unexpected.

The JSON view of a message (for viewers such as Foxglove, which cannot read msgpack) is
:func:`to_json` with the JSON Schema :func:`json_schema`: the same fields, arrays as nested lists.
"""

from __future__ import annotations

import dataclasses
import math
import typing
from typing import Any

import msgpack
import numpy as np

from common.errors import CodecError
from common.messages import ARRAY_RANKS, MESSAGE_TYPES, SCHEMA_VERSION

_ALLOWED_DTYPES = {"<f8", "<f4", "<i8", "<i4", "|u1"}
_ITEMSIZE = {d: np.dtype(d).itemsize for d in _ALLOWED_DTYPES}
_FLOAT_DTYPES = {"<f8", "<f4"}


def _pack(value: Any) -> Any:
    if isinstance(value, np.ndarray):
        arr = np.ascontiguousarray(value)
        if arr.dtype.str not in _ALLOWED_DTYPES:
            arr = arr.astype("<f8")
        return {"nd": [arr.dtype.str, list(arr.shape), arr.tobytes()]}
    if isinstance(value, tuple):
        return list(value)
    if isinstance(value, (np.integer,)):
        return int(value)
    if isinstance(value, (np.floating,)):
        return float(value)
    return value


def encode(message: Any) -> bytes:
    """Serialize a message dataclass to bytes."""
    name = type(message).__name__
    if name not in MESSAGE_TYPES:
        raise CodecError(f"cannot encode {name}: not a message type")
    fields = {f.name: _pack(getattr(message, f.name)) for f in dataclasses.fields(message)}
    return msgpack.packb({"type": name, "v": SCHEMA_VERSION, "f": fields}, use_bin_type=True)


def _unpack_array(value: Any, where: str) -> np.ndarray:
    if not (isinstance(value, dict) and set(value) == {"nd"} and isinstance(value["nd"], list) and len(value["nd"]) == 3):
        raise CodecError(f"{where}: expected an encoded array")
    dtype, shape, raw = value["nd"]
    if dtype not in _ALLOWED_DTYPES or not isinstance(shape, list) or not isinstance(raw, bytes):
        raise CodecError(f"{where}: bad array header")
    if not all(isinstance(s, int) and not isinstance(s, bool) and 0 <= s < 1 << 24 for s in shape):
        raise CodecError(f"{where}: bad array shape {shape}")
    size = math.prod(shape) * _ITEMSIZE[dtype]  # math.prod: np.prod costs 7 us on a short list (every message)
    if size != len(raw):
        raise CodecError(f"{where}: array of shape {shape} needs {size} bytes, got {len(raw)}")
    arr = np.frombuffer(raw, dtype=dtype).reshape(shape)
    if dtype in _FLOAT_DTYPES and not np.isfinite(arr).all():
        raise CodecError(f"{where}: array holds NaN or infinity")
    return arr


def _check_bool(value: Any, where: str) -> bool:
    if not isinstance(value, bool):
        raise CodecError(f"{where}: expected a bool")
    return value


def _check_int(value: Any, where: str) -> int:
    if isinstance(value, bool) or not isinstance(value, int):
        raise CodecError(f"{where}: expected an integer")
    return value


def _check_float(value: Any, where: str) -> float:
    if isinstance(value, bool) or not isinstance(value, (int, float)):
        raise CodecError(f"{where}: expected a number")
    return float(value)


def _check_str(value: Any, where: str) -> str:
    if not isinstance(value, str):
        raise CodecError(f"{where}: expected a string")
    return value


def _check_int_tuple(value: Any, where: str) -> tuple:
    if not isinstance(value, list) or not all(isinstance(v, int) and not isinstance(v, bool) for v in value):
        raise CodecError(f"{where}: expected a list of integers")
    return tuple(value)


def _ranked_array(rank: int) -> Any:
    def check(value: Any, where: str) -> np.ndarray:
        arr = _unpack_array(value, where)
        if arr.ndim != rank:
            raise CodecError(f"{where}: an array of {arr.ndim} dimensions, expected {rank}")
        return arr
    return check


def _checker(hint: Any, rank: int | None = None) -> Any:
    """The function that checks and converts a decoded value of a field with type ``hint`` (an array: of ``rank``
    dimensions)."""
    if hint is np.ndarray:
        return _ranked_array(rank) if rank is not None else _unpack_array
    simple = {bool: _check_bool, int: _check_int, float: _check_float, str: _check_str}
    if hint in simple:
        return simple[hint]
    if typing.get_origin(hint) is tuple:
        return _check_int_tuple
    raise TypeError(f"unsupported field type {hint}")  # a message type the codec cannot carry: a bug, at import


_HINTS = {name: typing.get_type_hints(cls) for name, cls in MESSAGE_TYPES.items()}
# per message type: field -> (its checker, the "Type.field" an error names)
_CHECKS = {name: {k: (_checker(h, ARRAY_RANKS.get((name, k))), f"{name}.{k}") for k, h in hints.items()}
           for name, hints in _HINTS.items()}
# fields a message must carry: those without a default (a field added later with a default may be
# missing, so logs written before it was added still decode)
_REQUIRED = {name: {f.name for f in dataclasses.fields(cls)
                    if f.default is dataclasses.MISSING and f.default_factory is dataclasses.MISSING}
             for name, cls in MESSAGE_TYPES.items()}


def decode(payload: bytes, expected: type | None = None) -> Any:
    """Parse bytes into a message; raise CodecError if malformed or not of the expected type."""
    try:
        obj = msgpack.unpackb(payload, raw=False, strict_map_key=True)
    except Exception as exc:  # msgpack raises several unrelated exception types on bad input
        raise CodecError(f"not a msgpack message: {type(exc).__name__}: {exc}") from None
    if not isinstance(obj, dict) or set(obj) != {"type", "v", "f"}:
        raise CodecError("not a message envelope (expected keys type, v, f)")
    name, version, fields = obj["type"], obj["v"], obj["f"]
    if not isinstance(name, str) or name not in MESSAGE_TYPES:
        raise CodecError(f"unknown message type {name!r}")
    if version != SCHEMA_VERSION:
        raise CodecError(f"{name}: schema version {version!r}, this build reads version {SCHEMA_VERSION}")
    cls = MESSAGE_TYPES[name]
    if expected is not None and cls is not expected:
        raise CodecError(f"expected a {expected.__name__}, got a {name}")
    checks = _CHECKS[name]
    if not isinstance(fields, dict) or not _REQUIRED[name] <= fields.keys() <= checks.keys():
        raise CodecError(f"{name}: fields do not match the schema")
    out = {}
    for k, v in fields.items():
        check, where = checks[k]
        out[k] = check(v, where)
    return cls(**out)


# -- the JSON view --------------------------------------------------------------------------------------
def _jsonable(value: Any) -> Any:
    if isinstance(value, np.ndarray):
        return value.tolist()
    if isinstance(value, tuple):
        return list(value)
    if isinstance(value, float) and not math.isfinite(value):
        return None  # JSON has no NaN or infinity
    return value


def to_json(message: Any) -> dict[str, Any]:
    """A message as a JSON object: its fields, arrays as nested lists, non-finite floats as null."""
    return {f.name: _jsonable(getattr(message, f.name)) for f in dataclasses.fields(message)}


def _field_schema(cls_name: str, name: str, hint: Any) -> dict[str, Any]:
    if hint is np.ndarray:
        item: dict[str, Any] = {"type": "integer" if name in ("controlled", "command_steps", "vehicle_ids") else "number"}
        for _ in range(ARRAY_RANKS[(cls_name, name)]):
            item = {"type": "array", "items": item}
        return item
    if typing.get_origin(hint) is tuple:
        return {"type": "array", "items": {"type": "integer"}}
    return {bool: {"type": "boolean"}, int: {"type": "integer"}, str: {"type": "string"},
            float: {"type": ["number", "null"]}}[hint]


def json_schema(cls: type) -> dict[str, Any]:
    """The JSON Schema (draft 2020-12) of :func:`to_json` of a message type, titled ``scdmpc.<Type>``."""
    hints = _HINTS[cls.__name__]
    props = {f.name: _field_schema(cls.__name__, f.name, hints[f.name]) for f in dataclasses.fields(cls)}
    return {"$schema": "https://json-schema.org/draft/2020-12/schema", "title": f"scdmpc.{cls.__name__}",
            "description": " ".join((cls.__doc__ or "").split()), "type": "object", "properties": props,
            "required": sorted(props), "additionalProperties": False}
