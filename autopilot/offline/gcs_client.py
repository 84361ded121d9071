"""A small ground-station client: the other side of the link, for `autopilot mission` and the demo.

It speaks the mission protocol as a ground station does (MISSION_COUNT, answering each
MISSION_REQUEST_INT, waiting for MISSION_ACK; download with MISSION_REQUEST_LIST and
MISSION_REQUEST_INT per item, re-asking on a timeout), sends commands and waits for their
COMMAND_ACK, and sends GCS heartbeats at 1 Hz from a thread so the vessel knows it is watched.
"""
from __future__ import annotations

import select
import threading
import time

from autopilot.mavlink.link import MavlinkLink, mavlink as mv
from autopilot.mission import items as mi
from autopilot.mission.items import MissionItem
from autopilot.modes import Mode


class ClientError(RuntimeError):
    """The vehicle refused, or did not answer in time; the message says which."""


def endpoint_from_url(url: str) -> str:
    """MAVSDK's udpin://HOST:PORT, or MAVProxy's udpin:HOST:PORT / udpout:HOST:PORT."""
    return url.replace("://", ":", 1)


class GroundClient:
    def __init__(self, url: str = "udpin:127.0.0.1:14550", system_id: int = 255, component_id: int = 190,
                 signing_key: bytes | None = None, target_system: int | None = None):
        # No receive budget: the vehicle's budget guards it against floods, but a ground station
        # that budgeted its vehicle dropped replies behind a backlog of telemetry it had not read
        # (LOG_DATA lost in the flight-log HIL test under load).
        self.link = MavlinkLink([endpoint_from_url(url)], system_id, component_id, signing_key=signing_key,
                                admit_unverified=True, rx_budget=None)
        self.endpoint = self.link.endpoints[0]
        self.target: tuple[int, int] | None = None if target_system is None else (target_system, 1)
        self.last: dict[str, object] = {}  # latest message of each type from the vehicle
        self.statustexts: list[str] = []
        self.reached: list[int] = []
        self._stop = threading.Event()
        self.heartbeats_on = threading.Event()  # clear it to fall silent (a lost ground station)
        self.heartbeats_on.set()
        self._heartbeats = threading.Thread(target=self._beat, name="gcs-heartbeat", daemon=True)
        self._heartbeats.start()

    def close(self) -> None:
        self._stop.set()
        self._heartbeats.join(timeout=2.0)
        self.link.close()

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()

    def _beat(self) -> None:
        while not self._stop.wait(1.0 if self.endpoint.destinations() else 0.1):
            if self.endpoint.destinations() and self.heartbeats_on.is_set():
                self.link.send("heartbeat", {"type": mv.MAV_TYPE_GCS, "autopilot": mv.MAV_AUTOPILOT_INVALID,
                                             "base_mode": 0, "custom_mode": 0, "system_status": mv.MAV_STATE_ACTIVE,
                                             "mavlink_version": 3})

    # -- receiving ---------------------------------------------------------------------------
    def recv(self, types: set[str], timeout_s: float, where=lambda m: True):
        """The next message of one of `types` from the vehicle satisfying `where`, or None."""
        deadline = time.monotonic() + timeout_s
        while (left := deadline - time.monotonic()) > 0:
            ready, _, _ = select.select([self.endpoint.sock], [], [], min(left, 0.1))
            if not ready:
                continue
            for rec in self.link.receive(self.endpoint):
                msg = rec.msg
                name = msg.get_type()
                if self.target is None and name == "HEARTBEAT" and msg.type != mv.MAV_TYPE_GCS:
                    self.target = (msg.get_srcSystem(), msg.get_srcComponent())
                if self.target is None or (msg.get_srcSystem(), msg.get_srcComponent()) != self.target:
                    continue
                self.last[name] = msg
                if name == "STATUSTEXT":
                    self.statustexts.append(msg.text)
                elif name == "MISSION_ITEM_REACHED":
                    self.reached.append(msg.seq)
                if name in types and where(msg):
                    return msg
        return None

    def wait_vehicle(self, timeout_s: float = 30.0) -> tuple[int, int]:
        if self.recv({"HEARTBEAT"}, timeout_s, lambda m: m.type != mv.MAV_TYPE_GCS) is None:
            raise ClientError(f"no vehicle heartbeat on {self.endpoint.text} within {timeout_s:g} s")
        return self.target

    def _send(self, name: str, **fields) -> None:
        self.link.send(name, {"target_system": self.target[0], "target_component": self.target[1], **fields})

    # -- mission -----------------------------------------------------------------------------
    def upload(self, items: list[MissionItem], timeout_s: float = 1.0, retries: int = 5,
               mission_type: int = mi.MISSION) -> None:
        """Upload a whole mission (or, mission_type FENCE, a geofence); ClientError unless the
        vehicle ACKs it ACCEPTED."""
        self._send("mission_count", count=len(items), mission_type=mission_type)
        tries, last = 0, None
        while True:
            msg = self.recv({"MISSION_REQUEST_INT", "MISSION_REQUEST", "MISSION_ACK"}, timeout_s)
            if msg is None:  # lost on the way, either way: say the last thing again
                tries += 1
                if tries > retries:
                    raise ClientError("mission upload: the vehicle stopped answering")
                if last is None:
                    self._send("mission_count", count=len(items), mission_type=mission_type)
                else:
                    self._send_item(*last)
                continue
            if msg.get_type() == "MISSION_ACK":
                if msg.type != mi.ACCEPTED:
                    raise ClientError(f"mission upload refused: {mi.RESULT_NAMES.get(msg.type, msg.type)}")
                return
            tries = 0
            if not 0 <= msg.seq < len(items):
                raise ClientError(f"mission upload: the vehicle asked for item {msg.seq} of {len(items)}")
            last = (items[msg.seq], msg.get_type() == "MISSION_REQUEST")
            self._send_item(*last)

    def _send_item(self, item: MissionItem, legacy: bool = False) -> None:
        fields = dict(seq=item.seq, frame=item.frame, command=item.command, current=item.current,
                      autocontinue=item.autocontinue, param1=item.param1, param2=item.param2, param3=item.param3,
                      param4=item.param4, z=item.z, mission_type=item.mission_type)
        if legacy:
            x, y = item.float_xy()
            self._send("mission_item", x=x, y=y, **fields)
        else:
            self._send("mission_item_int", x=item.x, y=item.y, **fields)

    def download(self, timeout_s: float = 1.0, retries: int = 5, mission_type: int = mi.MISSION) -> list[MissionItem]:
        count = None
        for _ in range(retries + 1):
            self._send("mission_request_list", mission_type=mission_type)
            msg = self.recv({"MISSION_COUNT"}, timeout_s)
            if msg is not None:
                count = msg.count
                break
        if count is None:
            raise ClientError("mission download: no MISSION_COUNT")
        items = []
        while len(items) < count:
            seq = len(items)
            for _ in range(retries + 1):
                self._send("mission_request_int", seq=seq, mission_type=mission_type)
                msg = self.recv({"MISSION_ITEM_INT", "MISSION_ACK"}, timeout_s,
                                lambda m: m.get_type() == "MISSION_ACK" or m.seq == seq)
                if msg is not None:
                    break
            else:
                raise ClientError(f"mission download: no item {seq}")
            if msg.get_type() == "MISSION_ACK":
                raise ClientError(f"mission download: {mi.RESULT_NAMES.get(msg.type, msg.type)} at item {seq}")
            items.append(MissionItem.from_int_message(msg))
        self._send("mission_ack", type=mi.ACCEPTED, mission_type=mission_type)
        return items

    # -- commands ----------------------------------------------------------------------------
    def command(self, command: int, *params: float, timeout_s: float = 2.0, retries: int = 3) -> int:
        p = (list(params) + [0.0] * 7)[:7]
        for confirmation in range(retries + 1):
            self._send("command_long", command=command, confirmation=confirmation, param1=p[0], param2=p[1],
                       param3=p[2], param4=p[3], param5=p[4], param6=p[5], param7=p[6])
            ack = self.recv({"COMMAND_ACK"}, timeout_s, lambda m: m.command == command)
            if ack is not None:
                return ack.result
        raise ClientError(f"command {command}: no COMMAND_ACK")

    def _require(self, what: str, result: int) -> None:
        if result != mv.MAV_RESULT_ACCEPTED:
            name = mv.enums["MAV_RESULT"][result].name if result in mv.enums["MAV_RESULT"] else result
            reason = self.statustexts[-1] if self.statustexts else ""
            raise ClientError(f"{what}: {name} {reason}".strip())

    def set_mode(self, mode: Mode) -> None:
        self._require(f"mode {mode.name}", self.command(mv.MAV_CMD_DO_SET_MODE,
                                                        mv.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, int(mode)))

    def arm(self, armed: bool = True) -> None:
        self._require("arm" if armed else "disarm", self.command(mv.MAV_CMD_COMPONENT_ARM_DISARM, 1.0 if armed else 0.0))

    def wait_armed(self, armed: bool, timeout_s: float = 5.0) -> None:
        """Until a heartbeat shows the vehicle armed (or disarmed): the COMMAND_ACK comes before
        the tick that does it."""
        if self.recv({"HEARTBEAT"}, timeout_s, lambda m: m.type != mv.MAV_TYPE_GCS and bool(
                m.base_mode & mv.MAV_MODE_FLAG_SAFETY_ARMED) == armed) is None:
            raise ClientError(f"no {'armed' if armed else 'disarmed'} heartbeat within {timeout_s:g} s")

    def arm_when_ready(self, timeout_s: float = 30.0) -> None:
        """Arm as soon as the pre-arm checks pass (a vessel just started needs a moment for its
        ESCs to report); ClientError if they still fail after timeout_s."""
        deadline = time.monotonic() + timeout_s
        while True:
            try:
                self.arm(True)
                return
            except ClientError:
                if time.monotonic() > deadline:
                    raise
                self.recv(set(), 0.5)  # let the vessel's status come in meanwhile
