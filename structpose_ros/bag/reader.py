"""Reading rosbag2 bags, MCAP or sqlite3: topics, decoded messages, raw messages for playback.

A bag is an ``.mcap`` or ``.db3`` file, or a rosbag2 folder (its ``metadata.yaml`` lists the
files; without one, its ``*.mcap`` / ``*.db3`` files in name order). :func:`iter_messages`
streams ``(topic, schema_name, log_time_ns, message)``; :func:`iter_raw` the CDR bytes, for
playback; :func:`bag_topics` lists the topics (from the index), :func:`readable_topics` also
those of a damaged bag's readable part. A bag file that is empty or no regular file (a
device, a pipe) is refused, naming what it is, before anything reads it. MCAP files are
read by a streaming reader that checks chunk, data-section and summary CRCs and needs no
index, so a truncated file or one whose summary is damaged still gives every message before
the damage; messages are decoded with the bag's own ``ros2msg`` schemas. sqlite3 files are
read through rosbags and decoded with its Jazzy typestore (plus the definitions the bag
stores); one rosbags cannot open (cut, broken pages) is read with sqlite directly: every row
before the damage, wherever the file was cut, in timestamp order. In both, the valid prefix
of a damaged file comes first, then :class:`DamagedBag` saying where and how far it got.
Frames (image + camera info + depth + pose) are paired in :mod:`structpose_ros.bag.frames`.
Times are integer nanoseconds (header stamps and log times).
"""

from __future__ import annotations

import io
import logging
import os
import stat
import struct
import zlib
from collections import Counter
from collections.abc import Callable, Iterator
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

try:  # a damaged zstd chunk fails to decompress before its CRC can be checked
    from zstandard import ZstdError as _ZstdError
except ImportError:  # pragma: no cover - zstandard comes with mcap's zstd support
    class _ZstdError(Exception):  # type: ignore[no-redef]
        """Never raised: zstandard is not installed."""

#: What reading a damaged MCAP file raises (MemoryError: a damaged size field, e.g. a chunk's
#: uncompressed size, asks the decompressor for an impossible buffer).
_READ_ERRORS = (McapError, struct.error, ValueError, UnicodeDecodeError, RuntimeError, KeyError,
                IndexError, OverflowError, EOFError, MemoryError, _ZstdError)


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
    if not 8 <= summary_start <= size - 8 - 29:  # a damaged footer points outside the file
        return False
    f.seek(summary_start)
    covered = f.read(size - 8 - 29 - summary_start) + record[:25]
    return zlib.crc32(covered) == crc


def _storage(path: Path) -> str:
    if path.suffix not in STORAGES:
        raise BagError(f"{path}: not a rosbag2 storage file (.mcap or .db3)")
    return STORAGES[path.suffix]


def _file_kind(mode: int) -> str:
    """What a file that is not a regular file is, in words."""
    kinds = ((stat.S_ISDIR, "a directory"), (stat.S_ISCHR, "a character device"),
             (stat.S_ISBLK, "a block device"), (stat.S_ISFIFO, "a named pipe (FIFO)"),
             (stat.S_ISSOCK, "a socket"))
    return next((text for test, text in kinds if test(mode)), "a special file")


def _check_file(path: Path, listed_in: Path | None = None) -> None:
    """BagError unless ``path`` is a non-empty regular file (a storage file of a bag).

    The message says what the file is instead: missing, a device, pipe or socket (reading
    one could block or never end), or empty (a bag with no messages: nothing was recorded
    into it, or it was cut to nothing).
    """
    try:
        info = path.stat()
    except FileNotFoundError:
        where = f" (listed in {listed_in})" if listed_in else ""
        raise BagError(f"{path}: no such bag file{where}") from None
    except OSError as err:
        raise BagError(f"{path}: cannot read the bag file ({err.strerror or err})") from None
    if not stat.S_ISREG(info.st_mode):
        raise BagError(f"{path}: {_file_kind(info.st_mode)}, not a bag file")
    if info.st_size == 0:
        raise BagError(f"{path}: empty file (0 bytes): the bag has no messages (nothing was "
                       "recorded into it, or it was cut to nothing)")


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
        _check_file(path)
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
    for file in files:
        _check_file(file, meta if meta.is_file() else None)
    return files


def find_bags(path: str | os.PathLike) -> list[Path]:
    """The bags ``path`` stands for: a bag file, a rosbag2 folder, or each bag in a folder.

    A folder with ``metadata.yaml`` is one bag; any other folder holds separate recordings
    (its ``.mcap`` / ``.db3`` files and rosbag2 sub-folders, sorted by name).
    """
    path = Path(path)
    if not path.exists():
        raise BagError(f"{path}: no such scene folder or bag (file or folder)")
    if not path.is_dir():
        _check_file(path)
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


def readable_topics(path: str | os.PathLike) -> tuple[list[TopicInfo], str | None]:
    """The topics of a bag as far as it reads, damaged or not: ``(topics, damage)``.

    A file whose index is whole (an MCAP summary whose CRC checks, a sqlite3 file rosbags
    opens) gives its topics from there, like :func:`bag_topics`. Otherwise (a cut file, a
    damaged summary or footer, broken pages) its readable messages are streamed and the
    topics and counts are those before the damage; ``damage`` is then the
    :class:`DamagedBag` text (None when no damage was found). Files after a damaged one are
    not read, as no reader gets past it. BagError for what is no bag at all.
    """
    counts: dict[str, tuple[str, int]] = {}
    damage = None
    for file in bag_files(path):
        found, damage = _readable_file_topics(file)
        for t in found:
            kind, n = counts.get(t.name, (t.type, 0))
            counts[t.name] = (kind, n + t.count)
        if damage is not None:
            break
    return [TopicInfo(name, kind, n) for name, (kind, n) in counts.items()], damage


def _mcap_summary_whole(path: Path) -> bool:
    """Whether an MCAP file ends in a footer whose summary (if any) passes its CRC."""
    size = path.stat().st_size
    try:
        with open(path, "rb") as f:
            return size >= 8 + 29 + 8 and _summary_crc_ok(f, size)
    except (struct.error, OSError, ValueError, OverflowError):
        return False


def _readable_file_topics(path: Path) -> tuple[list[TopicInfo], str | None]:
    if _storage(path) == "sqlite3":
        try:
            return _sqlite_topics(path), None
        except BagError:
            pass
        counts: Counter[tuple[str, str]] = Counter()
        try:
            for m in _iter_sqlite(path, None, decode=False):
                counts[m.topic, m.schema_name] += 1
        except DamagedBag as err:
            return [TopicInfo(t, kind, n) for (t, kind), n in counts.items()], str(err)
        return [TopicInfo(t, kind, n) for (t, kind), n in counts.items()], None
    if _mcap_summary_whole(path):
        try:
            return _mcap_topics(path), None
        except BagError:
            pass
    decoder = _RecordDecoder(path, None, decode=False)
    by_topic: Counter[str] = Counter()
    damage = None
    try:
        for m in _iter_mcap(path, None, decode=False, decoder=decoder):
            by_topic[m.topic] += 1
    except DamagedBag as err:
        damage = str(err)
    out: dict[str, TopicInfo] = {}
    for _, channel in sorted(decoder.channels.items()):
        schema = decoder.schemas.get(channel.schema_id)
        if channel.message_encoding == "cdr" and schema is not None:
            out.setdefault(channel.topic, TopicInfo(channel.topic, schema.name,
                                                    by_topic[channel.topic]))
    return list(out.values()), damage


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


def _iter_mcap(path: Path, wanted: set[str] | None, decode: bool,
               decoder: _RecordDecoder | None = None) -> Iterator[BagMessage]:
    """The messages of one MCAP file, streamed (no index needed), CRCs checked.

    ``decoder``: the one to use (its schemas and channels can be looked at afterwards).
    """
    size = path.stat().st_size
    decoder = decoder or _RecordDecoder(path, wanted, decode)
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
    """The rows of a damaged sqlite3 file before the damage, in timestamp order.

    rosbags cannot open a file whose pages are cut or broken. A copy of its whole pages,
    with the page count in its header set to match (a cut file holds fewer than it says),
    lets sqlite read the ``topics`` table and the ``messages`` rows: see
    :func:`_rows_before_damage`. The file is then reported damaged (:class:`DamagedBag`),
    after the rows read.
    """
    import tempfile

    with open(path, "rb") as f:
        head = f.read(100)
    if len(head) < 100 or not head.startswith(b"SQLite format 3\0"):
        raise BagError(why)
    page = int.from_bytes(head[16:18], "big")
    page = 65536 if page == 1 else max(page, 512)
    pages = path.stat().st_size // page
    with tempfile.TemporaryDirectory() as tmp:
        copy = Path(tmp) / path.name
        with open(path, "rb") as src, open(copy, "wb") as dst:
            left = pages * page
            while left > 0:  # streamed: a bag can be larger than memory
                block = src.read(min(left, 1 << 20))
                if not block:
                    break
                dst.write(block)
                left -= len(block)
            dst.seek(28)
            dst.write(pages.to_bytes(4, "big"))
        yield from _rows_before_damage(path, copy, wanted, decode, why)


def _row_keys(db: Any) -> tuple[list[tuple[int, int, int]], str | None]:
    """``(rowid, topic_id, timestamp)`` of the rows the table scan reaches, in rowid order.

    The scan reads only the start of each row (its table page, not the overflow pages that
    hold the rest of a large message) and stops at the first page it cannot read; the
    second value is sqlite's error then (None: the scan reached the end). Rows come in
    batches; near the damage one at a time, as Python's cursor reads a row ahead and drops
    the row it has when that read fails.
    """
    import sqlite3

    keys: list[tuple[int, int, int]] = []
    last, batch = -(2**63), 512
    while True:
        try:  # execute() reads the first row already: it is inside the recovery too
            rows = db.execute("SELECT id, topic_id, timestamp FROM messages WHERE id > ? "
                              "ORDER BY id LIMIT ?", (last, batch)).fetchall()
            if not rows:
                return keys, None
            bad = next((r for r in rows if not all(isinstance(v, int) for v in r)), None)
            if bad is not None:  # a damaged row whose columns are no longer integers
                raise ValueError(f"row {bad[0]!r} has non-integer topic_id or timestamp")
        except (sqlite3.Error, ValueError) as err:
            if batch > 1:
                batch = 1
                continue
            return keys, str(err)
        keys += [(rowid, topic_id, stamp) for rowid, topic_id, stamp in rows]
        last = keys[-1][0]


class _WholeRows:
    """The whole rows of a damaged ``messages`` table: ``(rowid, topic_id, stamp, bytes)``.

    Rows are checked in rowid (insertion) order up to the first one that cannot be read
    whole: its table page, or one of the overflow pages that hold the rest of a large
    message, is missing or broken. Those rows whose ``topic_id`` is wanted come in timestamp
    order (rowid for equal stamps), as an intact file gives them. After an iteration,
    ``whole`` is how many rows were whole and ``damage`` sqlite's error where they ended.
    """

    def __init__(self, db: Any, want: Callable[[int], bool]) -> None:
        self.db, self.want = db, want
        self.whole = 0
        self.damage: str | None = None

    def data(self, rowid: int) -> bytes | None:
        """The row's message bytes; None when a page of it is missing or broken."""
        import sqlite3

        try:
            row = self.db.execute("SELECT data FROM messages WHERE id = ?", (rowid,)).fetchone()
        except sqlite3.Error as err:
            self.damage = str(err)
            return None
        if row is None or not isinstance(row[0], bytes):
            self.damage = f"row {rowid} has no message bytes"
            return None
        return bytes(row[0])

    def __iter__(self) -> Iterator[tuple[int, int, int, bytes]]:
        keys, self.damage = _row_keys(self.db)
        self.whole = len(keys)
        if all(a[2] <= b[2] for a, b in zip(keys, keys[1:])):  # the usual case: one pass
            for i, (rowid, topic_id, stamp) in enumerate(keys):
                raw = self.data(rowid)
                if raw is None:
                    self.whole = i
                    return
                if self.want(topic_id):
                    yield rowid, topic_id, stamp, raw
            return
        # rows inserted out of stamp order: find the whole ones, then give them sorted
        self.whole = next((i for i, key in enumerate(keys) if self.data(key[0]) is None),
                          len(keys))
        for rowid, topic_id, stamp in sorted(keys[:self.whole], key=lambda k: (k[2], k[0])):
            if self.want(topic_id):
                raw = self.data(rowid)
                if raw is None:  # read whole a moment ago: the file changed under us
                    return
                yield rowid, topic_id, stamp, raw


def _rows_before_damage(path: Path, copy: Path, wanted: set[str] | None, decode: bool,
                        why: str) -> Iterator[BagMessage]:
    """The whole rows (:class:`_WholeRows`) of the page-count fixed ``copy`` of ``path``.

    Then :class:`DamagedBag`. sqlite writes a table's pages after the rows' overflow pages
    (a page split moves rows to new pages), so a cut in the first part of a small bag can
    leave no whole row at all: then nothing comes before the DamagedBag.
    """
    import sqlite3

    count = 0
    db = sqlite3.connect(f"file:{copy}?mode=ro&immutable=1", uri=True)
    try:
        try:
            topics = {int(tid): (str(name), str(kind)) for tid, name, kind in
                      db.execute("SELECT id, name, type FROM topics")}
        except (sqlite3.Error, ValueError, TypeError):
            raise BagError(why) from None
        rows = _WholeRows(db, lambda tid: tid in topics and (
            wanted is None or topics[tid][0] in wanted))
        for rowid, topic_id, stamp, raw in rows:
            topic, kind = topics[topic_id]
            msg: Any = raw
            if decode and kind in schemas.TYPESTORE.fielddefs:
                try:
                    msg = schemas.decode(raw, kind)
                except Exception as err:  # noqa: BLE001 - any CDR error: a damaged row
                    raise DamagedBag(f"{path}: damaged sqlite3 data: row {rowid} ({topic}) "
                                     f"does not decode as {kind} ({type(err).__name__}: "
                                     f"{err}) after {count} messages") from None
            yield BagMessage(topic, kind, stamp, msg)
            count += 1
        detail = rows.damage or why.split(": ", 1)[-1]
        raise DamagedBag(f"{path}: damaged sqlite3 file ({detail}) after {count} messages "
                         f"(the {rows.whole} rows before the first broken page, read with "
                         "sqlite directly)")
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
