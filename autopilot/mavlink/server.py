"""The ground-station link: one thread that owns MAVLink, beside the control loop.

It reads every endpoint, answers the mission and parameter protocols and commands from the loop's
latest VehicleSnapshot, queues requests for the loop (applied between ticks), sends the telemetry
streams, and turns the loop's events into STATUSTEXT and MISSION_ITEM_REACHED. Disk writes (the
mission, parameters) happen here, never on the loop's thread.

Messages addressed to another system are ignored; every message that cannot be parsed, fails its
signature, or carries values that make no sense is counted (`counters`) and answered where the
protocol has an answer, never raised. Answers go to the sender only (its ids *and* its UDP
address: two uploads with the same ids from two ports are two uploads), and the answers a request
can multiply (a refusal's STATUSTEXT, the whole parameter list, an unchanged MISSION_CURRENT) are
rate-limited per peer and kind; the rest are counted in `ignored`.
"""
from __future__ import annotations

import logging
import math
import select
import threading
from collections import Counter
from dataclasses import replace

from autopilot.mavlink import commands, telemetry
from autopilot.mavlink.failures import FailureCounter
from autopilot.mavlink.external_nav import MESSAGES as EXTERNAL_NAV_MESSAGES
from autopilot.mavlink.link import MavlinkLink, Received, mavlink as mv
from autopilot.mavlink.log_protocol import MESSAGES as LOG_MESSAGES
from autopilot.mavlink.mission_protocol import MissionServer, Out
from autopilot.mavlink.params import ParamServer
from autopilot.mavlink.prearm import PrearmTexts
from autopilot.mavlink.ratelimit import KeyedBuckets
from autopilot.mission.geo import LocalFrame
from autopilot.common.mailbox import Mailbox
from autopilot.modes import Mode
from autopilot.vehicle import Inbox, ItemReached, ManualSticks, SetMissionCurrent, StatusText

log = logging.getLogger("autopilot.mavlink")

MISSION_MESSAGES = frozenset({"MISSION_COUNT", "MISSION_ITEM_INT", "MISSION_ITEM", "MISSION_REQUEST_LIST",
                              "MISSION_REQUEST_INT", "MISSION_REQUEST", "MISSION_CLEAR_ALL"})
PARAM_MESSAGES = frozenset({"PARAM_REQUEST_LIST", "PARAM_REQUEST_READ", "PARAM_SET"})
# Signed messages that change the vessel: their stream timestamps are on disk before they act,
# so not even a crash right after one lets its replay through (signing.py).
STATE_CHANGING = frozenset({"COMMAND_LONG", "COMMAND_INT", "PARAM_SET", "MISSION_COUNT", "MISSION_CLEAR_ALL",
                            "SET_MODE", "MISSION_SET_CURRENT", "SET_POSITION_TARGET_LOCAL_NED",
                            "SET_POSITION_TARGET_GLOBAL_INT"})
PARAM_LISTS_PER_S = 1.0  # whole parameter lists one peer gets a second (burst 2): each is ~20 messages
SIGNING_SAVE_PERIOD_S = 1.0  # the other streams' timestamps reach the disk this often


class GroundLink:
    def __init__(self, cfg, link: MavlinkLink, frame: LocalFrame, mission: MissionServer, params: ParamServer,
                 snapshots: Mailbox, requests: Inbox, events: Inbox, clock, signing_store=None):
        self.cfg, self.link, self.frame = cfg, link, frame
        self.signing_store = signing_store  # keeps the streams' timestamps across restarts
        self.external_nav = None  # an ExternalNavSource where position or heading come over MAVLink
        self.logs = None  # a LogTransfer (log_protocol.py) where the daemon keeps a flight log
        self._signing_saved_s = -math.inf
        self._answers = KeyedBuckets(cfg.mavlink.answers_per_s, cfg.mavlink.answers_per_s)
        self._param_lists = KeyedBuckets(PARAM_LISTS_PER_S, 2.0)
        self._endpoint_index = {id(ep): i for i, ep in enumerate(link.endpoints)}
        self._own_addresses = {ep.sock.getsockname() for ep in link.endpoints}
        self._warned_same_id = False
        self._current: Received | None = None  # the message being handled: refusals go to its sender
        self.mission, self.params = mission, params
        self.snapshots, self.requests, self.events, self.clock = snapshots, requests, events, clock
        self.streams = telemetry.Streams(cfg.mavlink.stream_rate_hz)
        self.gcs_last_heard_s: float | None = None  # read by the loop for the GCS failsafe
        self.ignored = Counter()  # why messages went unanswered, by reason
        self.failures = FailureCounter(log)  # messages that could not be built or sent, by kind
        self.prearm = PrearmTexts()  # "PreArm: ..." while disarmed and failing, from the snapshot
        self._last_home = None
        self._builders = {  # message id -> (name, fields from a snapshot, or None)
            mv.MAVLINK_MSG_ID_HEARTBEAT: ("heartbeat", telemetry.heartbeat),
            mv.MAVLINK_MSG_ID_SYS_STATUS: ("sys_status", lambda s: telemetry.sys_status(s, self.link.counters.bad_frames)),
            mv.MAVLINK_MSG_ID_MISSION_CURRENT: ("mission_current", telemetry.mission_current),
            mv.MAVLINK_MSG_ID_HOME_POSITION: ("home_position", lambda s: telemetry.home_position(s, self.frame)),
            mv.MAVLINK_MSG_ID_ESC_TELEMETRY_1_TO_4: ("esc_telemetry_1_to_4", telemetry.esc_telemetry),
            mv.MAVLINK_MSG_ID_BATTERY_STATUS: ("battery_status", telemetry.battery_status),
            mv.MAVLINK_MSG_ID_GPS_RAW_INT: ("gps_raw_int", lambda s: telemetry.gps_raw_int(s, self.frame)),
            mv.MAVLINK_MSG_ID_ESTIMATOR_STATUS: ("estimator_status", telemetry.estimator_status),
            mv.MAVLINK_MSG_ID_FENCE_STATUS: ("fence_status", telemetry.fence_status),
            mv.MAVLINK_MSG_ID_GLOBAL_POSITION_INT: ("global_position_int",
                                                    lambda s: telemetry.global_position_int(s, self.frame)),
            mv.MAVLINK_MSG_ID_LOCAL_POSITION_NED: ("local_position_ned", telemetry.local_position_ned),
            mv.MAVLINK_MSG_ID_ATTITUDE: ("attitude", telemetry.attitude),
            mv.MAVLINK_MSG_ID_VFR_HUD: ("vfr_hud", telemetry.vfr_hud),
        }
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name="mavlink", daemon=True)
        params.statustext = self.statustext

    # -- lifecycle ---------------------------------------------------------------------------
    def start(self) -> None:
        self._thread.start()

    def stop(self) -> None:
        self._stop.set()
        if self._thread.is_alive():
            self._thread.join(timeout=2.0)
        self._save_signing(force=True)

    def update_params(self, cfg) -> None:
        """A parameter change, between ticks (SYSID_MYGCS is the link's)."""
        self.cfg = cfg
        self.link.gcs_system_id = cfg.mavlink.gcs_system_id
        for ep in self.link.endpoints:
            if ep.default_peer is None:  # a udpout destination stays protected whatever the id
                ep.peers.protect(cfg.mavlink.gcs_system_id)

    def params_in_use(self) -> dict:
        # SYSID_THISMAV is the one the link was opened with: it changes only at a start.
        return {"mavlink.gcs_system_id": self.link.gcs_system_id, "mavlink.system_id": self.link.system_id}

    def _run(self) -> None:
        socks = {ep.sock: ep for ep in self.link.endpoints}
        while not self._stop.is_set():
            try:
                ready, _, _ = select.select(list(socks), [], [], 0.02)  # streams are <= 50 Hz
                for sock in ready:
                    for received in self.link.receive_ready(socks[sock]):
                        self._dispatch(received)
                self._periodic(self.clock.now_s())
                self._save_signing()
            except Exception:  # the link must outlive any one bad message: log it and go on
                self.ignored["internal error"] += 1
                log.exception("MAVLink link: unexpected error (counted, link continues)")

    # -- inbound -----------------------------------------------------------------------------
    def _dispatch(self, rec: Received) -> None:
        self._current = rec
        try:
            self._handle(rec)
        finally:
            self._current = None

    def _handle(self, rec: Received) -> None:
        msg, name = rec.msg, rec.msg.get_type()
        # The sender is its ids *and* where it sends from: ids alone are anyone's to claim.
        source = (msg.get_srcSystem(), msg.get_srcComponent(), self._endpoint_index[id(rec.endpoint)], rec.address)
        if msg.get_srcSystem() == self.cfg.mavlink.system_id:
            if rec.address not in self._own_addresses and not self._warned_same_id:
                self._warned_same_id = True
                log.warning("another system uses our MAVLink system id %d (from %s)", msg.get_srcSystem(), rec.address)
                self.announce(mv.MAV_SEVERITY_WARNING, f"Another system uses system id {msg.get_srcSystem()}")
            self.ignored["own system id"] += 1
            return
        if not self._for_us(msg):
            self.ignored["for another system"] += 1
            return
        now_s = self.clock.now_s()
        if name == "HEARTBEAT":
            if self._counts_as_gcs(rec):
                self.gcs_last_heard_s = now_s
            return
        if rec.signed and name in STATE_CHANGING:
            self._save_signing(force=True)
        if name in MISSION_MESSAGES:
            self._send_outs(self.mission.handle(name, msg, source, now_s))
        elif name in PARAM_MESSAGES:
            if name == "PARAM_REQUEST_LIST" and not self._param_lists.take(rec.address, now_s):
                self.ignored["rate limited: PARAM_REQUEST_LIST"] += 1
                return
            self._send_outs(self.params.handle(name, msg, source, now_s))
        elif name in ("COMMAND_LONG", "COMMAND_INT"):
            self._command(msg, name, rec)
        elif name == "MISSION_SET_CURRENT":
            self._set_current(msg, rec)
        elif name == "SET_MODE":  # legacy (MAVProxy's `mode`): no ACK in the protocol
            snapshot = self._snapshot()
            if snapshot is not None and msg.base_mode & mv.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED:
                as_command = commands.Command(mv.MAV_CMD_DO_SET_MODE, (msg.base_mode, msg.custom_mode, 0, 0, 0, 0, 0))
                self._apply(commands.handle(as_command, snapshot, self.frame, **self._limits()))
        elif name in ("SET_POSITION_TARGET_LOCAL_NED", "SET_POSITION_TARGET_GLOBAL_INT"):
            self._position_target(msg, name)
        elif name == "MANUAL_CONTROL":
            values = (msg.x, msg.y, msg.r)
            self.requests.put(ManualSticks(now_s, *(max(-1.0, min(1.0, v / 1000.0)) for v in values)))
        elif name == "MISSION_ACK":
            pass  # the end of a download: nothing to do
        elif name in LOG_MESSAGES and self.logs is not None:
            snapshot = self._snapshot()
            self._send_outs(self.logs.handle(name, msg, source, now_s, snapshot is not None and snapshot.armed))
        elif name in EXTERNAL_NAV_MESSAGES and self.external_nav is not None:
            self.external_nav.on_message(msg, rec.signed, now_s)
        else:
            self.ignored[f"unhandled {name}"] += 1

    def _counts_as_gcs(self, rec: Received) -> bool:
        """Whose heartbeat feeds the GCS failsafe: a ground station's, SYSID_MYGCS's if set, and
        with signing on only a signed one (unsigned heartbeats from anyone once kept it quiet)."""
        msg = rec.msg
        if msg.type != mv.MAV_TYPE_GCS:
            return False
        wanted = self.cfg.mavlink.gcs_system_id
        if wanted and msg.get_srcSystem() != wanted:
            self.ignored["heartbeat of another ground station"] += 1
            return False
        if self.link.signing_key is not None and not rec.signed:
            self.ignored["unsigned heartbeat (signing on)"] += 1
            return False
        return True

    def _save_signing(self, force: bool = False) -> None:
        streams = self.link.signing_streams
        if self.signing_store is None or not streams.dirty:
            return
        now_s = self.clock.now_s()
        if not force and now_s - self._signing_saved_s < SIGNING_SAVE_PERIOD_S:
            return
        streams.own_timestamp = self.link.own_signing_timestamp()
        try:
            self.signing_store.save(streams)
            self._signing_saved_s = now_s
        except OSError as exc:
            self.ignored["signing state not saved"] += 1
            log.error("cannot save the signing state: %s", exc)

    def _for_us(self, msg) -> bool:
        target = getattr(msg, "target_system", getattr(msg, "target", 0))  # MANUAL_CONTROL says `target`
        component = getattr(msg, "target_component", 0)
        return target in (0, self.cfg.mavlink.system_id) and component in (0, self.cfg.mavlink.component_id)

    def _snapshot(self):
        """The loop's latest snapshot, with the mission as this thread knows it: an upload just
        ACKed is the mission a command right after it must see, before the loop has published."""
        snapshot = self.snapshots.get()[0]
        if snapshot is None:
            return None
        n = len(self.mission.items)
        return replace(snapshot, mission_total=n, health=replace(snapshot.health, mission_items=n))

    def _limits(self) -> dict:
        return {"max_range_m": self.cfg.mission.max_range_m, "max_speed_mps": self.cfg.mission.max_speed_mps}

    def _command(self, msg, name: str, rec: Received) -> None:
        snapshot = self._snapshot()
        cmd = commands.Command.from_long(msg) if name == "COMMAND_LONG" else commands.Command.from_int(msg)
        after = []  # replies that follow the ACK
        try:
            outcome = self._outcome(cmd, snapshot, after, rec)
        except Exception:  # every command gets its ACK, even one that finds a bug here
            log.exception("command %d: unexpected error", cmd.command)
            self.ignored["command error"] += 1
            outcome, after = commands.Outcome(commands.FAILED, text=f"command {cmd.command}: internal error"), []
        self._reply(rec, "command_ack", {"command": cmd.command, "result": outcome.result, "progress": 0,
                                         "result_param2": 0, "target_system": msg.get_srcSystem(),
                                         "target_component": msg.get_srcComponent()})
        self._apply(outcome)
        for reply in after:
            self._reply(rec, *reply)
        for msg_id in outcome.messages:
            self._send_message_id(msg_id, snapshot, rec)

    def _outcome(self, cmd: commands.Command, snapshot, after: list, rec: Received) -> commands.Outcome:
        if snapshot is None:
            outcome = commands.Outcome(commands.FAILED, text="autopilot starting")
        elif cmd.command == mv.MAV_CMD_SET_MESSAGE_INTERVAL:
            ok = math.isfinite(cmd.params[0]) and self.streams.set_interval(int(cmd.params[0]), cmd.params[1])
            outcome = commands.Outcome(commands.ACCEPTED if ok else commands.UNSUPPORTED)
        elif cmd.command == mv.MAV_CMD_GET_MESSAGE_INTERVAL:
            msg_id = int(cmd.params[0]) if math.isfinite(cmd.params[0]) else -1
            outcome = commands.Outcome(commands.ACCEPTED if self.streams.supports(msg_id) else commands.UNSUPPORTED)
            if self.streams.supports(msg_id):
                after.append(("message_interval", {"message_id": msg_id, "interval_us": self.streams.interval_us(msg_id)}))
        elif cmd.command == mv.MAV_CMD_DO_FENCE_ENABLE:
            outcome = self._fence_enable(cmd.params[0], rec.address)
        else:
            outcome = commands.handle(cmd, snapshot, self.frame, **self._limits(), supports_stream=self.streams.supports)
        return outcome

    def _fence_enable(self, value: float, source) -> commands.Outcome:
        """MAV_CMD_DO_FENCE_ENABLE (MAVProxy's `fence enable`): FENCE_ENABLE set as by PARAM_SET,
        so the parameter, what is stored and what is checked never disagree. 2 (a floor only) is
        nothing on a boat."""
        if value == 2:
            return commands.Outcome(commands.ACCEPTED)
        if value not in (0, 1):
            return commands.Outcome(commands.DENIED, text=f"fence enable: param1 {value:g} is not 0, 1 or 2")
        accepted = self.params.counters["sets_accepted"]
        self._send_outs(self.params.set_param("FENCE_ENABLE", float(value), source))
        ok = self.params.counters["sets_accepted"] > accepted
        return commands.Outcome(commands.ACCEPTED if ok else commands.FAILED)

    def _apply(self, outcome: commands.Outcome) -> None:
        for request in outcome.requests:
            self.requests.put(request)
        if outcome.text:
            self.statustext(mv.MAV_SEVERITY_WARNING if outcome.result else mv.MAV_SEVERITY_INFO, outcome.text)

    def _set_current(self, msg, rec: Received) -> None:
        snapshot = self._snapshot()
        total = 0 if snapshot is None else snapshot.mission_total
        if 1 <= msg.seq < total and msg.seq != snapshot.mission_seq:
            self.requests.put(SetMissionCurrent(msg.seq))
            return
        if 1 <= msg.seq < total:
            self.ignored["set current: already the current item"] += 1  # the loop checks again too
        else:
            self.statustext(mv.MAV_SEVERITY_WARNING, f"no mission item {msg.seq}")
        # The protocol's answer to a bad or unchanged seq: the current item, to the sender.
        if snapshot is not None and self._answers.take((rec.address, "mission_current"), self.clock.now_s()):
            self._reply(rec, "mission_current", telemetry.mission_current(snapshot))

    def _position_target(self, msg, name: str) -> None:
        snapshot = self._snapshot()
        if snapshot is None or snapshot.mode != Mode.GUIDED:
            self.ignored["position target outside GUIDED"] += 1
            return
        convert = commands.guided_target_local if name.endswith("LOCAL_NED") else commands.guided_target_global
        target = convert(msg, self.frame, self.cfg.mission.max_range_m)
        if isinstance(target, str):
            self.statustext(mv.MAV_SEVERITY_WARNING, target)
        else:
            self.requests.put(target)

    # -- outbound ----------------------------------------------------------------------------
    def statustext(self, severity: int, text: str) -> None:
        """A STATUSTEXT: while a message is being handled, an answer to its sender alone (rate-
        limited: a flood of refused requests must not become a flood to every ground station);
        otherwise news of the vessel, to everyone."""
        rec = self._current
        if rec is None:
            self.announce(severity, text)
            return
        fields = {"severity": severity, "text": text.encode("utf-8", "replace")[:50], "id": 0, "chunk_seq": 0}
        if self._answers.take((rec.address, "statustext"), self.clock.now_s()):
            self._reply(rec, "statustext", fields)
        else:
            self.ignored["rate limited: STATUSTEXT"] += 1

    def announce(self, severity: int, text: str) -> None:
        """A STATUSTEXT for every ground station: news of the vessel."""
        self._broadcast("statustext", {"severity": severity, "text": text.encode("utf-8", "replace")[:50], "id": 0,
                                       "chunk_seq": 0})

    def _reply(self, rec: Received, name: str, fields: dict) -> None:
        self.link.send(name, fields, rec.endpoint, rec.address)

    def _broadcast(self, name: str, fields: dict) -> None:
        # telemetry_to = signed: HEARTBEAT still to all, or no ground station could find the
        # vessel to speak to it first; everything else only to peers that signed.
        signed_only = self.cfg.mavlink.telemetry_to == "signed" and name != "heartbeat"
        self.link.send(name, fields, signed_only=signed_only)

    def _send_outs(self, outs: list[Out]) -> None:
        for out in outs:
            fields = dict(out.fields)
            if out.name.startswith("mission_"):
                fields.update(target_system=out.target[0], target_component=out.target[1])
            if len(out.target) == 4:  # (sys, comp, endpoint index, address): to that sender
                self.link.send(out.name, fields, self.link.endpoints[out.target[2]], out.target[3])
            else:
                self._broadcast(out.name, fields)

    def _periodic(self, now_s: float) -> None:
        self._send_outs(self.mission.poll(now_s))
        if self.logs is not None:
            self._send_outs(self.logs.poll(now_s))
        for event in self.events.drain():
            if isinstance(event, StatusText):
                self.statustext(event.severity, event.text)
            elif isinstance(event, ItemReached):
                self._broadcast("mission_item_reached", {"seq": event.seq})
        snapshot = self._snapshot()
        if snapshot is None:
            return
        if snapshot.home_xy != self._last_home and snapshot.home_xy is not None:
            self._last_home = snapshot.home_xy
            self._send_message_id(mv.MAVLINK_MSG_ID_HOME_POSITION, snapshot)
        for msg_id in self.streams.due(now_s):
            self._send_message_id(msg_id, snapshot)
        self.failures.run("prearm_statustext", self._prearm_texts, now_s, snapshot)

    def _prearm_texts(self, now_s: float, snapshot) -> None:
        for text in self.prearm.due(now_s, snapshot, self.gcs_last_heard_s is not None):
            self.statustext(mv.MAV_SEVERITY_WARNING, text)

    def _send_message_id(self, msg_id: int, s, rec: Received | None = None) -> None:
        """Build and send one message; a failure is this message's alone (counted, logged once)."""
        kind = self._builders.get(msg_id, (f"message {msg_id}",))[0]
        self.failures.run(kind, self._build_and_send, msg_id, s, rec)

    def _build_and_send(self, msg_id: int, s, rec: Received | None) -> None:
        built = self._build(msg_id, s)
        if built is None:
            return
        if rec is None:
            self._broadcast(*built)
        else:
            self._reply(rec, *built)

    def _build(self, msg_id: int, s) -> tuple[str, dict] | None:
        """(message name, fields) of one message id from the snapshot; None when there is none to send."""
        if msg_id == mv.MAVLINK_MSG_ID_AUTOPILOT_VERSION:
            return "autopilot_version", telemetry.autopilot_version(self.cfg.mavlink.system_id)
        if s is None or msg_id not in self._builders:
            return None
        name, build = self._builders[msg_id]
        fields = build(s)
        return None if fields is None else (name, fields)

    def counters(self) -> dict:
        c = self.link.counters
        return {"mavlink_rx": c.messages_rx, "mavlink_tx": c.messages_tx, "mavlink_bad_frames": c.bad_frames,
                "mavlink_bad_signatures": c.bad_signatures, "mavlink_send_errors": c.send_errors,
                "mavlink_rx_over_budget": c.rx_over_budget, "mavlink_peers_refused": c.peers_refused,
                "mavlink_ignored": dict(self.ignored), "mavlink_stream_errors": dict(self.failures.counts),
                "mission": dict(self.mission.counters),
                "params": dict(self.params.counters),
                "logs": None if self.logs is None else dict(self.logs.counters)}
