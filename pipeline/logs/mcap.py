"""MCAP logs (ROS 2 bags, Foxglove recordings): camera images out, and writers for fixtures.

The reader walks the MCAP record structure itself rather than going through ``mcap.reader``:
that reader sorts an unindexed file in memory and loses every message of a file that ends
early, which is exactly what a robot that lost power leaves behind. It still uses the ``mcap``
record classes and the protobuf / ROS 2 message decoders. An intact file is read through its
summary (chunk indexes, statistics) without touching the data; any other file is scanned.
"""

from __future__ import annotations

import base64
import binascii
import contextlib
import functools
import heapq
import io
import json
import os
import re
import struct
from collections import Counter
from collections.abc import Callable, Iterable, Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import BinaryIO, NamedTuple

import cv2
import lz4.frame
import numpy as np
import zstandard
from foxglove_schemas_protobuf.CompressedImage_pb2 import CompressedImage
from foxglove_schemas_protobuf.RawImage_pb2 import RawImage
from google.protobuf.timestamp_pb2 import Timestamp
from mcap.data_stream import ReadDataStream
from mcap.decoder import DecoderFactory
from mcap.exceptions import McapError
from mcap.opcode import Opcode
from mcap.records import Channel, ChunkIndex, Metadata, MetadataIndex, Schema, Statistics
from mcap.writer import CompressionType
from mcap.writer import Writer as McapWriter
from mcap_protobuf.decoder import DecoderFactory as ProtobufDecoders
from mcap_protobuf.writer import Writer as ProtobufWriter
from mcap_ros2.decoder import DecoderFactory as Ros2Decoders
from mcap_ros2.writer import Writer as Ros2Writer

from pipeline import imaging
from pipeline.errors import InputError
from pipeline.logs.base import LogImage, ReadReport, SourceInfo
from pipeline.store import atomic_file

MAGIC = b"\x89MCAP0\r\n"
_RECORD_HEAD = struct.Struct("<BQ")  # opcode, body length
_MESSAGE_HEAD = struct.Struct("<HIQQ")  # channel id, sequence, log time, publish time
_CHUNK_HEAD = struct.Struct("<QQQII")  # start time, end time, uncompressed size, crc, name length
_FOOTER_RECORD = struct.Struct("<BQQQI")  # opcode, length, summary start, summary offsets, crc

# schema name -> (family, compressed)
_IMAGE_SCHEMAS = {
    "foxglove.CompressedImage": ("foxglove", True),
    "foxglove.RawImage": ("foxglove", False),
    "sensor_msgs/msg/Image": ("ros2", False),
    "sensor_msgs/Image": ("ros2", False),
    "sensor_msgs/msg/CompressedImage": ("ros2", True),
    "sensor_msgs/CompressedImage": ("ros2", True),
}
_EXPECTED = "foxglove.CompressedImage, foxglove.RawImage, sensor_msgs/msg/Image or sensor_msgs/msg/CompressedImage"
_COMPRESSED_FORMATS = {"jpeg", "jpg", "png", "webp"}
_CAMERA_WORDS = {"upper": "upper", "top": "upper", "lower": "lower", "bottom": "lower", "bot": "lower"}
_CONDITION_KEYS = ("condition", "environment", "scenario")
_LISTED = 12  # channels named in an error message before "and N more"


class _Corrupt(Exception):
    """A record that cannot be parsed; the caller decides whether to skip it or stop."""


class _NoFooter(_Corrupt):
    """The file does not end as an MCAP file must: cut off, or something appended."""


class _Unsupported(Exception):
    """Chunk compression this reader cannot undo: the whole file is unreadable."""


# --- file structure -------------------------------------------------------------------------


@dataclass
class _Block:
    """A chunk, or a message outside any chunk: located in the file, read only when iterated."""

    start_ns: int  # earliest log time inside
    offset: int  # of the record's opcode
    length: int  # bytes of the record present in the file, opcode and length included
    chunk: bool
    channel_ids: frozenset[int] | None  # None: unknown (chunk index without message indexes)


@dataclass
class _Contents:
    """What the index (summary) or a scan of the data section found."""

    schemas: dict[int, Schema] = field(default_factory=dict)
    channels: dict[int, Channel] = field(default_factory=dict)
    counts: Counter[int] = field(default_factory=Counter)
    blocks: list[_Block] = field(default_factory=list)
    metadata: list[Metadata] = field(default_factory=list)
    cut: str | None = None  # where and how the file ends early

    def add(self, opcode: int, body: bytes | memoryview) -> None:
        if opcode == Opcode.SCHEMA:
            schema = _parse(Schema, body)
            self.schemas[schema.id] = schema
        elif opcode == Opcode.CHANNEL:
            channel = _parse(Channel, body)
            self.channels[channel.id] = channel
        elif opcode == Opcode.METADATA:
            self.metadata.append(_parse(Metadata, body))

    def add_chunk(self, offset: int, body: bytes) -> None:
        """Channels and message counts of a chunk; a cut-off chunk adds its complete records."""
        start_ns, records = _chunk_records(body, offset)
        ids = set()
        for opcode, start, end in _inner_records(records):
            if opcode == Opcode.MESSAGE and end - start >= _MESSAGE_HEAD.size:
                (channel_id,) = struct.unpack_from("<H", records, start)
                self.counts[channel_id] += 1
                ids.add(channel_id)
            else:
                self.add(opcode, records[start:end])
        self.blocks.append(_Block(start_ns, offset, _RECORD_HEAD.size + len(body), True, frozenset(ids)))


def _parse(record_type: type, body: bytes | memoryview):
    try:
        return record_type.read(ReadDataStream(io.BytesIO(body)))
    except (McapError, struct.error, ValueError) as exc:  # EndOfFile, short fields, bad UTF-8
        raise _Corrupt(f"damaged {record_type.__name__} record ({exc})") from exc


def _inner_records(buf: bytes | memoryview) -> Iterator[tuple[int, int, int]]:
    """(opcode, body start, body end) of each complete record in ``buf``."""
    pos, size = 0, len(buf)
    while pos + _RECORD_HEAD.size <= size:
        opcode, length = _RECORD_HEAD.unpack_from(buf, pos)
        end = pos + _RECORD_HEAD.size + length
        if end > size:
            return
        yield opcode, pos + _RECORD_HEAD.size, end
        pos = end


def _chunk_records(body: bytes, offset: int) -> tuple[int, memoryview]:
    """Start time and decompressed records of a chunk record's body.

    Streaming decompressors are used so that a chunk cut off by the end of the file still gives
    the records of its complete part.
    """
    try:
        start_ns, _, _, _, name_length = _CHUNK_HEAD.unpack_from(body)
        name_end = _CHUNK_HEAD.size + name_length
        compression = bytes(body[_CHUNK_HEAD.size : name_end]).decode()
        (records_length,) = struct.unpack_from("<Q", body, name_end)
    except (struct.error, UnicodeDecodeError) as exc:
        raise _Corrupt(f"chunk at byte {offset} has a damaged header") from exc
    data = memoryview(body)[name_end + 8 : name_end + 8 + records_length]
    try:
        if compression == "":
            return start_ns, data
        if compression == "zstd":
            return start_ns, memoryview(zstandard.ZstdDecompressor().decompressobj().decompress(data))
        if compression == "lz4":
            return start_ns, memoryview(lz4.frame.LZ4FrameDecompressor().decompress(data))
    except (zstandard.ZstdError, RuntimeError) as exc:  # lz4 raises RuntimeError
        raise _Corrupt(f"chunk at byte {offset} cannot be decompressed ({compression}: {exc})") from exc
    raise _Unsupported(
        f"chunk at byte {offset} uses compression {compression!r}, which this reader cannot undo "
        "(supported: none, zstd, lz4)"
    )


def _from_summary(f: BinaryIO, size: int) -> _Contents | None:
    """Contents from the summary section; None where the file has no summary that indexes
    every message (which the MCAP format allows); _Corrupt where the end of the file is damaged."""
    footer_at = size - _FOOTER_RECORD.size - len(MAGIC)
    if footer_at >= len(MAGIC):
        f.seek(footer_at)
        tail = f.read(_FOOTER_RECORD.size + len(MAGIC))
        opcode, length, summary_start, _, _ = _FOOTER_RECORD.unpack_from(tail)
    if footer_at < len(MAGIC) or tail[-len(MAGIC) :] != MAGIC or opcode != Opcode.FOOTER or length != 20:
        raise _NoFooter("the file does not end with the MCAP footer and magic")
    if summary_start == 0:
        return None
    if not len(MAGIC) <= summary_start <= footer_at:
        raise _Corrupt(f"footer points to a summary at byte {summary_start}, outside the file")
    f.seek(summary_start)
    section = memoryview(f.read(footer_at - summary_start))
    contents, statistics, chunks, metadata_at = _Contents(), None, [], []
    for opcode, start, end in _inner_records(section):
        body = section[start:end]
        if opcode == Opcode.STATISTICS:
            statistics = _parse(Statistics, body)
        elif opcode == Opcode.CHUNK_INDEX:
            chunks.append(_parse(ChunkIndex, body))
        elif opcode == Opcode.METADATA_INDEX:
            metadata_at.append(_parse(MetadataIndex, body))
        else:
            contents.add(opcode, body)
    if statistics is None or (statistics.message_count and not chunks):
        return None  # counts unknown, or messages outside chunks: only a scan finds them
    contents.counts.update(statistics.channel_message_counts)
    for index in chunks:
        if index.compression not in ("", "zstd", "lz4"):
            raise _Unsupported(
                f"chunk at byte {index.chunk_start_offset} uses compression {index.compression!r}, "
                "which this reader cannot undo (supported: none, zstd, lz4)"
            )
        if not _RECORD_HEAD.size < index.chunk_length <= size - index.chunk_start_offset:
            raise _Corrupt(f"summary indexes a chunk at byte {index.chunk_start_offset} that does not fit the file")
        ids = frozenset(index.message_index_offsets) or None
        block = _Block(index.message_start_time, index.chunk_start_offset, index.chunk_length, True, ids)
        contents.blocks.append(block)
    for index in metadata_at:
        if not _RECORD_HEAD.size <= index.length <= size - index.offset:
            raise _Corrupt(f"summary indexes a metadata record at byte {index.offset} that does not fit the file")
        f.seek(index.offset + _RECORD_HEAD.size)
        contents.add(Opcode.METADATA, f.read(index.length - _RECORD_HEAD.size))
    return contents


def _scan(f: BinaryIO, size: int, report: ReadReport) -> _Contents:
    """Walk the data section record by record, up to its end or to where the file is cut off."""
    contents = _Contents()
    pos = len(MAGIC)
    while pos + _RECORD_HEAD.size <= size:
        f.seek(pos)
        opcode, length = _RECORD_HEAD.unpack(f.read(_RECORD_HEAD.size))
        if opcode in (Opcode.DATA_END, Opcode.FOOTER):
            return contents
        available = size - pos - _RECORD_HEAD.size
        if length > available:
            if opcode == Opcode.CHUNK:
                with contextlib.suppress(_Corrupt):  # a cut-off header leaves nothing to recover
                    contents.add_chunk(pos, f.read(available))
            contents.cut = (
                f"file ends at byte {size} inside a {_record_name(opcode)} record that starts at byte "
                f"{pos} and needs {length} bytes, {available} of which are present: the recording was "
                "cut off (e.g. the robot lost power)"
            )
            break
        try:
            if opcode == Opcode.CHUNK:
                contents.add_chunk(pos, f.read(length))
            elif opcode == Opcode.MESSAGE and length >= _MESSAGE_HEAD.size:
                channel_id, _, log_time, _ = _MESSAGE_HEAD.unpack(f.read(_MESSAGE_HEAD.size))
                contents.counts[channel_id] += 1
                record_length = _RECORD_HEAD.size + length
                contents.blocks.append(_Block(log_time, pos, record_length, False, frozenset([channel_id])))
            elif opcode in (Opcode.SCHEMA, Opcode.CHANNEL, Opcode.METADATA):
                contents.add(opcode, f.read(length))
        except _Corrupt as exc:
            if opcode != Opcode.CHUNK:  # without its channels or schemas the rest cannot be read
                contents.cut = f"{exc} at byte {pos}; stopped reading there"
                break
            report.problems.append(f"{exc}; its messages were skipped")
        pos += _RECORD_HEAD.size + length
    if contents.cut is None:
        contents.cut = (
            f"file ends at byte {size} without the MCAP data-end and footer records: the recording "
            "was cut off (e.g. the robot lost power)"
        )
    report.truncated = True
    report.dropped_bytes = size - pos
    return contents


def _record_name(opcode: int) -> str:
    try:
        return Opcode(opcode).name.lower().replace("_", " ")
    except ValueError:
        return f"unknown (opcode {opcode})"


def _bad_magic(head: bytes) -> str:
    if len(head) < len(MAGIC) and MAGIC.startswith(head):
        return f"file is only {len(head)} bytes long: cut off before its first MCAP record"
    problem = f"corrupt MCAP file: it starts with {head!r} instead of the MCAP magic {MAGIC!r}"
    for damaged, change in ((b"\x89MCAP0\n", "\\r\\n became \\n"), (b"\x89MCAP0\r\r", "\\n became \\r\\n")):
        if head.startswith(damaged):
            problem += (
                f"; its {change}, the mark of a line-ending conversion, typically git with eol/text "
                "settings in .gitattributes or core.autocrlf, or a text-mode transfer. The same "
                "conversion damaged the data inside, so fetch the original file again and mark "
                "*.mcap as binary in .gitattributes (`*.mcap binary`)"
            )
    return problem


def _index(path: Path, report: ReadReport) -> _Contents:
    try:
        f = open(path, "rb")
    except OSError as exc:
        raise InputError(path, f"cannot open: {exc.strerror or exc}") from exc
    with f:
        size = os.fstat(f.fileno()).st_size
        head = f.read(len(MAGIC))
        if head != MAGIC:
            raise InputError(path, _bad_magic(head))
        try:
            try:
                contents = _from_summary(f, size)
            except _Corrupt as exc:
                contents = _scan(f, size, report)
                if contents.cut is None:  # else the line about the cut says it all
                    report.truncated = isinstance(exc, _NoFooter)
                    problem = f"summary section unreadable ({exc}); read the data section, which is complete"
                    report.problems.append(problem)
            return contents if contents is not None else _scan(f, size, report)
        except _Unsupported as exc:
            raise InputError(path, str(exc)) from exc


# --- image messages -------------------------------------------------------------------------


class _Fields(NamedTuple):
    """What every image schema has, in one shape."""

    stamp_ns: int
    frame_id: str
    kind: str  # format of a compressed image, encoding of a raw one
    width: int
    height: int
    step: int
    data: bytes | str  # str: base64 (JSON), decoded only for the frames that are kept


def _foxglove_fields(msg, compressed: bool) -> _Fields:
    stamp = msg.timestamp.seconds * 1_000_000_000 + msg.timestamp.nanos
    if compressed:
        return _Fields(stamp, msg.frame_id, msg.format, 0, 0, 0, msg.data)
    return _Fields(stamp, msg.frame_id, msg.encoding, msg.width, msg.height, msg.step, msg.data)


def _json_fields(obj: dict, compressed: bool) -> _Fields:
    stamp = obj.get("timestamp") or {}
    sec, nsec = stamp.get("sec", 0), stamp.get("nsec", 0)
    # Checked before the arithmetic: a string "sec" times 10**9 is a gigabyte string, not a number.
    if not all(isinstance(v, int) and not isinstance(v, bool) for v in (sec, nsec)):
        raise TypeError(f"timestamp sec and nsec must be integers, got {sec!r} and {nsec!r}")
    stamp_ns = sec * 1_000_000_000 + nsec
    frame_id = obj.get("frame_id", "")
    if compressed:
        return _Fields(stamp_ns, frame_id, obj["format"], 0, 0, 0, obj["data"])
    return _Fields(stamp_ns, frame_id, obj["encoding"], obj["width"], obj["height"], obj.get("step", 0), obj["data"])


def _ros2_fields(msg, compressed: bool) -> _Fields:
    stamp = msg.header.stamp.sec * 1_000_000_000 + msg.header.stamp.nanosec
    if compressed:
        return _Fields(stamp, msg.header.frame_id, msg.format, 0, 0, 0, msg.data)
    return _Fields(stamp, msg.header.frame_id, msg.encoding, msg.width, msg.height, msg.step, msg.data)


def _checked(fields: _Fields) -> _Fields:
    """The fields with the types their schema promises: a damaged schema can still parse and
    hand out, say, a float array as image data."""
    if not all(isinstance(v, int) for v in (fields.stamp_ns, fields.width, fields.height, fields.step)):
        raise TypeError("timestamp, width, height and step must be integers")
    if not all(isinstance(v, str) for v in (fields.frame_id, fields.kind)):
        raise TypeError("frame id, format and encoding must be strings")
    if not isinstance(fields.data, (bytes, str)):
        raise TypeError(f"image data is a {type(fields.data).__name__}, not bytes")
    return fields


def _unbase64(text: str) -> bytes:
    try:
        return base64.b64decode(text, validate=True)
    except (binascii.Error, ValueError) as exc:
        raise imaging.FrameError(f"image data is not valid base64 ({exc})") from exc


def _camera_in(name: str) -> str | None:
    """"upper" or "lower" where a topic or frame id names exactly one of the NAO's cameras.

    Whole words only, camelCase split ("CameraTop", "/nao/bottom/image", "upper_camera"), so
    that "robot" or "topic" do not count.
    """
    words = re.findall(r"[A-Z]?[a-z]+|[A-Z]+(?![a-z])|\d+", name)
    found = {_CAMERA_WORDS[w.lower()] for w in words if w.lower() in _CAMERA_WORDS}
    return found.pop() if len(found) == 1 else None


@dataclass
class _ImageChannel:
    topic: str
    schema: str
    compressed: bool
    camera: str | None  # from the topic; otherwise per message from frame_id
    decode: Callable[[bytes], object]  # payload -> message object
    fields: Callable[[object, bool], _Fields]  # message object, compressed -> _Fields


def _image_channel(path: Path, channel: Channel, schema: Schema) -> _ImageChannel:
    family, compressed = _IMAGE_SCHEMAS[schema.name]
    encodings = (channel.message_encoding, schema.encoding)
    if family == "foxglove" and encodings == ("json", "jsonschema"):
        decode, fields = json.loads, _json_fields
    elif family == "foxglove" and encodings == ("protobuf", "protobuf"):
        decode, fields = _decoder(path, channel, schema, ProtobufDecoders()), _foxglove_fields
    elif family == "ros2" and encodings == ("cdr", "ros2msg"):
        decode, fields = _decoder(path, channel, schema, Ros2Decoders()), _ros2_fields
    else:
        supported = "protobuf or json (jsonschema)" if family == "foxglove" else "cdr (ros2msg)"
        raise InputError(
            path,
            f"image channel {channel.topic} ({schema.name}) has message encoding "
            f"{channel.message_encoding!r} with schema encoding {schema.encoding!r}, for which this "
            f"reader has no decoder; {schema.name} is read as {supported}",
        )
    return _ImageChannel(channel.topic, schema.name, compressed, _camera_in(channel.topic), decode, fields)


def _decoder(path: Path, channel: Channel, schema: Schema, factory: DecoderFactory) -> Callable[[bytes], object]:
    try:
        return factory.decoder_for(channel.message_encoding, schema)
    except Exception as exc:  # the schema parsers raise anything from DecodeError to ValueError
        problem = f"schema of image channel {channel.topic} ({schema.name}) cannot be parsed: {exc}"
        raise InputError(path, problem) from exc


def _listing(contents: _Contents, ids: Iterable[int]) -> str:
    def name(channel_id: int) -> str:
        schema = contents.schemas.get(contents.channels[channel_id].schema_id)
        return f"{contents.channels[channel_id].topic} ({schema.name if schema else 'no schema'})"

    ids = list(ids)
    text = ", ".join(name(i) for i in ids[:_LISTED])
    return text + (f" and {len(ids) - _LISTED} more" if len(ids) > _LISTED else "")


def _image_channels(path: Path, contents: _Contents) -> dict[int, _ImageChannel]:
    """The image channels, or the InputError that says why the file holds no images."""
    cut = f" ({contents.cut})" if contents.cut else ""
    if not contents.channels and contents.cut:
        raise InputError(path, f"no channel could be read before the damage: {contents.cut}")
    if not contents.channels:
        raise InputError(path, "the MCAP file holds no channels and no messages: an empty recording")
    images = {}
    for channel_id, channel in sorted(contents.channels.items()):
        schema = contents.schemas.get(channel.schema_id)
        if schema is not None and schema.name in _IMAGE_SCHEMAS:
            images[channel_id] = _image_channel(path, channel, schema)
    if not images:
        used = [i for i in sorted(contents.channels) if contents.counts[i]]
        unused = [i for i in sorted(contents.channels) if not contents.counts[i]]
        found = _listing(contents, used) if used else "no channel with messages"
        problem = f"no image channel: found {found}; expected {_EXPECTED}"
        if unused:
            problem += f"; channels without messages: {_listing(contents, unused)}"
        raise InputError(path, problem + cut)
    if not any(contents.counts[i] for i in images):
        raise InputError(path, f"image channels {_listing(contents, images)} hold no messages{cut}")
    return images


def _image(
    channel: _ImageChannel, log_time: int, payload: bytes, offset: int, report: ReadReport
) -> LogImage | None:
    """The LogImage of one message, or None (and a line in ``report.skipped``) where it is unusable."""
    where = f"{channel.topic} at log time {log_time}"
    try:
        fields = _checked(channel.fields(channel.decode(payload), channel.compressed))
    except Exception as exc:  # decoders raise anything from struct.error to DecodeError on damaged payloads
        why = f"{type(exc).__name__}: {exc}"
        report.skipped.append(f"{where}: cannot decode {channel.schema} message ({why}); skipped")
        return None
    kind = fields.kind.lower()
    if not fields.data:
        report.skipped.append(f"{where}: the message holds no image data; skipped")
        return None
    if channel.compressed:
        if not _COMPRESSED_FORMATS & set(re.split(r"[^a-z0-9]+", kind)):
            report.skipped.append(f"{where}: compressed format {fields.kind!r} is not jpeg, png or webp; skipped")
            return None
        encoding = "compressed"
    elif kind in imaging.RAW_ENCODINGS:
        encoding = kind
    else:
        known = ", ".join(sorted(imaging.RAW_ENCODINGS))
        report.skipped.append(f"{where}: raw encoding {fields.kind!r} is not supported ({known}); skipped")
        return None
    data = fields.data
    return LogImage(
        camera=channel.camera or _camera_in(fields.frame_id) or channel.topic,
        timestamp_ns=fields.stamp_ns if fields.stamp_ns > 0 else log_time,
        encoding=encoding,
        fetch=functools.partial(_unbase64, data) if isinstance(data, str) else lambda: data,
        width=fields.width,
        height=fields.height,
        step=fields.step,
        offset=offset,
    )


def _messages(f: BinaryIO, block: _Block, wanted: dict, report: ReadReport) -> list[tuple[int, int, bytes]]:
    """(channel id, log time, payload) of the wanted messages in one block."""
    f.seek(block.offset + _RECORD_HEAD.size)
    body = f.read(block.length - _RECORD_HEAD.size)
    if not block.chunk:
        channel_id, _, log_time, _ = _MESSAGE_HEAD.unpack_from(body)
        return [(channel_id, log_time, body[_MESSAGE_HEAD.size :])]
    try:
        _, records = _chunk_records(body, block.offset)
    except (_Corrupt, _Unsupported) as exc:  # the index promised a readable chunk here
        report.problems.append(f"{exc}; its messages were skipped")
        return []
    found = []
    for opcode, start, end in _inner_records(records):
        if opcode == Opcode.MESSAGE and end - start >= _MESSAGE_HEAD.size:
            channel_id, _, log_time, _ = _MESSAGE_HEAD.unpack_from(records, start)
            if channel_id in wanted:
                found.append((channel_id, log_time, bytes(records[start + _MESSAGE_HEAD.size : end])))
    return found


def _images(
    path: Path, blocks: list[_Block], channels: dict[int, _ImageChannel], report: ReadReport
) -> Iterator[LogImage]:
    """Images in log-time order, merging blocks through a heap as indexed MCAP readers do: a
    block is opened when its start time comes up, so only blocks overlapping in time are in memory."""
    heap: list = [(b.start_ns, b.offset, -1, b) for b in blocks]
    heapq.heapify(heap)
    with open(path, "rb") as f:
        while heap:
            log_time, offset, _, item = heapq.heappop(heap)
            if isinstance(item, _Block):
                for k, (channel_id, time_ns, payload) in enumerate(_messages(f, item, channels, report)):
                    heapq.heappush(heap, (time_ns, offset, k, (channel_id, payload)))
                continue
            channel_id, payload = item
            image = _image(channels[channel_id], log_time, payload, offset, report)
            if image is not None:
                yield image


def _condition(metadata: list[Metadata]) -> str | None:
    for key in _CONDITION_KEYS:
        for record in metadata:
            value = record.metadata.get(key, "").strip()
            if value:
                return value
    return None


class McapReader:
    """The registry's MCAP reader: content-sniffed, images from the schemas in ``_IMAGE_SCHEMAS``."""

    name = "mcap"

    def sniff(self, path: Path, head: bytes) -> bool:
        # Only the first five bytes: a file whose "\r\n" was converted still reaches open(),
        # which explains what happened instead of "unknown format".
        return head.startswith(MAGIC[:5])

    def open(self, path: Path, report: ReadReport) -> tuple[SourceInfo, Iterator[LogImage]]:
        path = Path(path)
        contents = _index(path, report)
        channels = _image_channels(path, contents)
        if contents.cut:
            kept = sum(contents.counts[i] for i in channels)
            report.problems.append(f"{contents.cut}; kept the {kept} complete image messages before that point")
        listing = [
            {
                "topic": c.topic,
                "schema": c.schema,
                "message_encoding": contents.channels[i].message_encoding,
                "messages": contents.counts[i],
            }
            for i, c in channels.items()
        ]
        blocks = [b for b in contents.blocks if b.channel_ids is None or b.channel_ids & channels.keys()]
        info = SourceInfo(format="mcap", condition=_condition(contents.metadata), extra={"channels": listing})
        return info, _images(path, blocks, channels, report)


READER = McapReader()


# --- writers --------------------------------------------------------------------------------

SCHEMAS = ("foxglove_compressed", "foxglove_raw", "ros2_image", "ros2_compressed")
_COMPRESSIONS = {"zstd": CompressionType.ZSTD, "lz4": CompressionType.LZ4, "none": CompressionType.NONE}
_LIBRARY = "ssl-ball-pipeline"
_BYTES_PER_PIXEL = {e: 2 for e in imaging.YUYV_NAMES | imaging.UYVY_NAMES} | {
    "rgb8": 3, "bgr8": 3, "8uc3": 3, "rgba8": 4, "bgra8": 4, "mono8": 1, "8uc1": 1,
}

_ROS2_TIME = "int32 sec\nuint32 nanosec\n"
_ROS2_HEADER = "builtin_interfaces/Time stamp\nstring frame_id\n"
_ROS2_DEPENDENCIES = (
    f"{'=' * 80}\nMSG: std_msgs/Header\n{_ROS2_HEADER}{'=' * 80}\nMSG: builtin_interfaces/Time\n{_ROS2_TIME}"
)
_ROS2_DEFINITIONS = {
    "ros2_image": (
        "sensor_msgs/msg/Image",
        "std_msgs/Header header\nuint32 height\nuint32 width\nstring encoding\nuint8 is_bigendian\n"
        "uint32 step\nuint8[] data\n" + _ROS2_DEPENDENCIES,
    ),
    "ros2_compressed": (
        "sensor_msgs/msg/CompressedImage",
        "std_msgs/Header header\nstring format\nuint8[] data\n" + _ROS2_DEPENDENCIES,
    ),
}

_JSON_TIME = {
    "type": "object",
    "properties": {"sec": {"type": "integer", "minimum": 0}, "nsec": {"type": "integer", "minimum": 0}},
}
_JSON_BYTES = {"type": "string", "contentEncoding": "base64"}
_JSON_SCHEMAS = {
    "foxglove_compressed": {
        "title": "foxglove.CompressedImage",
        "type": "object",
        "properties": {"timestamp": _JSON_TIME, "frame_id": {"type": "string"}, "data": _JSON_BYTES,
                       "format": {"type": "string"}},
    },
    "foxglove_raw": {
        "title": "foxglove.RawImage",
        "type": "object",
        "properties": {"timestamp": _JSON_TIME, "frame_id": {"type": "string"}, "width": {"type": "integer"},
                       "height": {"type": "integer"}, "encoding": {"type": "string"}, "step": {"type": "integer"},
                       "data": _JSON_BYTES},
    },
}


@dataclass
class McapImage:
    """One camera image to write: ``rgb`` (encoded as the schema needs), or ready bytes:
    ``compressed`` (JPEG/PNG/WebP in ``format``) for compressed schemas, ``raw`` (pixels in
    ``raw_encoding``, ``width`` x ``height``) for raw ones."""

    camera: str
    timestamp_ns: int  # the message's own stamp; 0 makes readers fall back to the log time
    rgb: np.ndarray | None = None
    raw: bytes | None = None
    raw_encoding: str = "rgb8"
    width: int = 0
    height: int = 0
    format: str = "jpeg"
    quality: int = 90
    compressed: bytes | None = None
    log_time_ns: int | None = None  # when the recorder wrote it; default timestamp_ns
    topic: str | None = None  # default /camera/<camera>/image[/compressed]
    frame_id: str | None = None  # default <camera>_camera


class _Payload(NamedTuple):
    data: bytes
    format: str
    encoding: str
    width: int
    height: int
    step: int


def _rgb_to_raw(rgb: np.ndarray, encoding: str) -> bytes:
    enc = encoding.lower()
    if enc in imaging.YUYV_NAMES:
        return imaging.rgb_to_yuyv(rgb).tobytes()
    if enc in imaging.UYVY_NAMES:
        return imaging.rgb_to_yuyv(rgb)[:, :, [1, 0, 3, 2]].tobytes()
    if enc == "rgb8":
        return np.ascontiguousarray(rgb).tobytes()
    if enc == "bgr8":
        return np.ascontiguousarray(rgb[:, :, ::-1]).tobytes()
    if enc == "mono8":
        return cv2.cvtColor(rgb, cv2.COLOR_RGB2GRAY).tobytes()
    raise ValueError(f"cannot write RGB as raw {encoding!r} (yuyv, yuv422_yuy2, uyvy, yuv422, rgb8, bgr8, mono8)")


def _payload(image: McapImage, compressed: bool) -> _Payload:
    ready = image.compressed if compressed else image.raw
    if image.rgb is None and ready is None:
        given = "compressed" if compressed else "raw"
        raise ValueError(f"McapImage of {image.camera} at {image.timestamp_ns} has neither rgb nor {given} bytes")
    if compressed:
        data = ready if ready is not None else imaging.encode_compressed(image.rgb, image.format, image.quality)
        return _Payload(data, image.format, "", 0, 0, 0)
    encoding = image.raw_encoding.lower()
    if encoding not in _BYTES_PER_PIXEL:
        known = ", ".join(sorted(_BYTES_PER_PIXEL))
        raise ValueError(f"unknown raw encoding {image.raw_encoding!r} (known: {known})")
    if ready is not None:
        if image.width <= 0 or image.height <= 0:
            raise ValueError("raw McapImage bytes need width and height")
        data, width, height = ready, image.width, image.height
    else:
        data, (height, width) = _rgb_to_raw(image.rgb, encoding), image.rgb.shape[:2]
    return _Payload(data, "", image.raw_encoding, width, height, width * _BYTES_PER_PIXEL[encoding])


class _ProtobufSink:
    def __init__(self, f, schema: str, compression: CompressionType, chunk_size: int):
        self._writer = ProtobufWriter(f, chunk_size=chunk_size, compression=compression)
        self._compressed = schema == "foxglove_compressed"
        self.add_metadata = self._writer.add_metadata
        self.finish = self._writer.finish

    def write(self, topic: str, frame_id: str, stamp_ns: int, log_time_ns: int, sequence: int, p: _Payload) -> None:
        stamp = Timestamp(seconds=stamp_ns // 1_000_000_000, nanos=stamp_ns % 1_000_000_000)
        if self._compressed:
            msg = CompressedImage(timestamp=stamp, frame_id=frame_id, data=p.data, format=p.format)
        else:
            msg = RawImage(timestamp=stamp, frame_id=frame_id, width=p.width, height=p.height,
                           encoding=p.encoding, step=p.step, data=p.data)
        self._writer.write_message(topic, msg, log_time=log_time_ns, publish_time=log_time_ns, sequence=sequence)


class _JsonSink:
    def __init__(self, f, schema: str, compression: CompressionType, chunk_size: int):
        self._writer = McapWriter(f, chunk_size=chunk_size, compression=compression)
        self._writer.start(profile="", library=_LIBRARY)
        definition = _JSON_SCHEMAS[schema]
        self._schema_id = self._writer.register_schema(
            definition["title"], "jsonschema", json.dumps(definition).encode()
        )
        self._compressed = schema == "foxglove_compressed"
        self._channels: dict[str, int] = {}
        self.add_metadata = self._writer.add_metadata
        self.finish = self._writer.finish

    def write(self, topic: str, frame_id: str, stamp_ns: int, log_time_ns: int, sequence: int, p: _Payload) -> None:
        if topic not in self._channels:
            self._channels[topic] = self._writer.register_channel(topic, "json", self._schema_id)
        sec, nsec = divmod(stamp_ns, 1_000_000_000)
        msg = {"timestamp": {"sec": sec, "nsec": nsec}, "frame_id": frame_id}
        if self._compressed:
            msg["format"] = p.format
        else:
            msg |= {"width": p.width, "height": p.height, "encoding": p.encoding, "step": p.step}
        msg["data"] = base64.b64encode(p.data).decode("ascii")
        self._writer.add_message(self._channels[topic], log_time=log_time_ns, data=json.dumps(msg).encode(),
                                 publish_time=log_time_ns, sequence=sequence)


class _Ros2Sink:
    def __init__(self, f, schema: str, compression: CompressionType, chunk_size: int):
        self._writer = Ros2Writer(f, chunk_size=chunk_size, compression=compression)
        self._schema = self._writer.register_msgdef(*_ROS2_DEFINITIONS[schema])
        self._compressed = schema == "ros2_compressed"
        self.add_metadata = self._writer.add_metadata
        self.finish = self._writer.finish

    def write(self, topic: str, frame_id: str, stamp_ns: int, log_time_ns: int, sequence: int, p: _Payload) -> None:
        sec, nanosec = divmod(stamp_ns, 1_000_000_000)
        header = {"stamp": {"sec": sec, "nanosec": nanosec}, "frame_id": frame_id}
        if self._compressed:
            msg = {"header": header, "format": p.format, "data": p.data}
        else:
            msg = {"header": header, "height": p.height, "width": p.width, "encoding": p.encoding,
                   "is_bigendian": 0, "step": p.step, "data": p.data}
        self._writer.write_message(topic, self._schema, msg, log_time=log_time_ns, publish_time=log_time_ns,
                                   sequence=sequence)


_SINKS = {"protobuf": _ProtobufSink, "json": _JsonSink, "cdr": _Ros2Sink}


def write_mcap(
    path: str | Path,
    images: Iterable[McapImage],
    *,
    schema: str = "foxglove_compressed",
    encoding: str | None = None,
    metadata: dict[str, str] | None = None,
    compression: str = "zstd",
    chunk_size: int = 1024 * 1024,
) -> None:
    """Write ``images`` (streamed: one image in memory at a time) as an MCAP file.

    ``encoding``: "protobuf" (default) or "json" for the foxglove schemas; ROS 2 schemas are
    always "cdr". ``metadata`` becomes one metadata record named "recording", written first so
    that a file cut short keeps it. The file appears atomically (temp file, then rename).
    """
    if schema not in SCHEMAS:
        raise ValueError(f"unknown MCAP image schema {schema!r} (known: {', '.join(SCHEMAS)})")
    allowed = ("cdr",) if schema.startswith("ros2") else ("protobuf", "json")
    encoding = encoding or allowed[0]
    if encoding not in allowed:
        raise ValueError(f"{schema} is written as {' or '.join(allowed)}, not {encoding!r}")
    if compression not in _COMPRESSIONS:
        raise ValueError(f"unknown chunk compression {compression!r} (known: {', '.join(_COMPRESSIONS)})")
    compressed = schema.endswith("compressed")
    with atomic_file(path) as f:
        sink = _SINKS[encoding](f, schema, _COMPRESSIONS[compression], chunk_size)
        if metadata:
            sink.add_metadata("recording", dict(metadata))
        sequences: Counter[str] = Counter()
        for image in images:
            topic = image.topic or f"/camera/{image.camera}/image" + ("/compressed" if compressed else "")
            log_time = image.timestamp_ns if image.log_time_ns is None else image.log_time_ns
            frame_id = image.frame_id if image.frame_id is not None else f"{image.camera}_camera"
            payload = _payload(image, compressed)
            sink.write(topic, frame_id, image.timestamp_ns, log_time, sequences[topic], payload)
            sequences[topic] += 1
        sink.finish()
