"""The vessel in-process: the daemon's ports without sockets or threads, on the simulated clock.

    sensors     the plant (simulator/plant.py) sampled by simulator/sensors.py, each sample offered
                to the daemon's own SampleIntake (its checks: finite, not too old, not in the
                future, in order), as its receive threads would
    thrusters   the daemon's ThrusterDriver on a python-can `virtual` bus (InProcessBus); on the other end the
                simulated ESCs (simulator/esc.py) decode its real DroneCAN esc.RawCommand frames,
                drive the plant's shaft speeds, stop after esc.command_timeout_s without commands,
                and answer with esc.Status at 20 Hz (the simulated battery's voltage)
    ground      an in-process ground station: requests into the daemon's queue, the daemon's
                events kept (the latest `max_events`), GCS heartbeats by `heartbeat(t_s)`,
                parameters through the link's own ParamServer, whole missions and fences
                through the upload's checks into the daemon's stores

`InProcessVessel(cfg, guidance=...)` builds a real `Daemon` on these ports. The plant is a task of
the daemon's own loop, first in its table: each tick it lets the ESCs take the last command,
steps the plant by one period, and offers the sensor samples due; then the daemon's control task
reads, updates and writes. Run it with `vessel.run(seconds)` (the daemon's real `FixedRateLoop`
and schedule table) or tick by tick with `vessel.tick()`. Nothing here sleeps or binds a socket.

Fault hooks (for tests and `autopilot soak`): `position(t_s, fix)` and `heading(t_s, sample)` may
replace or drop (None) a sample; `esc_silent` (set of thruster indices whose esc.Status stops),
`esc_dead` (thrusters whose ESC stops driving its motor too), `bus.off` (every send of the daemon's
fails, as on a CAN bus-off or an interface that is down).
"""
from __future__ import annotations

import itertools
import math
import queue
from collections import deque

import can
import numpy as np
from can.interfaces.virtual import VirtualBus, channels_lock

from autopilot.config import with_values
from autopilot.mavlink.params import ParamServer
from autopilot.runtime.clock import SimulatedClock
from autopilot.runtime.daemon import Daemon
from autopilot.runtime.loop import Task
from autopilot.runtime.ports import Ports
from autopilot.vehicle import NewConfig, NewFence, NewMission
from drivers.thruster_driver import ThrusterDriver
from simulator.battery import Battery
from simulator.esc import EscBank
from simulator.plant import Plant
from simulator.sensors import SensorSuite

ESC_STATUS_RATE_HZ = 20.0
_channels = itertools.count()


class _FrameQueue(deque):
    """A bus's receive queue without queue.Queue's lock and condition (a frame costs two
    deque operations): in-process there is no receive thread to wake. Peers on the channel
    that are plain VirtualBus instances put into it as into their own queue."""

    # Compared by identity, as queue.Queue is: the channel's list finds (and removes) a bus's own
    # queue, not another that is equal because it is empty too.
    __eq__, __hash__ = object.__eq__, object.__hash__

    def put_nowait(self, msg: can.Message) -> None:
        self.append(msg)

    def get(self, block: bool = True, timeout: float | None = None) -> can.Message:
        try:
            return self.popleft()
        except IndexError:
            raise queue.Empty from None


class InProcessBus(VirtualBus):
    """python-can's `virtual` bus, with three differences for a long in-process run:

    - a sent Message is handed to the other buses on the channel as it is: `VirtualBus.send`
      deep-copies it for each (20 us a frame, half the cost of the CAN path here), and nobody
      on an in-process bus changes a Message after sending it;
    - its receive queue is a plain deque (_FrameQueue) and `recv` never blocks: nothing runs
      beside the loop to deliver a frame while it would wait (and no filters are applied);
    - `off`: every send fails with CanOperationError and delivers nothing, as SocketCAN's do while
      the interface is down or the controller is bus-off.
    """

    def __init__(self, channel: str):
        super().__init__(channel=channel, receive_own_messages=False)
        with channels_lock:
            self.channel[self.channel.index(self.queue)] = self.queue = _FrameQueue()
        self.off = False

    def send(self, msg: can.Message, timeout: float | None = None) -> None:
        self._check_if_open()
        if self.off:
            raise can.CanOperationError("Failed to transmit: Network is down")
        for bus_queue in self.channel:
            if bus_queue is not self.queue:
                bus_queue.put_nowait(msg)

    def recv(self, timeout: float | None = None) -> can.Message | None:
        """The next frame waiting, or None at once."""
        self._check_if_open()
        return self.queue.popleft() if self.queue else None


class InProcessGround:
    """A ground station in the same process: it puts requests straight into the daemon's queue
    and keeps the events the daemon says (STATUSTEXT, items reached)."""

    def __init__(self, daemon, max_events: int = 1000):
        self.requests, self._events, self._daemon = daemon.requests, daemon.events, daemon
        self.params = ParamServer(daemon.cfg, daemon.params_store.load(), save=daemon.params_store.save,
                                  on_change=lambda cfg, key: daemon.requests.put(NewConfig(cfg, key)))
        self.gcs_last_heard_s: float | None = None  # what the daemon's GCS failsafe reads
        self.events: deque = deque(maxlen=max_events)
        self.requests_sent = 0
        self.external_nav = None  # no MAVLink position source in process

    def heartbeat(self, t_s: float) -> None:
        self.gcs_last_heard_s = t_s

    def set_param(self, name: str, value: float) -> bool:
        """PARAM_SET as the MAVLink link takes it (ParamServer: checked, stored, then applied
        between ticks); False when refused."""
        accepted = self.params.counters["sets_accepted"]
        self.params.set_param(name, value)
        return self.params.counters["sets_accepted"] > accepted

    def upload(self, items) -> str | None:
        """A whole mission as a MAVLink upload ends: the upload's checks, stored, then applied
        between ticks; why it was refused, or None."""
        return self._keep(items, self._daemon.mission_store, NewMission)

    def upload_fence(self, items) -> str | None:
        """A whole geofence (MISSION_TYPE_FENCE items) as its upload ends; why it was refused, or None."""
        return self._keep(items, self._daemon.fence_store, NewFence)

    def _keep(self, items, store, request) -> str | None:
        """Through the store's own checks (those an upload makes), onto disk, then to the daemon."""
        items = list(items)  # once: an iterator would reach the store and the daemon empty
        refusal = store.check(items, self._daemon.limits(), self._daemon.frame.distance_m)
        if refusal is not None:
            return refusal[1]
        store.save(items)
        self.send(request(tuple(items)))
        return None

    def send(self, request) -> None:
        self.requests.put(request)
        self.requests_sent += 1

    def take_events(self) -> list:
        """The daemon's events since the last call (also kept in `events`)."""
        new = self._events.drain()
        self.events.extend(new)
        return new

    def texts(self) -> list[str]:
        self.take_events()
        return [e.text for e in self.events if hasattr(e, "text")]

    def start(self) -> None: ...

    def stop(self) -> None: ...

    def close(self) -> None: ...

    def update_params(self, cfg) -> None:
        self.params.cfg = cfg

    def params_in_use(self) -> dict:
        return {}

    def counters(self) -> dict:
        return {"requests": self.requests_sent, "events": len(self.events)}


class LatestTelemetry:
    """Telemetry kept as the latest payload per key, instead of a Zenoh publisher."""

    def __init__(self):
        self.latest: dict[str, dict] = {}

    def put(self, key: str, payload: dict) -> None:
        self.latest[key] = payload

    def close(self) -> None: ...


def inprocess_config(cfg, channel: str | None = None):
    """The configuration the in-process vessel runs: its own virtual CAN channel, no MAVLink
    endpoint, and ticks on the grid (the simulated clock has no arrival to start a tick early on)."""
    return with_values(cfg, {"can.interface": "virtual",
                             "can.channel": channel or f"inprocess-{next(_channels)}",
                             "mavlink.endpoints": [], "loop.sample_trigger_window": 0.0}, source="in-process")


class InProcessVessel:
    def __init__(self, cfg, guidance: str | None = None, *, ground: bool = True, clock=None, eta0=None,
                 start_s: float = 100.0, after_tasks=()):
        self.cfg = cfg = inprocess_config(cfg)
        self.clock = clock or SimulatedClock(start_s)
        self.plant = Plant(cfg, eta0=cfg.simulator.initial_pose if eta0 is None else eta0)
        self.sensors = SensorSuite(cfg.sensors)
        sc = cfg.simulator
        self.battery = Battery(sc.battery_capacity_ah, sc.battery_full_v, sc.battery_empty_v, sc.battery_resistance_ohm)
        self.escs = EscBank(cfg.esc, cfg.thrusters.names, self.clock)
        self.esc_bus = InProcessBus(cfg.can.channel)
        self.bus: InProcessBus | None = None  # the daemon's end
        self.position = self.heading = None  # sample hooks: (t_s, sample) -> sample or None
        self.esc_silent: set[int] = set()
        self.esc_dead: set[int] = set()
        self.on_tick = None  # called with the vessel after the plant's part of each tick (a probe)
        self._with_ground = ground
        self._after_tasks = list(after_tasks)  # loop tasks after the daemon's own (autopilot soak's probe)
        self._status_every = max(1, round(cfg.loop.rate_hz / ESC_STATUS_RATE_HZ))
        self._k = 0
        self._stepped = False
        self._t0_s: float | None = None  # tick() keeps the loop's grid from here
        self._ticks = 0
        self.dt_s = 1.0 / cfg.loop.rate_hz
        try:
            self.daemon = Daemon(cfg, clock=self.clock, guidance=guidance, ports=self.ports)
        except BaseException:
            self.esc_bus.shutdown()
            raise
        self.ground: InProcessGround | None = self.daemon.ground

    def restart(self, guidance: str | None = None) -> None:
        """A fresh daemon on the same state folder, the world carrying on (as after a reboot)."""
        self.daemon.close()
        self.daemon = Daemon(self.cfg, clock=self.clock, guidance=guidance, ports=self.ports)
        self.ground = self.daemon.ground

    # -- the ports ---------------------------------------------------------------------------
    def ports(self, daemon) -> Ports:
        cfg = daemon.cfg
        self.bus = InProcessBus(cfg.can.channel)
        driver = ThrusterDriver(self.bus, cfg.can.node_id, cfg.esc.indices, cfg.esc.full_scale_rps, daemon.clock,
                                esc_node_ids=cfg.esc.node_ids, battery_node_id=cfg.esc.battery_node_id)
        return Ports(driver=driver, telemetry=LatestTelemetry(),
                     ground=InProcessGround(daemon) if self._with_ground else None,
                     read=lambda now_s: driver.receive_pending(), threads=False,
                     tasks=[Task("plant", cfg.loop.rate_hz, math.inf, self.world)], after=list(self._after_tasks))

    # -- the world's part of a tick ----------------------------------------------------------
    def world(self, now_s: float) -> None:
        """The ESCs take the daemon's last command, the plant steps one period, the sensors due
        are offered to the daemon, and the ESCs report (20 Hz)."""
        if self._stepped:
            self.deliver()
            targets = self.escs.shaft_targets()
            for i in self.esc_dead:
                targets[i] = 0.0
            self.plant.command(targets)
            self.plant.step(self.dt_s)
        self._stepped = True
        intake = self.daemon.intake
        # The plant's time on the loop's grid (k / rate): its own sum of steps drifts by ~1e-10 s
        # over hours, enough to make a sensor's schedule fire twice.
        # Stamped on arrival (now_s), as a receive thread would.
        fix, heading = self.sensors.sample(self._k / self.cfg.loop.rate_hz, self.plant.state[:3], now_s)
        if fix is not None:
            fix = self.position(now_s, fix) if self.position else fix
            if fix is not None:
                intake.offer("position", fix)
        if heading is not None:
            heading = self.heading(now_s, heading) if self.heading else heading
            if heading is not None:
                intake.offer("heading", heading)
        if self._k % self._status_every == 0:
            self._esc_status(now_s)
        self._k += 1
        if self.on_tick is not None:
            self.on_tick(self)

    def deliver(self) -> int:
        """The ESCs take every frame the daemon sent since the last call; how many there were."""
        n = 0
        while (msg := self.esc_bus.recv()) is not None:
            self.escs.on_frame(msg.arbitration_id, bytes(msg.data), msg.is_extended_id)
            n += 1
        return n

    def _esc_status(self, now_s: float) -> None:
        thrust_n = self.plant.thrust_n()
        self.battery.draw(sum(self.escs.currents_a(thrust_n)), self._status_every * self.dt_s)
        frames = self.escs.status_frames(self.plant.thrusters.n_rps, thrust_n, self.battery.voltage_v)
        per_esc = len(frames) // len(self.escs.names)
        for i in range(len(self.escs.names)):
            if i in self.esc_silent or i in self.esc_dead:
                continue
            for arbitration_id, data in frames[i * per_esc:(i + 1) * per_esc]:
                self.esc_bus.send(can.Message(arbitration_id=arbitration_id, data=data, is_extended_id=True))

    # -- running -----------------------------------------------------------------------------
    def tick(self) -> None:
        """One tick by hand: the world, then the daemon's control task."""
        if self._t0_s is None:
            self._t0_s, self._ticks = self.clock.now_s(), 0
        now_s = self.clock.now_s()
        self.world(now_s)
        self.daemon.control(now_s)
        self._ticks += 1
        self.clock.sleep_until(self._t0_s + self._ticks / self.cfg.loop.rate_hz)  # the loop's grid: no drift

    def run(self, seconds: float, each=None) -> None:
        """Tick for `seconds` of simulated time; `each(vessel)` after every tick."""
        for _ in range(int(round(seconds / self.dt_s))):
            self.tick()
            if each is not None:
                each(self)

    @property
    def n_cmd_rps(self) -> np.ndarray:
        """What the daemon commanded last."""
        return self.daemon.last_n_rps

    @property
    def true_xy(self) -> tuple[float, float]:
        return float(self.plant.state[0]), float(self.plant.state[1])

    def distance_from(self, xy) -> float:
        x, y = self.true_xy
        return math.hypot(x - xy[0], y - xy[1])

    def close(self) -> None:
        try:
            self.daemon.close()
        finally:
            self.esc_bus.shutdown()
