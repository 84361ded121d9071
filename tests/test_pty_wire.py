"""The simulator's serial wire (a pseudo-terminal) drops what an unread line cannot hold, but
never cuts a frame: a reader that arrives late sees whole frames only."""
from __future__ import annotations

import os
import tty

from simulator.wires import PtyWire


def test_a_full_terminal_drops_whole_frames_and_never_cuts_one(tmp_path):
    wire = PtyWire(str(tmp_path / "gnss.pty"))
    try:
        tty.setraw(wire._slave_fd)  # as pyserial opens it: no line discipline in the way
        frames = [bytes([0xB5, 0x62]) + bytes([k % 251]) * 97 + b"\n" for k in range(400)]
        for frame in frames:  # 40 KB with nobody reading: far more than the terminal holds
            wire.write(frame)
        assert wire.bytes_dropped > 0, "the terminal's buffer never filled: the test proves nothing"
        os.set_blocking(wire._slave_fd, False)
        got = b""
        while True:
            try:
                chunk = os.read(wire._slave_fd, 65536)
            except BlockingIOError:
                break
            if not chunk:
                break
            got += chunk
            wire.write(b"")  # what was held back goes out once there is room
        assert got and len(got) % 100 == 0, len(got)
        seen = [got[i:i + 100] for i in range(0, len(got), 100)]
        assert all(f in frames for f in seen), "a frame was cut"
        assert wire.bytes_tx == len(got)
    finally:
        wire.close()
