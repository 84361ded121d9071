"""drivers/can_checks.py over everything the wire can carry: a message is believed exactly when
every field is within its plausibility bounds (esc.Status's and BatteryInfo's floats may also be NaN,
the DSDL's "unknown"; never infinite), and the kind names the first bad field."""
from __future__ import annotations

import math

from hypothesis import given, settings, strategies as st

from drivers import can_checks
from drivers.can_checks import bad_field
from drivers.dronecan_codec import BatteryInfo, EscStatus, NodeStatus, RawCommand
from testing.floats import wire_floats

f16 = wire_floats(16)  # every float16, NaN and inf included
esc_statuses = st.builds(EscStatus, st.integers(0, 2**32 - 1), f16, f16, f16, st.integers(-(2**17), 2**17 - 1),
                         st.integers(0, 127), st.integers(0, 31))
battery_infos = st.builds(BatteryInfo, *[f16] * 7, st.integers(0, 2**11 - 1), *[st.integers(0, 127)] * 3,
                          st.integers(0, 255), st.integers(0, 2**32 - 1), st.binary(max_size=31))


def _plausible(message, ranges) -> bool:
    for name, (low, high) in ranges.items():
        value = getattr(message, name)
        if isinstance(value, float) and math.isnan(value):
            continue  # unknown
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


# ---------------------------------------------------------------- GNSS, compass, AHRS
from drivers.dronecan_codec import AhrsSolution, EcefPositionVelocity, Fix2, MagneticFieldStrength2  # noqa: E402

f32 = wire_floats(32)
layouts6 = st.sampled_from([0, 1, 2, 6, 21, 36]).flatmap(lambda n: st.lists(f16, min_size=n, max_size=n).map(tuple))
fix2s = st.builds(Fix2, st.integers(-(2**36), 2**36 - 1), st.integers(-(2**36), 2**36 - 1), st.integers(0, 3),
                  st.integers(0, 15), st.integers(0, 63), st.integers(0, 63), ned_velocity_mps=st.tuples(f32, f32, f32),
                  covariance=layouts6, pdop=f16,
                  ecef=st.none() | st.builds(EcefPositionVelocity, st.tuples(f32, f32, f32), covariance=layouts6))


def _variances_ok(cov, n) -> bool:
    if len(cov) not in (0, 1, n, n * (n + 1) // 2, n * n) or not all(math.isfinite(v) for v in cov):
        return False
    diagonal = {0: [], 1: [0], n: range(n), n * (n + 1) // 2: [i * n - i * (i - 1) // 2 for i in range(n)],
                n * n: [i * (n + 1) for i in range(n)]}[len(cov)]
    return all(cov[i] >= 0 for i in diagonal)


def _fix2_plausible(m: Fix2) -> bool:
    speeds = list(m.ned_velocity_mps) + (list(m.ecef.velocity_xyz_mps) if m.ecef else [])
    return (abs(m.latitude_deg_1e8) <= 90e8 and abs(m.longitude_deg_1e8) <= 180e8 and m.mode <= 3
            and all(math.isfinite(v) and abs(v) <= 100 for v in speeds) and _variances_ok(m.covariance, 6)
            and (m.ecef is None or _variances_ok(m.ecef.covariance, 6)) and math.isfinite(m.pdop)
            and 0 <= m.pdop <= 99.99)


@settings(max_examples=400)
@given(fix2s)
def test_a_fix2_is_believed_exactly_when_every_field_is_plausible(message):
    kind = bad_field(message)
    assert (kind is None) == _fix2_plausible(message), kind
    assert kind is None or kind.startswith("fix2_")


@settings(max_examples=300)
@given(st.builds(MagneticFieldStrength2, st.tuples(f16, f16, f16), st.integers(0, 255),
                 st.sampled_from([0, 1, 3, 4, 6, 9]).flatmap(lambda n: st.lists(f16, min_size=n, max_size=n).map(tuple))))
def test_a_compass_reading_is_believed_exactly_when_finite_within_16_gauss_and_its_covariance_sound(message):
    plausible = (all(math.isfinite(b) and abs(b) <= 16.0 for b in message.magnetic_field_ga)
                 and _variances_ok(message.covariance, 3))
    assert (bad_field(message) is None) == plausible


@settings(max_examples=300)
@given(st.tuples(f16, f16, f16, f16), st.tuples(f16, f16, f16))
def test_an_ahrs_solution_needs_a_unit_quaternion_and_finite_rates(q, rates):
    message = AhrsSolution(q, rates)
    norm_ok = all(math.isfinite(c) for c in q) and abs(math.sqrt(sum(c * c for c in q)) - 1.0) <= 0.05
    plausible = norm_ok and all(math.isfinite(w) and abs(w) <= 100.0 for w in rates)
    assert (bad_field(message) is None) == plausible
