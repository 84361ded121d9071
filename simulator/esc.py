"""Emulated DroneCAN ESC nodes, simulated at the wire: they decode the same esc.RawCommand frames
a real ESC would, drive the plant's shaft-speed targets, stop their motor when commands stop,
and answer with esc.Status and NodeStatus frames. They share one battery (simulator/battery.py):
each reports its bus voltage and its own current, which grows with its thrust.
"""
from __future__ import annotations

import threading

from drivers.dronecan_codec import (EscStatus, NodeStatus, RawCommand, TransferReassembler, encode_frames,
                                    raw_to_rps)

HEALTH_OK, HEALTH_WARNING = 0, 1
MODE_OPERATIONAL = 0
BUS_VOLTAGE_V = 12.0  # what status_frames reports when no battery voltage is given
AMPS_PER_NEWTON = 2.0  # an ESC's current per newton of its thruster's thrust (either sign)
MAX_CURRENT_A = 100.0
ROOM_TEMPERATURE_K = 293.15


class EscBank:
    """One emulated ESC per thruster. Thread-safe: frames arrive on the CAN receive thread."""

    def __init__(self, esc_cfg, thruster_names, clock):
        self.names = tuple(thruster_names)
        self.indices = tuple(esc_cfg.indices)
        self.node_ids = tuple(esc_cfg.node_ids)
        self.full_scale_rps = float(esc_cfg.full_scale_rps)
        self.command_timeout_s = float(esc_cfg.command_timeout_s)
        self.clock = clock
        self.reassembler = TransferReassembler()
        self.targets_rps = [0.0] * len(self.names)
        self.last_command_s: float | None = None
        self.commands_rx = 0
        self.timeouts = 0
        self.timed_out = True  # no command yet: motors stopped
        self.cut_after_s: float | None = None  # command age when the last timeout cut the motors
        self._start_s = clock.now_s()
        self._transfer_ids = [0] * len(self.names)
        self._node_transfer_ids = [0] * len(self.names)
        self._lock = threading.Lock()

    def on_frame(self, arbitration_id: int, data: bytes, is_extended: bool) -> None:
        decoded = self.reassembler.feed(arbitration_id, data, is_extended, self.clock.now_s())
        if decoded is None or not isinstance(decoded.message, RawCommand):
            return
        cmd = decoded.message.cmd
        with self._lock:
            # An ESC whose index is beyond the array gets no command: it stops (DroneCAN rule).
            self.targets_rps = [raw_to_rps(cmd[i], self.full_scale_rps) if i < len(cmd) else 0.0 for i in self.indices]
            self.last_command_s = self.clock.now_s()
            self.commands_rx += 1
            self.timed_out = False

    def shaft_targets(self) -> list[float]:
        """What each motor is driven towards now; zero once commands stop for the timeout."""
        now_s = self.clock.now_s()
        with self._lock:
            if not self.timed_out and (self.last_command_s is None or now_s - self.last_command_s > self.command_timeout_s):
                self.timed_out = True
                self.timeouts += 1
                # How old the last command was when the motors were cut (None: never commanded).
                self.cut_after_s = None if self.last_command_s is None else now_s - self.last_command_s
            if self.timed_out:
                self.targets_rps = [0.0] * len(self.names)
            return list(self.targets_rps)

    @staticmethod
    def currents_a(thrust_n) -> list[float]:
        """Each ESC's current, from its thruster's thrust."""
        return [min(abs(float(f)) * AMPS_PER_NEWTON, MAX_CURRENT_A) for f in thrust_n]

    def status_frames(self, shaft_rps, thrust_n, bus_voltage_v: float = BUS_VOLTAGE_V) -> list[tuple[int, bytes]]:
        """esc.Status from every ESC: rpm from the real shaft speed, current from the thrust, the
        battery's voltage."""
        frames = []
        for i, (n, current_a) in enumerate(zip(shaft_rps, self.currents_a(thrust_n))):
            status = EscStatus(error_count=self.timeouts, voltage_v=bus_voltage_v,
                               current_a=current_a, temperature_k=ROOM_TEMPERATURE_K,
                               rpm=int(round(n * 60.0)), power_rating_pct=min(int(abs(n) / self.full_scale_rps * 100), 127),
                               esc_index=self.indices[i])
            frames += encode_frames(status, self.node_ids[i], self._transfer_ids[i])
            self._transfer_ids[i] = (self._transfer_ids[i] + 1) % 32
        return frames

    def node_status_frames(self) -> list[tuple[int, bytes]]:
        uptime_s = int(self.clock.now_s() - self._start_s)
        health = HEALTH_WARNING if self.timed_out else HEALTH_OK
        frames = []
        for i, node_id in enumerate(self.node_ids):
            status = NodeStatus(uptime_s=uptime_s, health=health, mode=MODE_OPERATIONAL, sub_mode=0, vendor_status=0)
            frames += encode_frames(status, node_id, self._node_transfer_ids[i])
            self._node_transfer_ids[i] = (self._node_transfer_ids[i] + 1) % 32
        return frames
