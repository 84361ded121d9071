"""The autopilot's side of the thrusters: shaft speeds out as DroneCAN esc.RawCommand, ESC
status back into mailboxes. States: configured -> active -> faulted (a bus error); any state
can stop the thrusters with `stop()`.
"""
from __future__ import annotations

import threading

import can

from autopilot.runtime.mailbox import Mailbox
from drivers.dronecan_codec import EscStatus, NodeStatus, RawCommand, TransferReassembler, encode_frames, rps_to_raw

CONFIGURED, ACTIVE, FAULTED = "configured", "active", "faulted"


class ThrusterDriver:
    def __init__(self, bus: can.BusABC, node_id: int, esc_indices, full_scale_rps: float, clock):
        self.bus = bus
        self.node_id = int(node_id)
        self.esc_indices = tuple(int(i) for i in esc_indices)
        self.full_scale_rps = float(full_scale_rps)
        self.clock = clock
        self.state = CONFIGURED
        self.frames_tx = 0
        self.frames_rx = 0
        self.send_errors = 0
        self.recv_errors = 0
        self.last_error = ""
        self.reassembler = TransferReassembler()
        # Per thruster: the latest esc.Status, stamped with its receive time on our clock.
        self.esc_status = [Mailbox() for _ in self.esc_indices]
        self.node_status: dict[int, Mailbox] = {}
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
            self.last_error = str(exc)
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
                self.last_error = str(exc)
                self._stop.wait(0.05)  # no busy loop should an error repeat
                continue
            if msg is None:
                continue
            self.frames_rx += 1
            decoded = self.reassembler.feed(msg.arbitration_id, bytes(msg.data), msg.is_extended_id, self.clock.now_s())
            if decoded is None:
                continue
            now_s = self.clock.now_s()
            message = decoded.message
            if isinstance(message, EscStatus):
                for thruster, index in enumerate(self.esc_indices):
                    if index == message.esc_index:
                        self.esc_status[thruster].put(message, now_s)
            elif isinstance(message, NodeStatus):
                self.node_status.setdefault(decoded.source_node_id, Mailbox()).put(message, now_s)

    def status_times(self) -> list[float | None]:
        """Receive time of each thruster's latest esc.Status (None: never heard)."""
        return [mailbox.get()[1] for mailbox in self.esc_status]

    @property
    def bad_frames(self) -> int:
        return self.reassembler.bad_frames

    def close(self) -> None:
        self._stop.set()
        if self._rx_thread is not None:
            self._rx_thread.join(timeout=1.0)
        self.bus.shutdown()
