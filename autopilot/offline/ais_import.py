"""Import a real AIS track (CSV or raw NMEA `!AIVDM`) and turn it into a model-scale Track.

    python -m autopilot.offline.ais_import INPUT --out track.csv [--format csv|nmea] [--mmsi N] [--scale 70]

Readers return absolute samples (t_s, lat_deg, lon_deg); to_local_track projects them to the
local north-east frame and Froude-scales them.  Errors are TrackError naming file and line.
"""
from __future__ import annotations

import argparse
import math
import re
import sys
from datetime import datetime, timezone
from pathlib import Path
from typing import Sequence

import numpy as np
import pymap3d
from pyais import decode
from pyais.exceptions import AISBaseException

from autopilot.guidance import track as _tracks
from autopilot.guidance.track import Track, TrackError, save_track_csv

Sample = tuple[float, float, float]  # (t_s, lat_deg, lon_deg)

POSITION_MSG_TYPES = frozenset({1, 2, 3, 18, 19, 27})
_TIME_NAMES = ("timestamp", "time", "t")
_LAT_NAMES = ("lat", "latitude")
_LON_NAMES = ("lon", "lng", "longitude")
# Same-time samples (repeated receptions of one report) are merged below this spacing.
MERGE_DT_S = 1e-3


def _parse_time(text: str) -> float:
    """Seconds (any epoch) or ISO 8601; ISO without a zone is taken as UTC, as AIS logs are."""
    try:
        return float(text)
    except ValueError:
        pass
    dt = datetime.fromisoformat(text.replace(" ", "T", 1) if "T" not in text else text)
    if dt.tzinfo is None:
        dt = dt.replace(tzinfo=timezone.utc)
    return dt.timestamp()


def _check_lat_lon(lat: float, lon: float, path, line_no: int) -> None:
    if not (math.isfinite(lat) and -90.0 <= lat <= 90.0):
        raise TrackError(f"latitude {lat!r} is not a valid position", path, line_no)
    if not (math.isfinite(lon) and -180.0 <= lon <= 180.0):
        raise TrackError(f"longitude {lon!r} is not a valid position", path, line_no)


def _single_mmsi(mmsis: list[int], mmsi: int | None, path) -> None:
    seen = sorted(set(mmsis))
    if mmsi is None and len(seen) > 1:
        raise TrackError(f"position reports from {len(seen)} vessels (MMSI "
                         f"{', '.join(map(str, seen[:10]))}{' ...' if len(seen) > 10 else ''}); "
                         "choose one (mmsi= or --mmsi)", path)


def read_ais_csv(path: str | Path, mmsi: int | None = None) -> list[Sample]:
    """Rows of time (seconds or ISO 8601), lat, lon; header names are case-insensitive.

    An optional `mmsi` column is honoured the same way as in read_ais_nmea: filtered when mmsi
    is given, an error when it holds several vessels and none was chosen.
    """
    path = Path(path)
    header: list[str] | None = None
    out: list[Sample] = []
    mmsis: list[int] = []
    with path.open() as f:
        for line_no, raw in enumerate(f, start=1):
            text = raw.strip()
            if not text or text.startswith("#"):
                continue
            fields = [s.strip().strip('"') for s in text.split(",")]
            if header is None:
                header = [s.lower() for s in fields]
                cols = []
                for role, names in (("time", _TIME_NAMES), ("lat", _LAT_NAMES), ("lon", _LON_NAMES)):
                    hit = [header.index(n) for n in names if n in header]
                    if not hit:
                        raise TrackError(f"no {role} column (accepted: {'/'.join(names)}) in "
                                         f"header {text!r}", path, line_no)
                    cols.append(hit[0])
                i_t, i_lat, i_lon = cols
                i_mmsi = header.index("mmsi") if "mmsi" in header else None
                continue
            if len(fields) != len(header):
                raise TrackError(f"expected {len(header)} fields, got {len(fields)}", path, line_no)
            try:
                t = _parse_time(fields[i_t])
            except ValueError:
                raise TrackError(f"time {fields[i_t]!r} is neither seconds nor ISO 8601",
                                 path, line_no) from None
            if not math.isfinite(t):
                raise TrackError(f"time {fields[i_t]!r} is not finite", path, line_no)
            try:
                lat, lon = float(fields[i_lat]), float(fields[i_lon])
            except ValueError:
                raise TrackError(f"lat/lon {fields[i_lat]!r}, {fields[i_lon]!r} are not numbers",
                                 path, line_no) from None
            _check_lat_lon(lat, lon, path, line_no)
            if i_mmsi is not None:
                try:
                    row_mmsi = int(fields[i_mmsi])
                except ValueError:
                    raise TrackError(f"mmsi {fields[i_mmsi]!r} is not an integer", path, line_no) from None
                if mmsi is not None and row_mmsi != mmsi:
                    continue
                mmsis.append(row_mmsi)
            out.append((t, lat, lon))
    if header is None:
        raise TrackError("empty file: no header line", path)
    _single_mmsi(mmsis, mmsi, path)
    if not out:
        raise TrackError("no samples" + (f" for MMSI {mmsi}" if mmsi is not None else ""), path)
    return out


# ---------------------------------------------------------------------------------------------
# NMEA

_SENTENCE = re.compile(r"!AIVD[MO],[^\s\\]*")


def _nmea_checksum(body: str) -> int:
    c = 0
    for ch in body:
        c ^= ord(ch)
    return c


def _line_time(prefix: str, path, line_no: int) -> float | None:
    """Time from what precedes the sentence: a `\\...,c:<unix>*hh\\` tag block or a leading
    `<unix seconds or ISO 8601>` token; None when there is neither."""
    lead = prefix.strip()
    if "\\" in lead:
        start = lead.index("\\")
        end = lead.find("\\", start + 1)
        if end < 0:
            raise TrackError("unterminated tag block", path, line_no)
        body, _, check = lead[start + 1:end].partition("*")
        if check and check[:2].upper() != f"{_nmea_checksum(body):02X}":
            raise TrackError(f"tag block checksum {check!r} does not match", path, line_no)
        for item in body.split(","):
            key, _, value = item.partition(":")
            if key == "c":
                try:
                    t = float(value)
                except ValueError:
                    t = math.nan
                if not math.isfinite(t):
                    raise TrackError(f"tag block time c:{value!r} is not a number", path, line_no)
                # Some receivers write milliseconds; no AIS log is dated after the year 5000.
                return t / 1000.0 if t > 1e11 else t
        lead = lead[:start]
    lead = lead.strip().rstrip(",;").strip()
    if not lead:
        return None
    try:
        t = _parse_time(lead)
    except ValueError:
        t = math.nan
    if not math.isfinite(t):
        raise TrackError(f"leading timestamp {lead!r} is neither seconds nor ISO 8601",
                         path, line_no)
    return t


def read_ais_nmea(path: str | Path, mmsi: int | None = None) -> list[Sample]:
    """Position reports (types 1, 2, 3, 18, 19, 27) of one vessel from a raw AIVDM/AIVDO log.

    Time comes from each line's leading timestamp or tag-block `c:` field.  A log with no
    timestamps at all falls back on the message sequence: the UTC-second field of types
    1/2/3/18/19, unwrapped by adding a minute whenever it steps back -- only valid for logs
    without gaps of a minute or more, and an error when a report carries no second (60-63,
    or type 27).  Lines without an AIS sentence are skipped; damaged sentences are errors.
    Multi-sentence messages are reassembled; an incomplete one is an error only if its first
    fragment shows a position report.  Type 27 (long range) positions have 1/10-minute
    resolution, about 185 m (2.6 m at 1:70): usable only to bridge gaps.
    """
    path = Path(path)
    reports = []  # (line_no, mmsi, lat, lon, line_time or None, utc_second or None)
    pending: dict[tuple[str, str], list] = {}  # (seq id, channel) -> [line_no, time, parts]

    def incomplete(group) -> None:
        first = group[2][0].split(",")
        if first[2] == "1" and first[5] and _payload_type(first[5]) in POSITION_MSG_TYPES:
            raise TrackError("multi-sentence position report is missing fragments", path, group[0])

    with path.open(errors="replace") as f:
        for line_no, line in enumerate(f, start=1):
            m = _SENTENCE.search(line)
            if not m:
                continue
            sentence = m.group(0)
            fields = sentence.split(",")
            if len(fields) != 7 or not fields[1].isdigit() or not fields[2].isdigit():
                raise TrackError(f"malformed AIS sentence {sentence!r}", path, line_no)
            t_line = _line_time(line[:m.start()], path, line_no)
            count, number, key = int(fields[1]), int(fields[2]), (fields[3], fields[4])
            if count == 1:
                group = [line_no, t_line, [sentence]]
            else:
                if number == 1:
                    if key in pending:
                        incomplete(pending.pop(key))
                    pending[key] = [line_no, t_line, [sentence]]
                    continue
                group = pending.get(key)
                if group is None or len(group[2]) != number - 1:
                    continue  # continuation whose start the log missed
                group[2].append(sentence)
                if group[1] is None:
                    group[1] = t_line
                if number < count:
                    continue
                del pending[key]
            try:
                msg = decode(*group[2], error_if_checksum_invalid=True)
            except (AISBaseException, ValueError, IndexError) as e:
                raise TrackError(f"cannot decode AIS message: {e}", path, group[0]) from None
            if msg.msg_type not in POSITION_MSG_TYPES:
                continue
            if mmsi is not None and msg.mmsi != mmsi:
                continue
            lat, lon = float(msg.lat), float(msg.lon)
            if abs(lat - 91.0) < 1e-4 or abs(lon - 181.0) < 1e-4:
                continue  # "position not available"
            _check_lat_lon(lat, lon, path, group[0])
            second = getattr(msg, "second", None)
            reports.append((group[0], int(msg.mmsi), lat, lon, group[1], second))
    for group in pending.values():
        incomplete(group)

    if not reports:
        raise TrackError("no position reports" + (f" for MMSI {mmsi}" if mmsi is not None else ""),
                         path)
    _single_mmsi([r[1] for r in reports], mmsi, path)
    timed = [r for r in reports if r[4] is not None]
    if timed and len(timed) < len(reports):
        first = next(r for r in reports if r[4] is None)
        raise TrackError("position report has no timestamp while others do", path, first[0])
    if timed:
        return [(r[4], r[2], r[3]) for r in reports]
    out, minutes, prev = [], 0, None
    for line_no, _, lat, lon, _, second in reports:
        if second is None or not 0 <= second <= 59:
            raise TrackError("no time available: the line has no timestamp and the report no "
                             "UTC second", path, line_no)
        if prev is not None and second < prev:
            minutes += 1
        prev = second
        out.append((60.0 * minutes + second, lat, lon))
    return out


def _payload_type(payload: str) -> int:
    # the first 6-bit character of the armoured payload is the message type
    v = ord(payload[0]) - 48
    return v - 8 if v > 40 else v


# ---------------------------------------------------------------------------------------------

def to_local_track(samples: Sequence[Sample], origin: tuple[float, float] | None = None,
                   froude_scale: float = 70.0, label: str = "AIS track") -> Track:
    """Project (t_s, lat, lon) to north-east metres about origin (default: the first sample).

    Samples are sorted by time (AIS receptions arrive out of order), same-time samples are
    averaged, time starts at 0 and the result is Froude-scaled by froude_scale (1 keeps full
    scale).
    """
    if len(samples) == 0:
        raise TrackError("no AIS samples")
    a = np.asarray(samples, dtype=float).reshape(-1, 3)
    if not np.isfinite(a).all():
        raise TrackError("AIS samples contain NaN or infinite values")
    a = a[np.argsort(a[:, 0], kind="stable")]
    lat0, lon0 = (a[0, 1], a[0, 2]) if origin is None else (float(origin[0]), float(origin[1]))
    n, e, _ = pymap3d.geodetic2ned(a[:, 1], a[:, 2], 0.0, lat0, lon0, 0.0)
    t = a[:, 0] - a[0, 0]
    group = np.concatenate([[0], np.cumsum(np.diff(t) > MERGE_DT_S)])
    counts = np.bincount(group)
    if len(counts) < 2:
        raise TrackError(f"AIS samples span no time ({len(a)} sample(s) at one instant)")
    first = np.flatnonzero(np.r_[True, np.diff(group) > 0])
    track = Track(t[first], np.bincount(group, np.atleast_1d(n)) / counts,
                  np.bincount(group, np.atleast_1d(e)) / counts,
                  f"{label} (origin {lat0:.6f} N {lon0:.6f} E)")
    return _tracks.froude_scale(track, froude_scale)  # the parameter shadows the function


def main(argv: Sequence[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="autopilot track import",
                                 description="Convert an AIS log to a model-scale track CSV.")
    ap.add_argument("input", type=Path)
    ap.add_argument("--out", type=Path, required=True)
    ap.add_argument("--format", choices=("csv", "nmea"),
                    help="input format (default: csv for *.csv, otherwise nmea)")
    ap.add_argument("--mmsi", type=int)
    ap.add_argument("--scale", type=float, default=70.0, help="Froude scale C (default 70)")
    ap.add_argument("--origin", type=float, nargs=2, metavar=("LAT", "LON"),
                    help="local frame origin (default: first sample)")
    args = ap.parse_args(argv)
    fmt = args.format or ("csv" if args.input.suffix.lower() == ".csv" else "nmea")
    try:
        reader = read_ais_csv if fmt == "csv" else read_ais_nmea
        samples = reader(args.input, mmsi=args.mmsi)
        label = f"AIS {args.input.name}" + (f" MMSI {args.mmsi}" if args.mmsi is not None else "")
        track = to_local_track(samples, args.origin, args.scale, label)
        save_track_csv(track, args.out, comments=[
            f"AIS import of {args.input.name} ({fmt}, {len(samples)} samples"
            + (f", MMSI {args.mmsi})" if args.mmsi is not None else ")"),
            f"Froude scale C = {args.scale:g}: lengths / C, times and speeds / sqrt(C)",
            "frame: x north (m), y east (m) about the origin in the label"])
    except (TrackError, OSError) as e:
        print(f"error: {e}", file=sys.stderr)
        return 1
    print(f"{args.out}: {len(track)} samples, {track.duration_s:.1f} s, {track.length_m:.1f} m"
          f" ({track.label})")
    return 0


if __name__ == "__main__":
    sys.exit(main())
