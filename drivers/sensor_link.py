"""Sensor samples over Zenoh: the wire format, a publisher (simulator or sensor bridge) and a
subscriber that fills the daemon's latest-value mailboxes.

Key expressions, all under `vessel/<vessel_id>/`:
    sensors/position   {"t_s": float, "x_n_m": float, "y_e_m": float}
    sensors/heading    {"t_s": float, "psi_rad": float}
    sensors/yaw_rate   {"t_s": float, "r_radps": float}
    truth              {"t_s", "eta": [3], "nu": [3], "n_rps": [m]}      (simulator only)
    telemetry          {"t_s", "state", "eta", "eta_d", "n_cmd_rps", "faults"}   (daemon)
Payloads are UTF-8 JSON objects; `t_s` is the sample time on CLOCK_MONOTONIC of the host (the
sensor bridge runs on the vessel's computer, beside the daemon). NaN is a legal value meaning
"no measurement" (JSON's NaN token). Anything that does not parse is counted and dropped.

Before a sample reaches its mailbox the subscriber checks its size (before decoding: a padded
10 MB sample must not cost the loop its ticks), its values (NaN or inf: no measurement) and its
time: stamped later than now (beyond a small tolerance), older than the sensor timeout, or not
later than the last sample accepted on that topic. A rejected sample is counted by topic and
reason and never fused; the mailbox keeps the last good one, which then goes stale, so a
stream of bad samples is a sensor fault named after why they were rejected.
"""
from __future__ import annotations

import json
import math
import threading
from dataclasses import dataclass

from autopilot.messages import HeadingSample, PositionFix

SENSOR_TOPICS = {"position": ("x_n_m", "y_e_m"), "heading": ("psi_rad",), "yaw_rate": ("r_radps",)}


@dataclass(frozen=True, slots=True)
class YawRateSample:
    t_s: float
    r_radps: float


class SampleError(ValueError):
    """A payload that is not a sensor sample."""


def key(vessel_id: str, topic: str) -> str:
    return f"vessel/{vessel_id}/{topic}"


def sensor_key(vessel_id: str, sensor: str) -> str:
    return key(vessel_id, f"sensors/{sensor}")


def encode(fields: dict) -> bytes:
    return json.dumps(fields, separators=(",", ":")).encode()


def decode_sample(sensor: str, payload: bytes):
    """Payload of sensors/<sensor> to its message; SampleError if it is not one.

    Non-finite values pass through (they mean "no measurement"); wrong shapes do not.
    """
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
    return {"position": PositionFix, "heading": HeadingSample, "yaw_rate": YawRateSample}[sensor](*values)


NOT_FINITE, FUTURE, TOO_OLD, OUT_OF_ORDER, OVERSIZE = ("not finite", "stamped in the future", "too old",
                                                       "out of order", "oversize")


def stamp_rejection(sample, now_s: float, last_t_s: float | None, *, max_age_s: float,
                    max_future_s: float) -> str | None:
    """Why a decoded sample may not be fused (None: it may). Pure."""
    if not all(math.isfinite(getattr(sample, name)) for name in sample.__slots__):
        return NOT_FINITE
    if sample.t_s > now_s + max_future_s:
        return FUTURE
    if now_s - sample.t_s > max_age_s:
        return TOO_OLD
    if last_t_s is not None and sample.t_s <= last_t_s:
        return OUT_OF_ORDER
    return None


class SensorSubscriber:
    """Declares one subscriber per sensor; each sample that passes its checks goes into its mailbox.

    `rejected[sensor][reason]` counts the rest; `latest_rejection[sensor]` is why the newest
    sample on that topic was rejected (None once one is accepted), for the fault's name.
    """

    def __init__(self, session, vessel_id: str, mailboxes: dict, clock, *, max_age_s: float = 0.5,
                 max_future_s: float = 0.05, max_payload_bytes: int = 4096):
        self.mailboxes = mailboxes
        self.clock = clock
        self.max_age_s, self.max_future_s = float(max_age_s), float(max_future_s)
        self.max_payload_bytes = int(max_payload_bytes)
        self.received = {sensor: 0 for sensor in mailboxes}
        self.rejected = {sensor: dict.fromkeys((NOT_FINITE, FUTURE, TOO_OLD, OUT_OF_ORDER, OVERSIZE), 0)
                         for sensor in mailboxes}
        self.latest_rejection: dict[str, str | None] = dict.fromkeys(mailboxes)
        self._last_t_s: dict[str, float | None] = dict.fromkeys(mailboxes)
        self.malformed = 0
        self.last_error = ""
        self._lock = threading.Lock()
        self._subscribers = [
            session.declare_subscriber(sensor_key(vessel_id, sensor), self._callback(sensor))
            for sensor in mailboxes
        ]

    def _callback(self, sensor: str):
        def on_sample(sample) -> None:
            payload = sample.payload
            if len(payload) > self.max_payload_bytes:  # before any copy or parse
                self._reject(sensor, OVERSIZE)
                return
            try:
                message = decode_sample(sensor, payload.to_bytes())
            except SampleError as exc:  # never raise into zenoh's thread
                with self._lock:
                    self.malformed += 1
                    self.last_error = str(exc)
                return
            now_s = self.clock.now_s()
            with self._lock:
                reason = stamp_rejection(message, now_s, self._last_t_s[sensor], max_age_s=self.max_age_s,
                                         max_future_s=self.max_future_s)
                if reason is None:  # under the lock: mailbox order is stamp order
                    self._last_t_s[sensor] = message.t_s
                    self.latest_rejection[sensor] = None
                    self.received[sensor] += 1
                    self.mailboxes[sensor].put(message, now_s)
            if reason is not None:
                self._reject(sensor, reason)

        return on_sample

    def _reject(self, sensor: str, reason: str) -> None:
        with self._lock:
            self.rejected[sensor][reason] += 1
            self.latest_rejection[sensor] = reason

    @property
    def samples_rejected(self) -> int:
        with self._lock:
            return sum(sum(kinds.values()) for kinds in self.rejected.values())

    def rejected_by_kind(self) -> dict:
        """{sensor: {reason: count}} without the zero counts."""
        with self._lock:
            return {sensor: {k: n for k, n in kinds.items() if n} for sensor, kinds in self.rejected.items()
                    if any(kinds.values())}

    @property
    def samples_received(self) -> int:
        return sum(self.received.values())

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

    def close(self) -> None:
        for publisher in self._publishers.values():
            publisher.undeclare()
        self._publishers = {}
