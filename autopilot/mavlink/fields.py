"""Numbers into MAVLink fields: scaled, clamped to the field's type, and never an exception.

A value that is not finite goes out as the field's "unknown": the `invalid` value its message
definition gives (common.xml: SYS_STATUS.voltage_battery UINT16_MAX, current_battery -1,
GLOBAL_POSITION_INT.hdg UINT16_MAX, BATTERY_STATUS.temperature INT16_MAX, ...), and where the
definition gives none, the largest value of the field's type (INT32_MAX for a latitude, as the
messages that do define one use; INT16_MAX, UINT16_MAX, UINT8_MAX), which no surface vessel
reaches. Float fields carry NaN. A finite value beyond the type is clamped to its end.
"""
from __future__ import annotations

import math

INT8_MAX, UINT8_MAX = 127, 255
INT16_MIN, INT16_MAX, UINT16_MAX = -32768, 32767, 65535
INT32_MIN, INT32_MAX = -(2**31), 2**31 - 1
FLOAT32_MAX = 3.4028234663852886e38


def scaled(value, scale: float, low: int, high: int, unknown: int) -> int:
    """round(value * scale) within [low, high]; `unknown` when value is not a finite number."""
    try:
        x = float(value) * scale
    except (TypeError, ValueError):
        return unknown
    if not math.isfinite(x):
        return unknown
    return max(low, min(high, round(x)))


def f32(value) -> float:
    """A float field: NaN ("unknown") for anything non-finite or beyond float32."""
    try:
        x = float(value)
    except (TypeError, ValueError):
        return math.nan
    return x if math.isfinite(x) and abs(x) <= FLOAT32_MAX else math.nan


def finite(*values) -> bool:
    return all(isinstance(v, (int, float)) and math.isfinite(v) for v in values)
