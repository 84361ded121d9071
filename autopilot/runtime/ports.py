"""The daemon's ports: what it reads its sensors and ESCs from, writes its thrusters to, and talks to
ground stations through (ros2_control's hardware interfaces, swapped without touching the loop).

A port factory is called once with the daemon, after its mailboxes, intake, frame, mission store
and request/event queues exist, and returns `Ports`. Two sets exist:

    socket_ports              Zenoh sensor samples and telemetry, serial/UDP/CAN sensor wires, the
                              CAN bus config names (socketcan, zenoh, virtual) and MAVLink over UDP:
                              what `autopilot run` and hardware-in-the-loop use; receive threads
                              fill the mailboxes, `read` does nothing
    simulator/inprocess.py    the plant, a python-can `virtual` bus with the simulated ESCs and an
                              in-process ground station, on the SimulatedClock, no sockets and no
                              threads: `read` takes what the ESCs sent; the plant runs as a task
                              of the daemon's own loop (`tasks`)

Each tick is read -> update -> write: `Ports.read(now_s)` first, then the commander, the mode's
update() and the controller, then one `driver.send` of the shaft speeds.
"""
from __future__ import annotations

import logging
import os
import sys
from dataclasses import dataclass, field
from typing import Callable

log = logging.getLogger("autopilot")

LINK_SWITCH_INTERVAL_S = 0.0005


@dataclass
class Ports:
    """driver: a ThrusterDriver (send, esc_status and battery mailboxes, counters); telemetry:
    anything with put(key, payload); ground: the ground-station link or None. The optional parts
    only count what their wire did."""

    driver: object
    telemetry: object
    ground: object | None = None
    subscriber: object | None = None  # Zenoh sensor samples (counts the malformed ones)
    wire: object | None = None  # a serial or UDP sensor source (started with the daemon)
    can_sensors: object | None = None  # a DroneCAN GNSS/compass on the thruster bus
    read: Callable[[float], None] | None = None  # the tick's read step (None: threads fill the mailboxes)
    tasks: list = field(default_factory=list)  # loop tasks run before the daemon's own (the in-process plant)
    after: list = field(default_factory=list)  # loop tasks run after the daemon's own (a probe)
    threads: bool = True  # start the driver's and the link's receive threads
    closers: list = field(default_factory=list)  # closed last, in order (a Zenoh session)

    @property
    def malformed(self) -> int:
        return 0 if self.subscriber is None else self.subscriber.malformed

    def start(self) -> None:
        if self.threads:
            self.driver.start()
        if self.wire is not None:
            self.wire.start()
        if self.ground is not None:
            self.ground.start()

    def close(self) -> None:
        for part in (self.wire, self.can_sensors, self.subscriber, self.telemetry, self.driver, *self.closers):
            if part is not None:
                part.close()
        if self.ground is not None:
            close = getattr(self.ground, "close", None)
            (close or self.ground.link.close)()


def socket_ports(daemon) -> Ports:
    """Zenoh, CAN and UDP, as configured: what runs on the vessel and in hardware-in-the-loop."""
    from drivers.can_bus import open_bus
    from drivers.dronecan_sensors import open_can_sensors
    from drivers.sensor_link import Publisher, SensorSubscriber
    from drivers.sensor_sources import open_wire_source, zenoh_sensors
    from autopilot.fleet.presence import claim_identity
    from drivers.thruster_driver import ThrusterDriver
    from drivers.zenoh_session import link_session

    cfg = daemon.cfg
    # The ground link first: a bad endpoint or signing key fails here with a clear error,
    # before Zenoh and CAN threads exist that would keep a failed start from exiting.
    ground = open_ground_link(daemon) if cfg.mavlink.endpoints else None
    opened = Ports(driver=None, telemetry=None, ground=ground)
    try:
        session = link_session(cfg.link, connect=[cfg.link.sensor_endpoint], listen=[cfg.link.telemetry_endpoint])
        opened.closers.append(session)
        if cfg.link.router:  # a fleet: refuse to start beside a live vessel with this id or system id
            opened.closers.insert(0, claim_identity(session, cfg.link.vessel_id, cfg.mavlink.system_id))
        opened.subscriber = SensorSubscriber(session, cfg.link.vessel_id, daemon.intake,
                                             max_payload_bytes=cfg.link.max_payload_bytes, sensors=zenoh_sensors(cfg))
        opened.wire = open_wire_source(cfg, daemon.frame, daemon.intake, daemon.clock)
        opened.can_sensors = open_can_sensors(cfg, daemon.frame, daemon.intake, daemon.clock)  # a CAN GNSS/compass
        opened.telemetry = Publisher(session, cfg.link.vessel_id)
        opened.driver = ThrusterDriver(open_bus(cfg.can, role="autopilot"), cfg.can.node_id, cfg.esc.indices,
                                       cfg.esc.full_scale_rps, daemon.clock, esc_node_ids=cfg.esc.node_ids,
                                       battery_node_id=cfg.esc.battery_node_id,
                                       on_sensor=None if opened.can_sensors is None else opened.can_sensors.take)
    except BaseException:
        # Whatever opened must close, or its threads keep a failed start from exiting.
        opened.close()
        raise
    return opened


def open_ground_link(daemon):
    """MAVLink over UDP (autopilot/mavlink/server.py), its mission (and fence) and parameter servers
    on the daemon's stores, requests into the daemon's queue."""
    from autopilot import vehicle as v
    from autopilot.mavlink.link import MavlinkLink, RxBudget, load_signing_key
    from autopilot.mavlink.mission_protocol import MissionServer, fence_plan
    from autopilot.mavlink.params import ParamServer
    from autopilot.mavlink.server import GroundLink
    from autopilot.mavlink.signing import SigningStore
    from autopilot.runtime.daemon import state_dir

    cfg = daemon.cfg
    m = cfg.mavlink
    # A busy link thread keeps the interpreter until the switch interval (5 ms by default) when
    # the loop wakes: under a flood that was the loop's lateness. 0.5 ms bounds that wait.
    sys.setswitchinterval(LINK_SWITCH_INTERVAL_S)
    key = load_signing_key(os.path.expanduser(m.signing_key_file)) if m.signing_key_file else None
    signing_store = SigningStore(state_dir(cfg)) if key else None
    link = MavlinkLink(list(m.endpoints), m.system_id, m.component_id, signing_key=key,
                       signing_streams=signing_store.load() if signing_store else None,
                       rx_budget=RxBudget(m.peer_rx_per_s, m.rx_total_per_s), gcs_system_id=m.gcs_system_id)
    mc = cfg.mission
    mission = MissionServer(daemon.navigator.mission, daemon.limits(),
                            save=daemon.mission_store.save, distance_m=daemon.frame.distance_m,
                            home_item=daemon.home_item,
                            on_change=lambda items: daemon.requests.put(v.NewMission(tuple(items))),
                            item_timeout_s=mc.item_timeout_s, retries=mc.item_retries,
                            fence=fence_plan(daemon.fence_items, daemon.limits(), save=daemon.fence_store.save,
                                             distance_m=daemon.frame.distance_m,
                                             on_change=lambda items: daemon.requests.put(v.NewFence(tuple(items)))))
    params = ParamServer(cfg, daemon.params_store.load(), save=daemon.params_store.save,
                         on_change=lambda new_cfg, name: daemon.requests.put(v.NewConfig(new_cfg, name)))
    log.info("MAVLink: system %d component %d, %s%s", m.system_id, m.component_id, ", ".join(m.endpoints),
             ", signing on" if key else "")
    ground = GroundLink(cfg, link, daemon.frame, mission, params, daemon.snapshots, daemon.requests,
                        daemon.events, daemon.clock, signing_store=signing_store)
    ground.external_nav = _external_nav(daemon, key is not None)
    return ground


def _external_nav(daemon, signing: bool):
    """Position and heading from MAVLink (motion capture, a companion computer), where configured."""
    cfg = daemon.cfg
    sensors = tuple(s for s, source in (("position", cfg.gnss.source), ("heading", cfg.heading.source))
                    if source == "mavlink")
    if not sensors:
        return None
    from autopilot.mavlink.external_nav import ExternalNavDecoder, ExternalNavSource

    decoder = ExternalNavDecoder(daemon.frame, delay_s=cfg.gnss.delay_s)
    return ExternalNavSource(decoder, daemon.intake, sensors, system_id=cfg.gnss.mavlink_system_id, signing=signing)
