"""The autopilot's side of the thrusters: shaft speeds out as DroneCAN esc.RawCommand, ESC
status (and a battery monitor's BatteryInfo) back into mailboxes. States: configured -> active ->
faulted (a bus error); any state can stop the thrusters with `stop()`.

Trust no frame: an esc.Status counts for a thruster only when it comes from the node configured
for that thruster (`esc.node_ids`) and claims that thruster's index (`esc.indices`); another node
claiming one of our indices is counted and logged once per node, never believed. BatteryInfo counts
only from `esc.battery_node_id`. A message with a non-finite or implausible field
(drivers/can_checks.py) is a bad frame, counted by kind, never stored. A GNSS receiver's or
compass's transfers on the same bus go to `on_sensor` (drivers/dronecan_sensors.py), which checks
and counts them itself; without one they are ignored.
"""
from __future__ import annotations

import logging
import threading
from collections import Counter

import can

from autopilot.common.mailbox import Mailbox
from drivers.can_checks import bad_field
from drivers.dronecan_codec import (AhrsSolution, BatteryInfo, EscStatus, Fix2, MagneticFieldStrength2, NodeStatus,
                                    RawCommand, TransferReassembler, encode_frames, rps_to_raw)

log = logging.getLogger("autopilot.can")

CONFIGURED, ACTIVE, FAULTED = "configured", "active", "faulted"
SENSOR_MESSAGES = (Fix2, MagneticFieldStrength2, AhrsSolution)


class ThrusterDriver:
    def __init__(self, bus: can.BusABC, node_id: int, esc_indices, full_scale_rps: float, clock, *, esc_node_ids,
                 battery_node_id: int = 0, on_sensor=None):
        self.bus = bus
        self.node_id = int(node_id)
        self.esc_indices = tuple(int(i) for i in esc_indices)
        self.esc_node_ids = tuple(int(n) for n in esc_node_ids)  # one per thruster, in thruster order
        if len(self.esc_node_ids) != len(self.esc_indices):
            raise ValueError(f"{len(self.esc_indices)} ESC indices but {len(self.esc_node_ids)} ESC node ids")
        self._node_by_index = dict(zip(self.esc_indices, self.esc_node_ids))
        self.battery_node_id = int(battery_node_id)  # 0: no battery monitor is expected
        self.on_sensor = on_sensor  # called with each sensor transfer (Decoded), on the receive thread
        self.full_scale_rps = float(full_scale_rps)
        self.clock = clock
        self.state = CONFIGURED
        self.frames_tx = 0
        self.frames_rx = 0
        self.send_errors = 0
        self.recv_errors = 0
        # Kept apart: the receive thread's error (ENETDOWN on a read) must not become the text of
        # the send fault the daemon reports.
        self.last_send_error = ""
        self.last_recv_error = ""
        self.reassembler = TransferReassembler()
        # Per thruster: the latest esc.Status, stamped with its receive time on our clock.
        self.esc_status = [Mailbox() for _ in self.esc_indices]
        self.node_status: dict[int, Mailbox] = {}
        self.battery = Mailbox()  # the battery monitor's latest BatteryInfo
        self.bad_values: Counter = Counter()  # decoded, but a field not finite or out of range, by kind
        self.foreign_esc_status: Counter = Counter()  # esc.Status claiming our index from another node, by node
        self.foreign_battery_info: Counter = Counter()  # BatteryInfo from a node other than the monitor's
        self._transfer_id = 0
        self._stop = threading.Event()
        self._rx_thread: threading.Thread | None = None

    # -- transmit --------------------------------------------------------------------------
    def send(self, n_rps) -> bool:
        """Command shaft speeds (rev/s, one per thruster). False if the bus refused."""
        raw = [0] * (max(self.esc_indices) + 1)
        for index, n in zip(self.esc_indices, n_rps):
            raw[index] = rps_to_raw(float(n), self.full_scale_rps)
        frames = encode_frames(RawCommand(tuple(raw)), self.node_id, self._transfer_id)
        self._transfer_id = (self._transfer_id + 1) % 32
        try:
            for arbitration_id, data in frames:
                self.bus.send(can.Message(arbitration_id=arbitration_id, data=data, is_extended_id=True))
                self.frames_tx += 1
        except (can.CanError, OSError) as exc:  # e.g. ENETDOWN: the interface is down
            self.send_errors += 1
            self.last_send_error = str(exc)
            self.state = FAULTED
            return False
        self.state = ACTIVE
        return True

    def stop(self, repeats: int = 3) -> None:
        """Zero thrust, sent a few times: one lost frame must not leave a motor running."""
        for _ in range(repeats):
            self.send([0.0] * len(self.esc_indices))

    # -- receive -----------------------------------------------------------------------------
    def start(self) -> None:
        self._rx_thread = threading.Thread(target=self._receive, name="can-rx", daemon=True)
        self._rx_thread.start()

    def _receive(self) -> None:
        while not self._stop.is_set():
            try:
                msg = self.bus.recv(timeout=0.05)
            except (can.CanError, OSError) as exc:
                # SocketCAN reports an interface going down (ENETDOWN) once on each socket; the
                # socket stays bound and receives again once it is up: keep polling.
                self.recv_errors += 1
                self.last_recv_error = str(exc)
                self._stop.wait(0.05)  # no busy loop should an error repeat
                continue
            if msg is not None:
                self._frame(msg)

    def receive_pending(self, now_s: float | None = None) -> int:
        """Take every frame already waiting on the bus, on the caller's thread, without blocking
        (in-process, instead of the receive thread); how many there were."""
        n = 0
        while (msg := self.bus.recv(timeout=0.0)) is not None:
            self._frame(msg)
            n += 1
        return n

    def _frame(self, msg) -> None:
        self.frames_rx += 1
        decoded = self.reassembler.feed(msg.arbitration_id, bytes(msg.data), msg.is_extended_id, self.clock.now_s())
        if decoded is not None:
            self._take(decoded, self.clock.now_s())

    def _take(self, decoded, now_s: float) -> None:
        """Store one decoded transfer where it belongs, if it is believable and from whom it must be."""
        message, source = decoded.message, decoded.source_node_id
        if isinstance(message, SENSOR_MESSAGES):
            if self.on_sensor is not None:
                try:
                    self.on_sensor(decoded)
                except Exception:  # a sensor backend's bug must not silence the ESCs' receive thread
                    if not self.bad_values["sensor_backend_error"]:
                        log.exception("CAN: the sensor backend failed on node %d's %s (counted in "
                                      "can_bad_frame_kinds)", source, type(message).__name__)
                    self.bad_values["sensor_backend_error"] += 1
            return
        kind = bad_field(message)
        if kind is not None:
            if not self.bad_values[kind]:
                log.warning("CAN: node %d sent %s (dropped; counted in can_bad_frame_kinds)", source, kind)
            self.bad_values[kind] += 1
            return
        if isinstance(message, EscStatus):
            expected = self._node_by_index.get(message.esc_index)
            if expected is None:
                return  # another ESC on the bus, not one of ours
            if source != expected:
                if not self.foreign_esc_status[source]:
                    log.warning("CAN: node %d claims ESC index %d, which is node %d's: ignored", source,
                                message.esc_index, expected)
                self.foreign_esc_status[source] += 1
                return
            self.esc_status[self.esc_indices.index(message.esc_index)].put(message, now_s)
        elif isinstance(message, BatteryInfo):
            if source != self.battery_node_id:
                if not self.foreign_battery_info[source]:
                    log.warning("CAN: BatteryInfo from node %d, not the battery monitor (esc.battery_node_id = %d): "
                                "ignored", source, self.battery_node_id)
                self.foreign_battery_info[source] += 1
                return
            self.battery.put(message, now_s)
        elif isinstance(message, NodeStatus):
            self.node_status.setdefault(source, Mailbox()).put(message, now_s)

    def status_times(self) -> list[float | None]:
        """Receive time of each thruster's latest esc.Status (None: never heard)."""
        return [mailbox.get()[1] for mailbox in self.esc_status]

    @property
    def bad_frames(self) -> int:
        return self.reassembler.bad_frames + sum(dict(self.bad_values).values())  # a copy: the rx thread adds kinds

    def bad_frame_kinds(self) -> dict[str, int]:
        """Every kind of frame counted and ignored: the reassembler's and the implausible values."""
        kinds = {k: v for k, v in self.reassembler.counters.items() if v and k != "decoded"}
        kinds.update(self.bad_values)
        return kinds

    def close(self) -> None:
        self._stop.set()
        if self._rx_thread is not None:
            self._rx_thread.join(timeout=1.0)
        self.bus.shutdown()
