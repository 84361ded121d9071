"""NMEA 0183: the decoder against pynmea2-built sentences, bad input of every kind, and the real
wires: a pseudo-terminal read with pyserial (unplugged and plugged back) and UDP on 127.0.0.1."""
from __future__ import annotations

import math
import os
import socket
import threading
import time

import pynmea2
import pytest

from autopilot.messages import FIX_3D, FIX_RTK_FIXED
from autopilot.mission.geo import LocalFrame
from autopilot.runtime.clock import MonotonicClock
from drivers.byte_sources import SerialSource, UdpSource
from drivers.nmea import NmeaDecoder, checksum_ok, encode_gga, encode_hdt, encode_ths
from drivers.sensor_intake import DISCONNECTED
from testing.hil_support import free_udp_port
from testing.sensor_support import sample_intake, wait_until

FRAME = LocalFrame(63.4389, 10.399)
LAT, LON = FRAME.to_global(12.0, -3.0)


def _sentence(kind: str, fields, talker="GN") -> bytes:
    return (str(getattr(pynmea2, kind)(talker, kind, tuple(fields))) + "\r\n").encode()


def _gga(lat=LAT, lon=LON, quality="4", sats="12", hdop="0.6") -> bytes:
    return encode_gga(lat, lon, utc_s=3600.0, decimals=7, quality=int(quality), satellites=int(sats),
                      hdop=float(hdop)) if quality.isdigit() and hdop[0] != "-" else _sentence(
        "GGA", ("010000.00", "6326.3340000", "N", "01023.9400000", "E", quality, sats, hdop, "10.0", "M", "40.0", "M",
                "", ""))


def test_gga_is_a_fix_in_the_local_frame_with_its_quality():
    dec = NmeaDecoder(FRAME, uere_m=0.5, delay_s=0.1)
    [(sensor, fix)] = dec.feed(_gga(), arrival_s=100.0)
    assert sensor == "position" and fix.t_s == pytest.approx(99.9)
    assert math.hypot(fix.x_n_m - 12.0, fix.y_e_m + 3.0) < 2e-4  # 7 decimals of minutes: 0.2 mm
    assert fix.fix_type == FIX_RTK_FIXED and fix.satellites == 12 and fix.std_m == pytest.approx(0.3, rel=1e-6)


@pytest.mark.parametrize("decimals, bound_m", [(4, 0.19), (5, 0.019), (7, 0.0002)])
def test_the_wire_precision_is_the_decimals_of_minutes_and_is_in_the_accuracy(decimals, bound_m):
    dec = NmeaDecoder(FRAME, uere_m=0.001)
    worst = 0.0
    for k in range(200):
        x, y = 0.37 * k, -0.11 * k
        lat, lon = FRAME.to_global(x, y)
        [(_, fix)] = dec.feed(encode_gga(lat, lon, utc_s=k, decimals=decimals, hdop=1.0), arrival_s=k)
        worst = max(worst, math.hypot(fix.x_n_m - x, fix.y_e_m - y))
    assert worst < bound_m
    # The claimed accuracy includes the rounding: one step of 10^-decimals minutes over sqrt(12).
    assert fix.std_m == pytest.approx(math.hypot(0.001, 1852.0 * 10.0 ** -decimals / math.sqrt(12.0)))


@pytest.mark.parametrize("decoder", ["nmea", "ubx"])
def test_the_first_good_fix_can_be_the_origin_on_any_lake(decoder):
    from drivers.ubx import UbxDecoder, encode_nav_pvt

    frame = LocalFrame(63.4389, 10.399, first_fix=True)
    far = LocalFrame(47.6, 9.3)  # Lake Constance: 1800 km from the configured origin
    lat1, lon1 = far.to_global(0.0, 0.0)
    lat2, lon2 = far.to_global(10.0, 5.0)
    if decoder == "nmea":
        dec, wire = NmeaDecoder(frame), lambda lat, lon: encode_gga(lat, lon, utc_s=0.0)
        assert dec.feed(encode_gga(lat2, lon2, utc_s=0.0, quality=0), 0.5) == []  # no fix: not an origin
        assert frame.awaiting_first_fix
    else:
        dec, wire = UbxDecoder(frame), lambda lat, lon: encode_nav_pvt(lat, lon)
    [(_, first)] = dec.feed(wire(lat1, lon1), 1.0)
    [(_, second)] = dec.feed(wire(lat2, lon2), 2.0)
    assert math.hypot(first.x_n_m, first.y_e_m) < 0.012 and not frame.awaiting_first_fix
    assert second.x_n_m == pytest.approx(10.0, abs=0.012) and second.y_e_m == pytest.approx(5.0, abs=0.012)


def test_headings_from_hdt_and_ths():
    dec = NmeaDecoder(FRAME)
    [(s1, h1)] = dec.feed(encode_hdt(math.radians(274.07)), 1.0)
    [(s2, h2)] = dec.feed(encode_ths(math.radians(90.5)), 2.0)
    assert (s1, s2) == ("heading", "heading")
    assert h1.psi_rad == pytest.approx(math.radians(274.07 - 360.0)) and h2.psi_rad == pytest.approx(math.radians(90.5))
    assert dec.feed(encode_ths(math.radians(90.5), mode="V"), 3.0) == []  # invalid mode: not a heading
    assert dec.counters["no_fix"] == 1


def test_our_ths_checksum_is_the_standard_one():
    """THS is built by hand (pynmea2 lacks it): its checksum must be the one pynmea2 computes."""
    line = encode_ths(math.radians(123.4)).strip().decode()
    assert checksum_ok(line.encode()) and line[-2:] == f"{pynmea2.NMEASentence.checksum(line[1:-3]):02X}"


def test_a_sentence_split_across_reads_is_one_sentence():
    dec = NmeaDecoder(FRAME)
    data = _gga() + encode_hdt(1.0)
    out = []
    for i in range(0, len(data), 7):
        out += dec.feed(data[i:i + 7], 1.0)
    assert [s for s, _ in out] == ["position", "heading"] and dec.counters["sentences"] == 2


@pytest.mark.parametrize("data, kind", [
    (_gga()[:-8] + b"*00\r\n", "bad_checksum"),
    (b"$GNGGA,010000.00,6326.334,N,01023.940,E,1,08,0.9,10.0,M,40.0,M,,\r\n", "no_checksum"),
    (b"\xff\xfe garbage \x00\x01\r\n", "unparseable"),
    (b"$" + b"A" * 200 + b"\r\n", "overlong"),
    (b"x" * 500, "overlong"),  # no line end at all
    (_sentence("GSA", ("A", "3", "01", "", "", "", "", "", "", "", "", "", "", "", "1.0", "0.6", "0.8")), "unknown"),
    (_gga(quality="0"), "no_fix"),
    (_sentence("RMC", ("010000.00", "V", "6326.334", "N", "01023.940", "E", "0.0", "0.0", "161226", "", "")), "no_fix"),
    (_sentence("GGA", ("010000.00", "9500.000", "N", "01023.940", "E", "1", "08", "0.9", "1", "M", "1", "M", "", "")),
     "out_of_range"),
    (_gga(hdop="-0.9"), "out_of_range"),
    (_sentence("GGA", ("010000.00", "63xx.334", "N", "01023.940", "E", "1", "08", "0.9", "1", "M", "1", "M", "", "")),
     "unparseable"),
])
def test_bad_input_is_counted_by_kind_and_never_a_sample(data, kind):
    dec = NmeaDecoder(FRAME)
    assert dec.feed(data, 1.0) == []
    assert dec.counters[kind] == 1, dec.counters
    assert dec.counters["positions"] == dec.counters["headings"] == 0


def test_rmc_gives_the_position_only_without_gga():
    dec = NmeaDecoder(FRAME)
    rmc = _sentence("RMC", ("010000.00", "A", "6326.3340000", "N", "01023.9400000", "E", "1.0", "45.0", "161226", "",
                            ""))
    [(sensor, fix)] = dec.feed(rmc, 1.0)
    assert sensor == "position" and fix.fix_type == FIX_3D and math.isnan(fix.std_m)
    assert dec.speed_mps == pytest.approx(1852.0 / 3600.0)
    dec.feed(_gga(), 2.0)
    assert dec.feed(rmc, 2.5) == []  # GGA carries the epoch's position, with its quality


def test_a_flood_costs_one_parse_per_kind_per_read():
    dec = NmeaDecoder(FRAME)
    flood = b"".join(encode_gga(*FRAME.to_global(0.001 * k, 0.0), utc_s=k) for k in range(10_000))
    start = time.process_time()
    out = dec.feed(flood, 1.0)
    cpu_s = time.process_time() - start
    assert len(out) == 1 and dec.counters["superseded"] == 9_999 and dec.counters["sentences"] == 10_000
    assert out[0][1].x_n_m == pytest.approx(9.999, abs=1e-3)  # the newest one
    print(f"10,000 GGA in one read: {cpu_s * 1e3:.1f} ms of CPU")  # a figure, not a test of speed


# -- the wires ----------------------------------------------------------------------------------
def test_a_receiver_on_a_pseudo_terminal_unplugged_and_plugged_back():
    mailboxes, intake = sample_intake()
    master, slave = os.openpty()
    link = f"/tmp/nmea-test-{os.getpid()}-{threading.get_ident()}"
    os.symlink(os.ttyname(slave), link)  # a stable name, as udev gives a receiver
    source = SerialSource(link, 115200, NmeaDecoder(FRAME), intake, MonotonicClock(), ("position", "heading"),
                          reopen_s=0.1)
    try:
        source.start()
        assert wait_until(lambda: source.connected)
        os.write(master, _gga() + encode_hdt(0.5))
        assert wait_until(lambda: intake.received["position"] == 1 and intake.received["heading"] == 1)
        fix, _ = mailboxes["position"].get()
        assert math.hypot(fix.x_n_m - 12.0, fix.y_e_m + 3.0) < 1e-3
        # Unplugged: the terminal's other end goes away (EOF on the next read).
        os.close(master)
        os.close(slave)
        os.unlink(link)
        assert wait_until(lambda: source.disconnects == 1 and not source.connected)
        assert intake.latest_rejection["position"] == DISCONNECTED
        # Plugged back in under the same name: the source reopens it and goes on.
        master, slave = os.openpty()
        os.symlink(os.ttyname(slave), link)
        assert wait_until(lambda: source.connected)
        os.write(master, _gga(lat=LAT + 1e-5))
        assert wait_until(lambda: intake.received["position"] == 2)
        assert intake.latest_rejection["position"] is None
    finally:
        source.close()
        for fd in (master, slave):
            try:
                os.close(fd)
            except OSError:
                pass
        if os.path.lexists(link):
            os.unlink(link)


def test_nmea_over_udp_on_loopback():
    mailboxes, intake = sample_intake()
    port = free_udp_port()
    source = UdpSource("127.0.0.1", port, NmeaDecoder(FRAME), intake, MonotonicClock(), ("position", "heading"))
    sender = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    try:
        source.start()
        assert wait_until(lambda: source.connected)
        sender.sendto(_gga() + encode_hdt(-2.0), ("127.0.0.1", port))
        sender.sendto(b"$GNGGA,garbage*00\r\n", ("127.0.0.1", port))
        assert wait_until(lambda: intake.received["position"] == 1 and intake.received["heading"] == 1
                     and source.decoder.counters["bad_checksum"] == 1)
        heading, _ = mailboxes["heading"].get()
        assert heading.psi_rad == pytest.approx(-2.0, abs=1e-4)
    finally:
        sender.close()
        source.close()


def test_a_flood_of_10000_sentences_a_second_on_a_pseudo_terminal_is_counted_and_survived():
    mailboxes, intake = sample_intake()
    master, slave = os.openpty()
    source = SerialSource(os.ttyname(slave), 115200, NmeaDecoder(FRAME), intake, MonotonicClock(),
                          ("position", "heading"), reopen_s=0.1)
    try:
        source.start()
        assert wait_until(lambda: source.connected)
        garbage = b"$GNGGA,nonsense*00\r\n\xff\xfe\r\n"
        batch = b"".join((_gga() if k % 10 else garbage) for k in range(100))  # 100 sentences, 10 of them bad
        deadline = time.monotonic() + 1.0
        sent = 0
        while time.monotonic() < deadline:  # 10,000 sentences in a second, as fast as the terminal takes them
            if sent < 10_000:
                os.write(master, batch)
                sent += 100
            else:
                time.sleep(0.01)  # the rest of the second: the flood's rate, not a wait for the reader
        counters = source.decoder.counters
        assert wait_until(lambda: counters["sentences"] + counters["superseded"] >= 1 and counters["bad_checksum"] >= 1)
        assert source.connected and source.disconnects == 0
        os.write(master, encode_gga(*FRAME.to_global(1.0, 1.0), utc_s=9.0) + encode_hdt(0.25))
        assert wait_until(lambda: mailboxes["heading"].get()[0] is not None
                     and abs(mailboxes["heading"].get()[0].psi_rad - 0.25) < 1e-3)  # still reading, the newest
        fix, _ = mailboxes["position"].get()
        assert math.hypot(fix.x_n_m - 1.0, fix.y_e_m - 1.0) < 1e-3
        assert counters["sentences"] > 1000 and counters["bad_checksum"] > 100
        print(f"flood: {sent} sentences written, {counters['sentences']} valid read, {counters['superseded']} "
              f"superseded, {counters['bad_checksum']} bad checksums, {counters['unparseable']} unparseable")
    finally:
        source.close()
        os.close(master)
        os.close(slave)
