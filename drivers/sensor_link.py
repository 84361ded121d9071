"""Sensor samples over Zenoh: the wire format, a publisher (simulator or sensor bridge) and a
subscriber that fills the daemon's latest-value mailboxes.

Key expressions, all under `vessel/<vessel_id>/`:
    sensors/position   {"t_s": float, "x_n_m": float, "y_e_m": float}, optionally its quality:
                       "std_m" (1-sigma accuracy), "fix_type" (GPS_FIX_TYPE), "satellites"
    sensors/heading    {"t_s": float, "psi_rad": float}, optionally "std_rad"
    sensors/yaw_rate   {"t_s": float, "r_radps": float}
    truth              {"t_s", "eta": [3], "nu": [3], "n_rps": [m]}      (simulator only)
    telemetry          {"t_s", "state", "eta", "eta_d", "n_cmd_rps", "faults"}   (daemon)
Payloads are UTF-8 JSON objects, or the same sample in a compact binary form (below); `t_s` is
the sample time on CLOCK_MONOTONIC of the host (the sensor bridge runs on the vessel's computer,
beside the daemon). NaN is a legal value meaning "no measurement" (JSON's NaN token). Anything
that does not parse is counted and dropped.

The binary form (what the simulator sends unless simulator.sensor_payload = "json"): little
endian, byte 0 = 0xB5 (never the first byte of a JSON text), byte 1 = version 1, then float64s:
    position   t_s, x_n_m, y_e_m, std_m (NaN: not reported), then int8 fix_type, int16 satellites
               (-1: unknown)                                                        37 bytes
    heading    t_s, psi_rad, std_rad (NaN: not reported)                            26 bytes
    yaw_rate   t_s, r_radps                                                         18 bytes
A JSON sample without the optional fields means the same as these defaults (std NaN, fix_type
3 = 3D, satellites -1). One struct.unpack instead of a JSON parse and a check per field: the
receive threads share the interpreter lock with the control loop.

The subscriber drops a payload larger than link.max_payload_bytes before decoding it (a padded
10 MB sample must not cost the loop its ticks); every decoded sample then passes the sensor
front end's checks (drivers/sensor_intake.py) on its way to the mailbox.
"""
from __future__ import annotations

import json
import math
import struct
import threading
from dataclasses import dataclass

from autopilot.messages import FIX_3D, HeadingSample, PositionFix
from drivers.sensor_intake import OVERSIZE, SampleIntake

SENSOR_TOPICS = {"position": ("x_n_m", "y_e_m"), "heading": ("psi_rad",), "yaw_rate": ("r_radps",)}
# Optional fields: the sample's quality, as a bridge that knows it reports it (absent: unknown).
OPTIONAL_QUALITY = {"position": {"std_m": float, "fix_type": int, "satellites": int}, "heading": {"std_rad": float}}
_QUALITY_DEFAULTS = {"std_m": math.nan, "fix_type": FIX_3D, "satellites": -1, "std_rad": math.nan}


@dataclass(frozen=True, slots=True)
class YawRateSample:
    t_s: float
    r_radps: float

    VALUES = ("t_s", "r_radps")


class SampleError(ValueError):
    """A payload that is not a sensor sample."""


def key(vessel_id: str, topic: str) -> str:
    return f"vessel/{vessel_id}/{topic}"


def sensor_key(vessel_id: str, sensor: str) -> str:
    return key(vessel_id, f"sensors/{sensor}")


def encode(fields: dict) -> bytes:
    return json.dumps(fields, separators=(",", ":")).encode()


BINARY_MAGIC, BINARY_VERSION = 0xB5, 1
BINARY_FORMATS = {"position": struct.Struct("<BBddddbh"), "heading": struct.Struct("<BBddd"),
                  "yaw_rate": struct.Struct("<BBdd")}
_FIX_TYPE_RANGE, _SATELLITES_RANGE = (-128, 127), (-(2**15), 2**15 - 1)


def encode_binary(sensor: str, sample) -> bytes:
    """A PositionFix, HeadingSample or YawRateSample in the binary form (module doc)."""
    fmt = BINARY_FORMATS[sensor]
    if sensor == "position":
        return fmt.pack(BINARY_MAGIC, BINARY_VERSION, sample.t_s, sample.x_n_m, sample.y_e_m, sample.std_m,
                        sample.fix_type, sample.satellites)
    if sensor == "heading":
        return fmt.pack(BINARY_MAGIC, BINARY_VERSION, sample.t_s, sample.psi_rad, sample.std_rad)
    return fmt.pack(BINARY_MAGIC, BINARY_VERSION, sample.t_s, sample.r_radps)


def _decode_binary(sensor: str, payload: bytes):
    fmt = BINARY_FORMATS[sensor]
    if len(payload) != fmt.size:
        raise SampleError(f"{sensor}: binary sample of {len(payload)} bytes, expected {fmt.size}")
    values = fmt.unpack(payload)
    if values[1] != BINARY_VERSION:
        raise SampleError(f"{sensor}: binary sample version {values[1]}, expected {BINARY_VERSION}")
    if not math.isfinite(values[2]):
        raise SampleError(f"{sensor}: t_s must be finite")
    if sensor == "position":
        return PositionFix(*values[2:])
    return (HeadingSample if sensor == "heading" else YawRateSample)(*values[2:])


def decode_sample(sensor: str, payload: bytes):
    """Payload of sensors/<sensor> (JSON or binary) to its message; SampleError if it is not one.

    Non-finite values pass through (they mean "no measurement"); wrong shapes do not.
    """
    if payload[:1] == b"\xb5":
        return _decode_binary(sensor, payload)
    try:
        obj = json.loads(payload)
    except (UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise SampleError(f"{sensor}: not JSON: {exc}") from None
    names = ("t_s", *SENSOR_TOPICS[sensor])
    if not isinstance(obj, dict) or any(name not in obj for name in names):
        raise SampleError(f"{sensor}: expected an object with {', '.join(names)}")
    values = []
    for name in names:
        value = obj[name]
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            raise SampleError(f"{sensor}: {name} must be a number, got {value!r}")
        values.append(float(value))
    if not math.isfinite(values[0]):
        raise SampleError(f"{sensor}: t_s must be finite")
    quality = {}
    for name, kind in OPTIONAL_QUALITY.get(sensor, {}).items():  # a bridge may say what its fix is worth
        if name in obj:
            value = obj[name]
            if isinstance(value, bool) or not isinstance(value, int if kind is int else (int, float)):
                raise SampleError(f"{sensor}: {name} must be a{'n integer' if kind is int else ' number'}, got {value!r}")
            quality[name] = kind(value)
    return {"position": PositionFix, "heading": HeadingSample, "yaw_rate": YawRateSample}[sensor](*values, **quality)


class SensorSubscriber:
    """The Zenoh JSON backend: one subscriber per sensor, each decoded sample offered to the
    intake (drivers/sensor_intake.py), which checks it and fills the mailbox. `malformed` counts
    payloads that are not samples at all."""

    def __init__(self, session, vessel_id: str, intake: SampleIntake, *, max_payload_bytes: int = 4096,
                 sensors: tuple[str, ...] | None = None):
        self.intake = intake
        self.max_payload_bytes = int(max_payload_bytes)
        self.malformed = 0
        self.last_error = ""
        self._lock = threading.Lock()
        self._subscribers = [
            session.declare_subscriber(sensor_key(vessel_id, sensor), self._callback(sensor))
            for sensor in (intake.mailboxes if sensors is None else sensors)
        ]

    def _callback(self, sensor: str):
        def on_sample(sample) -> None:
            payload = sample.payload
            if len(payload) > self.max_payload_bytes:  # before any copy or parse
                self.intake.reject(sensor, OVERSIZE)
                return
            try:
                message = decode_sample(sensor, payload.to_bytes())
            except SampleError as exc:  # never raise into zenoh's thread
                with self._lock:
                    self.malformed += 1
                    self.last_error = str(exc)
                return
            self.intake.offer(sensor, message)

        return on_sample

    def close(self) -> None:
        for subscriber in self._subscribers:
            subscriber.undeclare()
        self._subscribers = []


class Publisher:
    """Publishes JSON samples on vessel/<id>/<topic> keys, declaring each publisher once."""

    def __init__(self, session, vessel_id: str):
        self.session, self.vessel_id = session, vessel_id
        self._publishers: dict[str, object] = {}

    def publisher(self, topic: str):
        if topic not in self._publishers:
            self._publishers[topic] = self.session.declare_publisher(key(self.vessel_id, topic))
        return self._publishers[topic]

    def put(self, topic: str, fields: dict) -> None:
        self.publisher(topic).put(encode(fields))

    def put_sample(self, sensor: str, sample, binary: bool = True) -> None:
        """A sensor sample on sensors/<sensor>, binary or as JSON (its value fields only when
        the quality fields hold their defaults, as a bridge that does not know them sends it)."""
        if binary:
            payload = encode_binary(sensor, sample)
        else:
            fields = {"t_s": sample.t_s, **{name: getattr(sample, name) for name in SENSOR_TOPICS[sensor]}}
            for name in OPTIONAL_QUALITY.get(sensor, {}):
                value = getattr(sample, name)
                if not (value == _QUALITY_DEFAULTS[name] or value != value):  # (NaN: not reported)
                    fields[name] = value
            payload = encode(fields)
        self.publisher(f"sensors/{sensor}").put(payload)

    def close(self) -> None:
        for publisher in self._publishers.values():
            publisher.undeclare()
        self._publishers = {}
