"""The msgpack envelope of DESIGN.md section 2, with strict validation.

``encode(msg)`` gives ``{"_type": TYPE, "_v": VERSION, **fields}``; a numpy array is the map
``{"dtype": "<f4", "shape": [..], "data": <bin>}``. ``decode(payload, Expected)`` checks everything a
hostile or buggy peer could get wrong and raises only :class:`DecodeError`.
"""

from __future__ import annotations

import dataclasses
import math
import threading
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
    check_finite = finite and is_float
    frombuffer, isfinite = np.frombuffer, np.isfinite

    def slow(v: Any) -> np.ndarray:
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
        arr = frombuffer(data, dtype).reshape(shape)
        if check_finite and n and not isfinite(arr).all():
            raise DecodeError(f"field {name!r} has non-finite values")
        return arr

    if ndim != 1:
        return slow

    def check(v: Any) -> np.ndarray:
        # the common case (a 1-D array, as every scan's ranges) in a few tests; anything unusual
        # takes the full checks above, which raise the precise error
        if type(v) is dict and len(v) == 3:
            shape, data = v.get("shape"), v.get("data")
            if (type(shape) is list and len(shape) == 1 and type(data) is bytes and v.get("dtype") == dtype_str
                    and type(n := shape[0]) is int and 0 <= n <= MAX_ARRAY_ELEMENTS
                    and len(data) == n * itemsize and (cols is None or n == cols)):
                arr = frombuffer(data, dtype)
                if check_finite and n and not isfinite(arr).all():
                    raise DecodeError(f"field {name!r} has non-finite values")
                return arr
        return slow(v)

    return check


def _kind(f: dataclasses.Field) -> str:
    if "array" in f.metadata:
        return "array"
    for kind, t in (("float", float), ("int", int), ("str", str), ("bytes", bytes)):
        if f.type in (kind, t):
            return kind
    raise TypeError(f"unsupported field type {f.type!r}")  # pragma: no cover - an error in messages.py


def _plan(cls: type[Message]) -> tuple[tuple[str, Callable[[Any], Any]], ...]:
    plan = []
    for f in dataclasses.fields(cls):
        meta = f.metadata
        try:
            kind = _kind(f)
        except TypeError as e:  # pragma: no cover - a programming error in messages.py
            raise TypeError(f"{cls.__name__}.{f.name}: {e}") from None
        if kind == "array":
            checker = _check_array(f.name, *meta["array"])
        elif kind == "float":
            checker = _check_float(f.name)
        elif kind == "int":
            checker = _check_int(f.name)
        elif kind == "str":
            checker = _check_str(f.name, meta.get("choice"))
        else:
            checker = _check_bytes(f.name)
        plan.append((f.name, checker))
    return tuple(plan)


_PLANS = {cls: _plan(cls) for cls in BY_TYPE.values()}
_ARRAY_FIELDS = {cls: tuple(n for n, _ in _PLANS[cls] if "array" in cls.__dataclass_fields__[n].metadata)
                 for cls in _PLANS}


# ---------------------------------------------------------------------------- compiled fast paths
# A LaserScan's eight fields through the generic loops above cost more than msgpack itself (a
# checker call, a metadata lookup and a dataclass __init__ per field). So each class also gets an
# encoder and a decoder written out for its fields, as dataclasses writes __init__: the common case
# is a few inline type tests, and anything unusual falls back to the generic checkers, which raise
# the same errors in the same order. tests/unit/test_codec.py holds both paths to the same bytes
# and the same errors.

_PLAIN = frozenset({float, int, str, bytes, bool})


def _compile_to_map(cls: type[Message]) -> Callable[[Message], dict[str, Any]]:
    env: dict[str, Any] = {"ndarray": np.ndarray, "np_generic": np.generic, "_array_map": _array_map,
                           "PLAIN": _PLAIN, "T": cls.TYPE, "V": cls.VERSION}
    lines = ["def to_map(msg):", "    g = msg.__dict__"]
    items = ['"_type": T', '"_v": V']
    for i, (name, _) in enumerate(_PLANS[cls]):
        meta = cls.__dataclass_fields__[name].metadata
        if "array" in meta:
            dtype = meta["array"][0]
            env[f"dt{i}"] = dtype
            lines += [f"    a = g[{name!r}]",
                      # tobytes() writes C order whatever the layout, as _array_map's copy would
                      f"    if type(a) is ndarray and a.ndim and a.dtype == dt{i}:",
                      f"        x{i} = {{'dtype': {dtype.str!r}, 'shape': list(a.shape), 'data': a.tobytes()}}",
                      "    else:",
                      f"        x{i} = _array_map(a, dt{i})"]
        else:
            lines += [f"    x{i} = g[{name!r}]",
                      f"    if type(x{i}) not in PLAIN and isinstance(x{i}, np_generic):",
                      f"        x{i} = x{i}.item()"]
        items.append(f"{name!r}: x{i}")
    lines.append("    return {" + ", ".join(items) + "}")
    exec("\n".join(lines), env)  # noqa: S102 - our own field names, as dataclasses does
    return env["to_map"]


def _compile_build(cls: type[Message]) -> Callable[[dict[str, Any]], Message]:
    plan = _PLANS[cls]
    env: dict[str, Any] = {"cls": cls, "READS": cls.READS, "slow": _build, "new": object.__new__,
                           "DecodeError": DecodeError, "MAX_STRING": MAX_STRING,
                           "MAX_ARRAY_ELEMENTS": MAX_ARRAY_ELEMENTS, "frombuffer": np.frombuffer}
    names = [name for name, _ in plan]
    xs = [f"x{i}" for i in range(len(plan))]
    lines = ["def build(d):",
             "    v = d.get('_v')",
             "    if type(v) is not int or v not in READS:",
             "        return slow(cls, d)",  # raises the version error
             "    try:",
             f"        {', '.join(xs) + ','} = {', '.join(f'd[{n!r}]' for n in names) + ','}",
             "    except KeyError:",
             "        return slow(cls, d)"]  # an older version's default, or the missing field's error
    for i, (name, check) in enumerate(plan):
        env[f"c{i}"] = check
        meta = cls.__dataclass_fields__[name].metadata
        kind = _kind(cls.__dataclass_fields__[name])
        x = f"x{i}"
        if kind == "array":
            dtype, ndim, cols, finite = meta["array"]
            if ndim == 1 and not (finite and dtype.kind == "f"):  # a scan's ranges: inline
                env[f"dt{i}"] = dtype
                lines += [f"    if (type({x}) is dict and len({x}) == 3 and type(s_ := {x}.get('shape')) is list",
                          f"            and len(s_) == 1 and type(b_ := {x}.get('data')) is bytes",
                          f"            and {x}.get('dtype') == {dtype.str!r} and type(n_ := s_[0]) is int",
                          f"            and 0 <= n_ <= MAX_ARRAY_ELEMENTS and len(b_) == n_ * {dtype.itemsize}"
                          + (f" and n_ == {cols}" if cols is not None else "") + "):",
                          f"        {x} = frombuffer(b_, dt{i})",
                          "    else:",
                          f"        {x} = c{i}({x})"]
            else:
                lines.append(f"    {x} = c{i}({x})")
            continue
        if kind == "float":  # x - x is 0.0 for a finite float only (inf and nan give nan)
            test = f"type({x}) is not float or {x} - {x} != 0.0"
        elif kind == "str":
            test = f"type({x}) is not str or len({x}) > MAX_STRING"
            if meta.get("choice") is not None:
                env[f"ch{i}"] = meta["choice"]
                test += f" or {x} not in ch{i}"
        else:
            test = f"type({x}) is not {kind}"
        lines += [f"    if {test}:", f"        {x} = c{i}({x})"]  # converts (an int for a float) or raises
    lines += ["    obj = new(cls)",  # a frozen dataclass's __init__ only sets the fields: set them at once
              f"    obj.__dict__.update({', '.join(f'{n}={x}' for n, x in zip(names, xs))})"]
    if hasattr(cls, "__post_init__"):
        env["post"] = cls.__post_init__
        env["T"] = cls.TYPE
        lines += ["    try:", "        post(obj)", "    except (ValueError, TypeError) as e:",
                  "        raise DecodeError(f'{T}: {e}') from None"]
    lines.append("    return obj")
    exec("\n".join(lines), env)  # noqa: S102
    return env["build"]


# ---------------------------------------------------------------------------- encode


def _array_map(a: np.ndarray, dtype: np.dtype) -> dict[str, Any]:
    a = np.ascontiguousarray(a, dtype=dtype)
    return {"dtype": dtype.str, "shape": list(a.shape), "data": a.tobytes()}


def _to_map_generic(msg: Message) -> dict[str, Any]:
    """The reference encoder the compiled ones must match (tests compare them)."""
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


def to_map(msg: Message) -> dict[str, Any]:
    return _TO_MAP[type(msg)](msg)


_PACKERS = threading.local()


def encode(msg: Message) -> bytes:
    # one Packer per thread, kept: msgpack.packb builds a new one per call, 256 KiB buffer and all
    # (a Packer resets itself after a failed pack, so a bad message leaves nothing behind)
    try:
        pack = _PACKERS.pack
    except AttributeError:
        pack = _PACKERS.pack = msgpack.Packer(use_bin_type=True).pack
    return pack(_TO_MAP[type(msg)](msg))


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
    return _DECODERS[expected](payload)  # type: ignore[return-value]


def decoder(expected: type[M]) -> Callable[[bytes | bytearray | memoryview], M]:
    """``decode(payload, expected)`` as one function of the payload (a subscriber's, per message)."""
    return _DECODERS[expected]  # type: ignore[return-value]


def _compile_decoder(cls: type[Message]) -> Callable[[bytes | bytearray | memoryview], Message]:
    build, type_name, unpackb = _BUILD[cls], cls.TYPE, msgpack.unpackb

    def decode_one(payload: bytes | bytearray | memoryview) -> Message:  # _unpack, inline
        if len(payload) > MAX_PAYLOAD_BYTES:
            raise DecodeError(f"payload of {len(payload)} bytes is over the bound {MAX_PAYLOAD_BYTES}")
        try:
            d = unpackb(payload, raw=False, strict_map_key=True, use_list=True)
        except Exception as e:
            raise DecodeError(f"not a msgpack payload: {type(e).__name__}") from None
        if type(d) is not dict:
            raise DecodeError("payload is not a msgpack map")
        t = d.get("_type")
        if t != type_name:
            raise DecodeError(f"expected {type_name}, got _type {t!r}")
        return build(d)

    return decode_one


def decode_any(payload: bytes | bytearray | memoryview) -> Message:
    """Decode a payload of any known message type (for tools such as ``agv echo``)."""
    d = _unpack(payload)
    t = d.get("_type")
    cls = BY_TYPE.get(t) if type(t) is str else None
    if cls is None:
        raise DecodeError(f"unknown _type {t!r}")
    return _BUILD[cls](d)


_TO_MAP = {cls: _compile_to_map(cls) for cls in _PLANS}
_BUILD = {cls: _compile_build(cls) for cls in _PLANS}
_DECODERS = {cls: _compile_decoder(cls) for cls in _PLANS}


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
