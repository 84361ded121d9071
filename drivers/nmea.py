"""NMEA 0183 backend: bytes from a GNSS receiver or gyrocompass into position and heading samples.

Sentences (parsed with pynmea2):
    GGA   position, fix quality, satellites, HDOP           -> PositionFix
    RMC   position and status, when no GGA is coming       -> PositionFix (quality unknown: 3D)
    VTG   speed and course over ground                     -> counted (the estimator derives speed)
    HDT   true heading                                     -> HeadingSample
    THS   true heading with a mode (only A, autonomous)   -> HeadingSample

Lines are reassembled across reads (a sentence split over two reads is one sentence). Every
sentence must carry a valid checksum. What cannot be used is counted by kind and dropped:
`bad_checksum`, `no_checksum`, `overlong` (beyond 82 characters, the standard's limit, or
garbage without a line end), `unparseable`, `unknown` (other talkers' sentences), `no_fix`
(GGA quality 0, RMC status V, THS mode not A), `out_of_range` (latitude beyond 90 degrees, a
negative HDOP) and `superseded` (an older sentence of a kind that the same read carries again: a
flood must cost one parse per kind per read, not one per sentence).

The horizontal accuracy is HDOP times the receiver's UERE (gnss.uere_m), NMEA having no better
figure, combined with the rounding of the sentence's own decimals of minutes. A sample is stamped at its arrival time less the receiver's latency (gnss.delay_s).
Pure: bytes, arrival times and a LocalFrame in; samples and counters out.
"""
from __future__ import annotations

import math
from collections import Counter
from functools import reduce
from operator import xor

import pynmea2

from autopilot.messages import (FIX_3D, FIX_DGPS, FIX_RTK_FIXED, FIX_RTK_FLOAT, HeadingSample,
                                PositionFix)

MAX_SENTENCE_CHARS = 82  # NMEA 0183: '$' to <LF> inclusive
# GGA quality indicator -> GPS_FIX_TYPE. 6 (dead reckoning), 7 (manual) and 8 (simulation) are
# not fixes to steer by; 8 is what a receiver's own simulator mode sends, not ours.
GGA_FIX = {1: FIX_3D, 2: FIX_DGPS, 3: FIX_3D, 4: FIX_RTK_FIXED, 5: FIX_RTK_FLOAT}
KINDS = ("sentences", "bad_checksum", "no_checksum", "overlong", "unparseable", "unknown", "no_fix",
         "out_of_range", "superseded", "positions", "headings", "courses")
RMC_AFTER_GGA_S = 2.0  # RMC gives the position only when no GGA has come for this long


def quantisation_std_m(ddmm: str) -> float:
    """The wire's own rounding as a standard deviation: the last decimal of minutes is 1852 m x
    10^-decimals (4 decimals: 0.19 m), uniform over one step (step / sqrt 12). A receiver's HDOP
    knows nothing of it, and on a 1:70 model it can be most of the error."""
    decimals = len(ddmm) - ddmm.index(".") - 1 if "." in ddmm else 0
    return 1852.0 * 10.0 ** -decimals / math.sqrt(12.0)


def checksum_ok(line: bytes) -> bool | None:
    """True / False for a '$...*hh' line's checksum; None when it has none."""
    star = line.rfind(b"*")
    if star < 0 or len(line) - star < 3:
        return None
    try:
        given = int(line[star + 1:star + 3], 16)
    except ValueError:
        return False
    return reduce(xor, line[1:star], 0) == given


class NmeaDecoder:
    def __init__(self, frame, *, uere_m: float = 1.0, delay_s: float = 0.0):
        self.frame = frame
        self.uere_m, self.delay_s = float(uere_m), float(delay_s)
        self.counters = Counter(dict.fromkeys(KINDS, 0))
        self.last_error = ""
        self._partial = b""
        self._last_gga_s = -math.inf
        self.speed_mps = math.nan  # from RMC or VTG, for telemetry
        self.course_rad = math.nan
        self.satellites = -1
        self.hdop = math.nan

    def feed(self, data: bytes, arrival_s: float) -> list[tuple[str, object]]:
        """Bytes as read from the wire -> [(sensor, sample)], oldest first."""
        buf = self._partial + data
        lines = buf.split(b"\n")
        self._partial = lines.pop()
        if len(self._partial) > MAX_SENTENCE_CHARS:  # no line end in sight: garbage or a flood
            self.counters["overlong"] += 1
            self._partial = b""
        latest: dict[bytes, bytes] = {}  # sentence type -> its newest line in this read
        for raw in lines:
            line = raw.strip()
            if not line:
                continue
            start = line.find(b"$")
            if start < 0:
                self.counters["unparseable"] += 1
                continue
            line = line[start:]
            if len(line) > MAX_SENTENCE_CHARS:
                self.counters["overlong"] += 1
                continue
            ok = checksum_ok(line)
            if ok is None:
                self.counters["no_checksum"] += 1
                continue
            if not ok:
                self.counters["bad_checksum"] += 1
                continue
            self.counters["sentences"] += 1
            kind = line[3:6]
            if kind in latest:
                self.counters["superseded"] += 1
            latest[kind] = line
        t_s = arrival_s - self.delay_s
        out = []
        for kind, line in latest.items():
            sample = self._decode(kind, line, t_s)
            if sample is not None:
                out.append(sample)
        return out

    def _decode(self, kind: bytes, line: bytes, t_s: float):
        if kind not in (b"GGA", b"RMC", b"VTG", b"HDT", b"THS"):
            self.counters["unknown"] += 1
            return None
        try:
            text = line.decode("ascii")
            if kind == b"THS":  # pynmea2 has no THS: '$xxTHS,heading,mode*hh'
                return self._ths(text[:text.rindex("*")].split(",")[1:], t_s)
            msg = pynmea2.parse(text, check=False)  # the checksum is checked above
            return getattr(self, "_" + kind.decode().lower())(msg, t_s)
        except (pynmea2.ParseError, UnicodeDecodeError, ValueError, TypeError, AttributeError) as exc:
            self.counters["unparseable"] += 1
            self.last_error = f"{kind.decode()}: {exc}"
            return None

    def _position(self, msg, t_s: float, fix_type: int, satellites: int, std_m: float):
        lat, lon = float(msg.latitude), float(msg.longitude)
        if not (abs(lat) <= 90.0 and abs(lon) <= 180.0 and msg.lat and msg.lon):
            self.counters["out_of_range"] += 1
            return None
        self.frame.first_fix(lat, lon)  # (the origin, where gnss.origin = first_fix)
        x_n_m, y_e_m = self.frame.to_local(lat, lon)
        self.counters["positions"] += 1
        return "position", PositionFix(t_s, x_n_m, y_e_m, std_m=std_m, fix_type=fix_type, satellites=satellites)

    def _gga(self, msg, t_s: float):
        quality = int(msg.gps_qual or 0)
        self._last_gga_s = t_s
        if quality not in GGA_FIX:
            self.counters["no_fix"] += 1
            return None
        hdop = float(msg.horizontal_dil) if msg.horizontal_dil else math.nan
        if hdop < 0.0:
            self.counters["out_of_range"] += 1
            return None
        self.satellites = int(msg.num_sats) if msg.num_sats else -1
        self.hdop = hdop
        return self._position(msg, t_s, GGA_FIX[quality], self.satellites,
                              math.hypot(hdop * self.uere_m, quantisation_std_m(msg.lat)))

    def _rmc(self, msg, t_s: float):
        if msg.status != "A":
            self.counters["no_fix"] += 1
            return None
        self._note_course(msg.spd_over_grnd, msg.true_course)
        if t_s - self._last_gga_s < RMC_AFTER_GGA_S:
            return None  # GGA carries this epoch's position, with its quality
        return self._position(msg, t_s, FIX_3D, -1, math.nan)

    def _vtg(self, msg, t_s: float):
        self._note_course(msg.spd_over_grnd_kts, msg.true_track)
        return None

    def _note_course(self, speed_kn, course_deg) -> None:
        if speed_kn not in (None, ""):
            self.speed_mps = float(speed_kn) * 1852.0 / 3600.0
        if course_deg not in (None, ""):
            self.course_rad = math.radians(float(course_deg))
        self.counters["courses"] += 1

    def _heading(self, heading_deg, t_s: float):
        heading_deg = float(heading_deg)
        if not 0.0 <= heading_deg <= 360.0:
            self.counters["out_of_range"] += 1
            return None
        self.counters["headings"] += 1
        return "heading", HeadingSample(t_s, math.remainder(math.radians(heading_deg), 2.0 * math.pi))

    def _hdt(self, msg, t_s: float):
        if msg.heading in (None, ""):
            self.counters["no_fix"] += 1
            return None
        return self._heading(msg.heading, t_s)

    def _ths(self, fields: list[str], t_s: float):
        heading_deg, mode = fields  # a wrong field count is unparseable (ValueError)
        if mode != "A" or not heading_deg:
            self.counters["no_fix"] += 1
            return None
        return self._heading(heading_deg, t_s)


# -- the simulator's side ------------------------------------------------------------------------
def _ddmm(value_deg: float, degree_digits: int, decimals: int) -> tuple[str, int]:
    """Degrees as NMEA's (d)ddmm.mmmm with `decimals` decimals of minutes, rounded on the wire."""
    sign = -1 if value_deg < 0 else 1
    scale = 10 ** decimals
    minutes_total = round(abs(value_deg) * 60.0 * scale)  # integer units of 10^-decimals minutes
    degrees, minutes_scaled = divmod(minutes_total, 60 * scale)
    text = f"{degrees:0{degree_digits}d}{minutes_scaled // scale:02d}"
    if decimals:
        text += f".{minutes_scaled % scale:0{decimals}d}"
    return text, sign


def encode_gga(lat_deg: float, lon_deg: float, *, utc_s: float, decimals: int = 7, quality: int = 4,
               satellites: int = 12, hdop: float = 0.6, talker: str = "GN") -> bytes:
    """A GGA sentence as a receiver sends it, with `decimals` decimals of minutes."""
    lat, lat_sign = _ddmm(lat_deg, 2, decimals)
    lon, lon_sign = _ddmm(lon_deg, 3, decimals)
    hms = _utc(utc_s)
    msg = pynmea2.GGA(talker, "GGA", (hms, lat, "N" if lat_sign > 0 else "S", lon, "E" if lon_sign > 0 else "W",
                                      str(quality), f"{satellites:02d}", f"{hdop:.1f}", "10.0", "M", "40.0", "M",
                                      "", ""))
    return (str(msg) + "\r\n").encode("ascii")


def encode_hdt(psi_rad: float, talker: str = "HE") -> bytes:
    msg = pynmea2.HDT(talker, "HDT", (f"{math.degrees(psi_rad) % 360.0:.3f}", "T"))
    return (str(msg) + "\r\n").encode("ascii")


def encode_ths(psi_rad: float, mode: str = "A", talker: str = "HE") -> bytes:
    """THS (true heading and status), which pynmea2 does not know: built here, checksum included."""
    body = f"{talker}THS,{math.degrees(psi_rad) % 360.0:.3f},{mode}"
    return f"${body}*{reduce(xor, body.encode(), 0):02X}\r\n".encode("ascii")


def _utc(utc_s: float) -> str:
    seconds = utc_s % 86400.0
    h, rest = divmod(seconds, 3600.0)
    m, s = divmod(rest, 60.0)
    return f"{int(h):02d}{int(m):02d}{s:05.2f}"
