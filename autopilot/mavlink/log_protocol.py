"""The MAVLink log-download protocol, as ArduPilot answers it (AP_Logger_MAVLinkLogTransfer):
LOG_REQUEST_LIST -> LOG_ENTRY, LOG_REQUEST_DATA -> LOG_DATA, LOG_REQUEST_END, LOG_ERASE.

A state machine with no sockets: `handle()` answers one request, `poll()` sends the next burst of
a transfer; both return `Out`s for the link to send to the requester. Log ids count from 1,
oldest first (ArduPilot's numbering; MAVProxy, QGroundControl and MAVSDK take it). While armed
every request is refused with a STATUSTEXT, as ArduPilot does: a download competes with the
telemetry. A request out of range gets the protocol's answer, never an exception: an unknown id
or an offset at or past the end a LOG_DATA with count 0 (end of log), a list beyond the logs a
STATUSTEXT.
"""
from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Callable

from autopilot.mavlink.mission_protocol import Out

DATA_LEN = 90  # LOG_DATA's payload
PACKETS_PER_POLL = 40  # ArduPilot SITL's burst; the link polls at least every 20 ms
MESSAGES = frozenset({"LOG_REQUEST_LIST", "LOG_REQUEST_DATA", "LOG_REQUEST_END", "LOG_ERASE"})
SEVERITY_WARNING, SEVERITY_INFO = 4, 6


@dataclass
class _Transfer:
    target: tuple
    log_id: int
    file: object
    ofs: int
    end: int  # the first byte not sent
    past_end: bool  # the request reached past the file: its end is said with a count-0 packet


class LogTransfer:
    def __init__(self, store, current: Callable[[], Path | None] = lambda: None,
                 packets_per_poll: int = PACKETS_PER_POLL):
        self.store = store  # files() oldest first, erase(keep)
        self.current = current  # the file being written, which LOG_ERASE keeps
        self.packets_per_poll = packets_per_poll
        self._transfer: _Transfer | None = None
        self.counters = {"entries_sent": 0, "data_sent": 0, "refused_armed": 0, "out_of_range": 0, "erased": 0}

    def handle(self, name: str, msg, source: tuple, now_s: float, armed: bool) -> list[Out]:
        if armed and name != "LOG_REQUEST_END":
            self.counters["refused_armed"] += 1
            return [_text(source, SEVERITY_WARNING, "Disarm for log download")]
        if name == "LOG_REQUEST_LIST":
            return self._list(source, msg.start, msg.end)
        if name == "LOG_REQUEST_DATA":
            return self._request(source, msg.id, msg.ofs, msg.count)
        if name == "LOG_REQUEST_END":
            self._end()
            return []
        if name == "LOG_ERASE":
            self._end()
            n = self.store.erase(keep=self.current())
            self.counters["erased"] += n
            return [_text(source, SEVERITY_INFO, f"Logs erased: {n}")]
        return []

    def poll(self, now_s: float) -> list[Out]:
        t = self._transfer
        if t is None:
            return []
        outs = []
        for _ in range(self.packets_per_poll):
            want = min(DATA_LEN, t.end - t.ofs)
            try:
                t.file.seek(t.ofs)
                data = t.file.read(want) if want > 0 else b""
            except OSError:
                data = b""  # a file removed or unreadable under us: the end, as ArduPilot says an error
            outs.append(_data(t.target, t.log_id, t.ofs, data))
            t.ofs += len(data)
            if len(data) < DATA_LEN or t.ofs >= t.end:
                if len(data) == DATA_LEN and t.past_end:
                    outs.append(_data(t.target, t.log_id, t.ofs, b""))
                self._end()
                break
        self.counters["data_sent"] += len(outs)
        return outs

    # -- internals ----------------------------------------------------------------------------
    def _list(self, source: tuple, start: int, end: int) -> list[Out]:
        files = self.store.files()
        if not files:
            self.counters["entries_sent"] += 1
            return [Out(source, "log_entry", {"id": 0, "num_logs": 0, "last_log_num": 0, "time_utc": 0, "size": 0})]
        first, last = max(start, 1), min(end, len(files))
        if first > last:
            self.counters["out_of_range"] += 1
            return [_text(source, SEVERITY_WARNING, f"No logs {start}-{end}: have 1-{len(files)}")]
        outs = [Out(source, "log_entry", {"id": f.id, "num_logs": len(files), "last_log_num": len(files),
                                          "time_utc": f.time_utc, "size": f.size_bytes})
                for f in files[first - 1:last]]
        self.counters["entries_sent"] += len(outs)
        return outs

    def _request(self, source: tuple, log_id: int, ofs: int, count: int) -> list[Out]:
        self._end()  # a new request replaces the one running (a client filling a gap)
        f = self.store.by_id(log_id)
        if f is None or ofs >= f.size_bytes or count == 0:
            self.counters["out_of_range"] += 1
            outs = [_data(source, log_id, ofs, b"")]
            if f is None:
                outs.append(_text(source, SEVERITY_WARNING, f"No log {log_id}"))
            return outs
        try:
            handle = open(f.path, "rb")
        except OSError:
            self.counters["out_of_range"] += 1
            return [_data(source, log_id, ofs, b""), _text(source, SEVERITY_WARNING, f"Log {log_id} unreadable")]
        end = min(f.size_bytes, ofs + count)
        self._transfer = _Transfer(source, log_id, handle, ofs, end, ofs + count > f.size_bytes)
        return self.poll(0.0)

    def _end(self) -> None:
        if self._transfer is not None:
            self._transfer.file.close()
            self._transfer = None


def _data(target: tuple, log_id: int, ofs: int, data: bytes) -> Out:
    return Out(target, "log_data", {"id": log_id, "ofs": ofs, "count": len(data),
                                    "data": list(data.ljust(DATA_LEN, b"\0"))})


def _text(target: tuple, severity: int, text: str) -> Out:
    return Out(target, "statustext", {"severity": severity, "text": text.encode()[:50], "id": 0, "chunk_seq": 0})
