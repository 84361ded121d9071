"""u-blox UBX: the decoder against frames built by pyubx2 (the independent reference), bad input of
every kind, and a receiver on a real pseudo-terminal read with pyserial."""
from __future__ import annotations

import math
import os

import pytest
from pyubx2 import GET, UBXMessage

from autopilot.messages import FIX_RTK_FIXED, FIX_RTK_FLOAT
from autopilot.mission.geo import LocalFrame
from autopilot.runtime.clock import MonotonicClock
from drivers.byte_sources import SerialSource
from drivers.ubx import UbxDecoder, encode_nav_pvt, encode_nav_relposned
from testing.sensor_support import sample_intake, wait_until

FRAME = LocalFrame(63.4389, 10.399)
LAT, LON = FRAME.to_global(12.0, -3.0)


def test_nav_pvt_is_a_fix_with_its_accuracy():
    dec = UbxDecoder(FRAME, delay_s=0.05)
    [(sensor, fix)] = dec.feed(encode_nav_pvt(LAT, LON, h_acc_mm=14, satellites=17), 10.0)
    assert sensor == "position" and fix.t_s == pytest.approx(9.95)
    assert math.hypot(fix.x_n_m - 12.0, fix.y_e_m + 3.0) < 0.012  # 1e-7 degrees is the wire's precision
    assert fix.std_m == pytest.approx(0.014) and fix.fix_type == FIX_RTK_FIXED and fix.satellites == 17
    [(_, float_fix)] = dec.feed(encode_nav_pvt(LAT, LON, carr_soln=1), 11.0)
    assert float_fix.fix_type == FIX_RTK_FLOAT


def test_nav_relposned_is_a_heading_with_its_accuracy():
    dec = UbxDecoder(FRAME)
    [(sensor, heading)] = dec.feed(encode_nav_relposned(math.radians(-100.0), acc_deg=0.4), 1.0)
    assert sensor == "heading" and heading.psi_rad == pytest.approx(math.radians(-100.0), abs=1e-6)
    assert heading.std_rad == pytest.approx(math.radians(0.4), rel=1e-3)


def test_frames_split_across_reads_and_behind_garbage():
    dec = UbxDecoder(FRAME)
    data = b"\x00\xb5garbage" + encode_nav_pvt(LAT, LON) + b"\xb5" + encode_nav_relposned(0.5)
    out = []
    for i in range(0, len(data), 5):
        out += dec.feed(data[i:i + 5], 1.0)
    assert [s for s, _ in out] == ["position", "heading"] and dec.counters["frames"] == 2
    assert dec.counters["garbage"] == 10


def _bad_checksum() -> bytes:
    frame = bytearray(encode_nav_pvt(LAT, LON))
    frame[-1] ^= 0xFF
    return bytes(frame)


@pytest.mark.parametrize("data, kind", [
    (_bad_checksum(), "bad_checksum"),
    (b"\xb5\x62\x01\x07\xff\xff" + b"\x00" * 10, "overlong"),
    (UBXMessage("NAV", "NAV-STATUS", GET).serialize(), "unknown"),
    (UBXMessage("NAV", "NAV-PVT", GET, lat=LAT, lon=LON, fixType=3, gnssFixOk=0).serialize(), "no_fix"),
    (UBXMessage("NAV", "NAV-PVT", GET, lat=LAT, lon=LON, fixType=2, gnssFixOk=1).serialize(), "no_fix"),
    (UBXMessage("NAV", "NAV-RELPOSNED", GET, version=1, relPosHeading=10.0, gnssFixOK=1, relPosValid=1,
                relPosHeadingValid=0).serialize(), "no_fix"),
    (UBXMessage("NAV", "NAV-PVT", GET, lat=95.0, lon=LON, fixType=3, gnssFixOk=1).serialize(), "out_of_range"),
])
def test_bad_input_is_counted_by_kind_and_never_a_sample(data, kind):
    dec = UbxDecoder(FRAME)
    assert dec.feed(data, 1.0) == []
    assert dec.counters[kind] >= 1, dec.counters
    assert dec.counters["positions"] == dec.counters["headings"] == 0


def test_a_flood_costs_one_decode_per_kind_per_read():
    dec = UbxDecoder(FRAME)
    flood = b"".join(encode_nav_pvt(*FRAME.to_global(0.01 * k, 0.0)) for k in range(2000))
    out = dec.feed(flood, 1.0)
    assert len(out) == 1 and dec.counters["superseded"] == 1999
    assert out[0][1].x_n_m == pytest.approx(19.99, abs=0.012)


def test_a_ubx_receiver_on_a_pseudo_terminal():
    mailboxes, intake = sample_intake()
    master, slave = os.openpty()
    source = SerialSource(os.ttyname(slave), 460800, UbxDecoder(FRAME), intake, MonotonicClock(),
                          ("position", "heading"), reopen_s=0.1)
    try:
        source.start()
        assert wait_until(lambda: source.connected)
        os.write(master, encode_nav_pvt(LAT, LON) + encode_nav_relposned(1.0))
        assert wait_until(lambda: intake.received["position"] == 1 and intake.received["heading"] == 1)
        heading, _ = mailboxes["heading"].get()
        assert heading.psi_rad == pytest.approx(1.0, abs=1e-6)
    finally:
        source.close()
        os.close(master)
        os.close(slave)
