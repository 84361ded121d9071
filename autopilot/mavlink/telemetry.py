"""Telemetry messages from a VehicleSnapshot, and the streams that send them at their intervals.

What a ground station needs to draw the vessel: HEARTBEAT (1 Hz), SYS_STATUS, GLOBAL_POSITION_INT,
LOCAL_POSITION_NED, ATTITUDE, VFR_HUD, ESC_TELEMETRY_1_TO_4, MISSION_CURRENT; HOME_POSITION and
AUTOPILOT_VERSION on request. Intervals change with MAV_CMD_SET_MESSAGE_INTERVAL. Pure.
"""
from __future__ import annotations

import math

from autopilot.mavlink.link import mavlink as mv
from autopilot.mission.geo import LocalFrame
from autopilot.modes import Mode
from autopilot.vehicle import MISSION_STATE_ACTIVE, VehicleSnapshot

VERSION = (0, 1, 0)
CAPABILITIES = (mv.MAV_PROTOCOL_CAPABILITY_MISSION_FLOAT | mv.MAV_PROTOCOL_CAPABILITY_MISSION_INT
                | mv.MAV_PROTOCOL_CAPABILITY_COMMAND_INT | mv.MAV_PROTOCOL_CAPABILITY_PARAM_FLOAT
                | mv.MAV_PROTOCOL_CAPABILITY_MAVLINK2 | mv.MAV_PROTOCOL_CAPABILITY_SET_POSITION_TARGET_LOCAL_NED
                | mv.MAV_PROTOCOL_CAPABILITY_SET_POSITION_TARGET_GLOBAL_INT)
# onboard_control_sensors bits: what the vessel has and reports the health of.
SENSOR_BITS = {"position": mv.MAV_SYS_STATUS_SENSOR_GPS, "heading": mv.MAV_SYS_STATUS_SENSOR_3D_MAG,
               "escs": mv.MAV_SYS_STATUS_SENSOR_MOTOR_OUTPUTS, "ahrs": mv.MAV_SYS_STATUS_AHRS}


def _time_boot_ms(s: VehicleSnapshot) -> int:
    return int(max(0.0, s.t_s - s.boot_t_s) * 1000) & 0xFFFFFFFF


def heartbeat(s: VehicleSnapshot) -> dict:
    base = mv.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED
    if s.armed:
        base |= mv.MAV_MODE_FLAG_SAFETY_ARMED
    if s.mode == Mode.MANUAL:
        base |= mv.MAV_MODE_FLAG_MANUAL_INPUT_ENABLED
    elif s.mode != Mode.HOLD:
        base |= mv.MAV_MODE_FLAG_GUIDED_ENABLED | mv.MAV_MODE_FLAG_STABILIZE_ENABLED
    if s.mode == Mode.AUTO:
        base |= mv.MAV_MODE_FLAG_AUTO_ENABLED
    if s.state == "fault":
        status = mv.MAV_STATE_CRITICAL
    else:
        status = mv.MAV_STATE_ACTIVE if s.armed else mv.MAV_STATE_STANDBY
    return {"type": mv.MAV_TYPE_SURFACE_BOAT, "autopilot": mv.MAV_AUTOPILOT_ARDUPILOTMEGA, "base_mode": base,
            "custom_mode": int(s.mode), "system_status": status, "mavlink_version": 3}


def sys_status(s: VehicleSnapshot, errors_comm: int) -> dict:
    present = sum(SENSOR_BITS.values())
    healthy = 0
    if s.health.sensors_fresh:
        healthy |= SENSOR_BITS["position"] | SENSOR_BITS["heading"] | SENSOR_BITS["ahrs"]
    if s.health.escs_alive:
        healthy |= SENSOR_BITS["escs"]
    return {"onboard_control_sensors_present": present, "onboard_control_sensors_enabled": present,
            "onboard_control_sensors_health": healthy, "load": min(1000, int(s.loop_load * 1000)),
            "voltage_battery": 65535, "current_battery": -1, "battery_remaining": -1, "drop_rate_comm": 0,
            "errors_comm": min(errors_comm, 65535), "errors_count1": 0, "errors_count2": 0, "errors_count3": 0,
            "errors_count4": 0}


def global_position_int(s: VehicleSnapshot, frame: LocalFrame) -> dict | None:
    """The estimate as latitude and longitude around the local origin; None without an estimate."""
    if s.eta is None:
        return None
    x, y, psi = s.eta
    vx, vy, _ = s.eta_dot or (0.0, 0.0, 0.0)
    lat, lon = frame.to_global(x, y)
    return {"time_boot_ms": _time_boot_ms(s), "lat": round(lat * 1e7), "lon": round(lon * 1e7), "alt": 0,
            "relative_alt": 0, "vx": _cm(vx), "vy": _cm(vy), "vz": 0,
            "hdg": int(round(_heading_deg(psi) * 100)) % 36000}


def local_position_ned(s: VehicleSnapshot) -> dict | None:
    if s.eta is None:
        return None
    x, y, _ = s.eta
    vx, vy, _ = s.eta_dot or (0.0, 0.0, 0.0)
    return {"time_boot_ms": _time_boot_ms(s), "x": x, "y": y, "z": 0.0, "vx": vx, "vy": vy, "vz": 0.0}


def attitude(s: VehicleSnapshot) -> dict | None:
    if s.eta is None:
        return None
    r = (s.eta_dot or (0.0, 0.0, 0.0))[2]
    return {"time_boot_ms": _time_boot_ms(s), "roll": 0.0, "pitch": 0.0, "yaw": s.eta[2], "rollspeed": 0.0,
            "pitchspeed": 0.0, "yawspeed": r}


def vfr_hud(s: VehicleSnapshot) -> dict | None:
    """Speed over ground, heading, and throttle as the largest shaft-speed command's share of the limit."""
    if s.eta is None:
        return None
    vx, vy, _ = s.eta_dot or (0.0, 0.0, 0.0)
    throttle = 0
    if s.n_cmd_rps and s.n_limit_rps > 0 and math.isfinite(s.n_limit_rps):
        throttle = int(min(100.0, 100.0 * max(abs(n) for n in s.n_cmd_rps) / s.n_limit_rps))
    return {"airspeed": 0.0, "groundspeed": math.hypot(vx, vy), "heading": int(_heading_deg(s.eta[2])) % 360,
            "throttle": throttle, "alt": 0.0, "climb": 0.0}


def _heading_deg(psi_rad: float) -> float:
    return math.degrees(psi_rad) % 360.0


def _cm(v_mps: float) -> int:
    return max(-32768, min(32767, round(v_mps * 100)))


def esc_telemetry(s: VehicleSnapshot) -> dict | None:
    """ESC_TELEMETRY_1_TO_4 for the first four ESCs (ArduPilot's message for DroneCAN ESCs)."""
    if not s.escs:
        return None
    four = (list(s.escs) + [None] * 4)[:4]
    return {"temperature": [0 if e is None else max(0, min(255, round(e.temperature_k - 273.15))) for e in four],
            "voltage": [0 if e is None else max(0, min(65535, round(e.voltage_v * 100))) for e in four],
            "current": [0 if e is None else max(0, min(65535, round(abs(e.current_a) * 100))) for e in four],
            "totalcurrent": [0, 0, 0, 0],
            "rpm": [0 if e is None else max(0, min(65535, abs(e.rpm))) for e in four],
            "count": [0, 0, 0, 0]}


def mission_current(s: VehicleSnapshot) -> dict:
    return {"seq": s.mission_seq, "total": max(0, s.mission_total - 1) if s.mission_total else 0xFFFF,
            "mission_state": s.mission_state,
            "mission_mode": 1 if s.mode == Mode.AUTO and s.mission_state == MISSION_STATE_ACTIVE else 0}


def home_position(s: VehicleSnapshot, frame: LocalFrame) -> dict | None:
    if s.home_xy is None:
        return None
    lat, lon = frame.to_global(*s.home_xy)
    return {"latitude": round(lat * 1e7), "longitude": round(lon * 1e7), "altitude": 0, "x": s.home_xy[0],
            "y": s.home_xy[1], "z": 0.0, "q": [1.0, 0.0, 0.0, 0.0], "approach_x": 0.0, "approach_y": 0.0,
            "approach_z": 0.0, "time_usec": 0}


def autopilot_version(system_id: int) -> dict:
    version = (VERSION[0] << 24) | (VERSION[1] << 16) | (VERSION[2] << 8) | 255  # 255: FIRMWARE_VERSION_TYPE_OFFICIAL
    return {"capabilities": CAPABILITIES, "flight_sw_version": version, "middleware_sw_version": 0,
            "os_sw_version": 0, "board_version": 0, "flight_custom_version": b"\0" * 8,
            "middleware_custom_version": b"\0" * 8, "os_custom_version": b"\0" * 8, "vendor_id": 0,
            "product_id": 0, "uid": system_id, "uid2": [0] * 18}


class Streams:
    """Which periodic message is due; intervals by message id, changed by SET_MESSAGE_INTERVAL."""

    def __init__(self, default_rate_hz: float):
        fast = 1.0 / default_rate_hz
        self.default_s = {mv.MAVLINK_MSG_ID_HEARTBEAT: 1.0, mv.MAVLINK_MSG_ID_SYS_STATUS: 1.0,
                          mv.MAVLINK_MSG_ID_GLOBAL_POSITION_INT: fast, mv.MAVLINK_MSG_ID_LOCAL_POSITION_NED: fast,
                          mv.MAVLINK_MSG_ID_ATTITUDE: fast, mv.MAVLINK_MSG_ID_VFR_HUD: fast,
                          mv.MAVLINK_MSG_ID_ESC_TELEMETRY_1_TO_4: 1.0, mv.MAVLINK_MSG_ID_MISSION_CURRENT: 1.0,
                          mv.MAVLINK_MSG_ID_HOME_POSITION: 0.0}  # 0: only on request
        self.interval_s = dict(self.default_s)
        self._next_s: dict[int, float] = {}

    def supports(self, msg_id: int) -> bool:
        return msg_id in self.default_s

    def set_interval(self, msg_id: int, interval_us: float) -> bool:
        """MAV_CMD_SET_MESSAGE_INTERVAL: -1 stops, 0 restores the default; False if not ours."""
        if not self.supports(msg_id) or not math.isfinite(interval_us) or interval_us < -1:
            return False
        if interval_us == -1:
            self.interval_s[msg_id] = 0.0
        elif interval_us == 0:
            self.interval_s[msg_id] = self.default_s[msg_id]
        else:
            self.interval_s[msg_id] = max(interval_us * 1e-6, 0.01)  # at most 100 Hz
        self._next_s.pop(msg_id, None)
        return True

    def interval_us(self, msg_id: int) -> int:
        s = self.interval_s.get(msg_id)
        return 0 if s is None else (-1 if s == 0 else round(s * 1e6))

    def due(self, now_s: float) -> list[int]:
        out = []
        for msg_id, interval in self.interval_s.items():
            if interval <= 0:
                continue
            if now_s >= self._next_s.get(msg_id, 0.0):
                out.append(msg_id)
                # Skip missed slots rather than burst to catch up after a stall.
                self._next_s[msg_id] = max(self._next_s.get(msg_id, now_s) + interval, now_s)
        return out
