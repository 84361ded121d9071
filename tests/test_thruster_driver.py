"""ThrusterDriver's receive side on a real python-can bus (`virtual`, in this process): which
esc.Status and BatteryInfo it believes, and that a frame with a non-finite or implausible field is
counted by kind and never stored."""
from __future__ import annotations

import logging
import math
import time
import uuid

import can
import pytest

from autopilot.runtime.clock import MonotonicClock
from drivers.dronecan_codec import BatteryInfo, EscStatus, NodeStatus, encode_frames
from drivers.thruster_driver import ThrusterDriver

TIMEOUT_S = 10.0
NODE_IDS = (20, 21, 22, 23)
BATTERY_NODE = 30
MARKER_NODE = 99  # its NodeStatus marks how far the driver has read


def status(index: int, **fields) -> EscStatus:
    values = dict(error_count=0, voltage_v=12.0, current_a=1.5, temperature_k=300.0, rpm=600, power_rating_pct=10,
                  esc_index=index) | fields
    return EscStatus(**values)


def battery(**fields) -> BatteryInfo:
    values = dict(temperature_k=298.0, voltage_v=12.25, current_a=4.0, average_power_10s_w=49.0,
                  remaining_capacity_wh=30.0, full_charge_capacity_wh=60.0, hours_to_full_charge_h=0.0,
                  status_flags=1, state_of_health_pct=127, state_of_charge_pct=50, state_of_charge_pct_stdev=3,
                  model_name=b"test 3S") | fields
    return BatteryInfo(**values)


class Rig:
    """The driver on one end of a virtual bus, the test as the other nodes on the other end."""

    def __init__(self):
        channel = f"test-{uuid.uuid4().hex[:8]}"
        self.driver = ThrusterDriver(can.Bus(interface="virtual", channel=channel), 10, (0, 1, 2, 3), 100.0,
                                     MonotonicClock(), esc_node_ids=NODE_IDS, battery_node_id=BATTERY_NODE)
        self.nodes = can.Bus(interface="virtual", channel=channel)
        self._transfer_ids: dict = {}
        self._marks = 0
        self.driver.start()

    def send(self, message, node: int) -> None:
        key = (node, type(message))
        tid = self._transfer_ids.get(key, 0)
        self._transfer_ids[key] = (tid + 1) % 32
        for arbitration_id, data in encode_frames(message, node, tid):
            self.nodes.send(can.Message(arbitration_id=arbitration_id, data=data, is_extended_id=True))

    def deliver(self, message, node: int) -> None:
        """Send a message, then wait until the driver has taken it: frames are handled in order on
        one thread, so once a NodeStatus marker sent after it is stored, the message was handled."""
        self.send(message, node)
        self._marks += 1
        self.send(NodeStatus(self._marks, 0, 0, 0, 0), MARKER_NODE)
        deadline = time.monotonic() + TIMEOUT_S
        while not self._marked():
            assert time.monotonic() < deadline, "the driver did not take the frames"
            time.sleep(0.001)  # polls another thread's mailbox, with a deadline

    def _marked(self) -> bool:
        box = self.driver.node_status.get(MARKER_NODE)
        return box is not None and box.get()[0].uptime_s == self._marks

    def close(self) -> None:
        self.driver.close()
        self.nodes.shutdown()


@pytest.fixture
def rig():
    r = Rig()
    yield r
    r.close()


def stored(rig: Rig) -> list:
    return [mailbox.get()[0] for mailbox in rig.driver.esc_status]


def test_esc_status_counts_only_from_the_node_configured_for_its_thruster(rig, caplog):
    caplog.set_level(logging.WARNING, logger="autopilot.can")
    for index in range(4):  # node 99 claims every thruster; then ESC 20 claims the starboard one
        rig.deliver(status(index, rpm=999), 99)
    rig.deliver(status(1, rpm=998), 20)
    assert stored(rig) == [None] * 4 and rig.driver.status_times() == [None] * 4
    assert dict(rig.driver.foreign_esc_status) == {99: 4, 20: 1}
    for thruster, node in enumerate(NODE_IDS):
        rig.deliver(status(thruster, rpm=100 + thruster), node)
    assert [s.rpm for s in stored(rig)] == [100, 101, 102, 103]
    rig.deliver(status(2, rpm=555), 99)  # once heard, the rightful ESC's reading stays
    assert stored(rig)[2].rpm == 102 and rig.driver.foreign_esc_status[99] == 5
    warnings = [r.getMessage() for r in caplog.records if "claims ESC index" in r.getMessage()]
    assert len(warnings) == 2 and "node 99" in warnings[0] and "node 20 claims ESC index 1" in warnings[1]


def test_an_esc_index_that_is_not_ours_is_ignored_without_a_warning(rig, caplog):
    caplog.set_level(logging.WARNING, logger="autopilot.can")
    rig.deliver(status(7), 40)
    assert stored(rig) == [None] * 4 and not rig.driver.foreign_esc_status and not caplog.records


FLOAT_FIELDS = ("voltage_v", "current_a", "temperature_k")


@pytest.mark.parametrize("field", FLOAT_FIELDS)
def test_a_nan_esc_status_field_is_unknown_and_the_esc_is_alive(rig, field):
    """The DSDL: "Unknown fields should be set to NAN" (an ESC without a temperature sensor)."""
    rig.deliver(status(0, rpm=321, **{field: math.nan}), 20)
    got = stored(rig)[0]
    assert got is not None and got.rpm == 321 and math.isnan(getattr(got, field))
    assert not rig.driver.bad_values and rig.driver.bad_frames == 0


@pytest.mark.parametrize("value", [math.inf, -math.inf], ids=["inf", "-inf"])
@pytest.mark.parametrize("field", FLOAT_FIELDS)
def test_an_infinite_esc_status_field_is_counted_and_never_stored(rig, field, value):
    rig.deliver(status(0, **{field: value}), 20)
    assert stored(rig)[0] is None
    kind = f"esc_status_{field}_not_finite"
    assert rig.driver.bad_values == {kind: 1} and rig.driver.bad_frame_kinds() == {kind: 1}
    assert rig.driver.bad_frames == 1
    rig.deliver(status(0), 20)  # the next good one is taken
    assert stored(rig)[0] == status(0)


@pytest.mark.parametrize("field, value", [
    ("voltage_v", -0.5), ("voltage_v", 150.0), ("current_a", 600.0), ("current_a", -600.0),
    ("temperature_k", 20.0), ("temperature_k", 600.0), ("rpm", 120_000), ("rpm", -120_000), ("esc_index", 25)])
def test_an_implausible_esc_status_field_is_counted_and_never_stored(rig, field, value):
    node = 20 if field != "esc_index" else 23
    rig.deliver(status(0, **{field: value}), node)
    assert stored(rig) == [None] * 4
    assert rig.driver.bad_frame_kinds() == {f"esc_status_{field}_out_of_range": 1}


def test_the_integer_fields_at_the_ends_of_their_wire_ranges_are_believed(rig):
    """error_count (uint32) and power_rating_pct (0..127 % in the DSDL) have no implausible values."""
    edge = status(0, error_count=2**32 - 1, power_rating_pct=127, rpm=-100_000, voltage_v=0.0)
    rig.deliver(edge, 20)
    assert stored(rig)[0] == edge and not rig.driver.bad_values


def test_battery_info_counts_only_from_the_battery_monitor_and_only_when_plausible(rig):
    rig.deliver(battery(voltage_v=11.0), 31)
    assert rig.driver.battery.get()[0] is None and dict(rig.driver.foreign_battery_info) == {31: 1}
    rig.deliver(battery(), BATTERY_NODE)
    assert rig.driver.battery.get()[0] == battery()
    for field, value, problem in [("voltage_v", math.inf, "not_finite"), ("current_a", -math.inf, "not_finite"),
                                  ("hours_to_full_charge_h", -1.0, "out_of_range"),
                                  ("state_of_charge_pct", 101, "out_of_range"),
                                  ("state_of_health_pct", 120, "out_of_range"),
                                  ("status_flags", 1024, "out_of_range")]:
        rig.deliver(battery(**{field: value}), BATTERY_NODE)
        assert rig.driver.bad_values[f"battery_info_{field}_{problem}"] == 1, field
    assert rig.driver.battery.get()[0] == battery()  # the last good one, untouched
