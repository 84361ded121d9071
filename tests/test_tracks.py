"""Tracks, the smooth TrackReference, the synthetic river voyage and the AIS importers."""
from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pymap3d
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from pyais import encode_dict

from autopilot.offline import ais_import, synthetic_river
from autopilot.offline.ais_import import read_ais_csv, read_ais_nmea, to_local_track
from autopilot.guidance.track import (Track, TrackError, TrackReference, froude_scale, load_track_csv,
                              save_track_csv)

REPO = Path(__file__).resolve().parents[1]
SYNTHETIC_CSV = REPO / "configs" / "river_synthetic_c70.csv"
LAT0, LON0 = 51.88, 4.35  # Rotterdam, near the Oude Maas
SQRT70 = math.sqrt(70.0)


def write(tmp_path: Path, name: str, text: str) -> Path:
    p = tmp_path / name
    p.write_text(text)
    return p


def circle_track(turns: float = 2.5, radius_m: float = 5.0, dt_s: float = 1.0) -> Track:
    t = np.arange(0.0, 60.0 * turns + dt_s / 2, dt_s)
    a = 2.0 * math.pi * t / 60.0
    return Track(t, radius_m * np.sin(a), radius_m * (1.0 - np.cos(a)), "circle")


# ---------------------------------------------------------------------------------------------
# Track files

def test_save_load_round_trip(tmp_path):
    tr = Track([0.0, 1.5, 3.25], [0.0, 0.123456, -2.0], [1.0, 2.0, 3.5], "round trip, with comma")
    p = tmp_path / "t.csv"
    save_track_csv(tr, p, comments=["first line", "second\nthird"])
    text = p.read_text()
    assert text.startswith("# first line\n# second\n# third\n# label: round trip, with comma\n")
    back = load_track_csv(p)
    assert back.label == tr.label
    for name in ("t_s", "x_n_m", "y_e_m"):
        np.testing.assert_allclose(getattr(back, name), getattr(tr, name), atol=1e-5)
    assert not back.t_s.flags.writeable


def test_load_accepts_column_order_extra_columns_and_blank_lines(tmp_path):
    p = write(tmp_path, "o.csv", "# c\n\ny_e_m, t_s ,x_n_m,extra\n1,0,2,a\n\n3,1,4,b\n")
    tr = load_track_csv(p)
    assert tr.label == "o"
    np.testing.assert_array_equal(tr.t_s, [0, 1])
    np.testing.assert_array_equal(tr.x_n_m, [2, 4])
    np.testing.assert_array_equal(tr.y_e_m, [1, 3])


@pytest.mark.parametrize("body, line, words", [
    ("t_s,x_n_m,y_e_m\n0,0,0\n1,abc,0\n", 3, "not a number"),
    ("t_s,x_n_m,y_e_m\n0,0,0\n1,nan,0\n", 3, "not finite"),
    ("t_s,x_n_m,y_e_m\n0,0,0\n1,0,inf\n", 3, "not finite"),
    ("t_s,x_n_m,y_e_m\n0,0,0\n1,0,0\n1,1,1\n", 4, "does not increase"),
    ("t_s,x_n_m,y_e_m\n0,0,0\n2,0,0\n1,1,1\n", 4, "does not increase"),
    ("t_s,x_n_m\n0,0\n1,1\n", 1, "y_e_m"),
    ("# only comments\nt_s,north,y_e_m\n0,0,0\n1,1,1\n", 2, "x_n_m"),
    ("t_s,x_n_m,y_e_m\n0,0,0\n1,1\n", 3, "expected 3 fields"),
])
def test_load_errors_name_file_and_line(tmp_path, body, line, words):
    p = write(tmp_path, "bad.csv", body)
    with pytest.raises(TrackError, match=words) as e:
        load_track_csv(p)
    assert e.value.line == line
    assert str(e.value).startswith(f"{p}:{line}: ")
    assert isinstance(e.value, ValueError)


@pytest.mark.parametrize("body, words", [
    ("", "no header"),
    ("# nothing\n", "no header"),
    ("t_s,x_n_m,y_e_m\n", "at least 2"),
    ("t_s,x_n_m,y_e_m\n0,0,0\n", "at least 2"),
])
def test_load_errors_without_line(tmp_path, body, words):
    p = write(tmp_path, "short.csv", body)
    with pytest.raises(TrackError, match=words) as e:
        load_track_csv(p)
    assert str(p) in str(e.value)


@pytest.mark.parametrize("t, x, y", [
    ([0.0], [0.0], [0.0]),
    ([0.0, 0.0], [0.0, 1.0], [0.0, 1.0]),
    ([0.0, 1.0], [0.0, float("nan")], [0.0, 1.0]),
    ([0.0, 1.0], [0.0, 1.0, 2.0], [0.0, 1.0]),
])
def test_track_validation(t, x, y):
    with pytest.raises(TrackError):
        Track(t, x, y)


def test_froude_scale():
    tr = froude_scale(Track([0.0, 70.0], [0.0, 700.0], [0.0, -1400.0], "full"), 70.0)
    np.testing.assert_allclose(tr.t_s, [0.0, 70.0 / SQRT70])
    np.testing.assert_allclose(tr.x_n_m, [0.0, 10.0])
    np.testing.assert_allclose(tr.y_e_m, [0.0, -20.0])
    assert "1:70" in tr.label
    with pytest.raises(TrackError):
        froude_scale(tr, 0.0)


# ---------------------------------------------------------------------------------------------
# TrackReference

def test_reference_passes_through_knots_and_holds_outside():
    tr = circle_track()
    ref = TrackReference(tr)
    for t, x, y in zip(tr.t_s, tr.x_n_m, tr.y_e_m):
        eta, _ = ref.sample(t)
        assert eta[0] == pytest.approx(x, abs=1e-9) and eta[1] == pytest.approx(y, abs=1e-9)
    before, before_dot = ref.sample(-10.0)
    np.testing.assert_allclose(before[:2], [tr.x_n_m[0], tr.y_e_m[0]])
    np.testing.assert_array_equal(before_dot, 0.0)
    assert before[2] == pytest.approx(ref.sample(1e-9)[0][2], abs=1e-6)
    end, _ = ref.sample(tr.t_s[-1])
    after, after_dot = ref.sample(tr.t_s[-1] + 100.0)
    np.testing.assert_allclose(after, end, atol=1e-12)
    np.testing.assert_array_equal(after_dot, 0.0)
    # returned arrays are fresh: mutating them cannot corrupt the reference
    after[:] = 99.0
    np.testing.assert_allclose(ref.sample(tr.t_s[-1] + 100.0)[0], end, atol=1e-12)


def test_reference_continuous_across_knots():
    tr = circle_track(dt_s=2.0)
    ref = TrackReference(tr)
    eps = 1e-7
    for t in tr.t_s[1:-1]:
        (a, ad), (b, bd) = ref.sample(t - eps), ref.sample(t + eps)
        np.testing.assert_allclose(a, b, atol=1e-6)
        np.testing.assert_allclose(ad, bd, atol=1e-5)


def test_reference_heading_unwrapped_and_rate_consistent():
    ref = TrackReference(circle_track(turns=2.5))
    t = np.arange(0.0, 150.0, 0.01)
    out = [ref.sample(ti) for ti in t]
    psi = np.array([o[0][2] for o in out])
    r = np.array([o[1][2] for o in out])
    assert np.abs(np.diff(psi)).max() < 0.01            # never a 2*pi jump
    inner = (t > 5.0) & (t < 145.0)                     # the ends use one-sided chords
    np.testing.assert_allclose(psi[inner], 2 * math.pi * t[inner] / 60.0, atol=2e-3)
    assert psi[-1] > 4.8 * math.pi
    np.testing.assert_allclose(r[500:-500], 2 * math.pi / 60.0, rtol=5e-3)
    # random-access order gives the same answer as the sequential sweep
    rng = np.random.default_rng(1)
    for i in rng.integers(0, len(t), 200):
        np.testing.assert_array_equal(ref.sample(t[i])[0], out[i][0])


def test_reference_velocity_is_derivative_of_position():
    tr = load_track_csv(SYNTHETIC_CSV)
    ref = TrackReference(tr)
    h = 1e-4
    for t in np.linspace(0.3, tr.t_s[-1] - 0.3, 400):
        eta_dot = ref.sample(t)[1]
        fd = (ref.sample(t + h)[0] - ref.sample(t - h)[0]) / (2 * h)
        np.testing.assert_allclose(eta_dot[:2], fd[:2], atol=1e-6)
        if np.hypot(*eta_dot[:2]) > 0.01:
            assert eta_dot[2] == pytest.approx(fd[2], abs=1e-5)


def test_reference_stop_holds_heading_and_does_not_reverse():
    # drive east, stop for 20 s (AIS repeats the position), then go north
    t = np.arange(0.0, 61.0, 2.0)
    x = np.where(t <= 40, 0.0, (t - 40) * 0.3)
    y = np.minimum(t, 20.0) * 0.3
    ref = TrackReference(Track(t, x, y))
    for ti in np.arange(0.1, 60.0, 0.1):
        eta, eta_dot = ref.sample(ti)
        assert eta_dot[0] >= -1e-12 and eta_dot[1] >= -1e-12   # never runs backwards
        if 21.0 < ti < 39.0:
            assert eta[2] == pytest.approx(math.pi / 2) and eta_dot[2] == 0.0
    assert ref.sample(59.0)[0][2] == pytest.approx(0.0, abs=1e-6)


def test_reference_starting_at_rest_uses_first_course():
    t = np.arange(0.0, 6.0)
    ref = TrackReference(Track(t, [0, 0, 0, -1, -2, -3], [0, 0, 0, 0, 0, 0]))
    for ti in (-1.0, 0.0, 1.5, 2.5):
        assert abs(ref.sample(ti)[0][2]) == pytest.approx(math.pi)
        assert ref.sample(ti)[1][2] == 0.0


@settings(max_examples=40, deadline=None)
@given(st.lists(st.tuples(st.floats(0.05, 5.0), st.floats(-3, 3), st.floats(-3, 3)),
                min_size=2, max_size=12))
def test_reference_knots_and_continuity_on_random_tracks(steps):
    t = np.cumsum([s[0] for s in steps])
    tr = Track(t, [s[1] for s in steps], [s[2] for s in steps])
    ref = TrackReference(tr)
    for k, tk in enumerate(t):
        eta, _ = ref.sample(tk)
        assert eta[:2] == pytest.approx([tr.x_n_m[k], tr.y_e_m[k]], abs=1e-9)
        if 0 < k < len(t) - 1:
            a, b = ref.sample(tk - 1e-9)[1], ref.sample(tk + 1e-9)[1]
            assert a[:2] == pytest.approx(b[:2], abs=1e-5)


# ---------------------------------------------------------------------------------------------
# Synthetic river voyage

def test_synthetic_file_regenerates_identically(tmp_path):
    out = tmp_path / "river.csv"
    assert synthetic_river.main(["--out", str(out)]) == 0
    assert out.read_bytes() == SYNTHETIC_CSV.read_bytes()


def test_synthetic_file_is_labelled_and_small():
    text = SYNTHETIC_CSV.read_text()
    assert text.startswith("# SYNTHETIC track: not real AIS data\n")
    head = text[:2000]
    assert "python -m autopilot.offline.synthetic_river" in head and "C = 70" in head
    assert "tau_c = [0.1, -0.1, 0] N" in head
    assert SYNTHETIC_CSV.stat().st_size < 1_000_000


def test_synthetic_track_is_followable_by_the_model():
    tr = load_track_csv(SYNTHETIC_CSV)
    assert tr.duration_s == pytest.approx(6400.0, abs=100.0)
    assert np.diff(tr.t_s).max() <= 1.0 + 1e-9
    ref = TrackReference(tr)
    t = np.arange(0.0, tr.t_s[-1], 0.1)
    out = np.array([np.concatenate(ref.sample(ti)) for ti in t])
    xd, yd = out[:, 3], out[:, 4]
    v = np.hypot(xd, yd)
    assert v[0] < 1e-3 and v[-1] < 1e-3                 # from rest to rest
    assert v.max() <= 0.5
    cruising = v[(t > 300) & (t < 6000)]
    assert cruising.min() >= 0.15                        # no stop on the way
    assert np.abs(np.gradient(v, t)).max() <= 0.01       # gentle speed changes
    xdd, ydd = np.gradient(xd, t), np.gradient(yd, t)
    moving = v > 0.05
    curvature = np.abs(xd * ydd - yd * xdd)[moving] / v[moving] ** 3
    # Tight enough to be real bends, wide enough for realistic thrusters: at 0.48 m/s holding the
    # track's heading through a 36 m bend takes ~0.3 N of sway thrust, inside the tunnel
    # thrusters' ~0.4 N in reverse (a 4 m bend would need ~2 N: no 30 rps thruster gives it).
    assert 30.0 <= 1.0 / curvature.max() <= 60.0
    assert np.abs(np.diff(out[:, 2])).max() < 0.05        # heading unwrapped


# ---------------------------------------------------------------------------------------------
# AIS CSV

def geodetic(n_m: float, e_m: float) -> tuple[float, float]:
    lat, lon, _ = pymap3d.ned2geodetic(n_m, e_m, 0.0, LAT0, LON0, 0.0)
    return float(lat), float(lon)


def test_ais_csv_seconds_scaled_distances(tmp_path):
    rows = [(1000.0, 0.0, 0.0), (1070.0, 700.0, 0.0), (1140.0, 700.0, 700.0)]
    lines = ["Time,Latitude,Lng,sog"] + [
        "{},{:.9f},{:.9f},3.2".format(t, *geodetic(n, e)) for t, n, e in rows]
    p = write(tmp_path, "ais.csv", "\n".join(lines) + "\n")
    samples = read_ais_csv(p)
    assert [s[0] for s in samples] == [1000.0, 1070.0, 1140.0]
    tr = to_local_track(samples, label="test")
    np.testing.assert_allclose(tr.t_s, [0.0, 70 / SQRT70, 140 / SQRT70])
    assert tr.t_s[1] == pytest.approx(8.37, abs=0.005)
    np.testing.assert_allclose(tr.x_n_m, [0.0, 10.0, 10.0], atol=1e-4)
    np.testing.assert_allclose(tr.y_e_m, [0.0, 0.0, 10.0], atol=1e-4)
    full = to_local_track(samples, froude_scale=1.0)
    assert full.length_m == pytest.approx(1400.0, abs=0.01)


def test_ais_csv_iso_timestamps(tmp_path):
    (la0, lo0), (la1, lo1) = geodetic(0, 0), geodetic(0, 700)
    p = write(tmp_path, "iso.csv", "TIMESTAMP,lat,longitude\n"
              f"2023-05-01T10:00:00Z,{la0},{lo0}\n2023-05-01 10:01:10,{la1},{lo1}\n")
    samples = read_ais_csv(p)
    assert samples[1][0] - samples[0][0] == pytest.approx(70.0)
    tr = to_local_track(samples)
    assert tr.y_e_m[-1] == pytest.approx(10.0, abs=1e-4)


@pytest.mark.parametrize("body, line, words", [
    ("t,lat,lon\n0,51.88,4.35\n1,nan,4.35\n", 3, "latitude"),
    ("t,lat,lon\n0,51.88,4.35\n1,95.0,4.35\n", 3, "latitude"),
    ("t,lat,lon\n0,51.88,4.35\n1,51.88,-181\n", 3, "longitude"),
    ("t,lat,lon\n0,51.88,4.35\n1,51.88,\n", 3, "not numbers"),
    ("t,lat,lon\nnoon,51.88,4.35\n", 2, "ISO 8601"),
    ("t,lat,lon\n0,51.88\n", 2, "expected 3 fields"),
    ("when,lat,lon\n0,51.88,4.35\n", 1, "no time column"),
    ("t,lat,x\n0,51.88,4.35\n", 1, "no lon column"),
])
def test_ais_csv_errors(tmp_path, body, line, words):
    p = write(tmp_path, "bad_ais.csv", body)
    with pytest.raises(TrackError, match=words) as e:
        read_ais_csv(p)
    assert e.value.line == line and str(p) in str(e.value)


def test_ais_csv_mmsi_column(tmp_path):
    p = write(tmp_path, "two.csv", "mmsi,t,lat,lon\n1,0,51.88,4.35\n2,0,51.9,4.3\n1,10,51.881,4.35\n")
    with pytest.raises(TrackError, match="2 vessels"):
        read_ais_csv(p)
    assert [s[0] for s in read_ais_csv(p, mmsi=1)] == [0.0, 10.0]
    with pytest.raises(TrackError, match="no samples for MMSI 3"):
        read_ais_csv(p, mmsi=3)


def test_to_local_track_sorts_merges_and_uses_origin():
    a, b = geodetic(0, 0), geodetic(350, 0)
    c = geodetic(700, 0)
    samples = [(20.0, *c), (0.0, *a), (10.0, *b), (10.0, *geodetic(352, 0)), (0.0, *a)]
    tr = to_local_track(samples, froude_scale=1.0)
    np.testing.assert_array_equal(tr.t_s, [0.0, 10.0, 20.0])
    np.testing.assert_allclose(tr.x_n_m, [0.0, 351.0, 700.0], atol=1e-3)
    shifted = to_local_track(samples, origin=geodetic(-70, 0), froude_scale=70.0)
    np.testing.assert_allclose(shifted.x_n_m, [1.0, 6.0142857, 11.0], atol=1e-4)
    with pytest.raises(TrackError, match="span no time"):
        to_local_track([(5.0, *a), (5.0, *b)])
    with pytest.raises(TrackError):
        to_local_track([])


# ---------------------------------------------------------------------------------------------
# AIS NMEA

def checksum(body: str) -> str:
    c = 0
    for ch in body:
        c ^= ord(ch)
    return f"{c:02X}"


def position(mmsi: int, n_m: float, e_m: float, msg_type: int = 1, **extra) -> list[str]:
    lat, lon = geodetic(n_m, e_m) if n_m is not None else (91.0, 181.0)
    return encode_dict({"type": msg_type, "mmsi": mmsi, "lat": lat, "lon": lon, **extra},
                       talker_id="AI", sentence_type="VDM")


def split_in_two(sentence: str, seq_id: int) -> list[str]:
    """Re-send a one-sentence message as a two-sentence one (fragment boundary is free)."""
    fields = sentence.split("*")[0].split(",")
    payload, fill = fields[5], fields[6]
    bodies = [f"AIVDM,2,1,{seq_id},A,{payload[:10]},0", f"AIVDM,2,2,{seq_id},A,{payload[10:]},{fill}"]
    return [f"!{b}*{checksum(b)}" for b in bodies]


def tag(unix_s: float, extra: str = "s:rx1,") -> str:
    body = f"{extra}c:{unix_s:.0f}"
    return f"\\{body}*{checksum(body)}\\"


def test_nmea_import_with_timestamps_multipart_and_not_available(tmp_path):
    own, other = 244000001, 244000002
    t0 = 1_700_000_000
    two_part = split_in_two(position(own, 700.0, 0.0)[0], seq_id=3)
    static = encode_dict({"type": 5, "mmsi": own, "shipname": "SYNTHETIC TANKER"},
                         talker_id="AI", sentence_type="VDM", seq_id=4)
    assert len(static) == 2
    lines = [
        "$GPGGA,not,ais,so,skipped*00",
        f"{t0} {position(own, 0.0, 0.0)[0]}",
        f"{t0 + 10} {position(own, None, None)[0]}",             # 91/181: not available
        f"{t0 + 35} {position(other, 50.0, 50.0, msg_type=18)[0]}",
        f"{tag(t0 + 70)}{two_part[0]}",                           # tag block on part 1 only
        static[0],
        two_part[1],
        static[1],
        f"{tag(t0 + 140)}{position(own, 700.0, 700.0, msg_type=3)[0]}",
        f"{t0 + 210}\t{position(own, 700.0, 1400.0, msg_type=27)[0]}",
    ]
    p = write(tmp_path, "log.nmea", "\n".join(lines) + "\n")
    with pytest.raises(TrackError, match="2 vessels"):
        read_ais_nmea(p)
    samples = read_ais_nmea(p, mmsi=own)
    assert [s[0] - t0 for s in samples] == [0.0, 70.0, 140.0, 210.0]
    tr = to_local_track(samples)
    np.testing.assert_allclose(tr.t_s[1], 70 / SQRT70)
    # Class A/B positions are quantised to 1/10000 minute (0.19 m, 2.7 mm at 1:70); the
    # long-range type 27 only to 1/10 minute (185 m north, 2.6 m at 1:70)
    np.testing.assert_allclose(tr.x_n_m[:3], [0.0, 10.0, 10.0], atol=0.004)
    np.testing.assert_allclose(tr.y_e_m[:3], [0.0, 0.0, 10.0], atol=0.004)
    assert tr.x_n_m[3] == pytest.approx(10.0, abs=1.4) and tr.y_e_m[3] == pytest.approx(20.0, abs=1.0)
    assert len(read_ais_nmea(p, mmsi=other)) == 1


def test_nmea_time_from_utc_second_sequence(tmp_path):
    seconds = [10, 20, 50, 5, 30]        # 5 after 50: the next minute
    lines = [position(7, 10.0 * i, 0.0, second=s)[0] for i, s in enumerate(seconds)]
    p = write(tmp_path, "notime.nmea", "\n".join(lines) + "\n")
    assert [s[0] for s in read_ais_nmea(p)] == [10.0, 20.0, 50.0, 65.0, 90.0]
    lines.append(position(7, 60.0, 0.0, second=60)[0])     # 60 = time stamp not available
    p = write(tmp_path, "notime2.nmea", "\n".join(lines) + "\n")
    with pytest.raises(TrackError, match="no time available") as e:
        read_ais_nmea(p)
    assert e.value.line == 6


def test_nmea_errors(tmp_path):
    good = position(7, 0.0, 0.0)[0]
    bad_sum = good[:-2] + ("00" if good[-2:] != "00" else "11")
    cases = {
        "empty": ("", "no position reports", None),
        "checksum": (f"1 {good}\n2 {bad_sum}\n", "cannot decode", 2),
        "mixed time": (f"1 {good}\n{good}\n", "no timestamp", 2),
        "bad stamp": (f"yesterday {good}\n", "neither seconds", 1),
        "bad tag": (f"\\c:5*00\\{good}\n", "tag block checksum", 1),
        "fragment": (f"1 {split_in_two(good, 1)[0]}\n2 {good}\n", "missing fragments", 1),
        "malformed": ("!AIVDM,1,1,A\n", "malformed", 1),
    }
    for name, (body, words, line) in cases.items():
        p = write(tmp_path, f"{name.replace(' ', '_')}.nmea", body)
        with pytest.raises(TrackError, match=words) as e:
            read_ais_nmea(p)
        assert e.value.line == line, name


def test_cli_imports_csv_and_nmea(tmp_path, capsys):
    (la0, lo0), (la1, lo1) = geodetic(0, 0), geodetic(700, 0)
    src = write(tmp_path, "in.csv", f"t,lat,lon\n0,{la0},{lo0}\n70,{la1},{lo1}\n")
    out = tmp_path / "track.csv"
    assert ais_import.main([str(src), "--out", str(out)]) == 0
    tr = load_track_csv(out)
    assert tr.x_n_m[-1] == pytest.approx(10.0, abs=1e-4)
    assert tr.t_s[-1] == pytest.approx(70 / SQRT70, abs=1e-4)
    lines = [f"{100 + 70 * i} {position(9, 700.0 * i, 0.0)[0]}" for i in range(3)]
    src = write(tmp_path, "in.txt", "\n".join(lines) + "\n")
    assert ais_import.main([str(src), "--out", str(out), "--mmsi", "9", "--scale", "1"]) == 0
    assert load_track_csv(out).x_n_m[-1] == pytest.approx(1400.0, abs=0.5)
    assert ais_import.main([str(tmp_path / "missing.csv"), "--out", str(out)]) == 1
    assert "error:" in capsys.readouterr().err
