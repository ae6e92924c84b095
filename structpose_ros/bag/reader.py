"""Reading rosbag2 bags, MCAP or sqlite3: topics, decoded messages, raw messages for playback.

A bag is an ``.mcap`` or ``.db3`` file, or a rosbag2 folder (its ``metadata.yaml`` lists the
files; without one, its ``*.mcap`` / ``*.db3`` files in name order). :func:`iter_messages`
streams ``(topic, schema_name, log_time_ns, message)``; :func:`iter_raw` the CDR bytes, for
playback; :func:`bag_topics` lists the topics. MCAP files are read by a streaming reader that
checks chunk, data-section and summary CRCs and needs no index, so a truncated file or one
whose summary is damaged still gives every message before the damage; messages are decoded
with the bag's own ``ros2msg`` schemas. sqlite3 files are read through rosbags and decoded
with its Jazzy typestore (plus the definitions the bag stores). In both, the valid prefix
of a damaged file comes first, then :class:`BagError` saying where and how far reading got.
Frames (image + camera info + depth + pose) are paired in :mod:`structpose_ros.bag.frames`.
Times are integer nanoseconds (header stamps and log times).
"""

from __future__ import annotations

import io
import logging
import os
import struct
import zlib
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any, NamedTuple

import yaml
from mcap.data_stream import ReadDataStream
from mcap.exceptions import EndOfFile, McapError, RecordLengthLimitExceeded
from mcap.opcode import Opcode
from mcap.reader import make_reader
from mcap.records import Channel, Chunk, Footer, Header, Message, Schema
from mcap.stream_reader import StreamReader, breakup_chunk
from mcap_ros2.decoder import DecoderFactory
from rosbags.interfaces import MessageDefinitionFormat
from rosbags.rosbag2.storage_sqlite3 import Sqlite3Reader
from rosbags.typesys import Stores, get_types_from_msg, get_typestore

from structpose_ros.bag import schemas

log = logging.getLogger(__name__)
#: File endings of the two rosbag2 storages.
STORAGES = {".mcap": "mcap", ".db3": "sqlite3"}

_READ_ERRORS = (McapError, struct.error, ValueError, UnicodeDecodeError, RuntimeError, KeyError,
                IndexError, OverflowError, EOFError)


class BagError(RuntimeError):
    """A bag that cannot be read (on) or written; the text says where and how far it got."""


class DamagedBag(BagError):
    """A bag file that ends or breaks early (truncated, bad CRC, damaged rows).

    Raised after every message before the damage was given out; readers that keep the
    readable part catch this one.
    """


class BagMessage(NamedTuple):
    """A decoded message: unpacks as ``topic, schema_name, log_time_ns, message``."""

    topic: str
    schema_name: str
    log_time_ns: int
    message: Any


# ----------------------------------------------------------------------------------- reader
def _summary_crc_ok(f: Any, size: int) -> bool:
    """Whether the footer's summary CRC (if any) matches the bytes it covers."""
    f.seek(size - 8 - 29)
    record = f.read(29)
    opcode, _, summary_start, _, crc = struct.unpack("<BQQQI", record)
    if opcode != 0x02 or crc == 0 or summary_start == 0:
        return opcode == 0x02
    f.seek(summary_start)
    covered = f.read(size - 8 - 29 - summary_start) + record[:25]
    return zlib.crc32(covered) == crc


def _storage(path: Path) -> str:
    if path.suffix not in STORAGES:
        raise BagError(f"{path}: not a rosbag2 storage file (.mcap or .db3)")
    return STORAGES[path.suffix]


def bag_files(path: str | os.PathLike) -> list[Path]:
    """The storage files of one bag: the file itself, or a rosbag2 folder's files in order.

    A folder's order is its ``metadata.yaml``'s ``relative_file_paths`` when present, else
    its ``*.mcap`` and ``*.db3`` files sorted by name. Raises BagError for a path that is
    neither, naming what it found.
    """
    path = Path(path)
    if not path.exists():
        raise BagError(f"{path}: no such bag (file or rosbag2 folder)")
    if not path.is_dir():
        _storage(path)
        return [path]
    meta = path / "metadata.yaml"
    if meta.is_file():
        try:
            info = yaml.safe_load(meta.read_text())["rosbag2_bagfile_information"]
            files = [path / name for name in info["relative_file_paths"]]
        except (yaml.YAMLError, KeyError, TypeError) as err:
            raise BagError(f"{meta}: not rosbag2 bag metadata ({err})") from err
    else:
        files = sorted(p for p in path.iterdir() if p.suffix in STORAGES)
    if not files or any(f.suffix not in STORAGES for f in files):
        raise BagError(f"{path}: a rosbag2 folder with .mcap or .db3 files was expected, "
                       f"found {[f.name for f in files]}")
    return files


def find_bags(path: str | os.PathLike) -> list[Path]:
    """The bags ``path`` stands for: a bag file, a rosbag2 folder, or each bag in a folder.

    A folder with ``metadata.yaml`` is one bag; any other folder holds separate recordings
    (its ``.mcap`` / ``.db3`` files and rosbag2 sub-folders, sorted by name).
    """
    path = Path(path)
    if path.is_file():
        _storage(path)
        return [path]
    if path.is_dir() and (path / "metadata.yaml").is_file():
        return [path]
    found = sorted(p for p in path.iterdir() if p.suffix in STORAGES
                   or (p / "metadata.yaml").is_file()) if path.is_dir() else []
    if not found:
        raise BagError(f"{path}: neither a scene folder in the 7-Scenes layout (split files "
                       "or seq-* folders) nor a bag (.mcap, .db3, rosbag2 folder) or a folder "
                       "of bags")
    return found


@dataclass(frozen=True)
class TopicInfo:
    """A topic of a bag: name, ROS type (pkg/msg/Type), message count."""

    name: str
    type: str
    count: int


def bag_topics(path: str | os.PathLike) -> list[TopicInfo]:
    """Topics of a bag (CDR topics with a type), message counts summed over its files.

    MCAP: from the summary (BagError when it is missing or unreadable: the file was not
    closed properly); sqlite3: from the ``topics`` table.
    """
    counts: dict[str, tuple[str, int]] = {}
    for file in bag_files(path):
        found = _sqlite_topics(file) if _storage(file) == "sqlite3" else _mcap_topics(file)
        for t in found:
            kind, n = counts.get(t.name, (t.type, 0))
            counts[t.name] = (kind, n + t.count)
    return [TopicInfo(name, kind, n) for name, (kind, n) in counts.items()]


def _mcap_topics(path: Path) -> list[TopicInfo]:
    try:
        with open(path, "rb") as f:
            summary = make_reader(f).get_summary()
    except Exception as err:  # noqa: BLE001 - any reader failure is "no usable summary"
        raise BagError(f"{path}: not a readable MCAP file ({type(err).__name__}: {err})"
                       ) from None
    if summary is None:
        raise BagError(f"{path}: the MCAP file has no summary (was it closed properly?)")
    counts = summary.statistics.channel_message_counts if summary.statistics else {}
    out = []
    for cid, channel in sorted(summary.channels.items()):
        schema = summary.schemas.get(channel.schema_id)
        if channel.message_encoding != "cdr" or schema is None:
            continue
        out.append(TopicInfo(channel.topic, schema.name, int(counts.get(cid, 0))))
    return out


def _open_sqlite(path: Path) -> Sqlite3Reader:
    reader = Sqlite3Reader(path)
    try:
        reader.open()
    except Exception as err:  # noqa: BLE001 - apsw and rosbags errors alike
        raise BagError(f"{path}: not a readable rosbag2 sqlite3 file "
                       f"({type(err).__name__}: {err})") from None
    return reader


def _sqlite_topics(path: Path) -> list[TopicInfo]:
    reader = _open_sqlite(path)
    try:
        return [TopicInfo(c.topic, c.msgtype, int(c.msgcount)) for c in reader.connections
                if getattr(c.ext, "serialization_format", "cdr") == "cdr"]
    finally:
        reader.close()


def topics_present(path: str | os.PathLike) -> dict[str, TopicInfo] | None:
    """The bag's topics by name; None when that cannot be known before reading the data."""
    try:
        return {t.name: t for t in bag_topics(path)}
    except BagError:
        return None


def iter_raw(path: str | os.PathLike, topics: set[str] | None = None
             ) -> Iterator[tuple[int, str, bytes]]:
    """(log_time_ns, topic, CDR bytes) of a bag in file order, CRCs checked (for playback).

    File order is log-time order for bags written by rosbag2 and by this project, which
    store messages as they arrive. The valid prefix of a damaged file comes first, then
    :class:`BagError` naming the file and where reading stopped.
    """
    for m in _iter(path, topics, decode=False):
        yield m.log_time_ns, m.topic, m.message


def iter_messages(path: str | os.PathLike, topics: set[str] | list[str] | None = None
                  ) -> Iterator[BagMessage]:
    """Decoded messages of a bag in file order, optionally only those on ``topics``.

    ``path``: a bag file or rosbag2 folder (its files in order, see :func:`bag_files`).
    Messages of encodings other than CDR come as raw bytes. After the valid prefix of a
    truncated or corrupt file it raises :class:`BagError` with the message count and the
    byte offset (MCAP) reached.
    """
    yield from _iter(path, None if topics is None else set(topics), decode=True)


def _iter(path: str | os.PathLike, topics: set[str] | None, decode: bool
          ) -> Iterator[BagMessage]:
    for file in bag_files(path):
        if _storage(file) == "sqlite3":
            yield from _iter_sqlite(file, topics, decode)
        else:
            yield from _iter_mcap(file, topics, decode)


class _RecordDecoder:
    """Keeps a file's schemas and channels and decodes the messages of its records."""

    def __init__(self, path: Path, wanted: set[str] | None, decode: bool) -> None:
        self.path, self.wanted, self.decode_messages = path, wanted, decode
        self.schemas: dict[int, Schema] = {}
        self.channels: dict[int, Channel] = {}
        self.decoders = DecoderFactory()

    def decode(self, records: list[Any]) -> list[BagMessage]:
        """The wanted messages among ``records`` (schemas and channels are remembered)."""
        decoded = []
        for rec in records:
            if isinstance(rec, Schema):
                self.schemas[rec.id] = rec
            elif isinstance(rec, Channel):
                self.channels[rec.id] = rec
            elif isinstance(rec, Message):
                channel = self.channels.get(rec.channel_id)
                if channel is None:
                    raise ValueError(f"message on unknown channel id {rec.channel_id}")
                if self.wanted is not None and channel.topic not in self.wanted:
                    continue
                schema = self.schemas.get(channel.schema_id)
                decoder = self.decoders.decoder_for(channel.message_encoding, schema) \
                    if self.decode_messages else None
                msg = rec.data if decoder is None else decoder(rec.data)
                decoded.append(BagMessage(channel.topic, schema.name if schema else "",
                                          rec.log_time, msg))
            elif isinstance(rec, Header) and rec.profile != "ros2":
                log.warning("%s: MCAP profile is %r, not ros2", self.path, rec.profile)
        return decoded


def _read_error(err: Exception, at_end: bool) -> str:
    """What a reading error means: truncated or corrupt, with the error's name and text."""
    if isinstance(err, RecordLengthLimitExceeded):
        kind = "truncated or corrupt file (record longer than the file)"
    elif at_end or isinstance(err, (EOFError, EndOfFile)):
        kind = "truncated file"
    else:
        kind = "corrupt data"
    name = "struct.error" if isinstance(err, struct.error) else type(err).__name__
    return f"{kind}: {name}" + (f": {err}" if str(err) else "")


def _salvage_chunk(f: Any, offset: int, size: int) -> list[Any]:
    """The whole records at the start of a chunk record at ``offset`` cut by the end of file.

    A truncated file often ends inside its last chunk; the records before the cut are as
    written (the chunk's CRC, which covers all of it, cannot be checked). Compressed chunks
    are decompressed as far as their bytes go. Nothing when the record is not a chunk or its
    header is cut.
    """
    f.seek(offset)
    raw = f.read(size - offset)
    if len(raw) < 1 + 8 + 28 or raw[0] != Opcode.CHUNK:
        return []
    pos = 1 + 8 + 8 + 8 + 8 + 4
    (n,) = struct.unpack_from("<I", raw, pos)
    compression = raw[pos + 4: pos + 4 + n].decode("utf-8", "replace")
    pos += 4 + n + 8  # the records' byte length, which runs past the end
    data = raw[pos:]
    try:
        if compression == "lz4":
            import lz4.frame

            data = lz4.frame.LZ4FrameDecompressor().decompress(data)
        elif compression == "zstd":
            import zstandard

            data = zstandard.ZstdDecompressor().decompressobj().decompress(data)
        elif compression:
            return []
    except Exception:  # noqa: BLE001 - what cannot be decompressed is lost
        return []
    records: list[Any] = []
    stream = ReadDataStream(io.BytesIO(data))
    while len(data) - stream.count >= 9:
        opcode, length = stream.read1(), stream.read8()
        if length > len(data) - stream.count:
            break  # the record the file was cut in
        if opcode == Opcode.MESSAGE:
            records.append(Message.read(stream, length))
        elif opcode == Opcode.CHANNEL:
            records.append(Channel.read(stream))
        elif opcode == Opcode.SCHEMA:
            records.append(Schema.read(stream))
        else:
            stream.read(length)
    return records


def _iter_mcap(path: Path, wanted: set[str] | None, decode: bool) -> Iterator[BagMessage]:
    """The messages of one MCAP file, streamed (no index needed), CRCs checked."""
    size = path.stat().st_size
    decoder = _RecordDecoder(path, wanted, decode)
    count, offset, footer = 0, 0, None

    def fail(what: str) -> DamagedBag:
        return DamagedBag(f"{path}: {what} at byte {offset} of {size}, after {count} messages")

    with open(path, "rb") as f:
        records = StreamReader(f, emit_chunks=True, validate_crcs=True,
                               record_size_limit=size).records
        while True:
            try:
                record = next(records)
                end = f.tell()
                if end > size - 37 and not isinstance(record, Footer):  # footer + magic: 37 B
                    raise EOFError("record runs into the end of the file")
                decoded = decoder.decode(breakup_chunk(record, validate_crc=True)
                                         if isinstance(record, Chunk) else [record])
            except StopIteration:
                break
            except _READ_ERRORS as err:
                at_end = f.tell() >= size
                salvaged = decoder.decode(_salvage_chunk(f, offset, size)) if at_end else []
                for msg in salvaged:  # whole records of a chunk cut by the end of the file
                    yield msg
                    count += 1
                extra = f" ({len(salvaged)} messages of the cut chunk kept)" if salvaged else ""
                raise fail(_read_error(err, at_end) + extra) from err
            for msg in decoded:
                yield msg
                count += 1
            offset = end
            if isinstance(record, Footer):
                footer = record
        if footer is None:
            raise fail("no footer (truncated file)")
        if not _summary_crc_ok(f, size):
            raise fail("summary CRC mismatch (corrupt summary section)")


def _iter_sqlite(path: Path, wanted: set[str] | None, decode: bool) -> Iterator[BagMessage]:
    """The messages of one rosbag2 sqlite3 file in timestamp order, decoded through rosbags.

    Types the Jazzy typestore lacks are registered from the definitions the bag stores;
    messages of a type with no definition come as raw bytes.
    """
    try:
        reader = _open_sqlite(path)
    except BagError as err:
        yield from _recover_sqlite(path, wanted, decode, str(err))
        return
    count, stamp = 0, None
    try:
        chosen = [c for c in reader.connections if wanted is None or c.topic in wanted]
        store = _typestore_for(reader.connections) if decode else None
        rows = reader.messages(chosen) if chosen else iter(())
        while True:
            try:
                conn, stamp, data = next(rows)
                msg: Any = bytes(data)
                if store is not None and conn.msgtype in store.fielddefs:
                    msg = store.deserialize_cdr(data, conn.msgtype)
            except StopIteration:
                break
            except Exception as err:  # noqa: BLE001 - apsw, sqlite and CDR errors alike
                raise DamagedBag(f"{path}: damaged sqlite3 data ({type(err).__name__}: {err}) "
                               f"after {count} messages (last log time {stamp} ns)") from err
            yield BagMessage(conn.topic, conn.msgtype, int(stamp), msg)
            count += 1
    finally:
        reader.close()


def _recover_sqlite(path: Path, wanted: set[str] | None, decode: bool, why: str
                    ) -> Iterator[BagMessage]:
    """The rows of a damaged sqlite3 file before the damage, in insertion order.

    rosbags cannot open a file whose pages are cut or broken. A copy of its whole pages,
    with the page count in its header set to match (a cut file holds fewer than it says),
    lets sqlite read the ``topics`` table and the ``messages`` rows up to the first broken
    page. The file is then reported damaged (:class:`DamagedBag`), after the rows read.
    """
    import tempfile

    data = path.read_bytes()
    if len(data) < 100 or not data.startswith(b"SQLite format 3\0"):
        raise BagError(why)
    page = int.from_bytes(data[16:18], "big")
    page = 65536 if page == 1 else max(page, 512)
    pages = len(data) // page
    fixed = bytearray(data[: pages * page])
    fixed[28:32] = pages.to_bytes(4, "big")
    with tempfile.TemporaryDirectory() as tmp:
        copy = Path(tmp) / path.name
        copy.write_bytes(bytes(fixed))
        yield from _rows_before_damage(path, copy, wanted, decode, why)


def _rows_before_damage(path: Path, copy: Path, wanted: set[str] | None, decode: bool,
                        why: str) -> Iterator[BagMessage]:
    import sqlite3

    count = 0
    db = sqlite3.connect(f"file:{copy}?mode=ro&immutable=1", uri=True)
    try:
        try:
            topics = {tid: (name, kind) for tid, name, kind in
                      db.execute("SELECT id, name, type FROM topics")}
        except sqlite3.Error:
            raise BagError(why) from None
        rows = db.execute("SELECT topic_id, timestamp, data FROM messages ORDER BY id")
        while True:
            try:
                row = next(rows)
            except StopIteration:
                break
            except sqlite3.Error as err:
                raise DamagedBag(f"{path}: damaged sqlite3 file ({err}) after {count} "
                                 "messages") from None
            topic, kind = topics.get(row[0], ("", ""))
            if not topic or (wanted is not None and topic not in wanted):
                continue
            msg: Any = bytes(row[2])
            if decode and kind in schemas.TYPESTORE.fielddefs:
                msg = schemas.decode(msg, kind)
            yield BagMessage(topic, kind, int(row[1]), msg)
            count += 1
        raise DamagedBag(f"{path}: damaged sqlite3 file ({why.split(': ', 1)[-1]}); read "
                         f"{count} messages with sqlite directly")
    finally:
        db.close()


def _typestore_for(connections: list[Any]) -> Any:
    """The Jazzy typestore, plus the ``ros2msg`` definitions a bag stores for other types."""
    store = schemas.TYPESTORE
    extra = [c for c in connections if c.msgtype not in store.fielddefs
             and c.msgdef.format == MessageDefinitionFormat.MSG and c.msgdef.data]
    if not extra:
        return store
    store = get_typestore(Stores.ROS2_JAZZY)
    for c in extra:
        try:
            store.register(get_types_from_msg(c.msgdef.data, c.msgtype))
        except Exception as err:  # noqa: BLE001 - a definition rosbags cannot parse
            log.warning("%s: cannot use the bag's definition of %s (%s); its messages stay "
                        "raw bytes", c.topic, c.msgtype, err)
    return store
