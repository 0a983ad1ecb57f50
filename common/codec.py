"""The msgpack envelope of DESIGN.md section 2, with strict validation.

``encode(msg)`` gives ``{"_type": TYPE, "_v": VERSION, **fields}``; a numpy array is the map
``{"dtype": "<f4", "shape": [..], "data": <bin>}``. ``decode(payload, Expected)`` checks everything a
hostile or buggy peer could get wrong and raises only :class:`DecodeError`.
"""

from __future__ import annotations

import dataclasses
import math
import sys
from collections.abc import Callable
from typing import Annotated, Any, Literal, TypeVar

import msgpack
import msgspec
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


def _array_field_lines(env: dict[str, Any], i: int, name: str, dtype: np.dtype, dtype_test: str,
                       fast: str) -> list[str]:
    """A generated encoder's lines for array field ``name`` (the i-th): ``fast`` (an expression of
    ``a``) for an ndarray of the field's dtype (``a.dtype <dtype_test> dt<i>``), else _array_map."""
    env[f"dt{i}"] = dtype
    return [f"    a = g[{name!r}]",
            f"    if type(a) is ndarray and a.ndim and a.dtype {dtype_test} dt{i}:",
            f"        x{i} = {fast}",
            "    else:",
            f"        x{i} = _array_map(a, dt{i})"]


def _compile_to_map(cls: type[Message]) -> Callable[[Message], dict[str, Any]]:
    env: dict[str, Any] = {"ndarray": np.ndarray, "np_generic": np.generic, "_array_map": _array_map,
                           "PLAIN": _PLAIN, "T": cls.TYPE, "V": cls.VERSION}
    lines = ["def to_map(msg):", "    g = msg.__dict__"]
    items = ['"_type": T', '"_v": V']
    for i, (name, _) in enumerate(_PLANS[cls]):
        meta = cls.__dataclass_fields__[name].metadata
        if "array" in meta:
            dtype = meta["array"][0]
            # tobytes() writes C order whatever the layout, as _array_map's copy would
            lines += _array_field_lines(env, i, name, dtype, "==",
                                        f"{{'dtype': {dtype.str!r}, 'shape': list(a.shape), 'data': a.tobytes()}}")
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


# msgspec's encoder writes the same bytes as msgpack's Packer(use_bin_type=True) for every value a
# map above holds (the smallest int and str/bin/map header, a float as float64; tests/unit/test_codec.py
# compares them), in C and with a fresh buffer per call (a failed encode leaves nothing behind). It is
# stateless, so one serves every thread.
_pack = msgspec.msgpack.Encoder().encode


_OutArray = msgspec.defstruct("_OutArray", [("dtype", str), ("shape", tuple), ("data", bytes)], gc=False)


def _compile_lean_encode(cls: type[Message]) -> Callable[[Message], bytes]:
    """encode through a msgspec Struct of the envelope (its fields in the map's order, under the map's
    keys, so the same bytes as the map: msgspec writes a Struct as that map), without the per-field
    numpy scalar tests of to_map: msgspec refuses a numpy scalar (TypeError, np.float64 included),
    and :func:`encode` then takes the full to_map. A Struct's keys are encoded once, not per call."""
    plan = _PLANS[cls]
    spec = [("t_", object, msgspec.field(name="_type")), ("v_", object, msgspec.field(name="_v"))]
    spec += [(f"f{i}", object, msgspec.field(name=name)) for i, (name, _) in enumerate(plan)]
    env: dict[str, Any] = {"ndarray": np.ndarray, "_array_map": _array_map, "T": cls.TYPE, "V": cls.VERSION,
                           "Out": msgspec.defstruct(f"_Out_{cls.__name__}", spec, gc=False),
                           "OutArray": _OutArray, "pack": _pack}
    lines = ["def lean_encode(msg):", "    g = msg.__dict__"]
    args = ["T", "V"]
    for i, (name, _) in enumerate(plan):
        meta = cls.__dataclass_fields__[name].metadata
        if "array" in meta:
            dtype = meta["array"][0]
            # a builtin dtype is one object; any other equal one takes _array_map (same bytes)
            lines += _array_field_lines(env, i, name, dtype, "is", f"OutArray({dtype.str!r}, a.shape, a.tobytes())")
            args.append(f"x{i}")
        else:
            args.append(f"g[{name!r}]")
    lines.append(f"    return pack(Out({', '.join(args)}))")
    exec("\n".join(lines), env)  # noqa: S102 - our own field names, as dataclasses does
    return env["lean_encode"]


def encode(msg: Message) -> bytes:
    cls = type(msg)
    try:
        return _LEAN_ENCODE[cls](msg)
    except TypeError:  # a numpy scalar in a plain field (or a value neither encoder takes: it raises again)
        return _pack(_TO_MAP[cls](msg))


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


# ---------------------------------------------------------------------------- msgspec fast paths
# The decoder a subscriber runs. Per class, a msgspec Struct of the envelope as it comes (``_type``,
# ``_v`` one of the versions with every field, each field's type, a float finite, a string within
# MAX_STRING or one of its choices, an array map with exactly dtype, shape and data, no other key) is
# decoded and checked in C in one pass; the rest (an array's length against its shape, the bounds,
# non-finite values, __post_init__) is a few lines of Python, as the compiled builds above. Whatever
# does not pass (an older version, a missing or odd field, anything msgspec refuses) is decoded again
# by the msgpack path above, which gives the precise error, or the message where that path accepts
# what this one does not take (an extra key, an older version's payload). So this path accepts a
# subset of what that one accepts and gives the same message for it (tests/unit/test_codec.py holds
# them to the same outcome); it costs half that one's time in a tight loop and about two thirds just
# after a thread wake (the caches cold), where a node meets a message.

_FLOAT_MAX = sys.float_info.max
_FINITE = Annotated[float, msgspec.Meta(ge=-_FLOAT_MAX, le=_FLOAT_MAX)]  # NaN and inf fail both bounds
_ARRAY_STRUCTS: dict[tuple[str, int], type] = {}


def _array_struct(dtype: np.dtype, ndim: int) -> type:
    key = (dtype.str, ndim)
    if key not in _ARRAY_STRUCTS:
        dim = Annotated[int, msgspec.Meta(ge=0)]
        _ARRAY_STRUCTS[key] = msgspec.defstruct(
            f"_Array_{dtype.str}_{ndim}", [("dtype", Literal[dtype.str]), ("shape", tuple[(dim,) * ndim]),
                                            ("data", bytes)], forbid_unknown_fields=True)
    return _ARRAY_STRUCTS[key]


def _compile_fast_decoder(cls: type[Message]) -> Callable[[bytes | bytearray | memoryview], Message]:
    plan, fields = _PLANS[cls], cls.__dataclass_fields__
    since = max((f.metadata.get("since", 1) for f in fields.values()), default=1)
    versions = tuple(sorted(v for v in cls.READS if v >= since))  # the versions that carry every field
    # ``_type`` a field, not the Struct's tag: msgspec takes a missing tag outside a union
    spec: list[tuple[str, Any, Any]] = [("t_", Literal[cls.TYPE], msgspec.field(name="_type")),
                                        ("v_", Literal[versions], msgspec.field(name="_v"))]
    env: dict[str, Any] = {"cls": cls, "new": object.__new__, "slow": _SLOW_DECODERS[cls],
                           "MAX_PAYLOAD_BYTES": MAX_PAYLOAD_BYTES,
                           "MAX_ARRAY_ELEMENTS": MAX_ARRAY_ELEMENTS, "frombuffer": np.frombuffer,
                           "isfinite": np.isfinite, "MsgspecError": msgspec.MsgspecError}
    lines = ["def decode_one(payload):",
             "    if len(payload) > MAX_PAYLOAD_BYTES:",
             "        return slow(payload)",
             "    try:",
             "        s = dec(payload)",
             "    except MsgspecError:",
             "        return slow(payload)"]
    names = []
    for i, (name, _) in enumerate(plan):
        meta, kind = fields[name].metadata, _kind(fields[name])
        attr = f"f{i}"  # a Struct field of any name (ours might clash with a Struct's own attributes)
        x = f"x{i}"
        names.append((name, x))
        if kind == "array":
            dtype, ndim, cols, finite = meta["array"]
            spec.append((attr, _array_struct(dtype, ndim), msgspec.field(name=name)))
            env[f"dt{i}"] = dtype
            lines.append(f"    a = s.{attr}")
            if ndim == 1:
                lines.append("    n_ = a.shape[0]")
            else:
                lines += ["    n_ = 1", "    for d_ in a.shape:", "        n_ *= d_"]
            test = f"n_ > MAX_ARRAY_ELEMENTS or len(a.data) != n_ * {dtype.itemsize}"
            if cols is not None:
                test += f" or a.shape[-1] != {cols}"
            lines += [f"    if {test}:", "        return slow(payload)",
                      f"    {x} = frombuffer(a.data, dt{i})"]
            if ndim != 1:
                lines.append(f"    {x} = {x}.reshape(a.shape)")
            if finite and dtype.kind == "f":
                lines += [f"    if n_ and not isfinite({x}).all():", "        return slow(payload)"]
            continue
        if kind == "float":
            t: Any = _FINITE
        elif kind == "int":
            t = int
        elif kind == "str":
            choices = meta.get("choice")
            t = (Literal[tuple(sorted(choices))] if choices is not None
                 else Annotated[str, msgspec.Meta(max_length=MAX_STRING)])
        else:
            t = bytes
        spec.append((attr, t, msgspec.field(name=name)))
        lines.append(f"    {x} = s.{attr}")
    lines += ["    obj = new(cls)",
              f"    obj.__dict__.update({', '.join(f'{n}={x}' for n, x in names)})"]
    if hasattr(cls, "__post_init__"):
        env["post"] = cls.__post_init__
        lines += ["    try:", "        post(obj)", "    except (ValueError, TypeError):",
                  "        return slow(payload)"]
    lines.append("    return obj")
    struct = msgspec.defstruct(f"_Wire_{cls.__name__}", spec, forbid_unknown_fields=True)
    env["dec"] = msgspec.msgpack.Decoder(struct).decode
    exec("\n".join(lines), env)  # noqa: S102 - our own field names, as dataclasses does
    return env["decode_one"]


def decode_any(payload: bytes | bytearray | memoryview) -> Message:
    """Decode a payload of any known message type (for tools such as ``agv echo``)."""
    d = _unpack(payload)
    t = d.get("_type")
    cls = BY_TYPE.get(t) if type(t) is str else None
    if cls is None:
        raise DecodeError(f"unknown _type {t!r}")
    return _BUILD[cls](d)


_TO_MAP = {cls: _compile_to_map(cls) for cls in _PLANS}
_LEAN_ENCODE = {cls: _compile_lean_encode(cls) for cls in _PLANS}
_BUILD = {cls: _compile_build(cls) for cls in _PLANS}
_SLOW_DECODERS = {cls: _compile_decoder(cls) for cls in _PLANS}  # the reference the fast ones match
_DECODERS = {cls: _compile_fast_decoder(cls) for cls in _PLANS}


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
