"""Is a decoded DroneCAN message believable? Pure: a message in, the kind of its first bad field out.

A frame can be well formed (right length, CRC, toggle) and still carry nonsense: a float16 NaN or
inf, or a value no thruster, battery, GNSS receiver or compass on this bus can have. Such a message is a bad frame like
any other: counted by kind (`<message>_<field>_not_finite`, `<message>_<field>_out_of_range`) and
dropped whole, never stored, so a mailbox only ever holds readings that passed.

The bounds are plausibility limits, not operating limits: far beyond any Cybership-sized vessel's
ESCs and batteries, so a value outside them is a broken or hostile frame, not a reading to act on.

NaN is "unknown" in esc.Status's and BatteryInfo's float fields, as their DSDL says ("Unknown
fields should be set to NAN"): an ESC with no temperature sensor still reports its speed and is
alive, as PX4 and ArduPilot take it. The reading keeps the NaN (battery.py, telemetry and the log
treat it as unknown); an infinity is still a bad frame.
"""
from __future__ import annotations

import math

from drivers.dronecan_codec import AhrsSolution, BatteryInfo, EscStatus, Fix2, MagneticFieldStrength2

MAX_VOLTAGE_V = 100.0          # no ESC or battery on a model ship's bus runs above this
MAX_CURRENT_A = 500.0          # either sign: regenerative braking reports negative current
TEMPERATURE_RANGE_K = (173.15, 473.15)   # -100 .. 200 degC
MAX_RPM = 100_000              # the wire carries +-131071
MAX_POWER_W = 50_000.0
MAX_ESC_INDEX = 19             # esc.RawCommand holds at most 20 commands

# field -> (low, high), inclusive; every float field is also checked for finiteness.
_ESC_STATUS = {"voltage_v": (0.0, MAX_VOLTAGE_V), "current_a": (-MAX_CURRENT_A, MAX_CURRENT_A),
               "temperature_k": TEMPERATURE_RANGE_K, "rpm": (-MAX_RPM, MAX_RPM),
               "power_rating_pct": (0, 127), "error_count": (0, 2**32 - 1), "esc_index": (0, MAX_ESC_INDEX)}
_BATTERY_INFO = {"temperature_k": TEMPERATURE_RANGE_K, "voltage_v": (0.0, MAX_VOLTAGE_V),
                 "current_a": (-MAX_CURRENT_A, MAX_CURRENT_A),
                 "average_power_10s_w": (-MAX_POWER_W, MAX_POWER_W),
                 "remaining_capacity_wh": (0.0, math.inf), "full_charge_capacity_wh": (0.0, math.inf),
                 "hours_to_full_charge_h": (0.0, math.inf),
                 "status_flags": (0, 511),            # bits 9 and 10 are reserved: "keep zero"
                 "state_of_charge_pct": (0, 100), "state_of_charge_pct_stdev": (0, 100)}
STATE_OF_HEALTH_UNKNOWN = 127
_RANGES = {EscStatus: ("esc_status", _ESC_STATUS), BatteryInfo: ("battery_info", _BATTERY_INFO)}

MAX_LATITUDE_1E8, MAX_LONGITUDE_1E8 = 90 * 10**8, 180 * 10**8
MAX_SPEED_MPS = 100.0          # a GNSS velocity beyond this (either frame) is no boat's
GNSS_MODES = (0, 1, 2, 3)      # single, DGPS, RTK, PPP; 4..15 are undefined
COVARIANCE_LENGTHS_6X6 = {0: 0, 1: 1, 6: 6, 21: 6, 36: 6}   # length -> how many diagonal entries it holds
COVARIANCE_LENGTHS_3X3 = {0: 0, 1: 1, 3: 3, 6: 3, 9: 3}
MAX_FIELD_GA = 16.0            # magnetometers saturate by +-16 G; the Earth's field is 0.25-0.65 G
MAX_RATE_RADPS = 100.0
MAX_ACCEL_MPS2 = 1000.0
QUATERNION_NORM_TOLERANCE = 0.05   # float16 components leave about 1e-3 of the unit norm


def diagonal(covariance: tuple[float, ...], n: int) -> tuple[float, ...]:
    """The variances of an n x n covariance in the UAVCAN layout (by its length: empty, a scalar
    times I, the diagonal, the upper triangle row by row, the full matrix); () when empty."""
    k = len(covariance)
    if k == 0:
        return ()
    if k == 1:
        return (covariance[0],) * n
    if k == n:
        return tuple(covariance)
    if k == n * (n + 1) // 2:          # row i of the upper triangle starts at i*n - i*(i-1)/2
        return tuple(covariance[i * n - i * (i - 1) // 2] for i in range(n))
    if k == n * n:
        return tuple(covariance[i * (n + 1)] for i in range(n))
    raise ValueError(f"a {n}x{n} covariance of {k} values")


def _floats_bad(prefix: str, name: str, values, limit: float) -> str | None:
    for x in values:
        if not math.isfinite(x):
            return f"{prefix}_{name}_not_finite"
        if abs(x) > limit:
            return f"{prefix}_{name}_out_of_range"
    return None


def _covariance_bad(prefix: str, name: str, covariance, lengths: dict, n: int) -> str | None:
    if len(covariance) not in lengths:
        return f"{prefix}_{name}_bad_layout"
    bad = _floats_bad(prefix, name, covariance, math.inf)
    if bad is None and any(v < 0.0 for v in diagonal(covariance, n)):
        return f"{prefix}_{name}_out_of_range"
    return bad


def _fix2_bad(m: Fix2) -> str | None:
    if abs(m.latitude_deg_1e8) > MAX_LATITUDE_1E8:
        return "fix2_latitude_out_of_range"
    if abs(m.longitude_deg_1e8) > MAX_LONGITUDE_1E8:
        return "fix2_longitude_out_of_range"
    if m.mode not in GNSS_MODES:
        return "fix2_mode_out_of_range"
    bad = (_floats_bad("fix2", "ned_velocity", m.ned_velocity_mps, MAX_SPEED_MPS)
           or _covariance_bad("fix2", "covariance", m.covariance, COVARIANCE_LENGTHS_6X6, 6)
           or _floats_bad("fix2", "pdop", (m.pdop,), 99.99))   # DOPs above 99.99 are no solution
    if bad is None and m.pdop < 0.0:
        return "fix2_pdop_out_of_range"
    if bad is None and m.ecef is not None:
        bad = (_floats_bad("fix2", "ecef_velocity", m.ecef.velocity_xyz_mps, MAX_SPEED_MPS)
               or _covariance_bad("fix2", "ecef_covariance", m.ecef.covariance, COVARIANCE_LENGTHS_6X6, 6))
    return bad


def _mag_bad(m: MagneticFieldStrength2) -> str | None:
    return (_floats_bad("mag", "field", m.magnetic_field_ga, MAX_FIELD_GA)
            or _covariance_bad("mag", "covariance", m.covariance, COVARIANCE_LENGTHS_3X3, 3))


def _solution_bad(m: AhrsSolution) -> str | None:
    bad = _floats_bad("ahrs_solution", "orientation", m.orientation_xyzw, 1.0 + QUATERNION_NORM_TOLERANCE)
    if bad is None and abs(math.sqrt(sum(q * q for q in m.orientation_xyzw)) - 1.0) > QUATERNION_NORM_TOLERANCE:
        return "ahrs_solution_orientation_not_normalised"
    return (bad or _floats_bad("ahrs_solution", "angular_velocity", m.angular_velocity_radps, MAX_RATE_RADPS)
            or _floats_bad("ahrs_solution", "linear_acceleration", m.linear_acceleration_mps2, MAX_ACCEL_MPS2)
            or _covariance_bad("ahrs_solution", "orientation_covariance", m.orientation_covariance,
                               COVARIANCE_LENGTHS_3X3, 3)
            or _covariance_bad("ahrs_solution", "angular_velocity_covariance", m.angular_velocity_covariance,
                               COVARIANCE_LENGTHS_3X3, 3)
            or _covariance_bad("ahrs_solution", "linear_acceleration_covariance",
                               m.linear_acceleration_covariance, COVARIANCE_LENGTHS_3X3, 3))


_SENSOR_CHECKS = {Fix2: _fix2_bad, MagneticFieldStrength2: _mag_bad, AhrsSolution: _solution_bad}


def bad_field(message) -> str | None:
    """None if every field of an esc.Status, BatteryInfo, Fix2, MagneticFieldStrength2 or
    ahrs.Solution is finite and within its range (other messages: None); else the counter kind of
    the first field that is not."""
    sensor_check = _SENSOR_CHECKS.get(type(message))
    if sensor_check is not None:
        return sensor_check(message)
    prefix, ranges = _RANGES.get(type(message), (None, None))
    if prefix is None:
        return None
    for name, (low, high) in ranges.items():
        value = getattr(message, name)
        if isinstance(value, float) and not math.isfinite(value):
            if value != value:  # NaN: unknown (the DSDL's), not wrong
                continue
            return f"{prefix}_{name}_not_finite"
        if not low <= value <= high:
            return f"{prefix}_{name}_out_of_range"
    if isinstance(message, BatteryInfo):
        soh = message.state_of_health_pct
        if not (0 <= soh <= 100 or soh == STATE_OF_HEALTH_UNKNOWN):
            return "battery_info_state_of_health_pct_out_of_range"
    return None
