"""Recover an unclosed rosbag2 bag (a recorder killed by SIGKILL, an OOM kill, a power cut), as `ros2 bag reindex`.

    reindex BAG                # rebuild BAG/metadata.yaml (and make the storage file readable) in place
    reindex BAG --out COPY     # write the recovered bag to COPY and leave BAG as it is

A recorder that dies leaves a storage file nobody closed: an MCAP file without its summary and
footer (perhaps ending in a half-written chunk), or a sqlite3 file with an open transaction in its
journal, and perhaps no metadata.yaml. The repair reads every complete MCAP record (chunks
included) or every committed sqlite3 row, cuts off a half-written MCAP tail and ends the file as a
file of the crash-safe recorder is ended between flushes (a data end record and a footer without
summary: readers scan it), rolls back an open sqlite3 transaction (sqlite itself does that when
the file is opened for writing), then writes metadata.yaml from what it found. It says how much
it recovered. No ROS needed: rosbags and the standard library only.
"""
from __future__ import annotations

import argparse
import os
import shutil
import sqlite3
import struct
import sys
from dataclasses import dataclass, field
from io import BytesIO
from pathlib import Path

from rosbags.rosbag2.errors import ReaderError
from rosbags.rosbag2.metadata import parse_qos
from rosbags.rosbag2.storage_mcap import decompress

from winflow_ros.bags.bag_format import (
    FOOTER_SIZE, MCAP_MAGIC, MCAP_TAIL, METADATA, OP_CHANNEL, OP_CHUNK, OP_DATA_END, OP_FOOTER, OP_HEADER, OP_MESSAGE,
    OP_SCHEMA, STORAGE_SUFFIXES, TopicCount, type_hash, write_metadata,
)


class RepairError(Exception):
    """The bag cannot be recovered; the message says why (nothing was changed)."""


@dataclass(frozen=True)
class Recovery:
    """What a repair found: the recovered bag and how much of the storage file it keeps."""

    bag: Path  # the bag that now has a metadata.yaml (the input bag, or the copy)
    storage_id: str
    file_name: str
    topics: list[TopicCount]
    start_ns: int | None
    end_ns: int | None
    closed: bool  # the storage file had been closed (footer, no open transaction): only metadata was missing
    dropped_bytes: int = 0  # MCAP: bytes of a half-written tail cut off
    rolled_back: bool = False  # sqlite3: an open transaction (its journal) was rolled back

    @property
    def message_count(self) -> int:
        return sum(t.message_count for t in self.topics)

    def describe(self) -> str:
        """One line for a person: what was recovered, what was lost."""
        seconds = 0.0 if self.start_ns is None or self.end_ns is None else (self.end_ns - self.start_ns) * 1e-9
        state = ("the storage file ends cleanly (closed, or ended at a flush): only metadata.yaml was rebuilt" if self.closed
                 else "the storage file was not closed"
                 + (f"; a half-written tail of {self.dropped_bytes} bytes was cut off" if self.dropped_bytes else "")
                 + ("; its open transaction (the last uncommitted messages) was rolled back" if self.rolled_back
                    else ""))
        busiest = sorted(self.topics, key=lambda t: -t.message_count)[:4]
        return (f"recovered {self.message_count} messages on {len(self.topics)} topics, {seconds:.1f} s of recording"
                + (" (" + ", ".join(f"{t.name}: {t.message_count}" for t in busiest) + ")" if busiest else "")
                + f" from {self.storage_id} file {self.file_name}; {state}")


def storage_file(bag: Path) -> tuple[Path, str]:
    """The bag's one storage file and its plugin; RepairError if there is none or several."""
    if not bag.is_dir():
        raise RepairError(f"{bag}: no such bag directory")
    files = sorted(p for p in bag.iterdir() if p.suffix in STORAGE_SUFFIXES and p.is_file())
    if len(files) != 1:
        raise RepairError(f"{bag}: expected one .mcap or .db3 storage file, found "
                          f"{[p.name for p in files] or 'none'}")
    return files[0], STORAGE_SUFFIXES[files[0].suffix]


def needs_repair(bag: Path) -> bool:
    """True for a bag that its writer did not close: no metadata.yaml, an MCAP file without its footer, or a
    sqlite3 file with a journal of an open transaction."""
    if not (bag / METADATA).exists():
        return True
    try:
        path, storage_id = storage_file(bag)
    except RepairError:
        return False
    if storage_id == "sqlite3":
        return Path(f"{path}-journal").exists() and Path(f"{path}-journal").stat().st_size > 0
    with path.open("rb") as stream:
        size = stream.seek(0, os.SEEK_END)
        if size < len(MCAP_MAGIC) + FOOTER_SIZE:
            return True
        stream.seek(-FOOTER_SIZE, os.SEEK_END)
        footer = stream.read()
    return footer[0] != OP_FOOTER or footer[-len(MCAP_MAGIC):] != MCAP_MAGIC


# ---- MCAP ------------------------------------------------------------------------------------


class _Truncated(Exception):
    """A record that does not fit (half-written or damaged): the scan ends before it."""


def _string(record: BytesIO) -> str:
    (size,) = struct.unpack("<I", _exact(record, 4))
    return _exact(record, size).decode()


def _exact(record: BytesIO, size: int) -> bytes:
    data = record.read(size)
    if len(data) != size:
        raise _Truncated
    return data


@dataclass
class _McapScan:
    schemas: dict[int, tuple[str, str]] = field(default_factory=dict)  # id -> (name, data)
    channels: dict[int, TopicCount] = field(default_factory=dict)
    start_ns: int | None = None
    end_ns: int | None = None

    def record(self, op: int, body: bytes) -> None:
        """Take one schema, channel or message record (inside a chunk or not); others are skipped."""
        record = BytesIO(body)
        if op == OP_SCHEMA:
            (schema_id,) = struct.unpack("<H", _exact(record, 2))
            name, _encoding = _string(record), _string(record)
            self.schemas[schema_id] = (name, _exact(record, struct.unpack("<I", _exact(record, 4))[0]).decode())
        elif op == OP_CHANNEL:
            channel_id, schema_id = struct.unpack("<HH", _exact(record, 4))
            topic, encoding = _string(record), _string(record)
            metadata = BytesIO(_exact(record, struct.unpack("<I", _exact(record, 4))[0]))
            values = {}
            while metadata.tell() < len(metadata.getbuffer()):
                key = _string(metadata)
                values[key] = _string(metadata)
            msgtype = self.schemas.get(schema_id, ("", ""))[0]
            if channel_id not in self.channels:
                self.channels[channel_id] = TopicCount(
                    topic, msgtype, encoding, parse_qos(values.get("offered_qos_profiles", "")),
                    values.get("topic_type_hash", "") or type_hash(msgtype))
        elif op == OP_MESSAGE:
            channel_id, _sequence, log_time = struct.unpack("<HIQ", _exact(record, 14))
            channel = self.channels.get(channel_id)
            if channel is None:
                raise _Truncated  # a message before its channel: not a file this scan can trust from here
            channel.message_count += 1
            self.start_ns = log_time if self.start_ns is None else min(self.start_ns, log_time)
            self.end_ns = log_time if self.end_ns is None else max(self.end_ns, log_time)


def _records(stream, end: int):
    """(op, body, offset after it) of each complete record from the stream's position to `end`."""
    while True:
        start = stream.tell()
        head = stream.read(9)
        if len(head) < 9:
            return
        op, length = head[0], struct.unpack("<Q", head[1:])[0]
        if start + 9 + length > end:
            return
        yield op, stream.read(length), start + 9 + length


def _chunk_records(body: bytes):
    record = BytesIO(body)
    _start, _end, uncompressed_size, crc = struct.unpack("<QQQI", _exact(record, 28))
    compression = _string(record)
    (compressed_size,) = struct.unpack("<Q", _exact(record, 8))
    try:
        data = decompress(_exact(record, compressed_size), compression, uncompressed_size, crc)
    except (ReaderError, ValueError, RuntimeError) as error:  # a damaged chunk (crc, compression)
        raise _Truncated from error
    inner = BytesIO(data)
    for op, inner_body, _ in _records(inner, len(data)):
        yield op, inner_body
    if inner.tell() != len(data):
        raise _Truncated


def scan_mcap(path: Path) -> tuple[_McapScan, int, bool]:
    """Every complete record of an MCAP file: (what they hold, offset after the last complete data record,
    whether the file was closed or flushed: its data section ends in a data end record and a footer)."""
    size = path.stat().st_size
    scan = _McapScan()
    with path.open("rb") as stream:
        magic = stream.read(len(MCAP_MAGIC))
        if not magic:
            raise RepairError(f"{path}: empty file, nothing was ever written to it")
        if magic != MCAP_MAGIC:
            raise RepairError(f"{path}: not an MCAP file")
        good_end, closed, first = stream.tell(), False, True
        for op, body, after in _records(stream, size):
            if first and op != OP_HEADER:
                raise RepairError(f"{path}: no MCAP header record")
            first = False
            if op in (OP_DATA_END, OP_FOOTER):
                stream.seek(-FOOTER_SIZE, os.SEEK_END)
                footer = stream.read()
                closed = footer[0] == OP_FOOTER and footer.endswith(MCAP_MAGIC)
                break
            try:
                if op == OP_CHUNK:
                    inner = _McapScan(dict(scan.schemas), {k: _copy(v) for k, v in scan.channels.items()},
                                      scan.start_ns, scan.end_ns)
                    for inner_op, inner_body in _chunk_records(body):
                        inner.record(inner_op, inner_body)
                    scan = inner  # a chunk counts whole or not at all
                else:
                    scan.record(op, body)
            except (_Truncated, UnicodeDecodeError, struct.error):
                break
            good_end = after
    if first:
        raise RepairError(f"{path}: the MCAP header record is incomplete, nothing to recover")
    return scan, good_end, closed


def _copy(topic: TopicCount) -> TopicCount:
    return TopicCount(topic.name, topic.msgtype, topic.serialization_format, list(topic.offered_qos_profiles),
                      topic.type_description_hash, topic.message_count)


def _repair_mcap(path: Path, bag: Path, out: Path | None) -> Recovery:
    scan, good_end, closed = scan_mcap(path)
    size = path.stat().st_size
    target = path if out is None else out / path.name
    if out is not None:
        with path.open("rb") as source, target.open("xb") as copy:
            _copy_bytes(source, copy, size if closed else good_end)
            if not closed:
                copy.write(MCAP_TAIL)
    elif not closed:
        with path.open("r+b") as stream:
            stream.truncate(good_end)
            stream.seek(good_end)
            stream.write(MCAP_TAIL)
            stream.flush()
            os.fsync(stream.fileno())
    return Recovery(bag=out or bag, storage_id="mcap", file_name=path.name, topics=list(scan.channels.values()),
                    start_ns=scan.start_ns, end_ns=scan.end_ns, closed=closed,
                    dropped_bytes=0 if closed else size - good_end)


def _copy_bytes(source, target, count: int) -> None:
    while count > 0:
        block = source.read(min(count, 1 << 20))
        if not block:
            break
        target.write(block)
        count -= len(block)


# ---- sqlite3 ---------------------------------------------------------------------------------


def _repair_sqlite3(path: Path, bag: Path, out: Path | None) -> Recovery:
    journal = Path(f"{path}-journal")
    rolled_back = journal.exists() and journal.stat().st_size > 0
    target = path
    if out is not None:  # sqlite rolls an open transaction back when it opens the file: do it on a copy
        target = out / path.name
        shutil.copyfile(path, target)
        for suffix in ("-journal", "-wal"):
            if Path(f"{path}{suffix}").exists():
                shutil.copyfile(f"{path}{suffix}", f"{target}{suffix}")
    try:
        connection = sqlite3.connect(target)
        try:
            tables = {row[0] for row in connection.execute("SELECT name FROM sqlite_master WHERE type='table'")}
            if not {"topics", "messages"} <= tables:
                raise RepairError(f"{path}: not a rosbag2 sqlite3 file (tables: {sorted(tables)})")
            columns = {row[1] for row in connection.execute("PRAGMA table_info(topics)")}
            hash_column = "type_description_hash" if "type_description_hash" in columns else "''"
            qos_column = "offered_qos_profiles" if "offered_qos_profiles" in columns else "''"
            counts = {topic_id: (count, first, last) for topic_id, count, first, last in connection.execute(
                "SELECT topic_id, COUNT(*), MIN(timestamp), MAX(timestamp) FROM messages GROUP BY topic_id")}
            topics = []
            for topic_id, name, msgtype, serialization, qos, digest in connection.execute(
                    f"SELECT id, name, type, serialization_format, {qos_column}, {hash_column} FROM topics ORDER BY id"):
                topics.append(TopicCount(name, msgtype, serialization, parse_qos(qos or ""),
                                         digest or type_hash(msgtype), counts.get(topic_id, (0,))[0]))
            firsts = [first for _, first, _ in counts.values()]
            lasts = [last for _, _, last in counts.values()]
        finally:
            connection.close()
    except sqlite3.DatabaseError as error:
        raise RepairError(f"{path}: not a readable sqlite3 file ({error})") from None
    closed = not rolled_back and (bag / METADATA).exists()
    return Recovery(bag=out or bag, storage_id="sqlite3", file_name=path.name, topics=topics,
                    start_ns=min(firsts, default=None), end_ns=max(lasts, default=None), closed=closed,
                    rolled_back=rolled_back)


# ---- the repair ------------------------------------------------------------------------------


def reindex(bag: Path, out: Path | None = None) -> Recovery:
    """Recover `bag` in place (out None) or into the new directory `out` (the bag is then only read).

    RepairError, with nothing changed, if the bag has no storage file or it holds no complete record.
    """
    bag = Path(bag)
    path, storage_id = storage_file(bag)
    if out is not None:
        out = Path(out)
        if out.exists():
            raise RepairError(f"{out} exists already, not overwriting")
        out.mkdir(parents=True)
    try:
        repair = _repair_mcap if storage_id == "mcap" else _repair_sqlite3
        recovery = repair(path, bag, out)
        write_metadata(recovery.bag, storage_id, recovery.file_name, recovery.topics, recovery.start_ns,
                       recovery.end_ns)
    except BaseException:
        if out is not None:
            shutil.rmtree(out, ignore_errors=True)
        raise
    return recovery


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="reindex", description=__doc__.split("\n\n")[0])
    parser.add_argument("bag", type=Path, help="rosbag2 bag directory (MCAP or sqlite3)")
    parser.add_argument("--out", type=Path, help="write the recovered bag here (a new directory) instead of in place")
    args = parser.parse_args(argv)
    try:
        recovery = reindex(args.bag, args.out)
    except (RepairError, OSError) as error:
        print(f"reindex: error: {error}", file=sys.stderr)
        return 2
    print(f"reindex: {recovery.bag}: {recovery.describe()}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
