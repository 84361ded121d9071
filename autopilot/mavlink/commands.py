"""COMMAND_LONG / COMMAND_INT: what each command asks of the vessel and the MAV_RESULT it gets.

Pure: a command and the latest snapshot in, the result, the requests for the control loop and any
messages to send back out. The answer is given from the snapshot; the loop checks again when it
applies a request, and says so in a STATUSTEXT if it must refuse after all.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field

from autopilot.mavlink.link import mavlink as mv
from autopilot.mission.geo import LocalFrame
from autopilot.modes import Mode
from autopilot.runtime.commander import mode_refusal, prearm_failures
from autopilot.vehicle import Arm, ChangeSpeed, GuidedTarget, SetMissionCurrent, SetMode, VehicleSnapshot

ARM_FORCE_MAGIC = 21196  # param2 of COMPONENT_ARM_DISARM: arm or disarm whatever the checks say
ACCEPTED, DENIED, UNSUPPORTED, FAILED = (mv.MAV_RESULT_ACCEPTED, mv.MAV_RESULT_DENIED,
                                         mv.MAV_RESULT_UNSUPPORTED, mv.MAV_RESULT_FAILED)


@dataclass
class Outcome:
    result: int
    requests: list = field(default_factory=list)
    messages: list[int] = field(default_factory=list)  # message ids to send once, after the ACK
    text: str = ""  # a STATUSTEXT explaining a refusal


@dataclass(frozen=True)
class Command:
    """COMMAND_LONG and COMMAND_INT alike; x, y as COMMAND_INT's degrees (global frames)."""

    command: int
    params: tuple[float, ...]  # param1..param7 (COMMAND_INT's x, y given as degrees * 1e7 -> degrees)
    frame: int = mv.MAV_FRAME_GLOBAL

    @classmethod
    def from_long(cls, msg) -> "Command":
        return cls(msg.command, (msg.param1, msg.param2, msg.param3, msg.param4, msg.param5, msg.param6, msg.param7))

    @classmethod
    def from_int(cls, msg) -> "Command":
        scale = 1e4 if msg.frame in (mv.MAV_FRAME_LOCAL_NED,) else 1e7
        return cls(msg.command, (msg.param1, msg.param2, msg.param3, msg.param4, msg.x / scale, msg.y / scale, msg.z),
                   msg.frame)


def handle(cmd: Command, s: VehicleSnapshot, frame: LocalFrame, *, max_range_m: float, max_speed_mps: float,
           supports_stream=lambda msg_id: False) -> Outcome:
    p = cmd.params
    c = cmd.command
    if c == mv.MAV_CMD_COMPONENT_ARM_DISARM:
        return _arm(p[0], p[1] == ARM_FORCE_MAGIC, s)
    if c == mv.MAV_CMD_DO_SET_MODE:
        if not _whole(p[0]) or not 0 <= p[0] < 256:  # MAV_MODE flags: NaN once raised here, unanswered
            return Outcome(DENIED, text=f"set mode: base mode {p[0]:g} is not a flag byte")
        if not int(p[0]) & mv.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED:
            return Outcome(UNSUPPORTED, text="set mode: only custom modes (ArduPilot Rover's numbers)")
        return _set_mode(p[1], s)
    if c == mv.MAV_CMD_MISSION_START:
        # param1 the first item: 0 (or NaN, "not given") resumes at the current one; any other must
        # exist, as DO_SET_MISSION_CURRENT's must (item 7 of 3 once ended the running mission).
        first = p[0]
        if not (math.isnan(first) or first == 0 or (_whole(first) and 1 <= first < s.mission_total)):
            return Outcome(DENIED, text=f"mission start: no mission item {first:g}")
        outcome = _set_mode(Mode.AUTO, s)
        if outcome.result == ACCEPTED and not math.isnan(first) and first >= 1:
            outcome.requests.insert(0, SetMissionCurrent(int(first)))
        return outcome
    if c == mv.MAV_CMD_NAV_RETURN_TO_LAUNCH:
        return _set_mode(Mode.RTL, s)
    if c == mv.MAV_CMD_NAV_LOITER_UNLIM:
        return _set_mode(Mode.LOITER, s)
    if c == mv.MAV_CMD_DO_SET_MISSION_CURRENT:
        seq = p[0]
        if not (_whole(seq) and 1 <= seq < s.mission_total):
            return Outcome(DENIED, text=f"no mission item {seq:g}")
        return Outcome(ACCEPTED, [SetMissionCurrent(int(seq))])
    if c == mv.MAV_CMD_DO_CHANGE_SPEED:
        if not (math.isfinite(p[1]) and 0 < p[1] <= max_speed_mps):
            return Outcome(DENIED, text=f"speed {p[1]:g} m/s outside (0, {max_speed_mps:g}]")
        return Outcome(ACCEPTED, [ChangeSpeed(p[1])])
    if c == mv.MAV_CMD_DO_REPOSITION:  # MAVSDK's goto_location: a GUIDED target
        return _reposition(cmd, s, frame, max_range_m)
    if c == mv.MAV_CMD_REQUEST_MESSAGE:
        msg_id = int(p[0]) if math.isfinite(p[0]) else -1
        if msg_id in (mv.MAVLINK_MSG_ID_AUTOPILOT_VERSION, mv.MAVLINK_MSG_ID_HOME_POSITION) or supports_stream(msg_id):
            if msg_id == mv.MAVLINK_MSG_ID_HOME_POSITION and s.home_xy is None:
                return Outcome(FAILED, text="no home position yet")
            return Outcome(ACCEPTED, messages=[msg_id])
        return Outcome(UNSUPPORTED)
    if c == mv.MAV_CMD_REQUEST_AUTOPILOT_CAPABILITIES:
        return Outcome(ACCEPTED, messages=[mv.MAVLINK_MSG_ID_AUTOPILOT_VERSION])
    return Outcome(UNSUPPORTED)


def _whole(x: float) -> bool:
    return math.isfinite(x) and x == int(x)


def _arm(want: float, force: bool, s: VehicleSnapshot) -> Outcome:
    if want not in (0.0, 1.0):
        return Outcome(DENIED, text=f"arm: param1 {want:g} is neither 0 nor 1")
    if want == 0.0:
        return Outcome(ACCEPTED, [Arm(False, force)])
    # Queued even if the snapshot says armed: it may be a tick old (a disarm still in the queue).
    failures = [] if force else prearm_failures(s.health, s.mode)
    if failures:
        return Outcome(FAILED, text="PreArm: " + "; ".join(failures))
    return Outcome(ACCEPTED, [Arm(True, force)])


def _set_mode(number: float, s: VehicleSnapshot) -> Outcome:
    try:
        if not _whole(number):
            raise ValueError(number)
        mode = Mode(int(number))
    except (ValueError, OverflowError):
        return Outcome(DENIED, text=f"no mode {number:g}")
    refusal = mode_refusal(mode, s.health)
    if refusal:
        return Outcome(DENIED, text=refusal)
    return Outcome(ACCEPTED, [SetMode(mode)])


def _reposition(cmd: Command, s: VehicleSnapshot, frame: LocalFrame, max_range_m: float) -> Outcome:
    lat, lon = cmd.params[4], cmd.params[5]
    if cmd.frame not in (mv.MAV_FRAME_GLOBAL, mv.MAV_FRAME_GLOBAL_INT, mv.MAV_FRAME_GLOBAL_RELATIVE_ALT,
                         mv.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT):
        return Outcome(UNSUPPORTED, text="reposition: global frames only")
    if not (math.isfinite(lat) and math.isfinite(lon) and abs(lat) <= 90 and abs(lon) <= 180):
        return Outcome(DENIED, text="reposition: position not valid")
    x, y = frame.to_local(lat, lon)
    if math.hypot(x, y) > max_range_m:
        return Outcome(DENIED, text=f"reposition: farther than {max_range_m:g} m")
    requests = [] if s.mode == Mode.GUIDED else [SetMode(Mode.GUIDED)]
    return Outcome(ACCEPTED, [*requests, GuidedTarget(x, y)])


def guided_target_local(msg, frame: LocalFrame, max_range_m: float) -> GuidedTarget | str:
    """SET_POSITION_TARGET_LOCAL_NED -> a target, or why not."""
    if msg.coordinate_frame != mv.MAV_FRAME_LOCAL_NED:
        return f"position target: frame {msg.coordinate_frame} (LOCAL_NED only)"
    if msg.type_mask & 0b111:
        return "position target: needs a position (type_mask ignores it)"
    return _target(msg.x, msg.y, None if msg.type_mask & mv.POSITION_TARGET_TYPEMASK_YAW_IGNORE else msg.yaw,
                   max_range_m)


def guided_target_global(msg, frame: LocalFrame, max_range_m: float) -> GuidedTarget | str:
    """SET_POSITION_TARGET_GLOBAL_INT -> a target, or why not."""
    if msg.type_mask & 0b111:
        return "position target: needs a position (type_mask ignores it)"
    lat, lon = msg.lat_int / 1e7, msg.lon_int / 1e7
    if abs(lat) > 90 or abs(lon) > 180:
        return "position target: latitude or longitude out of range"
    x, y = frame.to_local(lat, lon)
    return _target(x, y, None if msg.type_mask & mv.POSITION_TARGET_TYPEMASK_YAW_IGNORE else msg.yaw, max_range_m)


def _target(x: float, y: float, yaw: float | None, max_range_m: float) -> GuidedTarget | str:
    if not (math.isfinite(x) and math.isfinite(y)):
        return "position target: position is not a number"
    if math.hypot(x, y) > max_range_m:
        return f"position target: farther than {max_range_m:g} m"
    if yaw is not None and not math.isfinite(yaw):
        yaw = None
    return GuidedTarget(x, y, yaw)
