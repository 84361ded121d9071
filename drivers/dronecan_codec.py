"""Pure DroneCAN (UAVCAN v0) codec for the messages our thrusters and battery monitor use.

No bus, no clock: bytes and ints in, frozen dataclasses out.  Written from the UAVCAN v0 spec
and DSDL; the `dronecan` package is used only by the tests, as an independent cross-check.

  message id = priority[28:24] | data type id[23:8] | service[7]=0 | source node[6:0]
               (source node 0 = anonymous: bits 23:10 are a discriminator; bit 7 = service)
  tail byte  = last data byte: start[7] | end[6] | toggle[5] | transfer id[4:0]
Payloads over 7 bytes go 7 bytes per frame, the first frame led by the little-endian transfer
CRC (CRC-16/CCITT-FALSE over the 8-byte little-endian data type signature, then the payload);
the toggle bit alternates from 0.  Fields are packed MSB-first into one bit stream, each as
its low byte first, then the next byte, ..., then its remaining (width % 8) top bits.
"""
from __future__ import annotations

import math
import operator
import struct
from dataclasses import dataclass

# Default data type ids, from the DSDL file names (uavcan/equipment/esc/1030.RawCommand.uavcan,
# uavcan/equipment/esc/1034.Status.uavcan, uavcan/protocol/341.NodeStatus.uavcan,
# uavcan/equipment/power/1092.BatteryInfo.uavcan).
DATA_TYPE_IDS = {"RawCommand": 1030, "EscStatus": 1034, "NodeStatus": 341, "BatteryInfo": 1092}
# Data type signatures: CRC-64-WE of the normalised DSDL definition (UAVCAN v0 spec, "data type
# signature"), as emitted by the DSDL compilers (e.g. libcanard's *_SIGNATURE macros). The tests
# check them against the signature `dronecan` computes from the same DSDL files.
DATA_TYPE_SIGNATURES = {
    "RawCommand": 0x217F5C87D7EC951D,
    "EscStatus": 0xA9AF28AEA2FBB254,
    "NodeStatus": 0x0F0868D0C1A7C6F1,
    "BatteryInfo": 0x249C26548A711966,
}
MAX_CMD_LEN = 20
RAW_FULL_SCALE = 8191          # ESCs map +8191 to full power (int14 range is -8192..8191)
TRANSFER_TIMEOUT_S = 0.5       # half-finished multi-frame transfers are dropped after this
_FLOAT16_MAX = 65504.0


@dataclass(frozen=True)
class RawCommand:
    cmd: tuple[int, ...]

    def __post_init__(self):   # accept lists/arrays but keep the dataclass hashable
        object.__setattr__(self, "cmd", tuple(self.cmd))


@dataclass(frozen=True)
class EscStatus:
    error_count: int
    voltage_v: float
    current_a: float
    temperature_k: float
    rpm: int
    power_rating_pct: int
    esc_index: int


@dataclass(frozen=True)
class NodeStatus:
    uptime_s: int
    health: int
    mode: int
    sub_mode: int
    vendor_status: int


@dataclass(frozen=True)
class BatteryInfo:
    """uavcan.equipment.power.BatteryInfo: one battery, from a battery monitor (0.2-1 Hz)."""

    temperature_k: float
    voltage_v: float
    current_a: float
    average_power_10s_w: float
    remaining_capacity_wh: float
    full_charge_capacity_wh: float
    hours_to_full_charge_h: float
    status_flags: int              # uint11: IN_USE 1, CHARGING 2, CHARGED 4, ... BMS_ERROR 256
    state_of_health_pct: int       # 127: unknown
    state_of_charge_pct: int       # 0..100
    state_of_charge_pct_stdev: int
    battery_id: int = 0
    model_instance_id: int = 0
    model_name: bytes = b""        # up to 31 bytes

    def __post_init__(self):
        object.__setattr__(self, "model_name", bytes(self.model_name))


_BATTERY_FLOATS = ("temperature_k", "voltage_v", "current_a", "average_power_10s_w", "remaining_capacity_wh",
                   "full_charge_capacity_wh", "hours_to_full_charge_h")
MAX_MODEL_NAME = 31


@dataclass(frozen=True)
class Decoded:
    message: RawCommand | EscStatus | NodeStatus | BatteryInfo
    source_node_id: int
    transfer_id: int
    priority: int
    timestamp_s: float         # of the first frame, as libcanard/dronecan do


_NAME_BY_ID = {v: k for k, v in DATA_TYPE_IDS.items()}


def crc16_ccitt(data: bytes, crc: int = 0xFFFF) -> int:
    """CRC-16/CCITT-FALSE (poly 0x1021, init 0xFFFF, no reflection, no final xor)."""
    for byte in data:
        crc ^= byte << 8
        for _ in range(8):
            crc = ((crc << 1) ^ 0x1021) if crc & 0x8000 else crc << 1
            crc &= 0xFFFF
    return crc


def transfer_crc(type_name: str, payload: bytes) -> int:
    return crc16_ccitt(DATA_TYPE_SIGNATURES[type_name].to_bytes(8, "little") + payload)


# ---------------------------------------------------------------- bit-level (de)serialisation
class _BitWriter:
    def __init__(self):
        self.acc, self.n = 0, 0

    def put(self, value: int, width: int) -> None:   # negative values: two's complement
        for shift in range(0, width, 8):               # low byte first, top bits last
            k = min(8, width - shift)
            self.acc = (self.acc << k) | ((value >> shift) & ((1 << k) - 1))
        self.n += width

    def to_bytes(self) -> bytes:
        pad = -self.n % 8
        return (self.acc << pad).to_bytes((self.n + pad) // 8, "big")


class _BitReader:
    def __init__(self, data: bytes):
        self.acc, self.left = int.from_bytes(data, "big"), 8 * len(data)

    def get(self, width: int, signed: bool = False) -> int:
        value = 0
        for shift in range(0, width, 8):
            k = min(8, width - shift)
            self.left -= k
            value |= ((self.acc >> self.left) & ((1 << k) - 1)) << shift
        if signed and value >= 1 << (width - 1):
            value -= 1 << width
        return value

    def f16(self) -> float:
        return struct.unpack("<e", self.get(16).to_bytes(2, "little"))[0]

    def rest(self) -> bytes:           # a tail array of bytes: whatever is left
        return bytes(self.get(8) for _ in range(self.left // 8))


def _int(name: str, value, lo: int, hi: int) -> int:
    try:
        value = operator.index(value)      # ints and numpy ints, but not floats
    except TypeError:
        raise ValueError(f"{name} must be an integer, got {value!r}") from None
    if not lo <= value <= hi:
        raise ValueError(f"{name} must be in {lo}..{hi}, got {value}")
    return value


def _f16_bits(name: str, value) -> int:
    # NaN ("unknown", per the Status DSDL) and +-inf pass; finite overflow is a caller bug.
    # struct 'e' rounds half-to-even from float64; dronecan/libuavcan round float32 ties away
    # from zero, so exact ties can differ by one ulp (decoding is bit-identical).
    value = float(value)
    if math.isfinite(value) and abs(value) > _FLOAT16_MAX:
        raise ValueError(f"{name} = {value} exceeds the float16 range +-{_FLOAT16_MAX}")
    try:
        return int.from_bytes(struct.pack("<e", value), "little")
    except OverflowError:                  # 65504 < |x| < 65520 rounds up past the max
        raise ValueError(f"{name} = {value} exceeds the float16 range") from None


def _serialise(msg) -> tuple[str, bytes]:
    w = _BitWriter()
    name = next((c.__name__ for c in (RawCommand, EscStatus, NodeStatus, BatteryInfo) if isinstance(msg, c)), None)
    if isinstance(msg, RawCommand):
        if len(msg.cmd) > MAX_CMD_LEN:
            raise ValueError(f"RawCommand.cmd has {len(msg.cmd)} values, at most {MAX_CMD_LEN}")
        for i, c in enumerate(msg.cmd):    # tail array optimisation: no length prefix
            w.put(_int(f"cmd[{i}]", c, -8192, 8191), 14)
    elif isinstance(msg, EscStatus):
        w.put(_int("error_count", msg.error_count, 0, 2**32 - 1), 32)
        for field in ("voltage_v", "current_a", "temperature_k"):
            w.put(_f16_bits(field, getattr(msg, field)), 16)
        w.put(_int("rpm", msg.rpm, -(2**17), 2**17 - 1), 18)
        w.put(_int("power_rating_pct", msg.power_rating_pct, 0, 127), 7)
        w.put(_int("esc_index", msg.esc_index, 0, 31), 5)
    elif isinstance(msg, NodeStatus):
        w.put(_int("uptime_s", msg.uptime_s, 0, 2**32 - 1), 32)
        w.put(_int("health", msg.health, 0, 3), 2)
        w.put(_int("mode", msg.mode, 0, 7), 3)
        w.put(_int("sub_mode", msg.sub_mode, 0, 7), 3)
        w.put(_int("vendor_status", msg.vendor_status, 0, 0xFFFF), 16)
    elif isinstance(msg, BatteryInfo):
        for field in _BATTERY_FLOATS:
            w.put(_f16_bits(field, getattr(msg, field)), 16)
        w.put(_int("status_flags", msg.status_flags, 0, 2**11 - 1), 11)
        for field in ("state_of_health_pct", "state_of_charge_pct", "state_of_charge_pct_stdev"):
            w.put(_int(field, getattr(msg, field), 0, 127), 7)
        w.put(_int("battery_id", msg.battery_id, 0, 255), 8)
        w.put(_int("model_instance_id", msg.model_instance_id, 0, 2**32 - 1), 32)
        if len(msg.model_name) > MAX_MODEL_NAME:
            raise ValueError(f"model_name has {len(msg.model_name)} bytes, at most {MAX_MODEL_NAME}")
        for byte in msg.model_name:        # tail array optimisation: no length prefix
            w.put(byte, 8)
    else:
        raise TypeError(f"cannot encode {type(msg).__name__}; expected RawCommand, EscStatus, NodeStatus or BatteryInfo")
    return name, w.to_bytes()


_BATTERY_FIXED = 23   # bytes before BatteryInfo's model name
_MAX_PAYLOAD = {"RawCommand": 35, "EscStatus": 14, "NodeStatus": 7, "BatteryInfo": _BATTERY_FIXED + MAX_MODEL_NAME}


def _payload_ok(name: str, n: int) -> bool:
    if name == "RawCommand":   # TAO: n bytes hold k = 8n//14 values; other lengths carry junk
        return n <= 35 and (n * 8 // 14 * 14 + 7) // 8 == n
    if name == "BatteryInfo":  # TAO: the model name is whatever follows the fixed part
        return _BATTERY_FIXED <= n <= _MAX_PAYLOAD[name]
    return n == _MAX_PAYLOAD[name]


def _deserialise(name: str, payload: bytes):
    r = _BitReader(payload)
    if name == "RawCommand":
        return RawCommand(tuple(r.get(14, signed=True) for _ in range(len(payload) * 8 // 14)))
    if name == "EscStatus":
        return EscStatus(r.get(32), r.f16(), r.f16(), r.f16(), r.get(18, signed=True), r.get(7), r.get(5))
    if name == "BatteryInfo":
        floats = [r.f16() for _ in _BATTERY_FLOATS]
        return BatteryInfo(*floats, r.get(11), r.get(7), r.get(7), r.get(7), r.get(8), r.get(32), r.rest())
    return NodeStatus(r.get(32), r.get(2), r.get(3), r.get(3), r.get(16))


# ---------------------------------------------------------------- framing
def encode_frames(message, source_node_id: int, transfer_id: int, priority: int = 16) -> list[tuple[int, bytes]]:
    """Frames (29-bit arbitration id, data <= 8 bytes) of one broadcast transfer, in bus order."""
    node = _int("source_node_id", source_node_id, 1, 127)   # 0 = anonymous: not for us
    tid = _int("transfer_id", transfer_id, 0, 31)
    prio = _int("priority", priority, 0, 31)
    name, payload = _serialise(message)
    can_id = (prio << 24) | (DATA_TYPE_IDS[name] << 8) | node
    if len(payload) <= 7:
        return [(can_id, payload + bytes([0xC0 | tid]))]
    crc = transfer_crc(name, payload)
    stream = crc.to_bytes(2, "little") + payload
    chunks = [stream[i:i + 7] for i in range(0, len(stream), 7)]
    return [(can_id, chunk + bytes([(0x80 if i == 0 else 0) | (0x40 if i == len(chunks) - 1 else 0)
                                    | (0x20 if i % 2 else 0) | tid]))
            for i, chunk in enumerate(chunks)]


@dataclass
class _Rx:                     # one multi-frame transfer in progress
    tid: int
    priority: int
    t0: float
    buf: bytearray
    toggle: int = 0


class TransferReassembler:
    """Frames in, Decoded transfers out.  Never raises on bus data: bad frames are counted in
    `counters` and ignored (a duplicated frame, e.g. with a wrong toggle, does not kill the
    transfer in progress).  `incomplete` counts transfers dropped on timeout or restart."""

    COUNTER_KEYS = ("unknown_type", "not_extended", "bad_length", "bad_tail", "bad_toggle",
                    "bad_crc", "incomplete", "service_frame", "anonymous", "decoded")

    def __init__(self, timeout_s: float = TRANSFER_TIMEOUT_S):
        self.timeout_s = timeout_s
        self.counters: dict[str, int] = dict.fromkeys(self.COUNTER_KEYS, 0)
        self._rx: dict[tuple[int, int], _Rx] = {}      # (source node, data type id) -> state

    def _count(self, key: str) -> None:
        self.counters[key] += 1

    @property
    def bad_frames(self) -> int:
        """Every frame counted and ignored, whatever the reason."""
        return sum(v for k, v in self.counters.items() if k != "decoded")

    def feed(self, arbitration_id: int, data: bytes, is_extended: bool, timestamp_s: float) -> Decoded | None:
        for key in [k for k, s in self._rx.items() if timestamp_s - s.t0 > self.timeout_s]:
            del self._rx[key]
            self._count("incomplete")
        try:
            can_id = operator.index(arbitration_id)
        except TypeError:
            can_id = -1
        if not is_extended or not 0 <= can_id < 1 << 29:
            return self._count("not_extended")
        try:   # bytes(int) would make that many zeros, so ints are rejected explicitly
            data = None if isinstance(data, int) else bytes(data)
        except (TypeError, ValueError):
            data = None
        if data is None or not 1 <= len(data) <= 8:
            return self._count("bad_length")
        if can_id & 0x80:
            return self._count("service_frame")
        src = can_id & 0x7F
        if src == 0:
            return self._count("anonymous")
        dtid = (can_id >> 8) & 0xFFFF
        name = _NAME_BY_ID.get(dtid)
        if name is None:
            return self._count("unknown_type")
        tail, body = data[-1], data[:-1]
        start, end, toggle, tid = tail & 0x80, tail & 0x40, (tail >> 5) & 1, tail & 0x1F
        key = (src, dtid)
        if not end and len(data) != 8:                 # non-final frames are always full
            return self._count("bad_length")
        if start:
            if self._rx.pop(key, None) is not None:    # a new transfer supersedes the old one
                self._count("incomplete")
            if toggle:
                return self._count("bad_toggle")
            if end:                                    # single frame: no CRC
                if not _payload_ok(name, len(body)):
                    return self._count("bad_length")
                return self._done(name, body, src, tid, can_id >> 24, timestamp_s)
            self._rx[key] = _Rx(tid, can_id >> 24, timestamp_s, bytearray(body))
            return None
        rx = self._rx.get(key)
        if rx is None or tid != rx.tid:                # orphan frame or some other transfer's
            return self._count("bad_tail")
        if toggle == rx.toggle:                        # duplicate / reordered frame
            return self._count("bad_toggle")
        rx.toggle = toggle
        rx.buf += body
        if len(rx.buf) > 2 + _MAX_PAYLOAD[name]:
            del self._rx[key]
            return self._count("bad_length")
        if not end:
            return None
        del self._rx[key]
        payload = bytes(rx.buf[2:])
        if not _payload_ok(name, len(payload)):
            return self._count("bad_length")
        if int.from_bytes(rx.buf[:2], "little") != transfer_crc(name, payload):
            return self._count("bad_crc")
        return self._done(name, payload, src, tid, rx.priority, rx.t0)

    def _done(self, name, payload, src, tid, priority, t0) -> Decoded:
        self._count("decoded")
        return Decoded(_deserialise(name, payload), src, tid, priority, t0)


# ---------------------------------------------------------------- shaft speed <-> raw command
def _check_full_scale(full_scale_rps: float) -> None:
    if not (math.isfinite(full_scale_rps) and full_scale_rps > 0):
        raise ValueError(f"full_scale_rps must be finite and > 0, got {full_scale_rps}")


def rps_to_raw(n_rps: float, full_scale_rps: float) -> int:
    """Linear map, +-full_scale_rps -> +-8191, clipped symmetrically; NaN -> 0 (stop)."""
    _check_full_scale(full_scale_rps)
    n = float(n_rps)
    if math.isnan(n):
        return 0
    return round(max(-1.0, min(1.0, n / full_scale_rps)) * RAW_FULL_SCALE)   # clip first: inf


def raw_to_rps(raw: int, full_scale_rps: float) -> float:
    """Inverse of rps_to_raw; -8192 is clipped to -8191 so the result stays within +-full scale."""
    _check_full_scale(full_scale_rps)
    raw = max(-RAW_FULL_SCALE, min(RAW_FULL_SCALE, operator.index(raw)))
    return raw / RAW_FULL_SCALE * full_scale_rps
