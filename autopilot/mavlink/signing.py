"""MAVLink 2 message signing, checked in the order that cannot be poisoned, and kept across restarts.

mavlink.io/en/guide/message_signing.html: a signed frame ends with link id (1 byte), timestamp
(6 bytes, 10 us units since 2015-01-01) and the first 6 bytes of SHA-256(key + frame up to the
signature). A stream is (link id, system, component); its timestamp must rise. pymavlink's
`check_signature` records the stream's timestamp *before* it compares the signature, so one
forged frame with timestamp 2^48-1 made every later real message "old". Here the signature is
verified first, then the timestamp, and only then is it recorded.

The spec asks a system to keep its last timestamps across restarts, or a captured message can
be replayed within the one-minute window a new stream gets: `SigningStore` keeps them, with our
own outgoing timestamp, in signing.json beside the mission and parameters.

Pure apart from SigningStore's file.
"""
from __future__ import annotations

import hashlib
import hmac
import json
import logging
import time
from pathlib import Path

from autopilot.common.files import write_text_atomic

log = logging.getLogger("autopilot.mavlink")

SIGNATURE_BLOCK_LEN = 13  # link id, 6-byte timestamp, 6-byte signature
NEW_STREAM_WINDOW = 6_000_000  # 1 min in 10 us units: how far behind us a new stream may start
EPOCH_UNIX_S = 1420070400  # 2015-01-01
MAX_STREAMS = 256  # only key holders make streams; the bound keeps a leaked key from filling a disk
FORMAT = 1


def now_timestamp(unix_s: float | None = None) -> int:
    """MAVLink signing time now: 10 us units since 2015-01-01."""
    return int(((time.time() if unix_s is None else unix_s) - EPOCH_UNIX_S) * 100_000)


def signature_ok(key: bytes, msgbuf: bytes) -> bool:
    """The frame's 6-byte signature is the one `key` gives (constant-time compare)."""
    digest = hashlib.sha256(key + bytes(msgbuf[:-6])).digest()[:6]
    return hmac.compare_digest(digest, bytes(msgbuf[-6:]))


def frame_stream(msgbuf: bytes, system_id: int, component_id: int) -> tuple[tuple[int, int, int], int]:
    """((link id, system, component), timestamp) of a signed frame."""
    block = msgbuf[-SIGNATURE_BLOCK_LEN:]
    return (block[0], system_id, component_id), int.from_bytes(bytes(block[1:7]), "little")


class Streams:
    """The last accepted timestamp of each stream, and ours (the next one we sign with)."""

    def __init__(self, timestamps: dict | None = None, own_timestamp: int = 0):
        self.timestamps: dict[tuple[int, int, int], int] = dict(timestamps or {})
        self.own_timestamp = own_timestamp
        self.dirty = False  # changed since the last save

    def check(self, key: bytes, msgbuf: bytes, system_id: int, component_id: int) -> str | None:
        """None when the frame is accepted (and its timestamp recorded); else why not."""
        if not signature_ok(key, msgbuf):
            return "bad signature"  # nothing recorded: a forged frame cannot move a stream
        stream, timestamp = frame_stream(msgbuf, system_id, component_id)
        last = self.timestamps.get(stream)
        if last is not None and timestamp <= last:
            return "old timestamp (a replay?)"
        if last is None and timestamp + NEW_STREAM_WINDOW < self.own_timestamp:
            return "new stream more than a minute behind"
        if last is None and len(self.timestamps) >= MAX_STREAMS:
            del self.timestamps[min(self.timestamps, key=self.timestamps.get)]
        self.timestamps[stream] = timestamp
        # As the spec says: our next timestamp is at least the newest we accepted.
        self.own_timestamp = max(self.own_timestamp, timestamp)
        self.dirty = True
        return None

    def to_json(self) -> str:
        return json.dumps({"format": FORMAT, "own_timestamp": self.own_timestamp,
                           "streams": [[*stream, t] for stream, t in self.timestamps.items()]})

    @classmethod
    def from_json(cls, text: str) -> "Streams":
        data = json.loads(text)
        if not isinstance(data, dict) or data.get("format") != FORMAT:
            raise ValueError("not a signing state of format 1")
        own, rows = data.get("own_timestamp"), data.get("streams")
        if not _uint48(own) or not isinstance(rows, list):
            raise ValueError("own_timestamp or streams missing")
        timestamps = {}
        for row in rows[:MAX_STREAMS]:
            if not (isinstance(row, list) and len(row) == 4 and all(_uint48(v) for v in row)
                    and row[0] < 256 and row[1] < 256 and row[2] < 256):
                raise ValueError(f"bad stream entry {str(row)[:40]}")
            timestamps[(row[0], row[1], row[2])] = row[3]
        return cls(timestamps, own)


def _uint48(v) -> bool:
    return isinstance(v, int) and not isinstance(v, bool) and 0 <= v < 2**48


class SigningStore:
    """signing.json in the state folder, written atomically like the mission."""

    def __init__(self, state_dir: Path):
        self.path = Path(state_dir) / "signing.json"

    def load(self) -> Streams:
        """The stored streams, our timestamp at least now; empty (logged) if unreadable."""
        streams = Streams()
        if self.path.exists():
            try:
                streams = Streams.from_json(self.path.read_text())
            except (ValueError, RecursionError, UnicodeDecodeError, OSError) as exc:
                log.error("signing state %s unreadable (%s): replays of the last minute are not refused",
                          self.path, exc)
        streams.own_timestamp = max(streams.own_timestamp + 1, now_timestamp())
        return streams

    def save(self, streams: Streams) -> None:
        write_text_atomic(self.path, streams.to_json())
        streams.dirty = False
