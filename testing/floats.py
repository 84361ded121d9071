"""Hypothesis strategies for the wire's IEEE floats, drawn from their bit patterns.

`st.floats(width=16)` draws a float64 and rejects it unless it downcasts exactly: about four
draws in five, which made the CAN plausibility tests cost seconds each. A bit pattern is every
value of the width (NaN payloads, infinities, subnormals) at one draw; the specials are added so
that the edges, and the ones and halves a unit quaternion is made of, come up often.
"""
from __future__ import annotations

import math
import struct

from hypothesis import strategies as st

_SPECIALS = (0.0, -0.0, 1.0, -1.0, 0.5, math.inf, -math.inf, math.nan)
_FORMAT = {16: "<e", 32: "<f"}
_LARGEST = {16: 65504.0, 32: 3.4028234663852886e38}


def wire_floats(width: int, *, allow_infinity: bool = True):
    """Every float of `width` bits (16 or 32), NaN included; without infinities if asked
    (dronecan saturates them)."""
    fmt = _FORMAT[width]
    specials = st.sampled_from(_SPECIALS + (_LARGEST[width], -_LARGEST[width]))
    patterns = st.integers(0, 2**width - 1).map(lambda b: struct.unpack(fmt, b.to_bytes(width // 8, "little"))[0])
    floats = specials | patterns
    return floats if allow_infinity else floats.filter(lambda v: not math.isinf(v))
