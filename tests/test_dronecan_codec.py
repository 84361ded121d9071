"""drivers.dronecan_codec, cross-checked against the independent `dronecan` package.

dronecan exposes raw frames as dronecan.transport.Frame(message_id, data) (data kept in
.bytes as a bytearray); Transfer().from_frames(frames) parses them (raising TransferError on
bad tails/CRC) and Transfer(payload=msg, ...).to_frames() produces them.
"""
from __future__ import annotations

import math
import struct
import subprocess
import sys
from pathlib import Path

import pytest
from hypothesis import given, settings, strategies as st

from drivers import dronecan_codec as codec
from drivers.dronecan_codec import (
    DATA_TYPE_IDS, DATA_TYPE_SIGNATURES, AhrsSolution, BatteryInfo, Decoded, EcefPositionVelocity, EscStatus, Fix2,
    MagneticFieldStrength2, NodeStatus, RawCommand, TransferReassembler, crc16_ccitt, encode_frames, raw_to_rps,
    rps_to_raw, transfer_crc,
)
from testing.floats import wire_floats

try:
    import dronecan
    from dronecan.transport import Frame, Transfer
except ImportError:   # test-only dependency
    dronecan = None
needs_dronecan = pytest.mark.skipif(dronecan is None, reason="dronecan not installed")

DC_NAMES = {"RawCommand": "uavcan.equipment.esc.RawCommand", "EscStatus": "uavcan.equipment.esc.Status",
            "NodeStatus": "uavcan.protocol.NodeStatus", "BatteryInfo": "uavcan.equipment.power.BatteryInfo",
            "Fix2": "uavcan.equipment.gnss.Fix2", "MagneticFieldStrength2": "uavcan.equipment.ahrs.MagneticFieldStrength2",
            "AhrsSolution": "uavcan.equipment.ahrs.Solution"}


# ------------------------------------------------------------------ helpers
def to_dc(msg):
    """Our dataclass -> dronecan message object."""
    if isinstance(msg, RawCommand):
        return dronecan.uavcan.equipment.esc.RawCommand(cmd=list(msg.cmd))
    if isinstance(msg, EscStatus):
        return dronecan.uavcan.equipment.esc.Status(
            error_count=msg.error_count, voltage=msg.voltage_v, current=msg.current_a,
            temperature=msg.temperature_k, rpm=msg.rpm, power_rating_pct=msg.power_rating_pct,
            esc_index=msg.esc_index)
    if isinstance(msg, BatteryInfo):
        return dronecan.uavcan.equipment.power.BatteryInfo(
            temperature=msg.temperature_k, voltage=msg.voltage_v, current=msg.current_a,
            average_power_10sec=msg.average_power_10s_w, remaining_capacity_wh=msg.remaining_capacity_wh,
            full_charge_capacity_wh=msg.full_charge_capacity_wh, hours_to_full_charge=msg.hours_to_full_charge_h,
            status_flags=msg.status_flags, state_of_health_pct=msg.state_of_health_pct,
            state_of_charge_pct=msg.state_of_charge_pct, state_of_charge_pct_stdev=msg.state_of_charge_pct_stdev,
            battery_id=msg.battery_id, model_instance_id=msg.model_instance_id, model_name=list(msg.model_name))
    if isinstance(msg, Fix2):
        p = dronecan.uavcan.equipment.gnss.Fix2(
            gnss_time_standard=msg.gnss_time_standard, num_leap_seconds=msg.num_leap_seconds,
            longitude_deg_1e8=msg.longitude_deg_1e8, latitude_deg_1e8=msg.latitude_deg_1e8,
            height_ellipsoid_mm=msg.height_ellipsoid_mm, height_msl_mm=msg.height_msl_mm,
            ned_velocity=list(msg.ned_velocity_mps), sats_used=msg.sats_used, status=msg.status, mode=msg.mode,
            sub_mode=msg.sub_mode, covariance=list(msg.covariance), pdop=msg.pdop)
        p.timestamp.usec, p.gnss_timestamp.usec = msg.timestamp_us, msg.gnss_timestamp_us
        if msg.ecef is not None:
            p.ecef_position_velocity.append(dronecan.uavcan.equipment.gnss.ECEFPositionVelocity(
                velocity_xyz=list(msg.ecef.velocity_xyz_mps), position_xyz_mm=list(msg.ecef.position_xyz_mm),
                covariance=list(msg.ecef.covariance)))
        return p
    if isinstance(msg, MagneticFieldStrength2):
        return dronecan.uavcan.equipment.ahrs.MagneticFieldStrength2(
            sensor_id=msg.sensor_id, magnetic_field_ga=list(msg.magnetic_field_ga),
            magnetic_field_covariance=list(msg.covariance))
    if isinstance(msg, AhrsSolution):
        p = dronecan.uavcan.equipment.ahrs.Solution(
            orientation_xyzw=list(msg.orientation_xyzw), orientation_covariance=list(msg.orientation_covariance),
            angular_velocity=list(msg.angular_velocity_radps),
            angular_velocity_covariance=list(msg.angular_velocity_covariance),
            linear_acceleration=list(msg.linear_acceleration_mps2),
            linear_acceleration_covariance=list(msg.linear_acceleration_covariance))
        p.timestamp.usec = msg.timestamp_us
        return p
    return dronecan.uavcan.protocol.NodeStatus(
        uptime_sec=msg.uptime_s, health=msg.health, mode=msg.mode, sub_mode=msg.sub_mode,
        vendor_specific_status_code=msg.vendor_status)


def from_dc(p):
    """dronecan message object -> our dataclass."""
    name = dronecan.get_dronecan_data_type(p).full_name
    if name.endswith("RawCommand"):
        return RawCommand(tuple(p.cmd))
    if name.endswith("esc.Status"):
        return EscStatus(p.error_count, p.voltage, p.current, p.temperature, p.rpm, p.power_rating_pct, p.esc_index)
    if name.endswith("BatteryInfo"):
        return BatteryInfo(p.temperature, p.voltage, p.current, p.average_power_10sec, p.remaining_capacity_wh,
                           p.full_charge_capacity_wh, p.hours_to_full_charge, p.status_flags, p.state_of_health_pct,
                           p.state_of_charge_pct, p.state_of_charge_pct_stdev, p.battery_id, p.model_instance_id,
                           bytes(p.model_name))
    if name.endswith("Fix2"):
        ecef = [EcefPositionVelocity(tuple(e.velocity_xyz), tuple(e.position_xyz_mm), tuple(e.covariance))
                for e in p.ecef_position_velocity]
        return Fix2(p.latitude_deg_1e8, p.longitude_deg_1e8, p.status, p.mode, p.sub_mode, p.sats_used,
                    p.height_ellipsoid_mm, p.height_msl_mm, tuple(p.ned_velocity), tuple(p.covariance), p.pdop,
                    p.timestamp.usec, p.gnss_timestamp.usec, p.gnss_time_standard, p.num_leap_seconds,
                    ecef[0] if ecef else None)
    if name.endswith("MagneticFieldStrength2"):
        return MagneticFieldStrength2(tuple(p.magnetic_field_ga), p.sensor_id, tuple(p.magnetic_field_covariance))
    if name.endswith("ahrs.Solution"):
        return AhrsSolution(tuple(p.orientation_xyzw), tuple(p.angular_velocity), tuple(p.linear_acceleration),
                            tuple(p.orientation_covariance), tuple(p.angular_velocity_covariance),
                            tuple(p.linear_acceleration_covariance), p.timestamp.usec)
    return NodeStatus(p.uptime_sec, p.health, p.mode, p.sub_mode, p.vendor_specific_status_code)


def dc_decode(frames) -> Transfer:
    t = Transfer()
    t.from_frames([Frame(can_id, data) for can_id, data in frames])
    return t


def dc_encode(msg, node=42, tid=7, prio=16) -> list[tuple[int, bytes]]:
    t = Transfer(transfer_id=tid, source_node_id=node, payload=to_dc(msg), transfer_priority=prio)
    return [(f.message_id, bytes(f.bytes)) for f in t.to_frames()]


def feed_all(r: TransferReassembler, frames, t0=0.0, dt=1e-3):
    out = [r.feed(can_id, data, True, t0 + i * dt) for i, (can_id, data) in enumerate(frames)]
    assert all(o is None for o in out[:-1])
    return out[-1]


def _same_value(x, y) -> bool:
    if isinstance(x, tuple) and isinstance(y, tuple):
        return len(x) == len(y) and all(_same_value(a, b) for a, b in zip(x, y))
    if hasattr(x, "__dataclass_fields__") and type(x) is type(y):
        return same(x, y)
    return x == y or (isinstance(x, float) and isinstance(y, float) and math.isnan(x) and math.isnan(y))


def same(a, b) -> bool:
    """Dataclass equality with NaN == NaN (also inside tuples and nested messages)."""
    fa, fb = vars(a), vars(b)
    return fa.keys() == fb.keys() and all(_same_value(x, y) for x, y in zip(fa.values(), fb.values()))


def counts(r: TransferReassembler) -> dict[str, int]:
    return {k: v for k, v in r.counters.items() if v}


f16 = wire_floats(16)                               # every float16, incl. NaN and +-inf
f16_finite = wire_floats(16, allow_infinity=False)      # dronecan saturates inf to 65504
raw_cmds = st.builds(RawCommand, st.lists(st.integers(-8192, 8191), max_size=20).map(tuple))
node_statuses = st.builds(NodeStatus, st.integers(0, 2**32 - 1), st.integers(0, 3), st.integers(0, 7),
                          st.integers(0, 7), st.integers(0, 0xFFFF))


def esc_statuses(floats):
    return st.builds(EscStatus, st.integers(0, 2**32 - 1), floats, floats, floats,
                     st.integers(-(2**17), 2**17 - 1), st.integers(0, 127), st.integers(0, 31))


def battery_infos(floats):
    return st.builds(BatteryInfo, *[floats] * 7, st.integers(0, 2**11 - 1), *[st.integers(0, 127)] * 3,
                     st.integers(0, 255), st.integers(0, 2**32 - 1), st.binary(max_size=31))


f32 = wire_floats(32, allow_infinity=False)   # dronecan saturates float32 inf too
uint56 = st.integers(0, 2**56 - 1)


def f16_list(floats, max_size):
    return st.lists(floats, max_size=max_size).map(tuple)


def fix2s(floats):
    ecef = st.builds(EcefPositionVelocity, st.tuples(f32, f32, f32),
                     st.tuples(*[st.integers(-(2**35), 2**35 - 1)] * 3), f16_list(floats, 36))
    return st.builds(Fix2, st.integers(-(2**36), 2**36 - 1), st.integers(-(2**36), 2**36 - 1), st.integers(0, 3),
                     st.integers(0, 15), st.integers(0, 63), st.integers(0, 63), st.integers(-(2**26), 2**26 - 1),
                     st.integers(-(2**26), 2**26 - 1), st.tuples(f32, f32, f32), f16_list(floats, 36), floats,
                     uint56, uint56, st.integers(0, 7), st.integers(0, 255), st.none() | ecef)


def mags(floats):
    return st.builds(MagneticFieldStrength2, st.tuples(floats, floats, floats), st.integers(0, 255),
                     f16_list(floats, 9))


def solutions(floats):
    return st.builds(AhrsSolution, st.tuples(*[floats] * 4), st.tuples(*[floats] * 3), st.tuples(*[floats] * 3),
                     f16_list(floats, 9), f16_list(floats, 9), f16_list(floats, 9), uint56)


def messages(floats=f16):
    return st.one_of(raw_cmds, esc_statuses(floats), node_statuses, battery_infos(floats), fix2s(floats),
                     mags(floats), solutions(floats))


ESC_EXAMPLES = [
    EscStatus(0, 0.0, 0.0, 0.0, 0, 0, 0),
    EscStatus(7, 12.5, -3.25, 300.0, -12345, 50, 3),
    EscStatus(2**32 - 1, 65504.0, -65504.0, 6.103515625e-05, 2**17 - 1, 127, 31),
    EscStatus(123456, 16.796875, 0.0009765625, 333.25, -(2**17), 100, 1),
    EscStatus(1, float("nan"), float("nan"), float("nan"), 0, 0, 5),   # "unknown" per the DSDL
]
RAW_EXAMPLES = [(0,), (8191,), (-8192,), (1, -1), (8191, -8192, 0), (100, -100, 4000, -4000),
                (1, 2, 3, 4, 5), (-1, -2, -3, -4, -5, -6), (8191,) * 7, (-8192, 8191) * 4]
NODE_EXAMPLES = [NodeStatus(0, 0, 0, 0, 0), NodeStatus(1234, 1, 2, 3, 0xBEEF), NodeStatus(2**32 - 1, 3, 7, 7, 0xFFFF)]
BATTERY_EXAMPLES = [
    BatteryInfo(0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0, 0, 0, 0),                        # no model name: 23 B
    BatteryInfo(298.25, 12.5, -3.25, 40.0, 20.5, 55.0, 1.5, 0x7FF, 127, 100, 127, 255, 2**32 - 1, b"x" * 31),
    BatteryInfo(310.0, 11.125, 8.0, 88.75, 5.0, 50.0, 0.0, 1, 90, 10, 2, 1, 42, b"Zubax Smart Battery LiPo"),
    BatteryInfo(float("nan"), 16.75, float("nan"), float("nan"), 1.0, 2.0, 0.0, 0, 127, 50, 5),  # NaN: unknown
]
def h16(*xs):
    """The float16 nearest each x: examples must be exactly representable to compare equal."""
    return tuple(struct.unpack("<e", struct.pack("<e", x))[0] for x in xs)


def h32(*xs):
    return tuple(struct.unpack("<f", struct.pack("<f", x))[0] for x in xs)


# Trondheim's tank at 1e-8 degrees; RTK fixed with a diagonal covariance, as AP_Periph sends it.
FIX2_EXAMPLES = [
    Fix2(latitude_deg_1e8=6_343_890_000, longitude_deg_1e8=1_039_900_000),                 # no covariance: 50 B
    Fix2(latitude_deg_1e8=6_343_890_123, longitude_deg_1e8=1_039_912_345, status=3, mode=2, sub_mode=1, sats_used=24,
         height_ellipsoid_mm=41_250, height_msl_mm=1_250, ned_velocity_mps=(0.5, -0.25, 0.0),
         covariance=h16(1.0e-4, 1.0e-4, 4.0e-4, 0.0025, 0.0025, 0.01), pdop=1.25, timestamp_us=123_456,
         gnss_timestamp_us=1_700_000_000_000_000, gnss_time_standard=2, num_leap_seconds=18),
    Fix2(latitude_deg_1e8=-(90 * 10**8), longitude_deg_1e8=-(180 * 10**8), status=0, mode=15, sub_mode=63,
         sats_used=63, height_ellipsoid_mm=-(2**26), height_msl_mm=2**26 - 1, ned_velocity_mps=h32(-1e30, 3.5, 1e-30),
         covariance=tuple(float(i) for i in range(36)), pdop=65504.0, timestamp_us=2**56 - 1,
         gnss_timestamp_us=2**56 - 1, gnss_time_standard=7, num_leap_seconds=255),
    Fix2(latitude_deg_1e8=2**36 - 1, longitude_deg_1e8=-(2**36), covariance=(2.0,), pdop=0.0,
         ecef=EcefPositionVelocity((1.5, -2.25, 0.125), (2**35 - 1, -(2**35), 2_801_234_567), (0.5,) * 21)),
    Fix2(latitude_deg_1e8=1, longitude_deg_1e8=-1, pdop=float("nan"), covariance=(float("nan"),) * 6,
         ecef=EcefPositionVelocity()),                                                     # NaN: unknown
]
MAG_EXAMPLES = [
    MagneticFieldStrength2((0.0, 0.0, 0.0)),                                               # 7 B: one frame
    MagneticFieldStrength2(h16(0.135, -0.0234, 0.498), sensor_id=3, covariance=h16(1e-4)),
    MagneticFieldStrength2((-16.0, 65504.0, -6.103515625e-05), sensor_id=255, covariance=(0.5,) * 9),
    MagneticFieldStrength2((float("nan"), 0.25, 0.5), covariance=(0.125, 0.25, 0.5)),
]
SOLUTION_EXAMPLES = [
    AhrsSolution((0.0, 0.0, 0.0, 1.0)),
    AhrsSolution((0.0, 0.0, 0.70703125, 0.70703125), (0.0, 0.0, 0.125), (0.0, 0.0, -9.8125), h16(0.001),
                 h16(0.0001, 0.0001, 0.0001), (0.25,) * 9, timestamp_us=2**56 - 1),
    AhrsSolution((0.5, -0.5, 0.5, -0.5), (1.0, -2.0, 3.0), (4.0, -5.0, 6.0), (0.5,) * 9, (0.5,) * 6, ()),
]
SENSOR_EXAMPLES = FIX2_EXAMPLES + MAG_EXAMPLES + SOLUTION_EXAMPLES
ALL_EXAMPLES = ([RawCommand(c) for c in RAW_EXAMPLES] + ESC_EXAMPLES + NODE_EXAMPLES + BATTERY_EXAMPLES
                + SENSOR_EXAMPLES)


def has_nan(msg) -> bool:
    def nan_in(v) -> bool:
        if isinstance(v, tuple):
            return any(nan_in(x) for x in v)
        if hasattr(v, "__dataclass_fields__"):
            return has_nan(v)
        return isinstance(v, float) and math.isnan(v)
    return any(nan_in(v) for v in vars(msg).values())


# ------------------------------------------------------------------ constants and primitives
def test_crc16_ccitt_false_check_value():
    assert crc16_ccitt(b"123456789") == 0x29B1


def test_crc16_matches_a_bitwise_reference_and_chains():
    def bitwise(data: bytes, crc: int = 0xFFFF) -> int:  # the CRC's definition, bit by bit
        for byte in data:
            crc ^= byte << 8
            for _ in range(8):
                crc = (((crc << 1) ^ 0x1021) if crc & 0x8000 else crc << 1) & 0xFFFF
        return crc

    for n in (0, 1, 7, 8, 63, 300):
        data = bytes((37 * i + 11) % 256 for i in range(n))
        assert crc16_ccitt(data) == bitwise(data)
        assert crc16_ccitt(data[n // 2:], crc16_ccitt(data[:n // 2])) == bitwise(data)


@needs_dronecan
@pytest.mark.parametrize("name", list(DC_NAMES))
def test_ids_and_signatures_match_dsdl(name):
    t = dronecan.TYPENAMES[DC_NAMES[name]]
    assert DATA_TYPE_IDS[name] == t.default_dtid
    assert DATA_TYPE_SIGNATURES[name] == t.get_data_type_signature()


def test_production_code_does_not_import_dronecan():
    code = "import sys, drivers.dronecan_codec; assert 'dronecan' not in sys.modules"
    subprocess.run([sys.executable, "-c", code], check=True, cwd=Path(__file__).resolve().parents[1])


def test_four_thruster_command_fits_one_frame():
    frames = encode_frames(RawCommand((8191, -8192, 1234, -1)), source_node_id=10, transfer_id=3)
    assert len(frames) == 1
    can_id, data = frames[0]
    assert len(data) == 8 and data[-1] == 0xC0 | 3      # 4 x 14 bits = 7 bytes + tail (SOT|EOT)
    assert can_id == (16 << 24) | (1030 << 8) | 10


def test_sensor_frame_counts_and_payload_sizes():
    # Fix2: 50 B before the covariance, 2 B a value; a 6-value diagonal: 62 B + 2 B CRC = 10 frames.
    assert len(encode_frames(FIX2_EXAMPLES[0], 1, 0)) == 8          # 50 B + 2 B CRC
    assert len(encode_frames(FIX2_EXAMPLES[1], 1, 0)) == 10
    assert len(encode_frames(FIX2_EXAMPLES[3], 1, 0)) == 18         # 52 + 27 + 42 B (the ECEF element) + CRC
    assert len(encode_frames(MAG_EXAMPLES[0], 1, 0)) == 1           # 7 B: a compass in one frame
    assert len(encode_frames(MAG_EXAMPLES[2], 1, 0)) == 4           # 25 B + 2 B CRC
    assert len(encode_frames(SOLUTION_EXAMPLES[0], 1, 0)) == 5      # 29 B + 2 B CRC


def test_frame_counts():
    assert len(encode_frames(RawCommand((0,) * 20), 1, 0)) == 6      # 35 B + 2 B CRC
    assert len(encode_frames(ESC_EXAMPLES[1], 1, 0)) == 3           # 14 B + 2 B CRC
    assert len(encode_frames(NODE_EXAMPLES[0], 1, 0)) == 1          # 7 B
    assert len(encode_frames(BATTERY_EXAMPLES[0], 1, 0)) == 4       # 23 B + 2 B CRC
    assert len(encode_frames(BATTERY_EXAMPLES[1], 1, 0)) == 8       # 54 B + 2 B CRC


# ------------------------------------------------------------------ cross-checks with dronecan
@needs_dronecan
@pytest.mark.parametrize("msg", ALL_EXAMPLES, ids=repr)
def test_our_frames_decode_in_dronecan(msg):
    frames = encode_frames(msg, source_node_id=42, transfer_id=7, priority=20)
    t = dc_decode(frames)
    assert (t.source_node_id, t.transfer_id, t.transfer_priority) == (42, 7, 20)
    assert same(from_dc(t.payload), msg)
    if not has_nan(msg):                                                # NaN bit patterns differ
        assert frames == dc_encode(msg, node=42, tid=7, prio=20)         # byte-identical


@needs_dronecan
@pytest.mark.parametrize("msg", ALL_EXAMPLES, ids=repr)
def test_dronecan_frames_decode_in_ours(msg):
    r = TransferReassembler()
    d = feed_all(r, dc_encode(msg, node=99, tid=31, prio=0), t0=5.0)
    assert (d.source_node_id, d.transfer_id, d.priority, d.timestamp_s) == (99, 31, 0, 5.0)
    assert same(d.message, msg)
    assert counts(r) == {"decoded": 1}


@needs_dronecan
@settings(max_examples=150, deadline=None)
@given(messages(f16_finite), st.integers(1, 127), st.integers(0, 31), st.integers(0, 31))
def test_property_cross_round_trips(msg, node, tid, prio):
    ours = encode_frames(msg, node, tid, prio)
    assert same(from_dc(dc_decode(ours).payload), msg)
    d = feed_all(TransferReassembler(), dc_encode(msg, node, tid, prio))
    assert same(d.message, msg) and (d.source_node_id, d.transfer_id, d.priority) == (node, tid, prio)


@given(messages(), st.integers(1, 127), st.integers(0, 31), st.integers(0, 31))
def test_property_own_round_trip(msg, node, tid, prio):
    frames = encode_frames(msg, node, tid, prio)
    assert all(0 <= i < 1 << 29 and 1 <= len(d) <= 8 for i, d in frames)
    d = feed_all(TransferReassembler(), frames)
    assert isinstance(d, Decoded) and same(d.message, msg)


@needs_dronecan
@settings(max_examples=300, deadline=None)
@given(st.floats(-65504, 65504))
def test_float16_within_one_ulp_of_dronecan(x):
    """struct 'e' rounds ties to even; dronecan (libuavcan's algorithm) goes via float32 and
    rounds ties away from zero, so arbitrary values may differ by one float16 ulp."""
    msg = EscStatus(0, x, 0.0, 0.0, 0, 0, 0)
    ours = feed_all(TransferReassembler(), encode_frames(msg, 1, 0)).message.voltage_v
    theirs = from_dc(dc_decode(dc_encode(msg)).payload).voltage_v
    ulp = 2.0 ** max(math.frexp(max(abs(x), 2.0**-14))[1] - 11, -24)
    assert abs(ours - theirs) <= ulp and abs(ours - x) <= ulp / 2


@needs_dronecan
def test_float16_tie_example():
    tie = 1.0 + 2.0**-11                                  # halfway between 1.0 and 1.0 + 2**-10
    assert struct.unpack("<e", struct.pack("<e", tie))[0] == 1.0
    assert from_dc(dc_decode(dc_encode(EscStatus(0, tie, 0.0, 0.0, 0, 0, 0))).payload).voltage_v == 1.0 + 2.0**-10


# ------------------------------------------------------------------ input validation
@pytest.mark.parametrize("msg, kw, match", [
    (RawCommand((0,)), dict(source_node_id=0), "source_node_id"),
    (RawCommand((0,)), dict(source_node_id=128), "source_node_id"),
    (RawCommand((0,)), dict(transfer_id=32), "transfer_id"),
    (RawCommand((0,)), dict(transfer_id=-1), "transfer_id"),
    (RawCommand((0,)), dict(priority=32), "priority"),
    (RawCommand((8192,)), {}, r"cmd\[0\]"),
    (RawCommand((0, -8193)), {}, r"cmd\[1\]"),
    (RawCommand((1.5,)), {}, "integer"),
    (RawCommand((0,) * 21), {}, "at most 20"),
    (EscStatus(0, 1e5, 0.0, 0.0, 0, 0, 0), {}, "voltage_v"),
    (EscStatus(0, 0.0, 0.0, 0.0, 2**17, 0, 0), {}, "rpm"),
    (EscStatus(-1, 0.0, 0.0, 0.0, 0, 0, 0), {}, "error_count"),
    (EscStatus(0, 0.0, 0.0, 0.0, 0, 128, 0), {}, "power_rating_pct"),
    (EscStatus(0, 0.0, 0.0, 0.0, 0, 0, 32), {}, "esc_index"),
    (NodeStatus(0, 4, 0, 0, 0), {}, "health"),
    (NodeStatus(0, 0, 8, 0, 0), {}, "mode"),
    (BatteryInfo(0.0, 1e5, 0.0, 0.0, 0.0, 0.0, 0.0, 0, 0, 0, 0), {}, "voltage_v"),
    (BatteryInfo(0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 2**11, 0, 0, 0), {}, "status_flags"),
    (BatteryInfo(0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0, 128, 0, 0), {}, "state_of_health_pct"),
    (BatteryInfo(0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0, 0, 0, 0, model_name=b"x" * 32), {}, "model_name"),
    (NodeStatus(0, 0, 0, 0, 0x10000), {}, "vendor_status"),
])
def test_encode_validates(msg, kw, match):
    args = dict(source_node_id=1, transfer_id=0) | kw
    with pytest.raises(ValueError, match=match):
        encode_frames(msg, **args)


def test_encode_rejects_other_types():
    with pytest.raises(TypeError):
        encode_frames("hello", 1, 0)


def test_numpy_ints_and_lists_are_accepted():
    np = pytest.importorskip("numpy")
    assert encode_frames(RawCommand(list(np.array([1, -2]))), np.int64(5), np.int8(1)) == \
        encode_frames(RawCommand((1, -2)), 5, 1)


# ------------------------------------------------------------------ bad frames are counted, not raised
ESC = encode_frames(ESC_EXAMPLES[1], 42, 5)            # 3 frames
NODE = encode_frames(NODE_EXAMPLES[1], 42, 5)[0]


def with_tail(frame, tail):
    return frame[0], frame[1][:-1] + bytes([tail])


def test_truncated_multi_frame_then_next_transfer():
    r = TransferReassembler()
    assert feed_all(r, ESC[:2]) is None
    nxt = encode_frames(ESC_EXAMPLES[2], 42, 6)
    assert same(feed_all(r, nxt, t0=0.01).message, ESC_EXAMPLES[2])
    assert counts(r) == {"incomplete": 1, "decoded": 1}


def test_truncated_last_frame_is_bad_length():
    r = TransferReassembler()
    assert feed_all(r, ESC[:2] + [(ESC[2][0], ESC[2][1][1:])]) is None
    assert counts(r) == {"bad_length": 1}


def test_duplicated_frame_is_bad_toggle_but_transfer_survives():
    r = TransferReassembler()
    assert r.feed(*ESC[0], True, 0.0) is None
    assert r.feed(*ESC[1], True, 0.001) is None
    assert r.feed(*ESC[1], True, 0.002) is None          # duplicate: same toggle again
    assert same(r.feed(*ESC[2], True, 0.003).message, ESC_EXAMPLES[1])
    assert counts(r) == {"bad_toggle": 1, "decoded": 1}


def test_wrong_toggle_on_single_frame():
    r = TransferReassembler()
    assert r.feed(*with_tail(NODE, NODE[1][-1] | 0x20), True, 0.0) is None
    assert counts(r) == {"bad_toggle": 1}


@pytest.mark.parametrize("frame, byte", [(0, 0), (0, 1), (0, 4), (2, 0)])
def test_corrupted_crc_or_payload_is_bad_crc(frame, byte):
    frames = list(ESC)
    data = bytearray(frames[frame][1])
    data[byte] ^= 0x01
    frames[frame] = (frames[frame][0], bytes(data))
    r = TransferReassembler()
    assert feed_all(r, frames) is None
    assert counts(r) == {"bad_crc": 1}


@pytest.mark.parametrize("can_id, data, extended, key", [
    ((16 << 24) | (1031 << 8) | 42, NODE[1], True, "unknown_type"),     # RPMCommand: not ours
    (0x123, NODE[1], False, "not_extended"),
    (NODE[0], NODE[1], False, "not_extended"),                          # right id, 11-bit flag
    (1 << 29, NODE[1], True, "not_extended"),
    ((16 << 24) | (1 << 16) | (1 << 15) | (10 << 8) | 0x80 | 42, NODE[1], True, "service_frame"),
    ((16 << 24) | (0x1234 << 10) | (341 & 3) << 8, NODE[1], True, "anonymous"),
    (NODE[0], b"", True, "bad_length"),
    (NODE[0], NODE[1] + b"\x00", True, "bad_length"),                  # 9 bytes
    (NODE[0], NODE[1][:4] + NODE[1][-1:], True, "bad_length"),         # NodeStatus, 4 B payload
    (ESC[0][0], ESC[0][1][:7] + b"\xc5", True, "bad_length"),           # EscStatus in one frame
    (ESC[0][0] & ~(0xFFFF << 8) | 1030 << 8, b"\x00\x00\x00\xc5", True, "bad_length"),  # 3 B RawCommand
    (ESC[0][0], ESC[0][1][:5] + ESC[0][1][-1:], True, "bad_length"),    # short non-final frame
    (ESC[1][0], ESC[1][1], True, "bad_tail"),                          # continuation, no start
    (NODE[0], None, True, "bad_length"),
    ("x", NODE[1], True, "not_extended"),
])
def test_single_bad_frame_counters(can_id, data, extended, key):
    r = TransferReassembler()
    assert r.feed(can_id, data, extended, 0.0) is None
    assert counts(r) == {key: 1}
    assert set(TransferReassembler.COUNTER_KEYS) <= r.counters.keys()


def test_battery_info_shorter_than_its_fixed_part_is_bad_length():
    payload = b"\x00" * 22                                  # one byte short of the model name's start
    stream = transfer_crc("BatteryInfo", payload).to_bytes(2, "little") + payload
    can_id = (16 << 24) | (1092 << 8) | 30
    chunks = [stream[i:i + 7] for i in range(0, len(stream), 7)]
    frames = [(can_id, c + bytes([(0x80 if i == 0 else 0) | (0x40 if i == len(chunks) - 1 else 0) | (0x20 if i % 2 else 0)]))
              for i, c in enumerate(chunks)]
    r = TransferReassembler()
    assert feed_all(r, frames) is None
    assert counts(r) == {"bad_length": 1}


def test_transfer_id_mismatch_is_bad_tail():
    r = TransferReassembler()
    r.feed(*ESC[0], True, 0.0)
    assert r.feed(*with_tail(ESC[1], (ESC[1][1][-1] & ~0x1F) | 9), True, 0.001) is None
    assert counts(r) == {"bad_tail": 1}


def test_timeout_of_incomplete_transfer():
    r = TransferReassembler()
    r.feed(*ESC[0], True, 0.0)
    r.feed(*ESC[1], True, 0.1)
    assert r.feed(*ESC[2], True, 0.61) is None            # > 0.5 s after the start
    assert counts(r) == {"incomplete": 1, "bad_tail": 1}
    assert same(feed_all(r, ESC, t0=1.0, dt=0.2).message, ESC_EXAMPLES[1])   # 0.4 s is fine


def test_interleaved_transfers_from_two_escs():
    a, b = encode_frames(ESC_EXAMPLES[1], 11, 0), encode_frames(ESC_EXAMPLES[2], 12, 0)
    r = TransferReassembler()
    out = [r.feed(*f, True, 0.0) for pair in zip(a, b) for f in pair]
    assert [(d.source_node_id, d.message) for d in out if d] == [(11, ESC_EXAMPLES[1]), (12, ESC_EXAMPLES[2])]


def test_feed_python_can_message():
    can = pytest.importorskip("can")
    m = can.Message(arbitration_id=NODE[0], data=NODE[1], is_extended_id=True, timestamp=3.5)
    d = TransferReassembler().feed(m.arbitration_id, m.data, m.is_extended_id, m.timestamp)
    assert d.message == NODE_EXAMPLES[1] and d.timestamp_s == 3.5


frames_st = st.tuples(st.integers(-1, 2**32), st.binary(max_size=12), st.booleans())


@settings(max_examples=300)
@given(st.lists(frames_st, max_size=40), st.lists(st.sampled_from(ESC + [NODE]), max_size=10))
def test_never_raises_on_random_frames(junk, valid):
    r = TransferReassembler()
    ids = [0, (16 << 24) | (1034 << 8) | 42, (16 << 24) | (1030 << 8) | 42]
    for i, (can_id, data, ext) in enumerate(junk + [(c, d, True) for c, d in valid]):
        can_id = ids[can_id % 3] if can_id % 5 == 0 else can_id   # often hit our type ids
        out = r.feed(can_id, data, ext, i * 0.05)
        assert out is None or isinstance(out, Decoded)
    assert all(v >= 0 for v in r.counters.values())


# ------------------------------------------------------------------ rps <-> raw
def test_rps_raw_map():
    assert rps_to_raw(20.0, 20.0) == 8191 and rps_to_raw(-20.0, 20.0) == -8191
    assert rps_to_raw(100.0, 20.0) == 8191 and rps_to_raw(-float("inf"), 20.0) == -8191
    assert rps_to_raw(float("nan"), 20.0) == 0 and rps_to_raw(0.0, 20.0) == 0
    assert rps_to_raw(10.0, 20.0) == 4096                     # 4095.5 rounds to even
    assert raw_to_rps(8191, 20.0) == 20.0 and raw_to_rps(-8192, 20.0) == -20.0
    with pytest.raises(ValueError):
        rps_to_raw(1.0, 0.0)
    with pytest.raises(ValueError):
        raw_to_rps(1, float("nan"))


@given(st.floats(-30.0, 30.0), st.floats(1.0, 100.0))
def test_rps_raw_round_trip(n, full):
    raw = rps_to_raw(n, full)
    assert -8191 <= raw <= 8191
    assert abs(raw_to_rps(raw, full) - max(-full, min(full, n))) <= full / 8191 / 2 + 1e-12


# ------------------------------------------------------------------ the sensor types' bad transfers
FIX2 = FIX2_EXAMPLES[1]


def frames_of(name: str, payload: bytes, node: int = 40, tid: int = 0, signature_of: str | None = None):
    """A transfer built by hand: any payload, its CRC seeded with the signature of `signature_of`."""
    can_id = (16 << 24) | (DATA_TYPE_IDS[name] << 8) | node
    if len(payload) <= 7:
        return [(can_id, payload + bytes([0xC0 | tid]))]
    stream = transfer_crc(signature_of or name, payload).to_bytes(2, "little") + payload
    chunks = [stream[i:i + 7] for i in range(0, len(stream), 7)]
    return [(can_id, c + bytes([(0x80 if i == 0 else 0) | (0x40 if i == len(chunks) - 1 else 0)
                                | (0x20 if i % 2 else 0) | tid])) for i, c in enumerate(chunks)]


def fix2_payload(msg=FIX2) -> bytes:
    frames = encode_frames(msg, 40, 0)
    return b"".join(data[:-1] for _, data in frames)[2:]      # the stream less its CRC


def test_the_transfer_crc_is_seeded_with_each_sensor_types_own_signature():
    payload = fix2_payload()
    assert same(feed_all(TransferReassembler(), frames_of("Fix2", payload)).message, FIX2)
    for other in ("EscStatus", "MagneticFieldStrength2", "AhrsSolution"):
        r = TransferReassembler()
        assert feed_all(r, frames_of("Fix2", payload, signature_of=other)) is None
        assert counts(r) == {"bad_crc": 1}, other


@pytest.mark.parametrize("cut", [1, 2, 13])
def test_a_fix2_shorter_than_its_fields_is_bad_length(cut):
    r = TransferReassembler()
    assert feed_all(r, frames_of("Fix2", fix2_payload()[:-cut])) is None
    assert counts(r) == {"bad_length": 1}


def test_a_fix2_with_a_byte_beyond_its_fields_is_bad_length():
    r = TransferReassembler()                    # one byte is neither padding nor an ECEF element
    assert feed_all(r, frames_of("Fix2", fix2_payload() + b"\x00")) is None
    assert counts(r) == {"bad_length": 1}


def test_a_covariance_longer_than_its_maximum_is_bad_length():
    payload = bytearray(fix2_payload(Fix2(latitude_deg_1e8=1, longitude_deg_1e8=1)))
    # The 6-bit length of the covariance is the low bits of byte 47: 37 > 36, and the bytes it claims.
    payload[47] = (payload[47] & 0xC0) | 37
    r = TransferReassembler()
    assert feed_all(r, frames_of("Fix2", bytes(payload[:48]) + b"\x00" * (2 * 37 + 2))) is None
    assert counts(r) == {"bad_length": 1}


def test_a_fix2_cut_short_on_the_bus_is_incomplete_and_the_next_one_decodes():
    frames = encode_frames(FIX2, 40, 3)
    r = TransferReassembler()
    assert all(r.feed(*f, True, 0.0) is None for f in frames[:6])        # 6 of its 10 frames
    later = encode_frames(FIX2_EXAMPLES[0], 40, 4)
    assert same(feed_all(r, later, t0=0.1).message, FIX2_EXAMPLES[0])
    assert counts(r) == {"incomplete": 1, "decoded": 1}
    assert all(r.feed(*f, True, 1.0) is None for f in frames[:9])        # then silence: the timeout drops it
    assert r.feed(*NODE, True, 2.0) is not None and counts(r)["incomplete"] == 2


@pytest.mark.parametrize("name, n", [("MagneticFieldStrength2", 6), ("AhrsSolution", 28)])
def test_short_compass_and_ahrs_payloads_are_bad_length(name, n):
    r = TransferReassembler()
    assert feed_all(r, frames_of(name, bytes(n))) is None
    assert counts(r) == {"bad_length": 1}


def test_a_compass_reading_with_an_odd_byte_after_its_covariance_is_bad_length():
    payload = b"".join(d[:-1] for _, d in encode_frames(MAG_EXAMPLES[1], 41, 0))  # 9 B, one frame's worth + CRC
    body = payload[2:] + b"\x01"                                                      # a half float16
    r = TransferReassembler()
    assert feed_all(r, frames_of("MagneticFieldStrength2", body)) is None
    assert counts(r) == {"bad_length": 1}


@settings(max_examples=300, deadline=None)
@given(st.sampled_from(["Fix2", "MagneticFieldStrength2", "AhrsSolution"]), st.binary(min_size=1, max_size=230))
def test_any_payload_with_a_good_crc_decodes_or_is_bad_length_never_raises(name, payload):
    """A module's arbitrary bytes behind a valid CRC: the variable-length decoders stop at the end."""
    r = TransferReassembler()
    out = None
    for i, frame in enumerate(frames_of(name, payload)):
        out = r.feed(*frame, True, i * 1e-3)
    bad = {k for k in counts(r) if k != "decoded"}
    assert (out is not None and not bad) or (out is None and "bad_length" in bad and bad <= {"bad_length", "bad_tail"})
    if out is not None:   # what decoded (reserved bits aside) encodes to a message that decodes the same
        assert type(out.message).__name__ == name
        again = feed_all(TransferReassembler(), encode_frames(out.message, 40, 0)).message
        assert same(again, out.message)


# The two messages of every tick have a packing of their own (_esc_status_payload, _raw_command_from
# and _esc_status_from); the general bit writer and reader are what dronecan is checked against.
def _general_esc_status(msg):
    w = codec._BitWriter()
    w.put(msg.error_count, 32)
    for field in ("voltage_v", "current_a", "temperature_k"):
        w.put(codec._f16_bits(field, getattr(msg, field)), 16)
    w.put(msg.rpm, 18), w.put(msg.power_rating_pct, 7), w.put(msg.esc_index, 5)
    return w.to_bytes()


@settings(max_examples=300)
@given(st.builds(EscStatus, st.integers(0, 2**32 - 1), st.floats(-65504, 65504), st.floats(allow_nan=True, width=16),
                 st.floats(0, 1000), st.integers(-(2**17), 2**17 - 1), st.integers(0, 127), st.integers(0, 31)),
       st.binary(min_size=14, max_size=14))
def test_esc_status_packing_is_the_general_bit_packing(msg, junk):
    payload = codec._esc_status_payload(msg)
    assert payload == _general_esc_status(msg)
    for data in (payload, junk):
        r = codec._BitReader(data)
        general = EscStatus(r.get(32), r.f16(), r.f16(), r.f16(), r.get(18, signed=True), r.get(7), r.get(5))
        assert repr(codec._esc_status_from(data)) == repr(general)  # repr: NaN == NaN


@settings(max_examples=300)
@given(st.binary(max_size=35))
def test_raw_command_unpacking_is_the_general_bit_reader(data):
    r = codec._BitReader(data)
    assert codec._raw_command_from(data).cmd == tuple(r.get(14, signed=True) for _ in range(len(data) * 8 // 14))
