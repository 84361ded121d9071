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

from drivers.dronecan_codec import (
    DATA_TYPE_IDS, DATA_TYPE_SIGNATURES, BatteryInfo, Decoded, EscStatus, NodeStatus, RawCommand,
    TransferReassembler, crc16_ccitt, encode_frames, raw_to_rps, rps_to_raw, transfer_crc,
)

try:
    import dronecan
    from dronecan.transport import Frame, Transfer
except ImportError:   # test-only dependency
    dronecan = None
needs_dronecan = pytest.mark.skipif(dronecan is None, reason="dronecan not installed")

DC_NAMES = {"RawCommand": "uavcan.equipment.esc.RawCommand", "EscStatus": "uavcan.equipment.esc.Status",
            "NodeStatus": "uavcan.protocol.NodeStatus", "BatteryInfo": "uavcan.equipment.power.BatteryInfo"}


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


def same(a, b) -> bool:
    """Dataclass equality with NaN == NaN."""
    fa, fb = vars(a), vars(b)
    return fa.keys() == fb.keys() and all(
        x == y or (isinstance(x, float) and isinstance(y, float) and math.isnan(x) and math.isnan(y))
        for x, y in zip(fa.values(), fb.values()))


def counts(r: TransferReassembler) -> dict[str, int]:
    return {k: v for k, v in r.counters.items() if v}


f16 = st.floats(width=16)                        # exactly representable, incl. NaN and +-inf
f16_finite = st.floats(width=16, allow_infinity=False)   # dronecan saturates inf to 65504
raw_cmds = st.builds(RawCommand, st.lists(st.integers(-8192, 8191), max_size=20).map(tuple))
node_statuses = st.builds(NodeStatus, st.integers(0, 2**32 - 1), st.integers(0, 3), st.integers(0, 7),
                          st.integers(0, 7), st.integers(0, 0xFFFF))


def esc_statuses(floats):
    return st.builds(EscStatus, st.integers(0, 2**32 - 1), floats, floats, floats,
                     st.integers(-(2**17), 2**17 - 1), st.integers(0, 127), st.integers(0, 31))


def battery_infos(floats):
    return st.builds(BatteryInfo, *[floats] * 7, st.integers(0, 2**11 - 1), *[st.integers(0, 127)] * 3,
                     st.integers(0, 255), st.integers(0, 2**32 - 1), st.binary(max_size=31))


def messages(floats=f16):
    return st.one_of(raw_cmds, esc_statuses(floats), node_statuses, battery_infos(floats))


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
ALL_EXAMPLES = [RawCommand(c) for c in RAW_EXAMPLES] + ESC_EXAMPLES + NODE_EXAMPLES + BATTERY_EXAMPLES


def has_nan(msg) -> bool:
    return any(isinstance(v, float) and math.isnan(v) for v in vars(msg).values())


# ------------------------------------------------------------------ constants and primitives
def test_crc16_ccitt_false_check_value():
    assert crc16_ccitt(b"123456789") == 0x29B1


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
