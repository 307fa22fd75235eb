"""MCAP files of bus traffic: write, read, inspect and salvage.

Files hold one channel per Zenoh key (the topic is the key), schema encoding ``jsonschema``
(``Message.json_schema()``, bytes as base64 with ``contentEncoding``) and message encoding
``json``, in zstd chunks: what Foxglove opens. ``McapLogWriter.flush()`` closes the chunk in
progress and fsyncs, so a writer flushed every half second loses at most that much to ``kill -9``;
``recover`` rebuilds a valid file from every complete message of a truncated one (those in a
chunk cut off by the end of the file too, as far as its zstd blocks arrived).
"""

from __future__ import annotations

import io
import json
import logging
import os
import struct
import time
import zlib
from collections.abc import Iterable, Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import IO

import zenoh
import zstandard
from mcap.data_stream import ReadDataStream
from mcap.exceptions import EndOfFile, McapError
from mcap.opcode import Opcode
from mcap.reader import make_reader
from mcap.records import Channel, Chunk, Schema
from mcap.records import Message as McapMessage
from mcap.writer import MCAP0_MAGIC, CompressionType, Writer

from lmuav.errors import UserError
from schemas.base import Message
from schemas.messages import ALL_MESSAGES
from services.runtime.bus import parse_key_expr

PROFILE = ""  # no ROS profile: plain JSON messages
LIBRARY = "lmuav"

log = logging.getLogger("lmuav.mcap")

MESSAGE_BY_SCHEMA: dict[str, type[Message]] = {m.full_schema_name(): m for m in ALL_MESSAGES}


class McapFileError(UserError):
    """An MCAP file that cannot be read as a recording (names the file and what is wrong)."""


def message_type_for_schema(name: str) -> type[Message] | None:
    return MESSAGE_BY_SCHEMA.get(name)


class McapLogWriter:
    """One MCAP file: a channel per key, a schema per message type, zstd chunks."""

    def __init__(self, path: str | Path, chunk_size: int = 1 << 20) -> None:
        self.path = Path(path)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self._file: IO[bytes] = open(self.path, "wb")  # noqa: SIM115 - closed in close()
        self._writer = Writer(self._file, chunk_size=chunk_size, compression=CompressionType.ZSTD)
        self._writer.start(profile=PROFILE, library=LIBRARY)
        self._schemas: dict[str, int] = {}
        self._channels: dict[str, int] = {}
        self.messages = 0
        self.unflushed = 0
        self.closed = False

    def _channel(self, key: str, mtype: type[Message]) -> int:
        channel_id = self._channels.get(key)
        if channel_id is None:
            name = mtype.full_schema_name()
            schema_id = self._schemas.get(name)
            if schema_id is None:
                schema_id = self._writer.register_schema(
                    name=name, encoding="jsonschema", data=json.dumps(mtype.json_schema()).encode()
                )
                self._schemas[name] = schema_id
            channel_id = self._writer.register_channel(topic=key, message_encoding="json", schema_id=schema_id)
            self._channels[key] = channel_id
        return channel_id

    def write(self, key: str, message: Message, log_time_ns: int, publish_time_ns: int | None = None) -> None:
        self.write_json(key, type(message), message.to_json_bytes(), log_time_ns, publish_time_ns)

    def write_json(
        self, key: str, mtype: type[Message], data: bytes, log_time_ns: int, publish_time_ns: int | None = None
    ) -> None:
        channel_id = self._channel(key, mtype)
        self._writer.add_message(
            channel_id=channel_id,
            log_time=log_time_ns,
            publish_time=publish_time_ns if publish_time_ns is not None else log_time_ns,
            data=data,
            sequence=self.messages,
        )
        self.messages += 1
        self.unflushed += 1

    @property
    def size(self) -> int:
        return self._file.tell()

    def flush(self) -> None:
        """Write the chunk in progress and fsync: everything written so far survives ``kill -9``."""
        self._writer.flush()
        os.fsync(self._file.fileno())
        self.unflushed = 0

    def close(self) -> None:
        if self.closed:
            return
        self.closed = True
        self._writer.finish()
        self._file.flush()
        os.fsync(self._file.fileno())
        self._file.close()

    def __enter__(self) -> McapLogWriter:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


def _open(path: str | Path) -> IO[bytes]:
    try:
        return open(path, "rb")  # noqa: SIM115 - callers close it
    except OSError as exc:
        raise McapFileError(f"{path}: cannot open ({exc.strerror})") from exc


def _matches(key: str, topics: list[zenoh.KeyExpr] | None) -> bool:
    return topics is None or any(t.intersects(zenoh.KeyExpr(key)) for t in topics)


def key_filter(topics: Iterable[str] | None) -> list[zenoh.KeyExpr] | None:
    """Zenoh key expressions from user input; a malformed one is a UserError naming it."""
    if not topics:
        return None
    return [parse_key_expr(t, "--topics") for t in topics]


def _decode(path: str | Path, schema: Schema | None, topic: str, log_time: int, data: bytes) -> Message:
    mtype = message_type_for_schema(schema.name) if schema is not None else None
    if mtype is None:
        raise McapFileError(
            f"{path}: topic {topic} has schema {getattr(schema, 'name', None)!r} that no lmuav message has"
        )
    try:
        return mtype.model_validate_json(data)
    except ValueError as exc:
        raise McapFileError(
            f"{path}: message on {topic} at log time {log_time} ns does not validate "
            f"as {mtype.full_schema_name()}: {str(exc).splitlines()[0]}"
        ) from exc


def iter_recorded(
    path: str | Path, topics: Iterable[str] | None = None
) -> Iterator[tuple[str, int, Message]]:
    """``(key, log_time_ns, message)`` for every message of a recording.

    A finished file is read in log-time order through its index. A file without a summary (the
    recorder is still writing it, or it was cut off) is read in file order up to its last
    complete message, with a warning; one with no readable message at all raises. ``topics`` are
    Zenoh key expressions (``observer/**``). A message that does not validate raises
    McapFileError naming the file, the topic and the time.
    """
    exprs = key_filter(topics)
    with _open(path) as f:
        try:
            indexed = make_reader(f).get_summary() is not None
        except (McapError, EOFError, ValueError, OSError, struct.error):
            indexed = False
        f.seek(0)
        if indexed:
            try:
                for schema, channel, msg in make_reader(f, validate_crcs=True).iter_messages(log_time_order=True):
                    if _matches(channel.topic, exprs):
                        yield channel.topic, msg.log_time, _decode(path, schema, channel.topic, msg.log_time, msg.data)
            except (McapError, EOFError, ValueError, OSError, KeyError, zstandard.ZstdError) as exc:
                if isinstance(exc, McapFileError):
                    raise
                raise McapFileError(f"{path}: damaged MCAP file ({_describe(exc)}); try `lmuav mcap recover {path}`") from exc
            return
        yield from _iter_unindexed(f, path, exprs)


def _iter_unindexed(
    f: IO[bytes], path: str | Path, exprs: list[zenoh.KeyExpr] | None
) -> Iterator[tuple[str, int, Message]]:
    schemas: dict[int, Schema] = {}
    channels: dict[int, Channel] = {}
    read = 0
    try:
        for record in _scan(f, path):
            if isinstance(record, DamagedChunk):
                log.warning("%s: chunk at byte %d skipped: %s", path, record.offset, record.problem)
            elif isinstance(record, Schema):
                schemas[record.id] = record
            elif isinstance(record, Channel):
                channels[record.id] = record
            else:
                channel = channels.get(record.channel_id)
                if channel is None:
                    raise McapFileError(f"{path}: a message refers to channel {record.channel_id}, never defined")
                read += 1
                if _matches(channel.topic, exprs):
                    schema = schemas.get(channel.schema_id)
                    yield channel.topic, record.log_time, _decode(path, schema, channel.topic, record.log_time,
                                                                  record.data)
    except (McapError, EOFError, ValueError, OSError, zstandard.ZstdError) as exc:
        if isinstance(exc, McapFileError):
            raise
        if read == 0:
            raise McapFileError(f"{path}: no complete message ({_describe(exc)})") from exc
        log.warning("%s: %s after %d messages; `lmuav mcap recover %s` writes a complete copy",
                    path, _describe(exc), read, path)


@dataclass
class TopicInfo:
    topic: str
    schema: str
    encoding: str
    count: int = 0
    first_ns: int | None = None
    last_ns: int | None = None


@dataclass
class McapInfo:
    path: Path
    size: int
    topics: dict[str, TopicInfo] = field(default_factory=dict)
    complete: bool = True
    problem: str | None = None

    @property
    def messages(self) -> int:
        return sum(t.count for t in self.topics.values())

    @property
    def start_ns(self) -> int | None:
        return min((t.first_ns for t in self.topics.values() if t.first_ns is not None), default=None)

    @property
    def end_ns(self) -> int | None:
        return max((t.last_ns for t in self.topics.values() if t.last_ns is not None), default=None)


class Truncated(McapError):
    """The file ends inside a record."""


_RECORD_HEAD = struct.Struct("<BQ")
_CHUNK_HEAD = struct.Struct("<QQQII")  # start, end, uncompressed size, crc, compression length
_RECORD_LIMIT = 4 << 30


def _read_inner(data: bytes, complete: bool) -> Iterator[Schema | Channel | McapMessage]:
    """Schemas, channels and messages in (a prefix of) a chunk's decompressed records."""
    pos = 0
    while pos + _RECORD_HEAD.size <= len(data):
        opcode, length = _RECORD_HEAD.unpack_from(data, pos)
        body_end = pos + _RECORD_HEAD.size + length
        if body_end > len(data):
            break
        stream = ReadDataStream(io.BytesIO(data[pos + _RECORD_HEAD.size:body_end]))
        if opcode == Opcode.SCHEMA:
            yield Schema.read(stream)
        elif opcode == Opcode.CHANNEL:
            yield Channel.read(stream)
        elif opcode == Opcode.MESSAGE:
            yield McapMessage.read(stream, length)
        pos = body_end
    if complete and pos != len(data):
        raise McapError(f"chunk records end {len(data) - pos} bytes early")


def _partial_chunk(body: bytes) -> Iterator[Schema | Channel | McapMessage]:
    """The complete records at the start of a chunk cut off by the end of the file."""
    if len(body) < _CHUNK_HEAD.size:
        return
    *_, compression_length = _CHUNK_HEAD.unpack_from(body, 0)
    data_at = _CHUNK_HEAD.size + compression_length + 8
    if len(body) <= data_at:
        return
    compression = body[_CHUNK_HEAD.size:_CHUNK_HEAD.size + compression_length].decode(errors="replace")
    compressed = body[data_at:]
    if compression == "zstd":
        try:  # a zstd stream yields every block it has received in full
            data = zstandard.ZstdDecompressor().decompressobj().decompress(compressed)
        except zstandard.ZstdError:
            return
    elif compression == "":
        data = compressed
    else:
        return
    yield from _read_inner(data, complete=False)


@dataclass
class DamagedChunk:
    """A complete chunk whose contents are unreadable (bad compressed data, CRC or records)."""

    offset: int
    problem: str


def _read_chunk(chunk: Chunk) -> Iterator[Schema | Channel | McapMessage]:
    if chunk.compression == "zstd":
        data = zstandard.decompress(chunk.data, chunk.uncompressed_size)
    elif chunk.compression == "":
        data = chunk.data
    else:
        raise McapError(f"chunk compression {chunk.compression!r} is not supported")
    if zlib.crc32(data) != chunk.uncompressed_crc and chunk.uncompressed_crc != 0:
        raise McapError("a chunk fails its CRC check")
    return _read_inner(data, complete=True)


def _damage(chunks: list[DamagedChunk]) -> str:
    first = chunks[0]
    return f"{len(chunks)} damaged chunk(s) skipped, the first at byte {first.offset} ({first.problem})"


def _scan(f: IO[bytes], path: str | Path) -> Iterator[Schema | Channel | McapMessage | DamagedChunk]:
    """Schemas, channels and messages of the data section in file order, salvaging the complete
    records of a chunk cut off by the end of the file, then raising Truncated. A complete chunk
    that cannot be read is reported as a DamagedChunk and skipped."""
    if f.read(len(MCAP0_MAGIC)) != MCAP0_MAGIC:
        raise McapFileError(f"{path}: not an MCAP file (no MCAP magic at the start)")
    while True:
        head = f.read(_RECORD_HEAD.size)
        if len(head) < _RECORD_HEAD.size:
            raise Truncated(f"the file ends {'inside a record header' if head else 'without a data-end record'}")
        opcode, length = _RECORD_HEAD.unpack(head)
        if length > _RECORD_LIMIT:
            raise McapError(f"a record of {length} bytes (opcode {opcode:#x}): the file is damaged here")
        if opcode == Opcode.DATA_END or opcode == Opcode.FOOTER:
            f.seek(-len(MCAP0_MAGIC), os.SEEK_END)
            if f.read(len(MCAP0_MAGIC)) != MCAP0_MAGIC:
                raise Truncated("the summary at the end is cut off (every message is intact)")
            return
        if opcode not in (Opcode.SCHEMA, Opcode.CHANNEL, Opcode.MESSAGE, Opcode.CHUNK):
            if len(f.read(length)) < length:
                raise Truncated("the file ends inside a record")
            continue
        body = f.read(length)
        if len(body) < length:
            if opcode == Opcode.CHUNK:
                yield from _partial_chunk(body)
            raise Truncated("the file ends inside a record")
        stream = ReadDataStream(io.BytesIO(body))
        if opcode == Opcode.CHUNK:
            try:
                records = list(_read_chunk(Chunk.read(stream)))
            except (McapError, EOFError, ValueError, struct.error, zstandard.ZstdError) as exc:
                # the chunk's length was intact, so the records after it can still be read
                yield DamagedChunk(f.tell() - length - _RECORD_HEAD.size, _describe(exc))
                continue
            yield from records
        elif opcode == Opcode.SCHEMA:
            yield Schema.read(stream)
        elif opcode == Opcode.CHANNEL:
            yield Channel.read(stream)
        else:
            yield McapMessage.read(stream, length)


def _describe(exc: BaseException) -> str:
    if isinstance(exc, Truncated):
        return f"{exc} (truncated)"
    if isinstance(exc, EndOfFile | EOFError):
        return "the file ends inside a record (truncated)"
    return f"{type(exc).__name__}: {exc}"


def info(path: str | Path) -> McapInfo:
    """Topics, message counts and time ranges; a truncated file is scanned up to where it breaks."""
    size = Path(path).stat().st_size if Path(path).exists() else 0
    result = McapInfo(Path(path), size)
    schemas: dict[int, Schema] = {}
    channels: dict[int, TopicInfo] = {}
    damaged: list[DamagedChunk] = []
    with _open(path) as f:
        try:
            for record in _scan(f, path):
                if isinstance(record, DamagedChunk):
                    damaged.append(record)
                elif isinstance(record, Schema):
                    schemas[record.id] = record
                elif isinstance(record, Channel):
                    schema = schemas.get(record.schema_id)
                    ti = result.topics.setdefault(
                        record.topic,
                        TopicInfo(record.topic, schema.name if schema else "", record.message_encoding),
                    )
                    channels[record.id] = ti
                else:
                    ti = channels[record.channel_id]
                    ti.count += 1
                    ti.first_ns = record.log_time if ti.first_ns is None else min(ti.first_ns, record.log_time)
                    ti.last_ns = record.log_time if ti.last_ns is None else max(ti.last_ns, record.log_time)
        except (McapError, EOFError, ValueError, OSError, KeyError, zstandard.ZstdError) as exc:
            result.complete = False
            result.problem = _describe(exc)
    if damaged:
        result.complete = False
        result.problem = "; ".join(p for p in (_damage(damaged), result.problem) if p)
    return result


@dataclass
class RecoverReport:
    source: Path
    output: Path
    messages: int
    channels: int
    complete: bool
    problem: str | None


def recover(source: str | Path, output: str | Path) -> RecoverReport:
    """Copy every complete message of ``source`` (truncated or not) into a new valid MCAP file."""
    source, output = Path(source), Path(output)
    if source.resolve() == output.resolve():
        raise UserError(f"{output}: recover writes a new file; choose an output other than the source")
    problem: str | None = None
    count = 0
    with _open(source) as f:
        if f.read(len(MCAP0_MAGIC)) != MCAP0_MAGIC:
            raise McapFileError(f"{source}: not an MCAP file (no MCAP magic at the start)")
    try:
        out_file = open(output, "wb")  # noqa: SIM115 - closed by the with below
    except OSError as exc:
        raise UserError(f"{output}: cannot write ({exc.strerror or exc})") from exc
    with _open(source) as f, out_file as out:
        writer = Writer(out, compression=CompressionType.ZSTD)
        writer.start(profile=PROFILE, library=LIBRARY)
        schema_ids: dict[int, int] = {}
        channel_ids: dict[int, int] = {}
        damaged: list[DamagedChunk] = []
        try:
            for record in _scan(f, source):
                if isinstance(record, DamagedChunk):
                    damaged.append(record)
                elif isinstance(record, Schema):
                    if record.id not in schema_ids:
                        schema_ids[record.id] = writer.register_schema(record.name, record.encoding, record.data)
                elif isinstance(record, Channel):
                    if record.id not in channel_ids:
                        channel_ids[record.id] = writer.register_channel(
                            record.topic, record.message_encoding, schema_ids.get(record.schema_id, 0),
                            record.metadata,
                        )
                elif record.channel_id in channel_ids:
                    writer.add_message(
                        channel_ids[record.channel_id], record.log_time, record.data, record.publish_time,
                        record.sequence,
                    )
                    count += 1
        except (McapError, EOFError, ValueError, OSError, zstandard.ZstdError) as exc:
            problem = _describe(exc)
        if damaged:
            problem = "; ".join(p for p in (_damage(damaged), problem) if p)
        writer.finish()
    return RecoverReport(source, output, count, len(channel_ids), problem is None, problem)


def format_ns(ns: int | None, clock: bool = False) -> str:
    """UTC date and time of a nanosecond timestamp (``clock``: time of day only)."""
    if ns is None:
        return "-"
    text = time.strftime("%H:%M:%S" if clock else "%Y-%m-%d %H:%M:%S", time.gmtime(ns / 1e9))
    return text + f".{(ns % 10**9) // 10**6:03d}" + ("" if clock else " UTC")
