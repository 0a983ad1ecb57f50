"""Decode Foxglove messages with nothing but the schema they came with (tests only).

protobuf: the schema is a FileDescriptorSet (as foxglove-sdk sends it in an advertisement, base64, or
writes it in an MCAP schema record); google.protobuf builds the message class from it alone. json: the
message is JSON and its jsonschema's required properties must be there with the declared types.
"""

from __future__ import annotations

import json
from typing import Any

from google.protobuf import descriptor_pb2, descriptor_pool, json_format, message_factory

_JSON_TYPES = {"number": (int, float), "integer": int, "string": str, "array": list, "object": dict}


def protobuf_decoder(schema_name: str, fds: bytes):
    """A function bytes -> the protobuf message ``schema_name`` (a class built from ``fds`` alone)."""
    files = descriptor_pb2.FileDescriptorSet.FromString(fds).file
    pool = descriptor_pool.DescriptorPool()
    pending = list(files)
    while pending:  # add each file after its dependencies, in whatever order the set lists them
        added = [f for f in pending if all(_has(pool, d) for d in f.dependency)]
        if not added:
            raise ValueError(f"unresolvable dependencies in {[f.name for f in pending]}")
        for f in added:
            pool.Add(f)
            pending.remove(f)
    cls = message_factory.GetMessageClass(pool.FindMessageTypeByName(schema_name))

    def decode(data: bytes) -> Any:
        return cls.FromString(data)

    return decode


def as_dict(msg: Any) -> dict[str, Any]:
    """A decoded protobuf message as a dict (proto field names; every field, set or not)."""
    return json_format.MessageToDict(msg, preserving_proto_field_name=True,
                                     always_print_fields_with_no_presence=True)


def _has(pool: descriptor_pool.DescriptorPool, name: str) -> bool:
    try:
        pool.FindFileByName(name)
        return True
    except KeyError:
        return False


def json_decoder(schema: bytes | str):
    """bytes -> dict, checked against the schema's required properties and their types."""
    s = json.loads(schema)

    def decode(data: bytes) -> dict[str, Any]:
        obj = json.loads(data)
        assert isinstance(obj, dict), obj
        for name in s.get("required", []):
            assert name in obj, f"{s.get('title')}: {name} missing"
        for name, prop in s.get("properties", {}).items():
            kind = _JSON_TYPES.get(prop.get("type"))
            if name in obj and kind is not None and obj[name] is not None:
                assert isinstance(obj[name], kind) and not isinstance(obj[name], bool), (name, obj[name])
            if "enum" in prop and name in obj:
                assert obj[name] in prop["enum"], (name, obj[name])
        return obj

    return decode


def decoder(schema_name: str, schema_encoding: str, schema: bytes):
    if schema_encoding == "protobuf":
        return protobuf_decoder(schema_name, schema)
    if schema_encoding == "jsonschema":
        return json_decoder(schema)
    raise ValueError(f"no decoder for schema encoding {schema_encoding!r}")
