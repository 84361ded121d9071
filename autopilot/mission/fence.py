"""The geofence: fence items as MAVLink carries them (MISSION_TYPE_FENCE), the checks an upload
makes, the zones in the local frame, and the breach test. Pure: no I/O, no clocks.

A fence is any number of zones, as ArduPilot's AC_PolyFence_loader keeps them:

    MAV_CMD_NAV_FENCE_POLYGON_VERTEX_INCLUSION  5001  a vertex; param1: the polygon's vertex count
    MAV_CMD_NAV_FENCE_POLYGON_VERTEX_EXCLUSION  5002  the same, for a zone the vessel must stay out of
    MAV_CMD_NAV_FENCE_CIRCLE_INCLUSION          5003  a centre; param1: the radius in m
    MAV_CMD_NAV_FENCE_CIRCLE_EXCLUSION          5004
    MAV_CMD_NAV_FENCE_RETURN_POINT              5000  stored and reported, not used (RTL goes home)

The vessel is inside the fence when it is inside every inclusion zone and outside every exclusion
zone, and (FENCE_RADIUS > 0) within that distance of home. A polygon's inside is the even-odd rule,
so a polygon that crosses itself is still one answer, never an error at sea.
"""
from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass

from autopilot.mission import items as mi
from autopilot.mission.items import Limits, MissionItem

# MAV_CMD
RETURN_POINT, POLYGON_INCLUSION, POLYGON_EXCLUSION, CIRCLE_INCLUSION, CIRCLE_EXCLUSION = 5000, 5001, 5002, 5003, 5004
POLYGON_COMMANDS = frozenset({POLYGON_INCLUSION, POLYGON_EXCLUSION})
CIRCLE_COMMANDS = frozenset({CIRCLE_INCLUSION, CIRCLE_EXCLUSION})
FENCE_COMMANDS = POLYGON_COMMANDS | CIRCLE_COMMANDS | {RETURN_POINT}
MAX_VERTICES = 100  # a polygon; ArduPilot's ground stations draw far fewer
COMMAND_NAMES = {RETURN_POINT: "FENCE_RETURN_POINT", POLYGON_INCLUSION: "FENCE_POLYGON_VERTEX_INCLUSION",
                 POLYGON_EXCLUSION: "FENCE_POLYGON_VERTEX_EXCLUSION", CIRCLE_INCLUSION: "FENCE_CIRCLE_INCLUSION",
                 CIRCLE_EXCLUSION: "FENCE_CIRCLE_EXCLUSION"}


def describe(item: MissionItem) -> str:
    return f"#{item.seq} {COMMAND_NAMES.get(item.command, item.command)}"


# -- the checks an upload makes ------------------------------------------------------------------
def check_item(item: MissionItem, limits: Limits, distance_m=None) -> int:
    """ACCEPTED, or the MAV_MISSION_RESULT saying what is wrong with this one fence item."""
    if item.command not in FENCE_COMMANDS:
        return mi.UNSUPPORTED
    if item.frame not in mi.POSITION_FRAMES:
        return mi.UNSUPPORTED_FRAME
    result = mi.check_position(item, limits, distance_m)
    if result != mi.ACCEPTED:
        return result
    p1 = item.param1
    if item.command in POLYGON_COMMANDS and not (math.isfinite(p1) and p1 == int(p1) and 3 <= p1 <= MAX_VERTICES):
        return mi.INVALID_PARAM1  # vertex count
    if item.command in CIRCLE_COMMANDS and not (math.isfinite(p1) and 0 < p1 <= limits.max_range_m):
        return mi.INVALID_PARAM1  # radius m
    return mi.ACCEPTED


def check_fence(items: list[MissionItem]) -> tuple[int, int | None]:
    """Checks across items, once all are in: each polygon is a run of as many vertices of one kind
    as its param1 says. (result, seq of the offending item or None)."""
    seq = 0
    while seq < len(items):
        item = items[seq]
        if item.command not in POLYGON_COMMANDS:
            seq += 1
            continue
        n = int(item.param1)
        run = items[seq:seq + n]
        for vertex in run:
            if vertex.command != item.command or vertex.param1 != item.param1:
                return mi.INVALID_PARAM1, vertex.seq
        if len(run) < n:
            return mi.INVALID_PARAM1, item.seq
        seq += n
    return mi.ACCEPTED, None


def check_whole_fence(items: list[MissionItem], limits: Limits, distance_m=None) -> tuple[int, str] | None:
    """The checks an upload makes, over a fence that arrives whole (one loaded from disk): None if it
    passes, else (MAV_MISSION_RESULT, which item or why)."""
    if len(items) > limits.max_items:
        return mi.NO_SPACE, f"{len(items)} items, at most {limits.max_items}"
    for seq, item in enumerate(items):
        if item.seq != seq:
            return mi.INVALID_SEQUENCE, f"item {seq} has seq {item.seq}"
        if item.mission_type != mi.FENCE:
            return mi.INVALID, f"item {seq}: mission_type {item.mission_type}"
        result = check_item(item, limits, distance_m)
        if result != mi.ACCEPTED:
            return result, f"item {describe(item)}"
    result, seq = check_fence(items)
    return None if result == mi.ACCEPTED else (result, f"item {describe(items[seq])}")


# -- zones in the local frame ----------------------------------------------------------------------
@dataclass(frozen=True)
class Polygon:
    vertices_ne_m: tuple[tuple[float, float], ...]
    inclusion: bool
    number: int  # 1, 2, ...: how the ground station's list reads, for the messages

    def signed_distance_m(self, x_n_m: float, y_e_m: float) -> float:
        """How far inside (positive) or outside (negative) the polygon the point is."""
        inside, nearest_m = False, math.inf
        vertices = self.vertices_ne_m
        x1, y1 = vertices[-1]
        for x2, y2 in vertices:
            if (y1 > y_e_m) != (y2 > y_e_m) and x_n_m < x1 + (y_e_m - y1) * (x2 - x1) / (y2 - y1):
                inside = not inside  # the ray towards +north crosses this edge
            nearest_m = min(nearest_m, _to_segment_m(x_n_m, y_e_m, x1, y1, x2, y2))
            x1, y1 = x2, y2
        return nearest_m if inside else -nearest_m

    def describe(self) -> str:
        return f"{'inclusion' if self.inclusion else 'exclusion'} polygon {self.number}"


@dataclass(frozen=True)
class Circle:
    centre_ne_m: tuple[float, float]
    radius_m: float
    inclusion: bool
    number: int

    def signed_distance_m(self, x_n_m: float, y_e_m: float) -> float:
        return self.radius_m - math.hypot(x_n_m - self.centre_ne_m[0], y_e_m - self.centre_ne_m[1])

    def describe(self) -> str:
        return f"{'inclusion' if self.inclusion else 'exclusion'} circle {self.number}"


Zone = Polygon | Circle


def _to_segment_m(px: float, py: float, ax: float, ay: float, bx: float, by: float) -> float:
    dx, dy = bx - ax, by - ay
    length2 = dx * dx + dy * dy
    t = 0.0 if length2 == 0.0 else max(0.0, min(1.0, ((px - ax) * dx + (py - ay) * dy) / length2))
    return math.hypot(px - ax - t * dx, py - ay - t * dy)


def zones(items: list[MissionItem], position: Callable[[MissionItem], tuple[float, float]]) -> tuple[Zone, ...]:
    """The zones of a checked fence; position(item) is its place in the local frame (m)."""
    out: list[Zone] = []
    polygons = circles = 0
    seq = 0
    while seq < len(items):
        item = items[seq]
        if item.command in POLYGON_COMMANDS:
            n = int(item.param1)
            polygons += 1
            out.append(Polygon(tuple(position(v) for v in items[seq:seq + n]), item.command == POLYGON_INCLUSION,
                               polygons))
            seq += n
            continue
        if item.command in CIRCLE_COMMANDS:
            circles += 1
            out.append(Circle(position(item), float(item.param1), item.command == CIRCLE_INCLUSION, circles))
        seq += 1
    return tuple(out)


def breach(x_n_m: float, y_e_m: float, fence_zones: tuple[Zone, ...], home_ne_m: tuple[float, float] | None,
           radius_m: float, margin_m: float = 0.0) -> str | None:
    """What the point breaches, the first of them (None: inside the fence). margin_m > 0 asks for
    that much room inside every boundary: the test for being back inside after a breach."""
    if radius_m > 0 and home_ne_m is not None:
        from_home_m = math.hypot(x_n_m - home_ne_m[0], y_e_m - home_ne_m[1])
        if from_home_m > radius_m - margin_m:
            return f"beyond FENCE_RADIUS {radius_m:g} m"
    for zone in fence_zones:
        inside_m = zone.signed_distance_m(x_n_m, y_e_m)
        if (inside_m < margin_m) if zone.inclusion else (inside_m > -margin_m):
            return ("outside " if zone.inclusion else "inside ") + zone.describe()
    return None
