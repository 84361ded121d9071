"""The DroneCAN GNSS/compass backend behind the real thruster driver on a python-can `virtual` bus:
what becomes a sample (and where it lands), and that a frame from the wrong node, with a NaN or an
out-of-range field, or cut short on the bus is counted and never a sample."""
from __future__ import annotations

import logging
import math
import time
import uuid

import can
import pytest

from autopilot.config import ConfigError, load_config
from autopilot.messages import FIX_2D, FIX_3D, FIX_DGPS, FIX_RTK_FIXED, FIX_RTK_FLOAT
from autopilot.mission.geo import LocalFrame
from autopilot.runtime.clock import MonotonicClock
from autopilot.common.mailbox import Mailbox
from drivers.dronecan_codec import (AhrsSolution, EcefPositionVelocity, EscStatus, Fix2, MagneticFieldStrength2, NodeStatus,
                                    encode_frames)
from drivers.dronecan_sensors import CanSensors, fix_type, horizontal_std_m, mag_heading, open_can_sensors, quaternion_yaw
from drivers.sensor_intake import SampleIntake
from drivers.thruster_driver import ThrusterDriver
from simulator.can_sensors import CanSensorNodes

TIMEOUT_S = 10.0
GNSS_NODE, COMPASS_NODE, MARKER_NODE = 40, 41, 99
ORIGIN = (63.4389, 10.3990)
DELAY_S = 0.2


def fix(**fields) -> Fix2:
    """An RTK-fixed solution 10 m north and 5 m east of the origin (1e-8 degrees on the wire)."""
    lat, lon = LocalFrame(*ORIGIN).to_global(10.0, 5.0)
    values = dict(latitude_deg_1e8=round(lat * 1e8), longitude_deg_1e8=round(lon * 1e8), status=3, mode=2,
                  sub_mode=1, sats_used=18, covariance=(0.0004, 0.0001, 0.001, 0.01, 0.01, 0.01), pdop=1.5) | fields
    return Fix2(**values)


class Rig:
    """Driver + CAN sensor backend + intake on one end of a virtual bus; the test is the other nodes."""

    def __init__(self, heading="mag", first_fix=False, **kwargs):
        channel = f"test-{uuid.uuid4().hex[:8]}"
        self.clock = MonotonicClock()
        self.mailboxes = {name: Mailbox() for name in ("position", "heading", "yaw_rate")}
        self.intake = SampleIntake(self.mailboxes, self.clock, max_age_s=5.0)
        self.frame = LocalFrame(*ORIGIN, first_fix=first_fix)
        self.sensors = CanSensors(self.frame, self.intake, self.clock, gnss_node_id=GNSS_NODE, heading=heading,
                                  heading_node_id=COMPASS_NODE, delay_s=DELAY_S, mag_std_rad=0.03, **kwargs)
        self.driver = ThrusterDriver(can.Bus(interface="virtual", channel=channel), 10, (0, 1, 2, 3), 100.0,
                                     self.clock, esc_node_ids=(20, 21, 22, 23), on_sensor=self.sensors.take)
        self.nodes = can.Bus(interface="virtual", channel=channel)
        self._tids: dict = {}
        self._marks = 0
        self.driver.start()

    def send_frames(self, frames) -> None:
        for arbitration_id, data in frames:
            self.nodes.send(can.Message(arbitration_id=arbitration_id, data=data, is_extended_id=True))

    def frames(self, message, node: int):
        key = (node, type(message))
        tid = self._tids.get(key, 0)
        self._tids[key] = (tid + 1) % 32
        return encode_frames(message, node, tid)

    def deliver(self, message, node: int):
        """Send a message, wait until the driver's thread has handled it (a NodeStatus marker sent
        after it is stored); the position and heading mailboxes' latest (sample, put time)."""
        sent_s = self.clock.now_s()
        self.send_frames(self.frames(message, node) if not isinstance(message, list) else message)
        self._marks += 1
        self.send_frames(encode_frames(NodeStatus(self._marks, 0, 0, 0, 0), MARKER_NODE, self._marks % 32))
        deadline = time.monotonic() + TIMEOUT_S
        while (box := self.driver.node_status.get(MARKER_NODE)) is None or box.get()[0].uptime_s != self._marks:
            assert time.monotonic() < deadline, "the driver did not take the frames"
            time.sleep(0.001)  # polls another thread's mailbox, with a deadline
        self.sent_s = sent_s
        return self.mailboxes["position"].get()[0], self.mailboxes["heading"].get()[0]

    def close(self) -> None:
        self.driver.close()
        self.nodes.shutdown()


@pytest.fixture
def rig():
    r = Rig()
    yield r
    r.close()


# ---------------------------------------------------------------- position
def test_a_fix2_from_the_receiver_becomes_a_position_in_the_local_frame(rig):
    before_s = rig.clock.now_s()
    position, _ = rig.deliver(fix(), GNSS_NODE)
    assert position is not None
    assert position.x_n_m == pytest.approx(10.0, abs=0.002) and position.y_e_m == pytest.approx(5.0, abs=0.002)
    assert position.fix_type == FIX_RTK_FIXED and position.satellites == 18
    assert position.std_m == pytest.approx(0.02, rel=1e-3)  # the worse of north (0.0004 m^2) and east
    # Stamped at the first frame's arrival less gnss.delay_s.
    assert before_s - DELAY_S <= position.t_s <= rig.clock.now_s() - DELAY_S
    assert rig.sensors.kinds["positions"] == 1 and rig.intake.received["position"] == 1
    assert rig.driver.bad_frames == 0 and not rig.driver.bad_values  # sensor frames are not the ESCs' business


def test_first_fix_sets_the_origin():
    r = Rig(first_fix=True)
    try:
        position, _ = r.deliver(fix(), GNSS_NODE)
        assert abs(position.x_n_m) < 1e-6 and abs(position.y_e_m) < 1e-6  # the first fix is the origin
        lat, lon = LocalFrame(*ORIGIN).to_global(10.0, 5.0)
        assert r.frame.lat0_deg == pytest.approx(lat, abs=1e-8) and r.frame.lon0_deg == pytest.approx(lon, abs=1e-8)
        lat2, lon2 = LocalFrame(*ORIGIN).to_global(11.0, 5.0)
        position, _ = r.deliver(fix(latitude_deg_1e8=round(lat2 * 1e8), longitude_deg_1e8=round(lon2 * 1e8)),
                                GNSS_NODE)
        assert position.x_n_m == pytest.approx(1.0, abs=0.003) and abs(position.y_e_m) < 0.003
    finally:
        r.close()


@pytest.mark.parametrize("status, mode, sub_mode, expected", [
    (0, 0, 0, None), (1, 0, 0, None), (2, 0, 0, FIX_2D), (3, 0, 0, FIX_3D), (3, 1, 0, FIX_DGPS), (3, 1, 1, FIX_DGPS),
    (3, 2, 0, FIX_RTK_FLOAT), (3, 2, 1, FIX_RTK_FIXED), (3, 2, 5, FIX_RTK_FLOAT), (3, 3, 0, FIX_DGPS)])
def test_fix_type_from_status_mode_and_sub_mode(status, mode, sub_mode, expected):
    assert fix_type(status, mode, sub_mode) == expected


@pytest.mark.parametrize("covariance, std_m", [
    ((), math.nan), ((0.25,), 0.5), ((0.04, 0.09, 1.0, 0.1, 0.1, 0.1), 0.3),
    (tuple([0.01] + [0.5] * 5 + [0.04] + [0.5] * 14), 0.2),           # upper triangle: diagonal at 0, 6, 11, ...
    (tuple(0.16 if i in (0, 7) else 0.9 if i % 7 == 0 else 0.5 for i in range(36)), 0.4)])  # full: 0, 7, 14, ...
def test_horizontal_accuracy_from_each_covariance_layout(covariance, std_m):
    got = horizontal_std_m(covariance)
    assert (math.isnan(got) and math.isnan(std_m)) or got == pytest.approx(std_m)


def test_a_fix_without_covariance_has_no_accuracy_and_is_still_a_position(rig):
    position, _ = rig.deliver(fix(covariance=()), GNSS_NODE)
    assert position is not None and math.isnan(position.std_m)


def test_no_fix_is_counted_and_names_the_rejection_and_a_2d_fix_is_refused_by_the_intake(rig):
    position, _ = rig.deliver(fix(status=0), GNSS_NODE)
    assert position is None and rig.sensors.kinds["no_fix"] == 1
    assert rig.intake.latest_rejection["position"] == "no fix"
    position, _ = rig.deliver(fix(status=2), GNSS_NODE)
    assert position is None and rig.intake.rejected["position"]["no fix"] == 2


def test_fix2_from_another_node_is_counted_by_node_logged_once_and_never_a_sample(rig, caplog):
    caplog.set_level(logging.WARNING, logger="autopilot.sensors")
    for _ in range(3):
        position, _ = rig.deliver(fix(), 77)
    assert position is None and rig.sensors.kinds["foreign_fix2"] == 3
    assert rig.sensors.counters()["foreign"] == {"fix2 from node 77": 3}
    assert len([r for r in caplog.records if "fix2 from node 77" in r.getMessage()]) == 1
    assert rig.sensors.kinds["positions"] == 0 and rig.intake.received["position"] == 0


@pytest.mark.parametrize("fields, kind", [
    (dict(latitude_deg_1e8=90 * 10**8 + 1), "fix2_latitude_out_of_range"),
    (dict(latitude_deg_1e8=-(2**36)), "fix2_latitude_out_of_range"),
    (dict(longitude_deg_1e8=180 * 10**8 + 1), "fix2_longitude_out_of_range"),
    (dict(mode=7), "fix2_mode_out_of_range"),
    (dict(ned_velocity_mps=(math.nan, 0.0, 0.0)), "fix2_ned_velocity_not_finite"),
    (dict(ned_velocity_mps=(0.0, 1e6, 0.0)), "fix2_ned_velocity_out_of_range"),
    (dict(covariance=(math.nan, 0.0001, 0.001, 0.01, 0.01, 0.01)), "fix2_covariance_not_finite"),
    (dict(covariance=(math.inf,)), "fix2_covariance_not_finite"),
    (dict(covariance=(-0.0004, 0.0001, 0.001, 0.01, 0.01, 0.01)), "fix2_covariance_out_of_range"),
    (dict(covariance=(0.0004, 0.0001)), "fix2_covariance_bad_layout"),
    (dict(pdop=math.nan), "fix2_pdop_not_finite"),
    (dict(pdop=-1.0), "fix2_pdop_out_of_range"),
    (dict(ecef=EcefPositionVelocity((math.inf, 0.0, 0.0))), "fix2_ecef_velocity_not_finite"),
])
def test_a_fix2_with_a_bad_field_is_counted_by_kind_and_never_a_sample(rig, fields, kind):
    position, _ = rig.deliver(fix(**fields), GNSS_NODE)
    assert position is None and rig.sensors.kinds[kind] == 1
    assert rig.sensors.kinds["positions"] == 0 and rig.intake.received["position"] == 0
    position, _ = rig.deliver(fix(), GNSS_NODE)  # the next good one is taken
    assert position is not None and rig.sensors.kinds["positions"] == 1


def test_a_fix2_cut_short_on_the_bus_is_never_a_sample(rig):
    frames = rig.frames(fix(), GNSS_NODE)
    assert len(frames) == 10
    position, _ = rig.deliver(frames[:7], GNSS_NODE)  # 7 of 10 frames, then a new transfer starts
    assert position is None
    position, _ = rig.deliver(fix(), GNSS_NODE)
    assert position is not None and rig.driver.reassembler.counters["incomplete"] == 1
    assert rig.sensors.kinds["fixes"] == 1
    corrupted = rig.frames(fix(), GNSS_NODE)
    corrupted[4] = (corrupted[4][0], bytes([corrupted[4][1][0] ^ 1]) + corrupted[4][1][1:])
    before = rig.mailboxes["position"].count
    rig.deliver(corrupted, GNSS_NODE)
    assert rig.mailboxes["position"].count == before and rig.driver.reassembler.counters["bad_crc"] == 1


# ---------------------------------------------------------------- compass and AHRS
@pytest.mark.parametrize("field, hard_iron, declination_deg, mount_deg, heading_deg", [
    ((0.14, 0.0, 0.5), (0, 0, 0), 0.0, 0.0, 0.0),           # x axis at magnetic north
    ((0.0, -0.14, 0.5), (0, 0, 0), 0.0, 0.0, 90.0),         # east: the field comes from port (-y)
    ((0.0, 0.14, 0.5), (0, 0, 0), 0.0, 0.0, -90.0),         # west
    ((-0.14, 0.0, 0.5), (0, 0, 0), 0.0, 0.0, 180.0),        # south
    ((0.1, -0.1, 0.5), (0, 0, 0), 4.5, 0.0, 49.5),          # magnetic 45 plus 4.5 east declination
    ((0.15, 0.1, 0.6), (0.05, 0.1, 0.1), 0.0, 0.0, 0.0),    # hard iron removed first
    ((0.14, 0.0, 0.5), (0, 0, 0), 0.0, -12.0, 12.0),        # sensor 12 degrees to port of the bow
])
def test_compass_heading_by_hand(field, hard_iron, declination_deg, mount_deg, heading_deg):
    psi, horizontal = mag_heading(field, hard_iron, math.radians(declination_deg), math.radians(mount_deg))
    assert abs(math.remainder(math.degrees(psi) - heading_deg, 360.0)) < 1e-9 and -math.pi <= psi <= math.pi
    assert horizontal == pytest.approx(math.hypot(field[0] - hard_iron[0], field[1] - hard_iron[1]))


@pytest.mark.parametrize("psi_deg", [-179.0, -120.0, -45.0, 0.0, 30.0, 90.0, 135.0, 179.5])
def test_the_simulated_compass_and_ahrs_read_back_as_the_heading_through_the_bus(psi_deg):
    cfg = load_config(overrides=["heading.source=dronecan_mag", "heading.declination_deg=-7.5",
                                 "heading.mount_yaw_deg=20", "heading.hard_iron_ga=[-0.2, 0.15, 0.3]"])
    nodes = CanSensorNodes(cfg, LocalFrame(*ORIGIN))
    r = Rig(declination_rad=math.radians(-7.5), mount_yaw_rad=math.radians(20.0), hard_iron_ga=(-0.2, 0.15, 0.3))
    try:
        assert nodes.heading_node_id == COMPASS_NODE
        _, heading = r.deliver(nodes.heading_frames(math.radians(psi_deg)), COMPASS_NODE)
        # float16 holds the 0.14 G field to about 1e-4 G: 0.05 degrees.
        assert abs(math.degrees(math.remainder(heading.psi_rad - math.radians(psi_deg), 2 * math.pi))) < 0.1
        assert heading.std_rad == 0.03
    finally:
        r.close()


def test_compass_readings_from_another_node_sensor_or_too_weak_are_counted_never_a_sample(rig):
    good = MagneticFieldStrength2((0.14, 0.0, 0.5))
    _, heading = rig.deliver(good, 42)
    assert heading is None and rig.sensors.kinds["foreign_compass"] == 1
    _, heading = rig.deliver(MagneticFieldStrength2((0.14, 0.0, 0.5), sensor_id=1), COMPASS_NODE)
    assert heading is None and rig.sensors.kinds["other_sensor_id"] == 1
    _, heading = rig.deliver(MagneticFieldStrength2((0.01, 0.005, 0.5)), COMPASS_NODE)
    assert heading is None and rig.sensors.kinds["weak_field"] == 1
    for field, kind in [((math.nan, 0.0, 0.5), "mag_field_not_finite"), ((0.14, 0.0, 40.0), "mag_field_out_of_range")]:
        _, heading = rig.deliver(MagneticFieldStrength2(field), COMPASS_NODE)
        assert heading is None and rig.sensors.kinds[kind] == 1
    _, heading = rig.deliver(good, COMPASS_NODE)
    assert heading is not None and heading.psi_rad == 0.0 and rig.sensors.kinds["headings"] == 1
    assert rig.intake.received["heading"] == 1


def test_ahrs_solution_yaw_from_the_quaternion_and_its_checks():
    r = Rig(heading="ahrs", mount_yaw_rad=math.radians(10.0))
    try:
        half = math.radians(100.0) / 2  # 100 degrees of yaw, 10 of them the mounting
        _, heading = r.deliver(AhrsSolution((0.0, 0.0, math.sin(half), math.cos(half)),
                                            orientation_covariance=(0.0004, 0.0004, 0.0009)), COMPASS_NODE)
        assert math.degrees(heading.psi_rad) == pytest.approx(90.0, abs=0.05)
        assert heading.std_rad == pytest.approx(0.03, rel=1e-3)  # the yaw variance of the covariance
        before = r.mailboxes["heading"].count
        for q, kind in [((0.0, 0.0, 0.5, 0.5), "ahrs_solution_orientation_not_normalised"),
                        ((math.nan, 0.0, 0.0, 1.0), "ahrs_solution_orientation_not_finite")]:
            r.deliver(AhrsSolution(q), COMPASS_NODE)
            assert r.sensors.kinds[kind] == 1
        r.deliver(MagneticFieldStrength2((0.14, 0.0, 0.5)), COMPASS_NODE)  # not what heading.source reads
        assert r.mailboxes["heading"].count == before and r.sensors.kinds["compass"] == 0
    finally:
        r.close()


@pytest.mark.parametrize("yaw_deg", [-170.0, -90.0, 0.0, 45.0, 180.0])
def test_quaternion_yaw_with_roll_and_pitch(yaw_deg):
    """ZYX Euler angles to a quaternion by hand: the yaw comes back whatever the small roll and pitch."""
    y, p, r = (math.radians(a) / 2 for a in (yaw_deg, 4.0, -3.0))
    w = math.cos(r) * math.cos(p) * math.cos(y) + math.sin(r) * math.sin(p) * math.sin(y)
    x = math.sin(r) * math.cos(p) * math.cos(y) - math.cos(r) * math.sin(p) * math.sin(y)
    yq = math.cos(r) * math.sin(p) * math.cos(y) + math.sin(r) * math.cos(p) * math.sin(y)
    z = math.cos(r) * math.cos(p) * math.sin(y) - math.sin(r) * math.sin(p) * math.cos(y)
    got = math.degrees(quaternion_yaw((x, yq, z, w)))
    assert abs(math.remainder(got - yaw_deg, 360.0)) < 1e-9


# ---------------------------------------------------------------- config
def test_which_sources_are_on_the_can_bus():
    assert open_can_sensors(load_config(), None, None, None) is None
    both = open_can_sensors(load_config(overrides=["gnss.source=dronecan", "heading.source=dronecan_mag"]),
                            None, None, None)
    assert both.gnss_node_id == 40 and both.heading == "mag" and both.heading_node_id == 41
    # A CAN compass is not on the gnss wire: it goes with NMEA (or any other) positions.
    compass = open_can_sensors(load_config(overrides=["gnss.source=nmea_serial", "heading.source=dronecan_mag"]),
                               None, None, None)
    assert compass.gnss_node_id is None and compass.heading == "mag"


def test_config_refuses_a_wire_heading_without_its_wire_and_a_node_id_twice():
    with pytest.raises(ConfigError, match="heading.source.*gnss.source is 'dronecan'"):
        load_config(overrides=["gnss.source=dronecan", "heading.source=nmea"])
    with pytest.raises(ConfigError, match="gnss.can_node_id 21 is also the node id of an ESC"):
        load_config(overrides=["gnss.source=dronecan", "gnss.can_node_id=21"])
    with pytest.raises(ConfigError, match="heading.can_node_id 10 is also the node id of the autopilot"):
        load_config(overrides=["heading.source=dronecan_mag", "heading.can_node_id=10"])
    # Unused, a node id clashes with nothing; a combined GNSS/compass module has one node.
    assert load_config(overrides=["gnss.can_node_id=21"]).gnss.can_node_id == 21
    assert load_config(overrides=["gnss.source=dronecan", "heading.source=dronecan_mag",
                                  "heading.can_node_id=40"]).heading.can_node_id == 40


def test_a_failing_sensor_backend_is_counted_and_the_esc_status_still_arrives():
    """The CAN receive thread serves the ESCs first: a sensor backend that raises must not stop it."""
    r = Rig()
    calls = []

    def broken(decoded):
        calls.append(decoded)
        raise RuntimeError("a bug")
    r.driver.on_sensor = broken
    try:
        r.deliver(fix(), GNSS_NODE)
        r.deliver(fix(), GNSS_NODE)
        assert len(calls) == 2 and r.driver.bad_frame_kinds() == {"sensor_backend_error": 2}
        r.deliver(EscStatus(0, 12.0, 1.0, 300.0, 600, 10, 0), 20)
        assert r.driver.esc_status[0].get()[0] is not None  # the thread lives on
    finally:
        r.close()


def test_the_demos_dronecan_settings_are_a_valid_config(tmp_path):
    from autopilot.offline.demo import sensor_setup

    overrides, endpoints = sensor_setup("dronecan", tmp_path)
    cfg = load_config(overrides=overrides)
    assert endpoints == []  # the module is on the CAN bus, not the ground link
    assert (cfg.gnss.source, cfg.heading.source, cfg.heading.mag_std_rad) == ("dronecan", "dronecan_mag",
                                                                            cfg.estimator.heading_std_rad)
