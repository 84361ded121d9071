"""u-blox UBX backend: NAV-PVT and NAV-RELPOSNED frames into position and heading samples.

    NAV-PVT        position (1e-7 deg), fix type, carrier solution, satellites, hAcc -> PositionFix
    NAV-RELPOSNED  heading of a moving-base pair (relPosHeading, accHeading)          -> HeadingSample

Frames are found in the byte stream by their sync characters (0xB5 0x62), length and 8-bit
Fletcher checksum, reassembled across reads, and decoded with pyubx2. Counted by kind and
dropped: `garbage` (bytes skipped to the next sync), `bad_checksum`, `overlong` (a declared
length beyond any NAV message), `unparseable`, `unknown` (other classes and ids), `no_fix`
(gnssFixOK clear, fix type below 3D, heading or relative position not valid), `out_of_range`
and `superseded` (an older frame of a kind the same read carries again). The horizontal
accuracy is the receiver's own hAcc; the heading's its accHeading. Pure: bytes in, samples out.
"""
from __future__ import annotations

import math
from collections import Counter

from pyubx2 import UBXReader

from autopilot.messages import FIX_3D, FIX_RTK_FIXED, FIX_RTK_FLOAT, HeadingSample, PositionFix

SYNC = b"\xb5\x62"
MAX_PAYLOAD_BYTES = 1024  # every NAV message is far shorter; a longer claim is noise
NAV_PVT, NAV_RELPOSNED = (0x01, 0x07), (0x01, 0x3C)
KINDS = ("frames", "garbage", "bad_checksum", "overlong", "unparseable", "unknown", "no_fix", "out_of_range",
         "superseded", "positions", "headings")


def fletcher8(data: bytes) -> bytes:
    a = b = 0
    for byte in data:
        a = (a + byte) & 0xFF
        b = (b + a) & 0xFF
    return bytes((a, b))


class UbxDecoder:
    def __init__(self, frame, *, delay_s: float = 0.0):
        self.frame = frame
        self.delay_s = float(delay_s)
        self.counters = Counter(dict.fromkeys(KINDS, 0))
        self.last_error = ""
        self._buf = b""
        self.satellites = -1

    def feed(self, data: bytes, arrival_s: float) -> list[tuple[str, object]]:
        buf = self._buf + data
        latest: dict[tuple[int, int], bytes] = {}
        i = 0
        while True:
            start = buf.find(SYNC, i)
            if start < 0:
                keep = 1 if buf.endswith(SYNC[:1]) else 0  # a sync split across reads
                self.counters["garbage"] += len(buf) - i - keep
                buf = buf[len(buf) - keep:]
                break
            self.counters["garbage"] += start - i
            if len(buf) - start < 6:
                buf = buf[start:]
                break
            length = int.from_bytes(buf[start + 4:start + 6], "little")
            if length > MAX_PAYLOAD_BYTES:
                self.counters["overlong"] += 1
                i = start + 2
                continue
            end = start + 6 + length + 2
            if len(buf) < end:
                buf = buf[start:]
                break
            frame = buf[start:end]
            i = end
            if fletcher8(frame[2:-2]) != frame[-2:]:
                self.counters["bad_checksum"] += 1
                i = start + 2  # the sync may have been noise: look again just after it
                continue
            self.counters["frames"] += 1
            key = (frame[2], frame[3])
            if key in latest:
                self.counters["superseded"] += 1
            latest[key] = frame
        self._buf = buf
        t_s = arrival_s - self.delay_s
        out = []
        for key, frame in latest.items():
            sample = self._decode(key, frame, t_s)
            if sample is not None:
                out.append(sample)
        return out

    def _decode(self, key, frame: bytes, t_s: float):
        if key not in (NAV_PVT, NAV_RELPOSNED):
            self.counters["unknown"] += 1
            return None
        try:
            msg = UBXReader.parse(frame)
            return self._pvt(msg, t_s) if key == NAV_PVT else self._relposned(msg, t_s)
        except Exception as exc:  # pyubx2 raises its own error types, and struct/Value errors
            self.counters["unparseable"] += 1
            self.last_error = f"{key}: {exc}"
            return None

    def _pvt(self, msg, t_s: float):
        if not msg.gnssFixOk or msg.fixType not in (3, 4):  # 3D, or GNSS + dead reckoning
            self.counters["no_fix"] += 1
            return None
        lat, lon, h_acc_mm = float(msg.lat), float(msg.lon), float(msg.hAcc)
        if not (abs(lat) <= 90.0 and abs(lon) <= 180.0 and h_acc_mm >= 0.0):
            self.counters["out_of_range"] += 1
            return None
        fix_type = {1: FIX_RTK_FLOAT, 2: FIX_RTK_FIXED}.get(int(msg.carrSoln), FIX_3D)
        self.satellites = int(msg.numSV)
        self.frame.first_fix(lat, lon)  # (the origin, where gnss.origin = first_fix)
        x_n_m, y_e_m = self.frame.to_local(lat, lon)
        self.counters["positions"] += 1
        return "position", PositionFix(t_s, x_n_m, y_e_m, std_m=h_acc_mm / 1000.0, fix_type=fix_type,
                                       satellites=self.satellites)

    def _relposned(self, msg, t_s: float):
        if not (msg.gnssFixOK and msg.relPosValid and msg.relPosHeadingValid):
            self.counters["no_fix"] += 1
            return None
        heading_deg, acc_deg = float(msg.relPosHeading), float(msg.accHeading)
        if not (0.0 <= heading_deg <= 360.0 and acc_deg >= 0.0):
            self.counters["out_of_range"] += 1
            return None
        self.counters["headings"] += 1
        return "heading", HeadingSample(t_s, math.remainder(math.radians(heading_deg), 2.0 * math.pi),
                                        std_rad=math.radians(acc_deg) if acc_deg > 0.0 else math.nan)


# -- the simulator's side ------------------------------------------------------------------------
def encode_nav_pvt(lat_deg: float, lon_deg: float, *, h_acc_mm: int = 10, satellites: int = 20,
                   carr_soln: int = 2, itow_ms: int = 0) -> bytes:
    from pyubx2 import GET, UBXMessage

    return UBXMessage("NAV", "NAV-PVT", GET, iTOW=itow_ms, lat=lat_deg, lon=lon_deg, hAcc=h_acc_mm, fixType=3,
                      numSV=satellites, gnssFixOk=1, carrSoln=carr_soln).serialize()


def encode_nav_relposned(psi_rad: float, *, acc_deg: float = 0.3, itow_ms: int = 0) -> bytes:
    from pyubx2 import GET, UBXMessage

    return UBXMessage("NAV", "NAV-RELPOSNED", GET, version=1, iTOW=itow_ms,
                      relPosHeading=math.degrees(psi_rad) % 360.0, accHeading=acc_deg, gnssFixOK=1, relPosValid=1,
                      relPosHeadingValid=1, carrSoln=2).serialize()
