"""MAVLink as a sensor wire (autopilot/mavlink/external_nav.py): ODOMETRY, VISION_POSITION_ESTIMATE,
ATT_POS_MOCAP and GPS_INPUT as pymavlink packs and parses them, and bad ones of every kind."""
from __future__ import annotations

import math

import pytest

from autopilot.mavlink.external_nav import ExternalNavDecoder
from autopilot.mavlink.link import mavlink as mv
from autopilot.messages import FIX_RTK_FIXED
from autopilot.mission.geo import LocalFrame

FRAME = LocalFrame(63.4389, 10.399)
NAN21 = [math.nan] + [0.0] * 20


def _wire(msg):
    """Through MAVLink 2 bytes and back, as it arrives from a socket."""
    link = mv.MAVLink(None, srcSystem=42, srcComponent=197)
    return link.decode(bytearray(msg.pack(link)))


def _quat(yaw_rad: float):
    return [math.cos(yaw_rad / 2), 0.0, 0.0, math.sin(yaw_rad / 2)]


def _cov(var_x, var_y, var_yaw):
    cov = [0.0] * 21
    cov[0], cov[6], cov[20] = var_x, var_y, var_yaw
    return cov


def _odometry(x=1.5, y=-2.0, yaw=0.7, frame=mv.MAV_FRAME_LOCAL_NED, cov=None, quality=100, q=None):
    return mv.MAVLink_odometry_message(0, frame, mv.MAV_FRAME_BODY_FRD, x, y, 0.0, q or _quat(yaw), 0.0, 0.0, 0.0,
                                       0.0, 0.0, 0.0, cov or NAN21, NAN21, 0, 0, quality)


def test_odometry_is_a_position_and_a_heading_with_their_accuracy():
    dec = ExternalNavDecoder(FRAME, delay_s=0.01)
    out = dec.decode(_wire(_odometry(cov=_cov(1e-6, 4e-6, 1e-4))), 5.0)
    (s1, fix), (s2, heading) = out
    assert (s1, s2) == ("position", "heading") and fix.t_s == pytest.approx(4.99)
    assert (fix.x_n_m, fix.y_e_m) == pytest.approx((1.5, -2.0)) and fix.std_m == pytest.approx(0.002)
    assert heading.psi_rad == pytest.approx(0.7, abs=1e-6) and heading.std_rad == pytest.approx(0.01)


def test_vision_and_mocap_messages():
    dec = ExternalNavDecoder(FRAME)
    vision = _wire(mv.MAVLink_vision_position_estimate_message(0, 3.0, 4.0, 0.0, 0.0, 0.0, -2.5))
    mocap = _wire(mv.MAVLink_att_pos_mocap_message(0, _quat(3.1), 5.0, 6.0, 0.0))
    [(_, f1), (_, h1)] = dec.decode(vision, 1.0)
    [(_, f2), (_, h2)] = dec.decode(mocap, 2.0)
    assert (f1.x_n_m, f1.y_e_m, h1.psi_rad) == pytest.approx((3.0, 4.0, -2.5))
    assert (f2.x_n_m, f2.y_e_m, h2.psi_rad) == pytest.approx((5.0, 6.0, 3.1), abs=1e-6)
    assert math.isnan(f1.std_m)  # an all-zero covariance says nothing: the configured noise


def test_gps_input_goes_through_the_local_frame():
    dec = ExternalNavDecoder(FRAME)
    lat, lon = FRAME.to_global(7.0, -1.0)
    msg = _wire(mv.MAVLink_gps_input_message(0, 0, 0, 0, 0, FIX_RTK_FIXED, round(lat * 1e7), round(lon * 1e7), 0.0,
                                             0.5, 0.5, 0, 0, 0, 0.1, 0.02, 0.05, 14, 9000))
    (_, fix), (_, heading) = dec.decode(msg, 1.0)
    assert math.hypot(fix.x_n_m - 7.0, fix.y_e_m + 1.0) < 0.02
    assert fix.fix_type == FIX_RTK_FIXED and fix.satellites == 14 and fix.std_m == pytest.approx(0.02)
    assert heading.psi_rad == pytest.approx(math.pi / 2)


@pytest.mark.parametrize("msg, kind", [
    (_odometry(frame=mv.MAV_FRAME_LOCAL_FRD), "wrong_frame"),
    (_odometry(quality=-1), "no_fix"),
    (_odometry(x=math.nan), "not_finite"),
    (_odometry(q=[math.inf, 0.0, 0.0, 0.0]), "not_finite"),
    (_odometry(cov=_cov(-1.0, 0.0, 0.0)), "out_of_range"),
    (mv.MAVLink_gps_input_message(0, 0, 0, 0, 0, 2, 634389000, 103990000, 0, 1, 1, 0, 0, 0, 0, 1, 1, 8), "no_fix"),
    (mv.MAVLink_gps_input_message(0, 0, 0, 0, 0, 3, 950000000, 103990000, 0, 1, 1, 0, 0, 0, 0, 1, 1, 8),
     "out_of_range"),
])
def test_bad_messages_are_counted_and_never_samples(msg, kind):
    dec = ExternalNavDecoder(FRAME)
    assert dec.decode(_wire(msg), 1.0) == []
    assert dec.counters[kind] == 1 and dec.counters["positions"] == 0
