"""The msgpack envelope of DESIGN.md section 2, with strict validation.

``encode(msg)`` gives ``{"_type": TYPE, "_v": VERSION, **fields}``; a numpy array is the map
``{"dtype": "<f4", "shape": [..], "data": <bin>}``. ``decode(payload, Expected)`` checks everything a
hostile or buggy peer could get wrong and raises only :class:`DecodeError`.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Callable
from typing import Any, TypeVar

import msgpack
import numpy as np

from common.messages import BY_TYPE, Message

MAX_PAYLOAD_BYTES = 64 * 1024 * 1024  # policy weights are the largest payload (a few MB)
MAX_ARRAY_BYTES = 32 * 1024 * 1024
MAX_ARRAY_ELEMENTS = 8 * 1024 * 1024
MAX_STRING = 4096

M = TypeVar("M", bound=Message)


class DecodeError(ValueError):
    """Any payload that is not a valid message of the expected type and version."""


# ---------------------------------------------------------------------------- field plans
# Each message class is compiled once into a tuple of (name, checker) pairs; a checker takes the
# raw msgpack value and returns the Python value or raises DecodeError.


def _check_float(name: str) -> Callable[[Any], float]:
    def check(v: Any) -> float:
        if type(v) is float:
            if not math.isfinite(v):
                raise DecodeError(f"field {name!r} is not finite")
            return v
        if type(v) is int:  # other languages may encode 1.0 as 1
            return float(v)
        raise DecodeError(f"field {name!r} must be a number, got {type(v).__name__}")

    return check


def _check_int(name: str) -> Callable[[Any], int]:
    def check(v: Any) -> int:
        if type(v) is not int:
            raise DecodeError(f"field {name!r} must be an integer, got {type(v).__name__}")
        return v

    return check


def _check_str(name: str, choices: frozenset[str] | None) -> Callable[[Any], str]:
    def check(v: Any) -> str:
        if type(v) is not str:
            raise DecodeError(f"field {name!r} must be a string, got {type(v).__name__}")
        if len(v) > MAX_STRING:
            raise DecodeError(f"field {name!r} is longer than {MAX_STRING} characters")
        if choices is not None and v not in choices:
            raise DecodeError(f"field {name!r} is {v!r}, expected one of {sorted(choices)}")
        return v

    return check


def _check_bytes(name: str) -> Callable[[Any], bytes]:
    def check(v: Any) -> bytes:
        if type(v) is not bytes:
            raise DecodeError(f"field {name!r} must be binary, got {type(v).__name__}")
        return v

    return check


def _check_array(name: str, dtype: np.dtype, ndim: int, cols: int | None, finite: bool) -> Callable:
    dtype_str = dtype.str
    itemsize = dtype.itemsize
    is_float = dtype.kind == "f"

    def check(v: Any) -> np.ndarray:
        if type(v) is not dict or len(v) != 3:
            raise DecodeError(f"field {name!r} must be an array map with dtype, shape, data")
        try:
            dt, shape, data = v["dtype"], v["shape"], v["data"]
        except KeyError as e:
            raise DecodeError(f"field {name!r} array map lacks {e.args[0]!r}") from None
        if dt != dtype_str:
            raise DecodeError(f"field {name!r} has dtype {dt!r}, expected {dtype_str!r}")
        if type(shape) is not list or len(shape) != ndim:
            raise DecodeError(f"field {name!r} must have {ndim} dimensions")
        n = 1
        for d in shape:
            if type(d) is not int or d < 0:
                raise DecodeError(f"field {name!r} has a bad shape {shape!r}")
            n *= d
        if n > MAX_ARRAY_ELEMENTS:
            raise DecodeError(f"field {name!r} has {n} elements, over the bound {MAX_ARRAY_ELEMENTS}")
        if cols is not None and shape[-1] != cols:
            raise DecodeError(f"field {name!r} must have {cols} columns, got {shape[-1]}")
        if type(data) is not bytes or len(data) != n * itemsize:
            raise DecodeError(f"field {name!r} data length does not match shape {shape!r} and dtype {dt}")
        arr = np.frombuffer(data, dtype=dtype).reshape(shape)
        if finite and is_float and n and not np.isfinite(arr).all():
            raise DecodeError(f"field {name!r} has non-finite values")
        return arr

    return check


def _plan(cls: type[Message]) -> tuple[tuple[str, Callable[[Any], Any]], ...]:
    plan = []
    for f in dataclasses.fields(cls):
        meta = f.metadata
        if "array" in meta:
            checker = _check_array(f.name, *meta["array"])
        elif f.type in ("float", float):
            checker = _check_float(f.name)
        elif f.type in ("int", int):
            checker = _check_int(f.name)
        elif f.type in ("str", str):
            checker = _check_str(f.name, meta.get("choice"))
        elif f.type in ("bytes", bytes):
            checker = _check_bytes(f.name)
        else:  # pragma: no cover - a programming error in messages.py
            raise TypeError(f"{cls.__name__}.{f.name}: unsupported field type {f.type!r}")
        plan.append((f.name, checker))
    return tuple(plan)


_PLANS = {cls: _plan(cls) for cls in BY_TYPE.values()}
_ARRAY_FIELDS = {cls: tuple(n for n, _ in _PLANS[cls] if "array" in cls.__dataclass_fields__[n].metadata)
                 for cls in _PLANS}


# ---------------------------------------------------------------------------- encode


def _array_map(a: np.ndarray, dtype: np.dtype) -> dict[str, Any]:
    a = np.ascontiguousarray(a, dtype=dtype)
    return {"dtype": dtype.str, "shape": list(a.shape), "data": a.tobytes()}


def to_map(msg: Message) -> dict[str, Any]:
    cls = type(msg)
    d: dict[str, Any] = {"_type": cls.TYPE, "_v": cls.VERSION}
    fields = cls.__dataclass_fields__
    for name, _ in _PLANS[cls]:
        v = getattr(msg, name)
        if name in _ARRAY_FIELDS[cls]:
            v = _array_map(v, fields[name].metadata["array"][0])
        elif isinstance(v, np.generic):
            v = v.item()
        d[name] = v
    return d


def encode(msg: Message) -> bytes:
    return msgpack.packb(to_map(msg), use_bin_type=True)


# ---------------------------------------------------------------------------- decode


def _unpack(payload: bytes | bytearray | memoryview) -> dict[str, Any]:
    if len(payload) > MAX_PAYLOAD_BYTES:
        raise DecodeError(f"payload of {len(payload)} bytes is over the bound {MAX_PAYLOAD_BYTES}")
    try:
        d = msgpack.unpackb(payload, raw=False, strict_map_key=True, use_list=True)
    except Exception as e:  # msgpack raises many kinds (ExtraData, ValueError, UnicodeDecodeError...)
        raise DecodeError(f"not a msgpack payload: {type(e).__name__}") from None
    if type(d) is not dict:
        raise DecodeError("payload is not a msgpack map")
    return d


def _build(cls: type[M], d: dict[str, Any]) -> M:
    v = d.get("_v")
    if type(v) is not int or v not in cls.READS:
        raise DecodeError(f"{cls.TYPE} version {v!r} is not one this reader knows ({sorted(cls.READS)})")
    kwargs = {}
    for name, check in _PLANS[cls]:
        try:
            raw = d[name]
        except KeyError:
            if v < cls.__dataclass_fields__[name].metadata.get("since", 1):
                continue  # a field added after the payload's version: the dataclass default
            raise DecodeError(f"{cls.TYPE} lacks field {name!r}") from None
        kwargs[name] = check(raw)
    try:
        return cls(**kwargs)
    except (ValueError, TypeError) as e:  # cross-field checks in __post_init__
        raise DecodeError(f"{cls.TYPE}: {e}") from None


def decode(payload: bytes | bytearray | memoryview, expected: type[M]) -> M:
    """Decode a payload that must be an ``expected`` message."""
    d = _unpack(payload)
    t = d.get("_type")
    if t != expected.TYPE:
        raise DecodeError(f"expected {expected.TYPE}, got _type {t!r}")
    return _build(expected, d)


def decode_any(payload: bytes | bytearray | memoryview) -> Message:
    """Decode a payload of any known message type (for tools such as ``agv echo``)."""
    d = _unpack(payload)
    t = d.get("_type")
    cls = BY_TYPE.get(t) if type(t) is str else None
    if cls is None:
        raise DecodeError(f"unknown _type {t!r}")
    return _build(cls, d)


def to_jsonable(msg: Message, max_items: int = 16) -> dict[str, Any]:
    """A JSON-friendly view of a message; long arrays are summarised for display."""
    out: dict[str, Any] = {"_type": msg.TYPE, "_v": msg.VERSION}
    for f in dataclasses.fields(msg):
        v = getattr(msg, f.name)
        if isinstance(v, np.ndarray):
            flat = v.reshape(-1)
            vals = [None if not math.isfinite(float(x)) else round(float(x), 4) for x in flat[:max_items]]
            out[f.name] = {"shape": list(v.shape), "dtype": v.dtype.str, "head": vals}
        elif isinstance(v, bytes):
            out[f.name] = f"<{len(v)} bytes>"
        else:
            out[f.name] = v
    return out
