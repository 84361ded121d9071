"""The compact binary sensor payload beside the JSON one (drivers/sensor_link.py): the same
samples either way, bad payloads counted, and both forms over a real Zenoh session."""
from __future__ import annotations

import math
import struct
import threading

import pytest

from autopilot.common.mailbox import Mailbox
from autopilot.messages import FIX_3D, HeadingSample, PositionFix
from autopilot.runtime.clock import MonotonicClock
from drivers.sensor_intake import SampleIntake
from drivers.sensor_link import (Publisher, SampleError, SensorSubscriber, YawRateSample, decode_sample, encode,
                                 encode_binary)
from drivers.zenoh_session import open_session, wait_for_subscribers
from testing.hil_support import free_port

SAMPLES = [
    ("position", PositionFix(12.5, 10.123456789012, -3.25)),
    ("position", PositionFix(12.5, 1.0, 2.0, std_m=0.02, fix_type=6, satellites=17)),
    ("position", PositionFix(12.5, math.nan, math.nan, fix_type=1)),  # no fix: NaN passes, the intake decides
    ("heading", HeadingSample(7.25, -3.1, std_rad=0.01)),
    ("heading", HeadingSample(7.25, 0.5)),
    ("yaw_rate", YawRateSample(7.25, -0.0625)),
]


def _json(sensor, sample) -> bytes:
    """The JSON a bridge that knows every field would send."""
    fields = {"position": ("t_s", "x_n_m", "y_e_m", "std_m", "fix_type", "satellites"),
              "heading": ("t_s", "psi_rad", "std_rad"), "yaw_rate": ("t_s", "r_radps")}[sensor]
    return encode({name: getattr(sample, name) for name in fields})


def _same(a, b) -> bool:
    return type(a) is type(b) and all(x == y or (x != x and y != y) for x, y in
                                      zip((getattr(a, f) for f in a.__slots__), (getattr(b, f) for f in b.__slots__)))


@pytest.mark.parametrize("sensor, sample", SAMPLES)
def test_binary_and_json_decode_to_the_same_sample(sensor, sample):
    binary = encode_binary(sensor, sample)
    assert _same(decode_sample(sensor, binary), sample)
    assert _same(decode_sample(sensor, _json(sensor, sample)), sample)


def test_the_binary_layout_is_the_documented_one():
    # Written out by hand from the module doc: magic, version, float64s, int8, int16.
    payload = encode_binary("position", PositionFix(1.5, 2.0, -4.0, std_m=0.25, fix_type=FIX_3D, satellites=-1))
    assert len(payload) == 37
    assert payload[:2] == b"\xb5\x01"
    assert payload[2:34] == b"".join(struct.pack("<d", v) for v in (1.5, 2.0, -4.0, 0.25))
    assert payload[34:] == bytes([3]) + (-1).to_bytes(2, "little", signed=True)
    assert len(encode_binary("heading", HeadingSample(1.0, 0.5))) == 26
    assert len(encode_binary("yaw_rate", YawRateSample(1.0, 0.5))) == 18


@pytest.mark.parametrize("sensor, payload", [
    ("position", encode_binary("position", PositionFix(1.0, 2.0, 3.0))[:-1]),          # short
    ("position", encode_binary("position", PositionFix(1.0, 2.0, 3.0)) + b"\x00"),     # long
    ("heading", encode_binary("position", PositionFix(1.0, 2.0, 3.0))),                # another sensor's
    ("heading", b"\xb5\x02" + encode_binary("heading", HeadingSample(1.0, 0.5))[2:]),  # unknown version
    ("heading", encode_binary("heading", HeadingSample(math.inf, 0.5))),               # no usable stamp
    ("yaw_rate", encode_binary("yaw_rate", YawRateSample(math.nan, 0.5))),
    ("yaw_rate", b"\xb5"),
])
def test_a_bad_binary_payload_is_a_sample_error(sensor, payload):
    with pytest.raises(SampleError):
        decode_sample(sensor, payload)


def test_both_forms_over_a_real_zenoh_session_fill_the_same_mailbox():
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    listener, peer = open_session(listen=[endpoint]), None
    try:
        peer = open_session(connect=[endpoint])
        arrived = threading.Event()
        mailboxes = {name: Mailbox(lambda t_s: arrived.set()) for name in ("position", "heading", "yaw_rate")}
        clock = MonotonicClock()
        intake = SampleIntake(mailboxes, clock)
        subscriber = SensorSubscriber(peer, "v1", intake)
        publisher = Publisher(listener, "v1")
        assert wait_for_subscribers(publisher.publisher("sensors/position"), 10.0)
        assert wait_for_subscribers(publisher.publisher("sensors/heading"), 10.0)
        for binary in (True, False, True):
            arrived.clear()
            fix = PositionFix(clock.now_s(), 3.0 if binary else 4.0, -1.0, std_m=0.05, satellites=9)
            publisher.put_sample("position", fix, binary=binary)
            assert arrived.wait(10.0)
            assert _same(mailboxes["position"].get()[0], fix)
            arrived.clear()
            heading = HeadingSample(clock.now_s(), 1.25)
            publisher.put_sample("heading", heading, binary=binary)
            assert arrived.wait(10.0)
            assert _same(mailboxes["heading"].get()[0], heading)
        assert subscriber.malformed == 0 and intake.samples_received == 6
        subscriber.close()
        publisher.close()
    finally:
        if peer is not None:
            peer.close()
        listener.close()
