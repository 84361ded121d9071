"""Is a decoded DroneCAN message believable? Pure: a message in, the kind of its first bad field out.

A frame can be well formed (right length, CRC, toggle) and still carry nonsense: a float16 NaN or
inf, or a value no thruster or battery on this bus can have. Such a message is a bad frame like
any other: counted by kind (`<message>_<field>_not_finite`, `<message>_<field>_out_of_range`) and
dropped whole, never stored, so a mailbox only ever holds readings that passed.

The bounds are plausibility limits, not operating limits: far beyond any Cybership-sized vessel's
ESCs and batteries, so a value outside them is a broken or hostile frame, not a reading to act on.
The DSDL allows NaN for "unknown" fields; this bus believes only complete readings.
"""
from __future__ import annotations

import math

from drivers.dronecan_codec import BatteryInfo, EscStatus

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


def bad_field(message) -> str | None:
    """None if every field of an esc.Status or BatteryInfo is finite and within its range (other
    messages: None); else the counter kind of the first field that is not."""
    prefix, ranges = _RANGES.get(type(message), (None, None))
    if prefix is None:
        return None
    for name, (low, high) in ranges.items():
        value = getattr(message, name)
        if isinstance(value, float) and not math.isfinite(value):
            return f"{prefix}_{name}_not_finite"
        if not low <= value <= high:
            return f"{prefix}_{name}_out_of_range"
    if isinstance(message, BatteryInfo):
        soh = message.state_of_health_pct
        if not (0 <= soh <= 100 or soh == STATE_OF_HEALTH_UNKNOWN):
            return "battery_info_state_of_health_pct_out_of_range"
    return None
