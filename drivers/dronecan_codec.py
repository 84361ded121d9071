"""Pure DroneCAN (UAVCAN v0) codec for the messages our thrusters, battery monitor, GNSS receiver
and compass use.

No bus, no clock: bytes and ints in, frozen dataclasses out.  Written from the UAVCAN v0 spec
and DSDL; the `dronecan` package is used only by the tests, as an independent cross-check.

  message id = priority[28:24] | data type id[23:8] | service[7]=0 | source node[6:0]
               (source node 0 = anonymous: bits 23:10 are a discriminator; bit 7 = service)
  tail byte  = last data byte: start[7] | end[6] | toggle[5] | transfer id[4:0]
Payloads over 7 bytes go 7 bytes per frame, the first frame led by the little-endian transfer
CRC (CRC-16/CCITT-FALSE over the 8-byte little-endian data type signature, then the payload);
the toggle bit alternates from 0.  Fields are packed MSB-first into one bit stream, each as
its low byte first, then the next byte, ..., then its remaining (width % 8) top bits.
A dynamic array is led by its length (ceil(log2(max + 1)) bits), except as the last field of
the message when its elements are 8 bits or more: then it is simply whatever follows (tail
array optimisation), and its element's own arrays keep their length prefix.
"""
from __future__ import annotations

import binascii

import math
import operator
import struct
from dataclasses import dataclass

# Default data type ids, from the DSDL file names (uavcan/equipment/esc/1030.RawCommand.uavcan,
# uavcan/equipment/esc/1034.Status.uavcan, uavcan/protocol/341.NodeStatus.uavcan,
# uavcan/equipment/power/1092.BatteryInfo.uavcan, uavcan/equipment/gnss/1063.Fix2.uavcan,
# uavcan/equipment/ahrs/1002.MagneticFieldStrength2.uavcan, uavcan/equipment/ahrs/1000.Solution.uavcan).
DATA_TYPE_IDS = {"RawCommand": 1030, "EscStatus": 1034, "NodeStatus": 341, "BatteryInfo": 1092, "Fix2": 1063,
                 "MagneticFieldStrength2": 1002, "AhrsSolution": 1000}
# Data type signatures: CRC-64-WE of the normalised DSDL definition (UAVCAN v0 spec, "data type
# signature"), as emitted by the DSDL compilers (e.g. libcanard's *_SIGNATURE macros). The tests
# check them against the signature `dronecan` computes from the same DSDL files.
DATA_TYPE_SIGNATURES = {
    "RawCommand": 0x217F5C87D7EC951D,
    "EscStatus": 0xA9AF28AEA2FBB254,
    "NodeStatus": 0x0F0868D0C1A7C6F1,
    "BatteryInfo": 0x249C26548A711966,
    "Fix2": 0xCA41E7000F37435F,
    "MagneticFieldStrength2": 0xB6AC0C442430297E,
    "AhrsSolution": 0x72A63A3C6F41FA9B,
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


@dataclass(frozen=True)
class EcefPositionVelocity:
    """uavcan.equipment.gnss.ECEFPositionVelocity, Fix2's optional high-resolution ECEF solution."""

    velocity_xyz_mps: tuple[float, float, float] = (0.0, 0.0, 0.0)   # float32
    position_xyz_mm: tuple[int, int, int] = (0, 0, 0)                # int36
    covariance: tuple[float, ...] = ()                               # float16[<=36], ECEF frame

    def __post_init__(self):
        for name in ("velocity_xyz_mps", "position_xyz_mm", "covariance"):
            object.__setattr__(self, name, tuple(getattr(self, name)))


@dataclass(frozen=True)
class Fix2:
    """uavcan.equipment.gnss.Fix2: a GNSS receiver's solution with its uncertainty.

    covariance (m^2, (m/s)^2, m^2/s) is the 6x6 position (N, E, D) and velocity matrix in the
    UAVCAN convention by length: 0 unknown, 1 a scalar times I, 6 the diagonal, 21 the upper
    triangle row by row, 36 the full matrix."""

    latitude_deg_1e8: int                  # int37
    longitude_deg_1e8: int                 # int37
    status: int = 3                        # uint2: 0 no fix, 1 time only, 2 2D, 3 3D
    mode: int = 0                          # uint4: 0 single, 1 DGPS, 2 RTK, 3 PPP
    sub_mode: int = 0                      # uint6: DGPS 0 other / 1 SBAS; RTK 0 float / 1 fixed
    sats_used: int = 0                     # uint6
    height_ellipsoid_mm: int = 0           # int27
    height_msl_mm: int = 0                 # int27
    ned_velocity_mps: tuple[float, float, float] = (0.0, 0.0, 0.0)   # float32
    covariance: tuple[float, ...] = ()     # float16[<=36]
    pdop: float = math.nan                 # float16
    timestamp_us: int = 0                  # uint56, network-synchronised time (0: none)
    gnss_timestamp_us: int = 0             # uint56
    gnss_time_standard: int = 0            # uint3: 0 none, 1 TAI, 2 UTC, 3 GPS
    num_leap_seconds: int = 0              # uint8 (0: unknown)
    ecef: EcefPositionVelocity | None = None

    def __post_init__(self):
        for name in ("ned_velocity_mps", "covariance"):
            object.__setattr__(self, name, tuple(getattr(self, name)))


@dataclass(frozen=True)
class MagneticFieldStrength2:
    """uavcan.equipment.ahrs.MagneticFieldStrength2: a magnetometer's reading in the body frame
    (x forward, y right, z down), in gauss (float16 has no room for tesla)."""

    magnetic_field_ga: tuple[float, float, float]
    sensor_id: int = 0                     # uint8: which of a node's magnetometers
    covariance: tuple[float, ...] = ()     # float16[<=9], ga^2

    def __post_init__(self):
        for name in ("magnetic_field_ga", "covariance"):
            object.__setattr__(self, name, tuple(getattr(self, name)))


@dataclass(frozen=True)
class AhrsSolution:
    """uavcan.equipment.ahrs.Solution: an AHRS's orientation (body to NED, normalised quaternion
    x, y, z, w), angular velocity (rad/s) and linear acceleration (m/s^2), with covariances."""

    orientation_xyzw: tuple[float, float, float, float]
    angular_velocity_radps: tuple[float, float, float] = (0.0, 0.0, 0.0)
    linear_acceleration_mps2: tuple[float, float, float] = (0.0, 0.0, 0.0)
    orientation_covariance: tuple[float, ...] = ()          # float16[<=9] each
    angular_velocity_covariance: tuple[float, ...] = ()
    linear_acceleration_covariance: tuple[float, ...] = ()
    timestamp_us: int = 0                  # uint56

    def __post_init__(self):
        for name in ("orientation_xyzw", "angular_velocity_radps", "linear_acceleration_mps2",
                     "orientation_covariance", "angular_velocity_covariance", "linear_acceleration_covariance"):
            object.__setattr__(self, name, tuple(getattr(self, name)))


MAX_COVARIANCE_FIX2 = 36
MAX_COVARIANCE_3X3 = 9

_BATTERY_FLOATS = ("temperature_k", "voltage_v", "current_a", "average_power_10s_w", "remaining_capacity_wh",
                   "full_charge_capacity_wh", "hours_to_full_charge_h")
MAX_MODEL_NAME = 31


@dataclass(frozen=True)
class Decoded:
    message: RawCommand | EscStatus | NodeStatus | BatteryInfo | Fix2 | MagneticFieldStrength2 | AhrsSolution
    source_node_id: int
    transfer_id: int
    priority: int
    timestamp_s: float         # of the first frame, as libcanard/dronecan do


_NAME_BY_ID = {v: k for k, v in DATA_TYPE_IDS.items()}


def crc16_ccitt(data: bytes, crc: int = 0xFFFF) -> int:
    """CRC-16/CCITT-FALSE (poly 0x1021, init 0xFFFF, no reflection, no final xor): the C in
    binascii, about 0.1 us a transfer where a Python bit loop took 20 us on the receive thread."""
    return binascii.crc_hqx(data, crc)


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


class _Truncated(ValueError):
    """A payload shorter than its fields (or an array longer than its maximum)."""


class _BitReader:
    def __init__(self, data: bytes):
        self.acc, self.left = int.from_bytes(data, "big"), 8 * len(data)

    def get(self, width: int, signed: bool = False) -> int:
        if width > self.left:
            raise _Truncated(f"{width} bits wanted, {self.left} left")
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

    def f32(self) -> float:
        return struct.unpack("<f", self.get(32).to_bytes(4, "little"))[0]

    def f16s(self, n: int) -> tuple[float, ...]:
        return tuple(self.f16() for _ in range(n))

    def f16_array(self, max_len: int, tail: bool = False) -> tuple[float, ...]:
        """A dynamic float16 array: length-prefixed, or (tail) whatever whole elements are left."""
        n = self.left // 16 if tail else self.get(max_len.bit_length())
        if n > max_len:
            raise _Truncated(f"an array of {n} where at most {max_len} may be")
        return self.f16s(n)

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


def _f32_bits(name: str, value) -> int:
    try:
        return int.from_bytes(struct.pack("<f", float(value)), "little")
    except OverflowError:
        raise ValueError(f"{name} = {value} exceeds the float32 range") from None


def _put_f16s(w: _BitWriter, name: str, values, n: int) -> None:
    if len(values) != n:
        raise ValueError(f"{name} has {len(values)} values, expected {n}")
    for i, x in enumerate(values):
        w.put(_f16_bits(f"{name}[{i}]", x), 16)


def _put_f16_array(w: _BitWriter, name: str, values, max_len: int, tail: bool = False) -> None:
    if len(values) > max_len:
        raise ValueError(f"{name} has {len(values)} values, at most {max_len}")
    if not tail:
        w.put(len(values), max_len.bit_length())
    _put_f16s(w, name, values, len(values))


def _put_fix2(w: _BitWriter, m: Fix2) -> None:
    w.put(_int("timestamp_us", m.timestamp_us, 0, 2**56 - 1), 56)
    w.put(_int("gnss_timestamp_us", m.gnss_timestamp_us, 0, 2**56 - 1), 56)
    w.put(_int("gnss_time_standard", m.gnss_time_standard, 0, 7), 3)
    w.put(0, 13)                                                          # void13
    w.put(_int("num_leap_seconds", m.num_leap_seconds, 0, 255), 8)
    w.put(_int("longitude_deg_1e8", m.longitude_deg_1e8, -(2**36), 2**36 - 1), 37)
    w.put(_int("latitude_deg_1e8", m.latitude_deg_1e8, -(2**36), 2**36 - 1), 37)
    w.put(_int("height_ellipsoid_mm", m.height_ellipsoid_mm, -(2**26), 2**26 - 1), 27)
    w.put(_int("height_msl_mm", m.height_msl_mm, -(2**26), 2**26 - 1), 27)
    if len(m.ned_velocity_mps) != 3:
        raise ValueError(f"ned_velocity_mps has {len(m.ned_velocity_mps)} values, expected 3")
    for i, x in enumerate(m.ned_velocity_mps):
        w.put(_f32_bits(f"ned_velocity_mps[{i}]", x), 32)
    w.put(_int("sats_used", m.sats_used, 0, 63), 6)
    w.put(_int("status", m.status, 0, 3), 2)
    w.put(_int("mode", m.mode, 0, 15), 4)
    w.put(_int("sub_mode", m.sub_mode, 0, 63), 6)
    _put_f16_array(w, "covariance", m.covariance, MAX_COVARIANCE_FIX2)
    w.put(_f16_bits("pdop", m.pdop), 16)
    if m.ecef is not None:             # a tail array of at most one: no length prefix
        e = m.ecef
        if len(e.velocity_xyz_mps) != 3 or len(e.position_xyz_mm) != 3:
            raise ValueError("ecef: velocity_xyz_mps and position_xyz_mm need 3 values each")
        for i, x in enumerate(e.velocity_xyz_mps):
            w.put(_f32_bits(f"ecef.velocity_xyz_mps[{i}]", x), 32)
        for i, x in enumerate(e.position_xyz_mm):
            w.put(_int(f"ecef.position_xyz_mm[{i}]", x, -(2**35), 2**35 - 1), 36)
        w.put(0, 6)                                                       # void6
        _put_f16_array(w, "ecef.covariance", e.covariance, MAX_COVARIANCE_FIX2)


def _get_fix2(r: _BitReader) -> Fix2:
    timestamp_us, gnss_timestamp_us, standard = r.get(56), r.get(56), r.get(3)
    r.get(13)
    leap = r.get(8)
    lon, lat = r.get(37, signed=True), r.get(37, signed=True)
    h_ell, h_msl = r.get(27, signed=True), r.get(27, signed=True)
    velocity = (r.f32(), r.f32(), r.f32())
    sats, status, mode, sub_mode = r.get(6), r.get(2), r.get(4), r.get(6)
    covariance = r.f16_array(MAX_COVARIANCE_FIX2)
    pdop = r.f16()
    ecef = None
    if r.left >= 8:                    # the tail array's one element
        ecef_velocity = (r.f32(), r.f32(), r.f32())
        position = tuple(r.get(36, signed=True) for _ in range(3))
        r.get(6)
        ecef = EcefPositionVelocity(ecef_velocity, position, r.f16_array(MAX_COVARIANCE_FIX2))
    return Fix2(latitude_deg_1e8=lat, longitude_deg_1e8=lon, status=status, mode=mode, sub_mode=sub_mode,
                sats_used=sats, height_ellipsoid_mm=h_ell, height_msl_mm=h_msl, ned_velocity_mps=velocity,
                covariance=covariance, pdop=pdop, timestamp_us=timestamp_us, gnss_timestamp_us=gnss_timestamp_us,
                gnss_time_standard=standard, num_leap_seconds=leap, ecef=ecef)


def _put_solution(w: _BitWriter, m: AhrsSolution) -> None:
    w.put(_int("timestamp_us", m.timestamp_us, 0, 2**56 - 1), 56)
    _put_f16s(w, "orientation_xyzw", m.orientation_xyzw, 4)
    w.put(0, 4)                                                           # void4
    _put_f16_array(w, "orientation_covariance", m.orientation_covariance, MAX_COVARIANCE_3X3)
    _put_f16s(w, "angular_velocity_radps", m.angular_velocity_radps, 3)
    w.put(0, 4)                                                           # void4
    _put_f16_array(w, "angular_velocity_covariance", m.angular_velocity_covariance, MAX_COVARIANCE_3X3)
    _put_f16s(w, "linear_acceleration_mps2", m.linear_acceleration_mps2, 3)
    _put_f16_array(w, "linear_acceleration_covariance", m.linear_acceleration_covariance, MAX_COVARIANCE_3X3,
                   tail=True)


def _get_solution(r: _BitReader) -> AhrsSolution:
    timestamp_us, orientation = r.get(56), r.f16s(4)
    r.get(4)
    orientation_cov, angular = r.f16_array(MAX_COVARIANCE_3X3), r.f16s(3)
    r.get(4)
    angular_cov, linear = r.f16_array(MAX_COVARIANCE_3X3), r.f16s(3)
    return AhrsSolution(orientation, angular, linear, orientation_cov, angular_cov,
                        r.f16_array(MAX_COVARIANCE_3X3, tail=True), timestamp_us)


_TYPES = (RawCommand, EscStatus, NodeStatus, BatteryInfo, Fix2, MagneticFieldStrength2, AhrsSolution)


def _raw_command_payload(cmd) -> bytes:
    """RawCommand's 14-bit values, packed as _BitWriter.put packs each (low byte, then the top
    six bits): one integer expression a value, for the command the loop sends every tick."""
    if len(cmd) > MAX_CMD_LEN:
        raise ValueError(f"RawCommand.cmd has {len(cmd)} values, at most {MAX_CMD_LEN}")
    acc = 0
    for i, c in enumerate(cmd):    # tail array optimisation: no length prefix
        if type(c) is not int or not -8192 <= c <= 8191:
            c = _int(f"cmd[{i}]", c, -8192, 8191)
        acc = (((acc << 8) | (c & 0xFF)) << 6) | ((c >> 8) & 0x3F)
    n = 14 * len(cmd)
    pad = -n % 8
    return (acc << pad).to_bytes((n + pad) // 8, "big")


_ESC_STATUS_HEAD = struct.Struct("<Ieee")  # error_count, voltage, current, temperature: byte-aligned


def _esc_status_payload(msg) -> bytes:
    """esc.Status as _BitWriter packs it, in two expressions: the fields up to the temperature are
    byte-aligned little-endian; rpm (its low byte, next byte, top 2 bits), the power rating and
    the index follow in one 30-bit group. The ESCs send it at 20 Hz each."""
    error_count = _int("error_count", msg.error_count, 0, 2**32 - 1)
    for field in ("voltage_v", "current_a", "temperature_k"):
        _f16_bits(field, getattr(msg, field))  # the range checks and errors of the general path
    rpm = _int("rpm", msg.rpm, -(2**17), 2**17 - 1)
    tail = ((rpm & 0xFF) << 22 | ((rpm >> 8) & 0xFF) << 14 | ((rpm >> 16) & 0x3) << 12
            | _int("power_rating_pct", msg.power_rating_pct, 0, 127) << 5 | _int("esc_index", msg.esc_index, 0, 31))
    return (_ESC_STATUS_HEAD.pack(error_count, msg.voltage_v, msg.current_a, msg.temperature_k)
            + (tail << 2).to_bytes(4, "big"))


def _esc_status_from(payload: bytes) -> "EscStatus":
    """The inverse of _esc_status_payload (the payload's length is checked before)."""
    error_count, voltage_v, current_a, temperature_k = _ESC_STATUS_HEAD.unpack_from(payload)
    tail = int.from_bytes(payload[10:14], "big") >> 2
    rpm = (tail >> 22) & 0xFF | ((tail >> 14) & 0xFF) << 8 | ((tail >> 12) & 0x3) << 16
    if rpm >= 1 << 17:
        rpm -= 1 << 18
    return EscStatus(error_count, voltage_v, current_a, temperature_k, rpm, (tail >> 5) & 0x7F, tail & 0x1F)


def _raw_command_from(payload: bytes) -> "RawCommand":
    """RawCommand's 14-bit values from one integer: each is its low byte then its top six bits."""
    n = len(payload) * 8 // 14
    acc = int.from_bytes(payload, "big") >> (len(payload) * 8 - 14 * n)
    cmd = []
    for shift in range(14 * (n - 1), -1, -14):
        group = acc >> shift
        c = (group >> 6) & 0xFF | (group & 0x3F) << 8
        cmd.append(c - 0x4000 if c & 0x2000 else c)
    return RawCommand(tuple(cmd))


def _serialise(msg) -> tuple[str, bytes]:
    if isinstance(msg, RawCommand):        # the two messages of every tick first, each in one expression
        return "RawCommand", _raw_command_payload(msg.cmd)
    if isinstance(msg, EscStatus):
        return "EscStatus", _esc_status_payload(msg)
    w = _BitWriter()
    name = next((c.__name__ for c in _TYPES if isinstance(msg, c)), None)
    if isinstance(msg, NodeStatus):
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
    elif isinstance(msg, Fix2):
        _put_fix2(w, msg)
    elif isinstance(msg, MagneticFieldStrength2):
        w.put(_int("sensor_id", msg.sensor_id, 0, 255), 8)
        _put_f16s(w, "magnetic_field_ga", msg.magnetic_field_ga, 3)
        _put_f16_array(w, "covariance", msg.covariance, MAX_COVARIANCE_3X3, tail=True)
    elif isinstance(msg, AhrsSolution):
        _put_solution(w, msg)
    else:
        raise TypeError(f"cannot encode {type(msg).__name__}; expected one of "
                        f"{', '.join(c.__name__ for c in _TYPES)}")
    return name, w.to_bytes()


_BATTERY_FIXED = 23   # bytes before BatteryInfo's model name
# Variable-length types (the last three) are checked by decoding: too short, an array beyond its
# maximum, or a whole byte left over is a bad length. Their maxima: the DSDL's bits, rounded up.
_MAX_PAYLOAD = {"RawCommand": 35, "EscStatus": 14, "NodeStatus": 7, "BatteryInfo": _BATTERY_FIXED + MAX_MODEL_NAME,
                "Fix2": 222, "MagneticFieldStrength2": 25, "AhrsSolution": 84}
_MIN_PAYLOAD = {"Fix2": 50, "MagneticFieldStrength2": 7, "AhrsSolution": 29}


def _payload_ok(name: str, n: int) -> bool:
    if name == "RawCommand":   # TAO: n bytes hold k = 8n//14 values; other lengths carry junk
        return n <= 35 and (n * 8 // 14 * 14 + 7) // 8 == n
    if name == "BatteryInfo":  # TAO: the model name is whatever follows the fixed part
        return _BATTERY_FIXED <= n <= _MAX_PAYLOAD[name]
    if name in _MIN_PAYLOAD:
        return _MIN_PAYLOAD[name] <= n <= _MAX_PAYLOAD[name]
    return n == _MAX_PAYLOAD[name]


def _deserialise(name: str, payload: bytes):
    """The message; _Truncated if the payload does not hold exactly its fields (padding aside)."""
    if name == "RawCommand":
        return _raw_command_from(payload)
    if name == "EscStatus":
        return _esc_status_from(payload)
    r = _BitReader(payload)
    if name in _MIN_PAYLOAD:
        if name == "Fix2":
            message = _get_fix2(r)
        elif name == "AhrsSolution":
            message = _get_solution(r)
        else:
            sensor_id = r.get(8)
            message = MagneticFieldStrength2(r.f16s(3), sensor_id, r.f16_array(MAX_COVARIANCE_3X3, tail=True))
        if r.left >= 8:
            raise _Truncated(f"{r.left // 8} bytes beyond the fields")
        return message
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

    def _done(self, name, payload, src, tid, priority, t0) -> Decoded | None:
        try:
            message = _deserialise(name, payload)
        except _Truncated:
            return self._count("bad_length")
        self._count("decoded")
        return Decoded(message, src, tid, priority, t0)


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
