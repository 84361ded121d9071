"""drivers/can_checks.py over everything the wire can carry: a message is believed exactly when
every field is finite and within its plausibility bounds, and the kind names the first bad field."""
from __future__ import annotations

import math

from hypothesis import given, settings, strategies as st

from drivers import can_checks
from drivers.can_checks import bad_field
from drivers.dronecan_codec import BatteryInfo, EscStatus, NodeStatus, RawCommand

f16 = st.floats(width=16)  # every float16, NaN and inf included
esc_statuses = st.builds(EscStatus, st.integers(0, 2**32 - 1), f16, f16, f16, st.integers(-(2**17), 2**17 - 1),
                         st.integers(0, 127), st.integers(0, 31))
battery_infos = st.builds(BatteryInfo, *[f16] * 7, st.integers(0, 2**11 - 1), *[st.integers(0, 127)] * 3,
                          st.integers(0, 255), st.integers(0, 2**32 - 1), st.binary(max_size=31))


def _plausible(message, ranges) -> bool:
    for name, (low, high) in ranges.items():
        value = getattr(message, name)
        if (isinstance(value, float) and not math.isfinite(value)) or not low <= value <= high:
            return False
    return True


@settings(max_examples=400)
@given(esc_statuses)
def test_an_esc_status_is_believed_exactly_when_every_field_is_plausible(message):
    kind = bad_field(message)
    assert (kind is None) == _plausible(message, can_checks._ESC_STATUS)
    if kind is not None:
        field = kind.removeprefix("esc_status_").removesuffix("_not_finite").removesuffix("_out_of_range")
        assert hasattr(message, field) and kind != f"esc_status_{field}"


@settings(max_examples=400)
@given(battery_infos)
def test_a_battery_info_is_believed_exactly_when_every_field_is_plausible(message):
    soh_ok = 0 <= message.state_of_health_pct <= 100 or message.state_of_health_pct == 127
    assert (bad_field(message) is None) == (_plausible(message, can_checks._BATTERY_INFO) and soh_ok)


def test_other_messages_are_not_judged_here():
    assert bad_field(RawCommand((0, 8191))) is None and bad_field(NodeStatus(0, 3, 7, 7, 0xFFFF)) is None
