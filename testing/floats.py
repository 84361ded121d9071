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


def _from_bits(width: int):
    fmt, bits = {16: ("<e", 16), 32: ("<f", 32)}[width]
    largest = struct.unpack(fmt, struct.pack(fmt, {16: 65504.0, 32: 3.4028234663852886e38}[width]))[0]
    specials = st.sampled_from(_SPECIALS + (largest, -largest))
    patterns = st.integers(0, 2**bits - 1).map(lambda b: struct.unpack(fmt, b.to_bytes(bits // 8, "little"))[0])
    return specials | patterns


def float16s(allow_infinity: bool = True):
    """Every float16, NaN included; without infinities if asked (dronecan saturates them)."""
    s = _from_bits(16)
    return s if allow_infinity else s.filter(lambda v: not math.isinf(v))


def float32s(allow_infinity: bool = True):
    """Every float32, NaN included; without infinities if asked."""
    s = _from_bits(32)
    return s if allow_infinity else s.filter(lambda v: not math.isinf(v))
