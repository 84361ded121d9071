"""Telemetry messages from a VehicleSnapshot, and the streams that send them at their intervals.

What a ground station needs to draw the vessel: HEARTBEAT (1 Hz), SYS_STATUS, GLOBAL_POSITION_INT,
LOCAL_POSITION_NED, ATTITUDE, VFR_HUD, ESC_TELEMETRY_1_TO_4, MISSION_CURRENT, BATTERY_STATUS, GPS_RAW_INT,
ESTIMATOR_STATUS, FENCE_STATUS (while the fence is enabled); HOME_POSITION and
AUTOPILOT_VERSION on request. Intervals change with MAV_CMD_SET_MESSAGE_INTERVAL. Pure.

Every builder turns whatever the snapshot holds into encodable fields: a non-finite number goes out
as its field's "unknown" (autopilot/mavlink/fields.py), never as an exception.
"""
from __future__ import annotations

import math

from autopilot.mavlink.fields import (INT16_MAX, INT16_MIN, INT32_MAX, INT32_MIN, UINT8_MAX, UINT16_MAX, f32, finite,
                                      scaled)
from autopilot.mavlink.link import mavlink as mv
from autopilot.mission.geo import LocalFrame
from autopilot.modes import Mode
from autopilot.runtime.commander import prearm_failures
from autopilot.vehicle import MISSION_STATE_ACTIVE, VehicleSnapshot

VERSION = (0, 1, 0)
CAPABILITIES = (mv.MAV_PROTOCOL_CAPABILITY_MISSION_FLOAT | mv.MAV_PROTOCOL_CAPABILITY_MISSION_INT
                | mv.MAV_PROTOCOL_CAPABILITY_COMMAND_INT | mv.MAV_PROTOCOL_CAPABILITY_PARAM_FLOAT
                | mv.MAV_PROTOCOL_CAPABILITY_MAVLINK2 | mv.MAV_PROTOCOL_CAPABILITY_SET_POSITION_TARGET_LOCAL_NED
                | mv.MAV_PROTOCOL_CAPABILITY_SET_POSITION_TARGET_GLOBAL_INT | mv.MAV_PROTOCOL_CAPABILITY_MISSION_FENCE)
# onboard_control_sensors bits: what the vessel has and reports the health of. PREARM_CHECK is
# what MAVSDK's health.is_armable and QGroundControl's "Ready to arm" read.
SENSOR_BITS = {"position": mv.MAV_SYS_STATUS_SENSOR_GPS, "heading": mv.MAV_SYS_STATUS_SENSOR_3D_MAG,
               "escs": mv.MAV_SYS_STATUS_SENSOR_MOTOR_OUTPUTS, "ahrs": mv.MAV_SYS_STATUS_AHRS,
               "prearm": mv.MAV_SYS_STATUS_PREARM_CHECK}
BATTERY_BIT = mv.MAV_SYS_STATUS_SENSOR_BATTERY  # present only while the battery's voltage is known
GEOFENCE_BIT = mv.MAV_SYS_STATUS_GEOFENCE  # present when a fence is defined, enabled when on, healthy unless breached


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


def sensor_health(s: VehicleSnapshot) -> int:
    """The healthy bits of SYS_STATUS. PREARM_CHECK is healthy exactly when an ARM now would be
    accepted: the same prearm_failures the daemon asks (and always while armed, as MAVLink says)."""
    h = s.health
    healthy = 0
    for ok, bit in ((h.position_ok, "position"), (h.heading_ok, "heading"), (h.estimate_ok, "ahrs"),
                    (h.escs_alive, "escs")):
        if ok:
            healthy |= SENSOR_BITS[bit]
    if s.armed or not prearm_failures(h, s.mode):
        healthy |= SENSOR_BITS["prearm"]
    if s.battery is not None and h.battery_ok:
        healthy |= BATTERY_BIT
    if s.fence is None or not s.fence.breached:  # as ArduPilot: healthy unless breached, fence or none
        healthy |= GEOFENCE_BIT
    return healthy


def _battery_mv(b) -> int:
    return UINT16_MAX if b is None else scaled(b.voltage_v, 1000, 0, UINT16_MAX - 1, UINT16_MAX)


def _battery_ca(b) -> int:  # -1: not measured (also the value for -0.01 A, as MAVLink has it)
    return -1 if b is None else scaled(b.current_a, 100, INT16_MIN, INT16_MAX, -1)


def _battery_remaining(b) -> int:
    return -1 if b is None or b.remaining_pct is None else scaled(b.remaining_pct, 1, 0, 100, -1)


def sys_status(s: VehicleSnapshot, errors_comm: int) -> dict:
    present = sum(SENSOR_BITS.values()) | (BATTERY_BIT if s.battery is not None else 0)
    enabled = present
    if s.fence is not None and s.fence.defined:
        present |= GEOFENCE_BIT
        enabled |= GEOFENCE_BIT if s.fence.enabled else 0
    healthy = sensor_health(s)
    return {"onboard_control_sensors_present": present, "onboard_control_sensors_enabled": enabled,
            "onboard_control_sensors_health": healthy, "load": scaled(s.loop_load, 1000, 0, 1000, UINT16_MAX),
            "voltage_battery": _battery_mv(s.battery), "current_battery": _battery_ca(s.battery),
            "battery_remaining": _battery_remaining(s.battery), "drop_rate_comm": 0,
            "errors_comm": min(errors_comm, 65535), "errors_count1": 0, "errors_count2": 0, "errors_count3": 0,
            "errors_count4": 0}


MAX_LOCAL_M = 2.0e7  # half the Earth's circumference: a local position beyond it is no place


def _lat_lon_e7(frame: LocalFrame, x, y) -> tuple[int, int]:
    if not finite(x, y) or max(abs(x), abs(y)) > MAX_LOCAL_M:
        return INT32_MAX, INT32_MAX  # unknown, as the messages that define an unknown latitude have it
    lat, lon = frame.to_global(x, y)
    return scaled(lat, 1e7, INT32_MIN, INT32_MAX, INT32_MAX), scaled(lon, 1e7, INT32_MIN, INT32_MAX, INT32_MAX)


def global_position_int(s: VehicleSnapshot, frame: LocalFrame) -> dict | None:
    """The estimate as latitude and longitude around the local origin; None without an estimate."""
    if s.eta is None:
        return None
    x, y, psi = s.eta
    vx, vy, _ = s.eta_dot or (0.0, 0.0, 0.0)
    lat, lon = _lat_lon_e7(frame, x, y)
    hdg = scaled(_heading_deg(psi), 100, 0, 36000, UINT16_MAX)  # UINT16_MAX: unknown, per its definition
    hdg = 0 if hdg == 36000 else hdg  # 359.996 deg rounds to north
    return {"time_boot_ms": _time_boot_ms(s), "lat": lat, "lon": lon, "alt": 0,
            "relative_alt": 0, "vx": _cm(vx), "vy": _cm(vy), "vz": 0, "hdg": hdg}


def local_position_ned(s: VehicleSnapshot) -> dict | None:
    if s.eta is None:
        return None
    x, y, _ = s.eta
    vx, vy, _ = s.eta_dot or (0.0, 0.0, 0.0)
    return {"time_boot_ms": _time_boot_ms(s), "x": f32(x), "y": f32(y), "z": 0.0, "vx": f32(vx), "vy": f32(vy),
            "vz": 0.0}


def attitude(s: VehicleSnapshot) -> dict | None:
    if s.eta is None:
        return None
    r = (s.eta_dot or (0.0, 0.0, 0.0))[2]
    return {"time_boot_ms": _time_boot_ms(s), "roll": 0.0, "pitch": 0.0, "yaw": f32(s.eta[2]), "rollspeed": 0.0,
            "pitchspeed": 0.0, "yawspeed": f32(r)}


def vfr_hud(s: VehicleSnapshot) -> dict | None:
    """Speed over ground, heading, and throttle as the largest shaft-speed command's share of the limit."""
    if s.eta is None:
        return None
    vx, vy, _ = s.eta_dot or (0.0, 0.0, 0.0)
    throttle = 0
    if s.n_cmd_rps and finite(s.n_limit_rps) and s.n_limit_rps > 0:
        largest = max(abs(n) if finite(n) else math.nan for n in s.n_cmd_rps)
        throttle = scaled(100.0 * largest / s.n_limit_rps, 1, 0, 100, UINT16_MAX)
    heading = math.floor(_heading_deg(s.eta[2])) if finite(_heading_deg(s.eta[2])) else math.nan
    return {"airspeed": 0.0, "groundspeed": f32(math.hypot(vx, vy) if finite(vx, vy) else math.nan),
            "heading": scaled(heading, 1, 0, 359, INT16_MAX), "throttle": throttle, "alt": 0.0, "climb": 0.0}


def _heading_deg(psi_rad) -> float:
    return math.degrees(psi_rad) % 360.0 if finite(psi_rad) else math.nan


def _cm(v_mps) -> int:  # int16 cm/s; INT16_MAX for unknown (the field defines none)
    return scaled(v_mps, 100, INT16_MIN, INT16_MAX, INT16_MAX)


_NO_ESC = object()  # a slot beyond the vessel's thrusters: zeros, as ArduPilot sends


def esc_telemetry(s: VehicleSnapshot) -> dict | None:
    """ESC_TELEMETRY_1_TO_4 for the first four ESCs (ArduPilot's message for DroneCAN ESCs). An ESC
    never heard, or a value not finite, is unknown: the field type's largest value (the message
    defines none)."""
    if not s.escs:
        return None
    four = (list(s.escs) + [_NO_ESC] * 4)[:4]

    def each(get, scale, high):
        return [0 if e is _NO_ESC else high if e is None else scaled(get(e), scale, 0, high, high) for e in four]

    return {"temperature": each(lambda e: e.temperature_k - 273.15, 1, UINT8_MAX),
            "voltage": each(lambda e: e.voltage_v, 100, UINT16_MAX),
            "current": each(lambda e: abs(e.current_a), 100, UINT16_MAX),
            "totalcurrent": [0, 0, 0, 0],
            "rpm": each(lambda e: abs(e.rpm), 1, UINT16_MAX),
            "count": [0, 0, 0, 0]}


def battery_status(s: VehicleSnapshot) -> dict | None:
    """BATTERY_STATUS of the one battery the ESCs share; None while nothing says what it is. No cell
    voltages are measured: the whole battery's voltage goes in cell 0, the rest are UINT16_MAX."""
    b = s.battery
    if b is None:
        return None
    total_mv = _battery_mv(b)
    cells = [total_mv] + [UINT16_MAX] * 9
    if total_mv == UINT16_MAX - 1:  # beyond 65.534 V: the rest in cell 1, as the field's definition says
        cells[1] = scaled(b.voltage_v * 1000 - (UINT16_MAX - 1), 1, 0, UINT16_MAX - 1, UINT16_MAX)
    if not s.health.battery_ok:
        charge_state = mv.MAV_BATTERY_CHARGE_STATE_LOW
    else:
        charge_state = mv.MAV_BATTERY_CHARGE_STATE_OK
    return {"id": 0, "battery_function": mv.MAV_BATTERY_FUNCTION_ALL, "type": mv.MAV_BATTERY_TYPE_UNKNOWN,
            "temperature": scaled(b.temperature_k - 273.15, 100, INT16_MIN, INT16_MAX - 1, INT16_MAX),
            "voltages": cells, "current_battery": _battery_ca(b), "current_consumed": -1, "energy_consumed": -1,
            "battery_remaining": _battery_remaining(b), "time_remaining": 0, "charge_state": charge_state,
            "voltages_ext": [0, 0, 0, 0], "mode": 0, "fault_bitmask": 0}


def gps_raw_int(s: VehicleSnapshot, frame: LocalFrame) -> dict | None:
    """The receiver's own latest fix (not the estimate): fix type, satellites, accuracy."""
    g = s.gnss
    if g is None:
        return None
    lat, lon = _lat_lon_e7(frame, g.x_n_m, g.y_e_m)
    vel = cog = UINT16_MAX  # over ground, from the estimate: the samples carry no velocity of their own
    if s.eta_dot is not None:
        vx, vy, _ = s.eta_dot
        vel = scaled(math.hypot(vx, vy), 100, 0, UINT16_MAX - 1, UINT16_MAX)
        cog = scaled(math.degrees(math.atan2(vy, vx)) % 360.0, 100, 0, 35999, UINT16_MAX)
    return {"time_usec": _time_boot_ms(s) * 1000, "fix_type": int(g.fix_type), "lat": lat, "lon": lon, "alt": 0,
            "eph": UINT16_MAX, "epv": UINT16_MAX, "vel": vel, "cog": cog,
            "satellites_visible": g.satellites if 0 <= g.satellites < UINT8_MAX else UINT8_MAX,
            "h_acc": scaled(g.std_m, 1000, 0, 2 ** 32 - 2, 0)}  # uint32 mm; 0 is its "unknown"


def estimator_status(s: VehicleSnapshot) -> dict | None:
    """The gates as EKF2 reports them: test ratios (above 1: rejected) and flags; a glitch sets
    ESTIMATOR_GPS_GLITCH, as ground stations expect."""
    e = s.estimator
    if e is None:
        return None
    flags = 0
    if e.healthy:
        flags |= (mv.ESTIMATOR_ATTITUDE | mv.ESTIMATOR_VELOCITY_HORIZ | mv.ESTIMATOR_POS_HORIZ_REL
                  | mv.ESTIMATOR_POS_HORIZ_ABS | mv.ESTIMATOR_PRED_POS_HORIZ_REL | mv.ESTIMATOR_PRED_POS_HORIZ_ABS)
    if e.position_glitch:
        flags |= mv.ESTIMATOR_GPS_GLITCH
    return {"time_usec": _time_boot_ms(s) * 1000, "flags": flags, "vel_ratio": math.nan,
            "pos_horiz_ratio": f32(e.position_test_ratio), "pos_vert_ratio": math.nan,
            "mag_ratio": f32(e.heading_test_ratio), "hagl_ratio": math.nan, "tas_ratio": math.nan,
            "pos_horiz_accuracy": math.nan, "pos_vert_accuracy": math.nan}


def fence_status(s: VehicleSnapshot) -> dict | None:
    """While the fence is enabled (as ArduPilot sends it): breached or not, how often, since when."""
    f = s.fence
    if f is None or not f.enabled:
        return None
    breach_ms = 0 if f.breach_t_s is None else int(max(0.0, f.breach_t_s - s.boot_t_s) * 1000) & 0xFFFFFFFF
    return {"breach_status": int(f.breached), "breach_count": min(f.breaches, UINT16_MAX),
            "breach_type": mv.FENCE_BREACH_BOUNDARY if f.breached else mv.FENCE_BREACH_NONE,
            "breach_time": breach_ms, "breach_mitigation": mv.FENCE_MITIGATE_NONE}


def mission_current(s: VehicleSnapshot) -> dict:
    return {"seq": s.mission_seq, "total": max(0, s.mission_total - 1) if s.mission_total else 0xFFFF,
            "mission_state": s.mission_state,
            "mission_mode": 1 if s.mode == Mode.AUTO and s.mission_state == MISSION_STATE_ACTIVE else 0}


def home_position(s: VehicleSnapshot, frame: LocalFrame) -> dict | None:
    if s.home_xy is None:
        return None
    lat, lon = _lat_lon_e7(frame, *s.home_xy)
    return {"latitude": lat, "longitude": lon, "altitude": 0, "x": f32(s.home_xy[0]),
            "y": f32(s.home_xy[1]), "z": 0.0, "q": [1.0, 0.0, 0.0, 0.0], "approach_x": 0.0, "approach_y": 0.0,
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
                          mv.MAVLINK_MSG_ID_BATTERY_STATUS: 1.0, mv.MAVLINK_MSG_ID_GPS_RAW_INT: 1.0,
                          mv.MAVLINK_MSG_ID_ESTIMATOR_STATUS: 1.0, mv.MAVLINK_MSG_ID_FENCE_STATUS: 1.0,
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
