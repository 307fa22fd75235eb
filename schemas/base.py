"""Base class of every bus message and the wire codec.

Every message has a schema name and version. On the wire a message is a small
binary envelope: ``LMU1``, the header length (u32, little endian), the JSON header,
then the raw bytes of every ``bytes`` field in order. Bytes fields are replaced in the
JSON by ``{"$blob": i}`` so a 36 MB raw frame is never base64-encoded on the hot path.
MCAP recordings use plain JSON with base64 (see ``to_json_dict``) because that is what
Foxglove and other tools open.
"""

from __future__ import annotations

import base64
import json
import struct
from typing import Any, ClassVar, Self

import pydantic_core
from pydantic import BaseModel, ConfigDict

MAGIC = b"LMU1"
_HEADER = struct.Struct("<4sI")


class WireError(ValueError):
    """A payload that is not a valid envelope for the expected message."""


class Message(BaseModel):
    """A typed message that crosses a process or device boundary."""

    model_config = ConfigDict(extra="forbid", frozen=False, ser_json_bytes="base64", val_json_bytes="base64")

    schema_name: ClassVar[str] = "lmuav.Message"
    schema_version: ClassVar[int] = 1

    @classmethod
    def full_schema_name(cls) -> str:
        return f"{cls.schema_name}.v{cls.schema_version}"

    @classmethod
    def json_schema(cls) -> dict[str, Any]:
        """JSON Schema of the JSON form (bytes as base64 strings with contentEncoding)."""
        schema = cls.model_json_schema(mode="serialization")
        schema["title"] = cls.full_schema_name()
        _mark_base64(schema)
        return schema

    def to_wire(self) -> bytes:
        return b"".join(self.wire_parts())

    def wire_parts(self) -> list[bytes]:
        """The envelope as pieces (header, then each blob uncopied): the bus writes them straight
        into a shared-memory buffer instead of joining them first."""
        blobs: list[bytes] = []
        header = _extract_blobs(self.model_dump(mode="python"), blobs)
        head = json.dumps({"schema": self.full_schema_name(), "data": header}, separators=(",", ":")).encode()
        return [_HEADER.pack(MAGIC, len(head)) + head, *blobs]

    @classmethod
    def from_wire(cls, payload: bytes | bytearray | memoryview, blobs: bytes | None = None) -> Self:
        """Decode and validate an envelope. ``blobs``: the bytes fields when they travel apart from
        the header (the bus sends one large blob as the Zenoh payload, the header as its
        attachment); a blob that is all of ``blobs`` is used as it is, without a copy."""
        view = memoryview(payload)
        if len(view) < _HEADER.size:
            raise WireError(f"payload of {len(view)} bytes is shorter than the envelope header")
        magic, head_len = _HEADER.unpack_from(view, 0)
        if magic != MAGIC:
            raise WireError("payload does not start with the LMU1 envelope")
        end = _HEADER.size + head_len
        if end > len(view):
            raise WireError(f"header length {head_len} runs past the payload ({len(view)} bytes)")
        try:
            head = json.loads(bytes(view[_HEADER.size:end]))
        except (UnicodeDecodeError, json.JSONDecodeError) as exc:
            raise WireError(f"header is not JSON: {exc}") from exc
        if not isinstance(head, dict) or "data" not in head:
            raise WireError("header lacks 'data'")
        schema = head.get("schema")
        if schema != cls.full_schema_name():
            raise WireError(f"schema {schema!r} where {cls.full_schema_name()!r} was expected")
        if blobs is None:
            data = _insert_blobs(head["data"], payload, view, [end])
        else:
            data = _insert_blobs(head["data"], blobs, memoryview(blobs), [0])
        return cls.model_validate(data)

    def to_json_dict(self) -> dict[str, Any]:
        """The JSON form used in MCAP files: bytes as standard base64 text (RFC 4648 section 4).

        pydantic's own JSON writes URL-safe base64, which JSON Schema's ``contentEncoding: base64``
        and Foxglove do not read; validation accepts both alphabets.
        """
        return pydantic_core.to_jsonable_python(_standard_base64(self.model_dump(mode="python")))

    def to_json_bytes(self) -> bytes:
        """``to_json_dict`` serialised: one MCAP message body."""
        return pydantic_core.to_json(_standard_base64(self.model_dump(mode="python")))

    @classmethod
    def from_json_bytes(cls, data: bytes | str) -> Self:
        return cls.model_validate_json(data)


def _extract_blobs(value: Any, blobs: list[bytes]) -> Any:
    if isinstance(value, bytes | bytearray | memoryview):
        blobs.append(bytes(value))
        return {"$blob": len(blobs) - 1, "len": len(value)}
    if isinstance(value, dict):
        return {k: _extract_blobs(v, blobs) for k, v in value.items()}
    if isinstance(value, list | tuple):
        return [_extract_blobs(v, blobs) for v in value]
    return value


def _insert_blobs(value: Any, source: Any, view: memoryview, offset: list[int]) -> Any:
    if isinstance(value, dict):
        if "$blob" in value and "len" in value and len(value) == 2:
            n = value["len"]
            if not isinstance(n, int) or n < 0 or offset[0] + n > len(view):
                raise WireError("blob runs past the end of the payload")
            whole = offset[0] == 0 and n == len(view) and isinstance(source, bytes)
            blob = source if whole else bytes(view[offset[0]:offset[0] + n])
            offset[0] += n
            return blob
        return {k: _insert_blobs(v, source, view, offset) for k, v in value.items()}
    if isinstance(value, list):
        return [_insert_blobs(v, source, view, offset) for v in value]
    return value


def _standard_base64(value: Any) -> Any:
    if isinstance(value, bytes | bytearray | memoryview):
        return base64.b64encode(value).decode()
    if isinstance(value, dict):
        return {k: _standard_base64(v) for k, v in value.items()}
    if isinstance(value, list | tuple):
        return [_standard_base64(v) for v in value]
    return value


def _mark_base64(schema: Any) -> None:
    """pydantic writes bytes as format 'base64'; JSON Schema says contentEncoding."""
    if isinstance(schema, dict):
        if schema.get("type") == "string" and schema.get("format") in ("base64", "binary", "base64url"):
            schema.pop("format", None)
            schema["contentEncoding"] = "base64"
        for v in schema.values():
            _mark_base64(v)
    elif isinstance(schema, list):
        for v in schema:
            _mark_base64(v)


def b64(data: bytes) -> str:
    return base64.b64encode(data).decode()
