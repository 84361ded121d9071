"""The writer thread: records go into a bounded queue and reach the disk from here, so the
control loop never waits on a disk.

`put()` appends a packed record to the pending buffer (a lock held for an append), and
`put_many()` a tick's records, each packed bytes or a `(MessageType, values)` pair that this
thread packs (struct work off the control thread); past `max_queue_bytes` pending (by each
record's size) they are dropped and counted. Every FLUSH_PERIOD_S the thread
writes what is pending, flushes and fsyncs: a SIGKILL or a power loss costs at most that much,
and a record is only ever written whole, so what is on disk parses. A write that fails (a full
disk, a read-only folder, a file-size limit) stops logging: `on_error` says why, once, and
everything after is dropped and counted; the control loop goes on.
"""
from __future__ import annotations

import logging
import os
import struct
import threading
from pathlib import Path
from typing import Callable

from autopilot.flightlog import records
from autopilot.flightlog.store import LogStore

log = logging.getLogger("autopilot.flightlog")

FLUSH_PERIOD_S = 0.5  # what a kill or power loss may lose
DSF_PERIOD_S = 1.0


class _Marker:
    def __init__(self, name: str):
        self.name = name


OPEN, CLOSE = _Marker("open"), _Marker("close")


def _size(item) -> int:
    return item[0].length if type(item) is tuple else len(item)


class LogWriter:
    def __init__(self, store: LogStore, header: bytes, *, max_queue_bytes: int, max_total_bytes: int,
                 time_us: Callable[[], int], on_error: Callable[[str], None]):
        self.store, self.header = store, header
        self.max_queue_bytes, self.max_total_bytes = max_queue_bytes, max_total_bytes
        self.time_us, self.on_error = time_us, on_error
        self._lock = threading.Lock()
        self._pending: list = []  # bytes, (MessageType, values), or OPEN / CLOSE, in order
        self._pending_bytes = 0
        self._wake = threading.Event()
        self._stop = False
        self._thread: threading.Thread | None = None
        self._file = None
        self.path: Path | None = None  # the file being written (or the last one)
        self.paths: list[Path] = []
        self.records = 0  # records accepted into the queue
        self.records_written = 0  # of those, the ones on disk
        self.dropped = 0  # records dropped: queue full, or logging stopped by an error
        self.bytes_written = 0
        self.error: str | None = None
        self.bad_values = 0  # records whose values their columns could not hold (dropped)
        self._free = [max_queue_bytes, 0, 0, 0]  # min, max, sum, samples since the last DSF
        self._dsf_us = 0

    # -- the caller's side (the control thread) ------------------------------------------------
    def put(self, record: bytes) -> None:
        with self._lock:
            if self.error is not None or self._pending_bytes + len(record) > self.max_queue_bytes:
                self.dropped += 1
                return
            self._pending.append(record)
            self._pending_bytes += len(record)
            self.records += 1

    def put_many(self, batch: list) -> None:
        """A tick's records at once: all of them, or (the queue full) none, counted."""
        size = sum(map(_size, batch))
        with self._lock:
            if self.error is not None or self._pending_bytes + size > self.max_queue_bytes:
                self.dropped += len(batch)
                return
            self._pending.extend(batch)
            self._pending_bytes += size
            self.records += len(batch)

    def open(self) -> None:
        """Start a new file (its header first) with the records queued after this."""
        with self._lock:
            self._pending.append(OPEN)
        self._wake.set()

    def start(self) -> None:
        """Start the thread (once; again after stop())."""
        if self._thread is None or not self._thread.is_alive():
            self._stop = False
            self._thread = threading.Thread(target=self._run, name="flightlog", daemon=True)
            self._thread.start()

    def close_file(self) -> None:
        with self._lock:
            self._pending.append(CLOSE)
        self._wake.set()

    def stop(self, timeout_s: float = 5.0) -> None:
        """Write what is pending, close the file, end the thread."""
        self._stop = True
        self._wake.set()
        if self._thread is not None:
            self._thread.join(timeout_s)

    def queue_free_bytes(self) -> int:
        return self.max_queue_bytes - self._pending_bytes

    # -- the thread ---------------------------------------------------------------------------
    def _run(self) -> None:
        while True:
            self._wake.wait(FLUSH_PERIOD_S)
            self._wake.clear()
            stopping = self._stop
            self._drain()
            if stopping:
                self._close()
                return

    def _drain(self) -> None:
        with self._lock:
            pending, self._pending, self._pending_bytes = self._pending, [], 0
        self._note_free(self.max_queue_bytes - sum(_size(p) for p in pending if not isinstance(p, _Marker)))
        chunk: list[bytes] = []
        for item in pending:
            kind = type(item)
            if kind is bytes:
                chunk.append(item)
                continue
            if kind is tuple:
                try:
                    chunk.append(item[0].pack(*item[1]))
                except (struct.error, TypeError) as exc:  # a value its column cannot hold: that record only
                    self.dropped += 1
                    if not self.bad_values:
                        log.warning("flight log: a %s record not written: %s", item[0].name, exc)
                    self.bad_values += 1
                continue
            self._write(chunk)
            chunk = []
            if item is OPEN:
                self._close()
                self._open()
            else:
                self._close()
        now_us = self.time_us()
        if self._file is not None and now_us - self._dsf_us >= DSF_PERIOD_S * 1e6:
            self._dsf_us = now_us
            self._write(chunk)
            chunk = []
            self._write([self._dsf(now_us)], counted=False)
        self._write(chunk)
        self._sync()

    def _note_free(self, free: int) -> None:
        f = self._free
        f[0], f[1], f[2], f[3] = min(f[0], free), max(f[1], free), f[2] + free, f[3] + 1

    def _dsf(self, now_us: int) -> bytes:
        mn, mx, total, n = self._free
        self._free = [self.max_queue_bytes, 0, 0, 0]
        return records.DSF.pack(now_us, self.dropped, 0, self.bytes_written, mn, mx, total // max(n, 1))

    def _open(self) -> None:
        if self.error is not None:
            return
        try:
            path = self.store.new_path()
            self.store.prune(self.max_total_bytes, extra_bytes=len(self.header))
            self._file = open(path, "xb", buffering=0)
            self.path = path
            self.paths.append(path)
            self._file_bytes = 0
            self._others_bytes = self._total_of_others()
            self._write([self.header], counted=False)
        except OSError as exc:
            self._fail(f"cannot open a log in {self.store.folder}: {exc.strerror or exc}")

    def _write(self, chunk: list[bytes], counted: bool = True) -> None:
        if not chunk:
            return
        if self._file is None:  # no file to take them (none opened, or it failed)
            if counted:
                self.dropped += len(chunk)
            return
        data = b"".join(chunk)
        if self._file_bytes + len(data) > self.max_total_bytes:
            self.dropped += len(chunk)
            self._fail(f"log {self.path.name} reached log.max_total_mb")
            return
        try:
            view = memoryview(data)
            while view:  # a short write (a disk filling up) writes the rest or raises
                n = self._file.write(view)
                view = view[n:]
        except OSError as exc:
            self.dropped += len(chunk)
            self._fail(f"write failed: {exc.strerror or exc}")
            return
        self._file_bytes += len(data)
        self.bytes_written += len(data)
        if counted:
            self.records_written += len(chunk)
        if self._others_bytes + self._file_bytes > self.max_total_bytes:  # the others make room as this grows
            self.store.prune(self.max_total_bytes, keep=self.path)
            self._others_bytes = self._total_of_others()

    def _total_of_others(self) -> int:
        return sum(f.size_bytes for f in self.store.files() if f.path != self.path)

    def _sync(self) -> None:
        if self._file is not None:
            try:
                os.fsync(self._file.fileno())
            except OSError as exc:
                self._fail(f"sync failed: {exc.strerror or exc}")

    def _close(self) -> None:
        if self._file is not None:
            try:
                self._file.close()
            except OSError:
                pass
            self._file = None

    def _fail(self, why: str) -> None:
        with self._lock:
            first = self.error is None
            self.error = why
            self.dropped += sum(1 for p in self._pending if not isinstance(p, _Marker))
            self._pending, self._pending_bytes = [p for p in self._pending if isinstance(p, _Marker)], 0
        self._close()
        if first:
            self.on_error(why)
