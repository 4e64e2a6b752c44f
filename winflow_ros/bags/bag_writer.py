"""A rosbag2 writer (rosbags) whose bag stays readable at every moment, up to `flush_period` s back.

rosbags' writer keeps an MCAP chunk in memory until it holds 1 MiB and writes the file's end (the
summary and footer) and metadata.yaml only at close; its sqlite3 writer commits only at close. A
recorder killed by SIGKILL therefore left an empty MCAP file or an uncommitted sqlite3 file. This
writer flushes at least every `flush_period` s:

- MCAP: the pending chunk is written (chunks by time as well as by size), followed by a data end
  record and a footer without summary, so readers (rosbags, the `mcap` library, rosbag2) scan the
  file as it is; the next flush writes its chunk over that tail. `close()` writes the full summary.
- sqlite3: the open transaction is committed.

After each flush metadata.yaml is replaced (atomically) with the counts of what is now on disk. A
kill in the middle of a flush leaves a half-written tail that `reindex` (winflow_ros.bags.bag_repair)
cuts off. Timestamps are kept non-decreasing (a wall clock stepped back by NTP is held), because
readers of an MCAP file without index need them in order.

When the storage refuses more bytes (a full disk, a file-size limit) the writer stops: it keeps the
bag as it was at the last flush (readable), closes its files and raises StorageError.
"""
from __future__ import annotations

import errno
import os
import resource
import shutil
import sqlite3
import time
from collections.abc import Sequence
from pathlib import Path
from typing import NoReturn

from rosbags.interfaces import Connection, ConnectionExtRosbag2, Qos
from rosbags.rosbag2 import StoragePlugin, Writer
from rosbags.rosbag2.enums import CompressionMode
from rosbags.rosbag2.storage_mcap import McapWriter
from rosbags.rosbag2.storage_sqlite3 import Sqlite3Writer
from rosbags.typesys.store import Typestore

from winflow_ros.bags.bag_format import BAG_VERSION, MCAP_TAIL, TopicCount, write_metadata

STORAGES = {"mcap": StoragePlugin.MCAP, "sqlite3": StoragePlugin.SQLITE3}
FULL_ERRNOS = {errno.ENOSPC, errno.EFBIG, errno.EDQUOT}


class StorageError(Exception):
    """The bag's storage refused a write (disk full, file-size limit, I/O error); the bag was kept as at
    the last flush and closed. The message says why and what the bag holds."""


class _FlushingMcapWriter(McapWriter):
    """rosbags' MCAP storage writer that can end its file readably at any flush."""

    def __init__(self, path: Path, compression: CompressionMode) -> None:
        super().__init__(path, compression)
        self.tail_offset: int | None = None  # where the last flush's data end + footer begin
        self.flushed_end = 0  # bytes of the file that hold flushed records (before the tail)

    def close_chunk(self) -> None:
        self._drop_tail()
        super().close_chunk()

    def _drop_tail(self) -> None:
        if self.tail_offset is not None:
            self.bio.seek(self.tail_offset)
            self.bio.truncate()
            self.tail_offset = None

    def flush(self) -> None:
        if self.tail_offset is not None and not self.chunk.bio.tell():
            return  # nothing new since the last flush
        if self.chunk.bio.tell():
            self.close_chunk()
        self.flushed_end = self.bio.tell()
        self.bio.write(MCAP_TAIL)
        self.tail_offset = self.flushed_end
        self.bio.flush()
        os.fsync(self.bio.fileno())

    def close(self, version: int, metadata: str) -> None:
        self._drop_tail()
        super().close(version, metadata)

    def keep_flushed(self) -> None:
        """After a failed write: the file as at the last flush (its records, then the tail), closed."""
        try:
            self.abort()  # may fail again writing its buffer: the truncation below undoes that
        except OSError:
            pass
        with open(self.path, "r+b") as stream:
            stream.truncate(self.flushed_end)
            stream.seek(self.flushed_end)
            stream.write(MCAP_TAIL)


class _FlushingSqlite3Writer(Sqlite3Writer):
    """rosbags' sqlite3 storage writer that commits on flush."""

    def flush(self) -> None:
        self.conn.commit()

    def keep_flushed(self) -> None:
        """After a failed write: drop the uncommitted rows (the file keeps what was committed), close."""
        self.abort()


class CrashSafeWriter(Writer):
    """A rosbags Writer that flushes its storage file and metadata.yaml at least every flush_period s."""

    STORAGE_PLUGINS = {StoragePlugin.SQLITE3: _FlushingSqlite3Writer, StoragePlugin.MCAP: _FlushingMcapWriter}

    def __init__(self, path: Path | str, storage: str, flush_period: float = 1.0) -> None:
        if storage not in STORAGES:
            raise ValueError(f"storage must be one of {sorted(STORAGES)}, got {storage!r}")
        if not flush_period > 0:
            raise ValueError(f"flush_period must be > 0 s, got {flush_period}")
        super().__init__(path, version=BAG_VERSION, storage_plugin=STORAGES[storage])
        self.storage_id = storage
        self.flush_period = flush_period
        self.failed: str | None = None  # why the storage stopped taking writes
        self._last_timestamp = 0
        self._last_flush = time.monotonic()
        self._flushed_counts: dict[int, int] = {}
        self._flushed_range: tuple[int | None, int | None] = (None, None)
        self._flushed_state: tuple[int, int] | None = None  # (connections, messages) at the last flush

    @property
    def message_count(self) -> int:
        return sum(self.counts.values())

    @property
    def flushed_message_count(self) -> int:
        """Messages on disk as of the last flush: what a kill now would leave."""
        return sum(self._flushed_counts.values())

    def open(self) -> None:
        """Create the bag, its storage file and a first metadata.yaml (no topics yet)."""
        super().open()
        self.flush()

    def add_connection(self, topic: str, msgtype: str, *, typestore: Typestore | None = None,
                       offered_qos_profiles: Sequence[Qos] = ()) -> Connection:  # type: ignore[override]
        self._ensure_open()
        try:
            return super().add_connection(topic, msgtype, typestore=typestore, offered_qos_profiles=offered_qos_profiles)
        except (OSError, sqlite3.Error) as error:
            self._fail(error)

    def write(self, connection: Connection, timestamp: int, data: bytes | memoryview) -> None:
        """Append one message (timestamp held at the last one if the clock went back); flush if due."""
        self._ensure_open()
        self._last_timestamp = max(timestamp, self._last_timestamp)
        try:
            super().write(connection, self._last_timestamp, data)
        except (OSError, sqlite3.Error) as error:
            self._fail(error)
        if time.monotonic() - self._last_flush >= self.flush_period:
            self.flush()

    def flush(self) -> None:
        """Put everything written so far on disk, readable, and metadata.yaml with its counts."""
        self._ensure_open()
        state = (len(self.connections), self.message_count)
        if state == self._flushed_state:
            self._last_flush = time.monotonic()
            return
        try:
            self.storage.flush()
            self._flushed_state = state
            self._flushed_counts = dict(self.counts)
            self._flushed_range = ((self.min_timestamp, self.max_timestamp) if self.message_count else (None, None))
            self._write_metadata()
        except (OSError, sqlite3.Error) as error:
            self._fail(error)
        self._last_flush = time.monotonic()

    def flush_if_due(self) -> None:
        if self.storage is not None and time.monotonic() - self._last_flush >= self.flush_period:
            self.flush()

    def close(self) -> None:
        """Finish the bag: MCAP summary and footer, last commit, metadata.yaml with every message."""
        if self.storage is None:
            return
        try:
            super().close()
        except (OSError, sqlite3.Error) as error:
            self._fail(error)

    def _write_metadata(self) -> None:
        topics = [TopicCount(c.topic, c.msgtype, c.ext.serialization_format, list(c.ext.offered_qos_profiles),
                             c.digest, self._flushed_counts.get(c.id, 0))
                  for c in self.connections if isinstance(c.ext, ConnectionExtRosbag2)]
        write_metadata(self.path, self.storage_id, self.storage.path.name, topics, *self._flushed_range)

    def _ensure_open(self) -> None:
        if self.storage is None:
            raise StorageError(self.failed or f"{self.path} is closed")

    def _fail(self, error: OSError | sqlite3.Error) -> NoReturn:
        """Keep the bag as at the last flush, close it, and raise StorageError saying why."""
        storage, self.storage = self.storage, None
        cause = _cause(error, storage.path if storage is not None else self.path)
        kept = "the bag is kept as at the last flush"
        try:
            if storage is not None:
                storage.keep_flushed()
        except (OSError, sqlite3.Error) as second:
            kept = f"the bag could not be ended cleanly ({second}); `reindex` recovers what it holds"
        self.failed = (f"{self.path}: {cause} ({type(error).__name__}: {error}); {kept}, with "
                       f"{self.flushed_message_count} messages, and closed")
        raise StorageError(self.failed) from error


def _cause(error: OSError | sqlite3.Error, path: Path) -> str:
    """Why a write failed, in words. sqlite reports a file-size limit as a plain I/O error, so the limit and
    the free space are looked at too."""
    if (isinstance(error, OSError) and error.errno in FULL_ERRNOS) or getattr(
            error, "sqlite_errorname", "") == "SQLITE_FULL":
        return "the disk is full or a file-size limit was reached"
    try:
        if shutil.disk_usage(path.parent).free < 16 << 20:
            return "the disk is full"
    except OSError:
        pass
    limit = resource.getrlimit(resource.RLIMIT_FSIZE)[0]
    if limit != resource.RLIM_INFINITY:
        return f"a write failed, probably at the file-size limit of {limit} bytes (RLIMIT_FSIZE) in force"
    return "a write failed"
