"""QGC WPL 110 plain-text plans (what Mission Planner and QGroundControl save as .waypoints).

    QGC WPL 110
    <seq> <current> <frame> <command> <p1> <p2> <p3> <p4> <x/lat> <y/lon> <z/alt> <autocontinue>

Tab-separated; line 1 after the header is item 0, the home position. x and y are degrees in the
global frames and metres in MAV_FRAME_LOCAL_NED.
"""
from __future__ import annotations

import math
from pathlib import Path

from autopilot.mission.items import FRAME_LOCAL_NED, INT32_MAX, MissionItem

HEADER = "QGC WPL 110"


class PlanError(ValueError):
    """A plan file is malformed; the message names the line."""


def parse(text: str, source: str = "<plan>") -> list[MissionItem]:
    lines = [ln.strip() for ln in text.splitlines()]
    if not lines or lines[0] != HEADER:
        raise PlanError(f"{source}:1: expected the header {HEADER!r}, got {lines[0][:40] if lines else ''!r}")
    items = []
    for number, line in enumerate(lines[1:], start=2):
        if not line:
            continue
        fields = line.split()
        if len(fields) != 12:
            raise PlanError(f"{source}:{number}: expected 12 fields, got {len(fields)}")
        try:
            seq, current, frame, command = (int(f) for f in fields[:4])
            p1, p2, p3, p4, x, y, z = (float(f) for f in fields[4:11])
            autocontinue = int(float(fields[11]))
        except ValueError as exc:
            raise PlanError(f"{source}:{number}: {exc}") from None
        if seq != len(items):
            raise PlanError(f"{source}:{number}: item {seq} out of sequence, expected {len(items)}")
        scale = 1e4 if frame == FRAME_LOCAL_NED else 1e7
        xi, yi = (round(v * scale) if math.isfinite(v) else None for v in (x, y))
        if xi is None or yi is None or abs(xi) > INT32_MAX or abs(yi) > INT32_MAX:
            raise PlanError(f"{source}:{number}: position ({x}, {y}) is not a finite coordinate")
        items.append(MissionItem(seq=seq, frame=frame, command=command, param1=p1, param2=p2, param3=p3,
                                 param4=p4, x=xi, y=yi, z=z, current=current, autocontinue=autocontinue))
    return items


def format_plan(items: list[MissionItem]) -> str:
    rows = [HEADER]
    for item in items:
        x, y = item.float_xy()
        digits = 4 if item.frame == FRAME_LOCAL_NED else 7
        values = [item.param1, item.param2, item.param3, item.param4]
        rows.append("\t".join([str(item.seq), str(item.current), str(item.frame), str(item.command),
                               *(repr(float(v)) for v in values), f"{x:.{digits}f}", f"{y:.{digits}f}",
                               repr(float(item.z)), str(item.autocontinue)]))
    return "\n".join(rows) + "\n"


def read(path: Path) -> list[MissionItem]:
    try:
        text = Path(path).read_bytes().decode("utf-8")
    except UnicodeDecodeError as exc:  # a binary file: name it, not only the codec
        raise PlanError(f"{path}: not a text plan (byte {exc.start} is not UTF-8)") from None
    return parse(text, str(path))


def write(path: Path, items: list[MissionItem]) -> None:
    Path(path).write_text(format_plan(items))
