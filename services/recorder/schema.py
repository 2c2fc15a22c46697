"""Schema records of the recorder's mcap files: a JSON description of each message type.

Every channel of a bifrost recording carries ``message_encoding="msgpack"`` and points at a
schema whose name is the message's ``SCHEMA`` (``bifrost.KeypointFrame``) and whose data is
a JSON document describing the wire layout (field names, scalar types, array dtypes and
shapes, schema version). The encoding string of those schema records is
``"bifrost.msgpack-json"``: not one of mcap's well-known schema encodings, so a generic
viewer shows raw bytes, while bifrost's reader (and anyone reading the JSON) can decode.
"""

from __future__ import annotations

import dataclasses
import json
import typing

from common.messages import SCHEMAS, Message

__all__ = ["MESSAGE_ENCODING", "REJECTED_PREFIX", "SCHEMA_ENCODING", "describe", "schema_data"]

MESSAGE_ENCODING = "msgpack"
SCHEMA_ENCODING = "bifrost.msgpack-json"
#: Channel topic prefix of payloads the recorder could not decode (kept raw, see service.py).
REJECTED_PREFIX = "_rejected/"


def describe(cls: type[Message]) -> dict:
    """A JSON-able description of one message type's wire layout."""
    hints = typing.get_type_hints(cls)
    fields = {}
    for f in dataclasses.fields(cls):
        spec = cls.ARRAYS.get(f.name)
        if spec is not None:
            fields[f.name] = {
                "kind": "array",
                "dtype": spec.dtype,
                "shape": list(spec.shape),
                "quat_wxyz": spec.quat,
                "finite": spec.finite,
                "optional": spec.optional,
                "wire": "map {dtype: str, shape: [int], data: bin (raw, C order)}",
            }
        else:
            fields[f.name] = {"kind": "scalar", "type": str(hints.get(f.name, f.type))}
    return {
        "schema": cls.SCHEMA,
        "version": cls.VERSION,
        "encoding": "msgpack map; keys 'schema' and 'v' carry name and version",
        "doc": (cls.__doc__ or "").strip().splitlines()[0] if cls.__doc__ else "",
        "fields": fields,
    }


def schema_data(name: str) -> bytes:
    """Schema record data for a known schema name (raises KeyError for unknown ones)."""
    return json.dumps(describe(SCHEMAS[name]), sort_keys=True).encode()
