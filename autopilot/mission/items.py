"""Mission items as MAVLink carries them, and the checks an item must pass to be accepted.

An item keeps MISSION_ITEM_INT's fields and encoding: x and y are latitude and longitude in
degrees * 1e7 for the global frames, metres * 1e4 for MAV_FRAME_LOCAL_NED (north, east); z is
ignored on a boat. Item 0 is the home position, as in ArduPilot: it is stored and reported but
never sailed to. Pure: no I/O, no clocks.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, fields, replace

# MAV_CMD
NAV_WAYPOINT, NAV_LOITER_UNLIM, NAV_LOITER_TURNS, NAV_LOITER_TIME, NAV_RETURN_TO_LAUNCH = 16, 17, 18, 19, 20
CONDITION_DELAY, DO_JUMP, DO_CHANGE_SPEED = 112, 177, 178
NAV_COMMANDS = frozenset({NAV_WAYPOINT, NAV_LOITER_UNLIM, NAV_LOITER_TURNS, NAV_LOITER_TIME})
SUPPORTED_COMMANDS = NAV_COMMANDS | {NAV_RETURN_TO_LAUNCH, CONDITION_DELAY, DO_JUMP, DO_CHANGE_SPEED}
COMMAND_NAMES = {NAV_WAYPOINT: "NAV_WAYPOINT", NAV_LOITER_UNLIM: "NAV_LOITER_UNLIM",
                 NAV_LOITER_TURNS: "NAV_LOITER_TURNS", NAV_LOITER_TIME: "NAV_LOITER_TIME",
                 NAV_RETURN_TO_LAUNCH: "NAV_RETURN_TO_LAUNCH", CONDITION_DELAY: "CONDITION_DELAY",
                 DO_JUMP: "DO_JUMP", DO_CHANGE_SPEED: "DO_CHANGE_SPEED"}

# MAV_FRAME
FRAME_GLOBAL, FRAME_LOCAL_NED, FRAME_MISSION, FRAME_GLOBAL_RELATIVE_ALT = 0, 1, 2, 3
FRAME_GLOBAL_INT, FRAME_GLOBAL_RELATIVE_ALT_INT = 5, 6
GLOBAL_FRAMES = frozenset({FRAME_GLOBAL, FRAME_GLOBAL_RELATIVE_ALT, FRAME_GLOBAL_INT, FRAME_GLOBAL_RELATIVE_ALT_INT})
POSITION_FRAMES = GLOBAL_FRAMES | {FRAME_LOCAL_NED}
KNOWN_FRAMES = POSITION_FRAMES | {FRAME_MISSION}

# MAV_MISSION_TYPE
MISSION, FENCE, RALLY, ALL = 0, 1, 2, 255

# MAV_MISSION_RESULT
ACCEPTED, ERROR, UNSUPPORTED_FRAME, UNSUPPORTED, NO_SPACE, INVALID = 0, 1, 2, 3, 4, 5
INVALID_PARAM1, INVALID_PARAM2, INVALID_PARAM3, INVALID_PARAM4 = 6, 7, 8, 9
INVALID_PARAM5_X, INVALID_PARAM6_Y, INVALID_PARAM7, INVALID_SEQUENCE, DENIED, OPERATION_CANCELLED = 10, 11, 12, 13, 14, 15
RESULT_NAMES = {ACCEPTED: "ACCEPTED", ERROR: "ERROR", UNSUPPORTED_FRAME: "UNSUPPORTED_FRAME",
                UNSUPPORTED: "UNSUPPORTED", NO_SPACE: "NO_SPACE", INVALID: "INVALID",
                INVALID_PARAM1: "INVALID_PARAM1", INVALID_PARAM2: "INVALID_PARAM2",
                INVALID_PARAM3: "INVALID_PARAM3", INVALID_PARAM4: "INVALID_PARAM4",
                INVALID_PARAM5_X: "INVALID_PARAM5_X", INVALID_PARAM6_Y: "INVALID_PARAM6_Y",
                INVALID_PARAM7: "INVALID_PARAM7", INVALID_SEQUENCE: "INVALID_SEQUENCE", DENIED: "DENIED",
                OPERATION_CANCELLED: "OPERATION_CANCELLED"}

INT32_MAX = 2**31 - 1


@dataclass(frozen=True, slots=True)
class MissionItem:
    seq: int
    frame: int
    command: int
    param1: float = 0.0
    param2: float = 0.0
    param3: float = 0.0
    param4: float = 0.0
    x: int = 0
    y: int = 0
    z: float = 0.0
    current: int = 0
    autocontinue: int = 1
    mission_type: int = MISSION

    @classmethod
    def from_int_message(cls, msg) -> "MissionItem":
        """From a pymavlink MISSION_ITEM_INT."""
        return cls(seq=msg.seq, frame=msg.frame, command=msg.command, param1=msg.param1, param2=msg.param2,
                   param3=msg.param3, param4=msg.param4, x=msg.x, y=msg.y, z=msg.z, current=msg.current,
                   autocontinue=msg.autocontinue, mission_type=getattr(msg, "mission_type", MISSION))

    @classmethod
    def from_float_message(cls, msg) -> "MissionItem | int":
        """From a legacy MISSION_ITEM (float x, y); a MAV_MISSION_RESULT when x or y cannot be one."""
        x, y = _to_int(msg.x, msg.frame), _to_int(msg.y, msg.frame)
        if x is None:
            return INVALID_PARAM5_X
        if y is None:
            return INVALID_PARAM6_Y
        return cls(seq=msg.seq, frame=msg.frame, command=msg.command, param1=msg.param1, param2=msg.param2,
                   param3=msg.param3, param4=msg.param4, x=x, y=y, z=msg.z, current=msg.current,
                   autocontinue=msg.autocontinue, mission_type=getattr(msg, "mission_type", MISSION))

    def float_xy(self) -> tuple[float, float]:
        """x and y as MISSION_ITEM carries them: degrees, or metres in the local frame."""
        return self.x / _scale(self.frame), self.y / _scale(self.frame)

    def with_seq(self, seq: int) -> "MissionItem":
        return replace(self, seq=seq)

    def to_dict(self) -> dict:
        # Every field is a number: asdict's deep copy is not needed, and costs 10x.
        return {f.name: getattr(self, f.name) for f in fields(self)}

    @classmethod
    def from_dict(cls, d: dict) -> "MissionItem":
        """From to_dict's form, every field of its own type (ValueError naming the field): a
        string coordinate once made the control task raise with no word said."""
        if not isinstance(d, dict):
            raise ValueError(f"item is not a table: {str(d)[:40]}")
        unknown = set(d) - set(_FIELD_KINDS)
        if unknown:
            raise ValueError(f"unknown item fields {sorted(unknown)[:3]}")
        for name, value in d.items():
            if isinstance(value, bool) or not isinstance(value, _FIELD_KINDS[name]):
                raise ValueError(f"item field {name}: expected {_FIELD_KINDS[name][0].__name__}, got {value!r:.40}")
        return cls(**d)

    def describe(self) -> str:
        return f"#{self.seq} {COMMAND_NAMES.get(self.command, self.command)}"


_INT, _NUMBER = (int,), (float, int)
_FIELD_KINDS = {"seq": _INT, "frame": _INT, "command": _INT, "param1": _NUMBER, "param2": _NUMBER,
                "param3": _NUMBER, "param4": _NUMBER, "x": _INT, "y": _INT, "z": _NUMBER, "current": _INT,
                "autocontinue": _INT, "mission_type": _INT}


def _scale(frame: int) -> float:
    return 1e4 if frame == FRAME_LOCAL_NED else 1e7


def _to_int(value: float, frame: int) -> int | None:
    if not math.isfinite(value):
        return None
    scaled = round(value * _scale(frame))
    return scaled if abs(scaled) <= INT32_MAX else None


@dataclass(frozen=True)
class Limits:
    """What an acceptable mission item may ask for (from the `mission` config section)."""

    max_items: int = 1000
    max_range_m: float = 10_000.0
    max_speed_mps: float = 2.0
    max_loiter_radius_m: float = 500.0


def check_item(item: MissionItem, limits: Limits, distance_m=None) -> int:
    """ACCEPTED, or the MAV_MISSION_RESULT saying what is wrong with this one item.

    distance_m(item) -> metres from the local origin, for the range check of position items.
    """
    if item.command not in SUPPORTED_COMMANDS:
        return UNSUPPORTED
    if item.frame not in KNOWN_FRAMES:
        return UNSUPPORTED_FRAME
    if item.seq == 0:  # home: never sailed to, replaced by the real home; clients send zeros too
        return check_position(item, limits, None) if item.command == NAV_WAYPOINT else INVALID
    if item.command in NAV_COMMANDS:
        if item.frame not in POSITION_FRAMES:
            return UNSUPPORTED_FRAME
        result = check_position(item, limits, distance_m)
        if result != ACCEPTED:
            return result
    return _check_params(item, limits)


def check_position(item: MissionItem, limits: Limits, distance_m) -> int:
    """A global item's latitude and longitude in range, and (distance_m) within max_range_m of the origin."""
    if item.frame in GLOBAL_FRAMES:
        if abs(item.x) > 90e7:
            return INVALID_PARAM5_X
        if abs(item.y) > 180e7:
            return INVALID_PARAM6_Y
    if distance_m is not None:
        d = distance_m(item)
        if not math.isfinite(d) or d > limits.max_range_m:
            return INVALID_PARAM5_X
    return ACCEPTED


def _nonneg_or_nan(v: float) -> bool:
    return math.isnan(v) or (math.isfinite(v) and v >= 0)


def _check_params(item: MissionItem, limits: Limits) -> int:
    p1, p2, p3, p4 = item.param1, item.param2, item.param3, item.param4
    c = item.command
    if c == NAV_WAYPOINT:
        if not _nonneg_or_nan(p1):
            return INVALID_PARAM1  # hold time s
        if not _nonneg_or_nan(p2) or (math.isfinite(p2) and p2 > limits.max_loiter_radius_m):
            return INVALID_PARAM2  # acceptance radius m
    elif c in (NAV_LOITER_UNLIM, NAV_LOITER_TIME):
        if c == NAV_LOITER_TIME and not (math.isfinite(p1) and p1 >= 0):
            return INVALID_PARAM1  # loiter time s
        if not (math.isnan(p4) or math.isfinite(p4)):
            return INVALID_PARAM4  # heading deg
    elif c == NAV_LOITER_TURNS:
        if not (math.isfinite(p1) and p1 > 0):
            return INVALID_PARAM1  # turns
        if not (math.isfinite(p3) and 0 < abs(p3) <= limits.max_loiter_radius_m):
            return INVALID_PARAM3  # radius m, negative: counter-clockwise
    elif c == DO_CHANGE_SPEED:
        if not (p2 == -1 or (math.isfinite(p2) and 0 < p2 <= limits.max_speed_mps)):
            return INVALID_PARAM2  # speed m/s; -1: no change
    elif c == DO_JUMP:
        if not (math.isfinite(p1) and p1 >= 1 and p1 == int(p1)):
            return INVALID_PARAM1  # target seq (item 0 is home)
        if not (math.isfinite(p2) and p2 >= -1 and p2 == int(p2)):
            return INVALID_PARAM2  # repeats; -1: for ever
    elif c == CONDITION_DELAY:
        if not (math.isfinite(p1) and p1 >= 0):
            return INVALID_PARAM1  # delay s
    return ACCEPTED


def check_mission(items: list[MissionItem]) -> tuple[int, int | None]:
    """Checks across items, once all are in: (result, seq of the offending item or None)."""
    for item in items:
        if item.command == DO_JUMP and not int(item.param1) < len(items):
            return INVALID_PARAM1, item.seq
        if item.command == DO_JUMP and int(item.param1) == item.seq:
            return INVALID_PARAM1, item.seq
    return ACCEPTED, None


def check_whole_mission(items: list[MissionItem], limits: Limits, distance_m=None) -> tuple[int, str] | None:
    """The checks an upload makes, over a mission that arrives whole (one loaded from disk):
    None if it passes, else (MAV_MISSION_RESULT, which item or why)."""
    if len(items) > limits.max_items:
        return NO_SPACE, f"{len(items)} items, at most {limits.max_items}"
    for seq, item in enumerate(items):
        if item.seq != seq:
            return INVALID_SEQUENCE, f"item {seq} has seq {item.seq}"
        if item.mission_type != MISSION:
            return INVALID, f"item {seq}: mission_type {item.mission_type}"
        result = check_item(item, limits, distance_m)
        if result != ACCEPTED:
            return result, f"item {item.describe()}"
    result, seq = check_mission(items)
    return None if result == ACCEPTED else (result, f"item {items[seq].describe()}")
