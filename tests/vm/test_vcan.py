"""The SocketCAN path on a real Linux CAN stack: the driver, the emulated ESCs, the daemon and the
simulator on vcan0, watched with a raw AF_CAN socket as candump would.

Marked `socketcan`: skipped unless vcan0 exists. tests/test_socketcan_vm.py runs them in a VM with
a stock Debian kernel where this machine's kernel has no SocketCAN; on a Linux machine with vcan
they run directly (docs/runtime.md, "SocketCAN tests in a VM"). Taking vcan0 down needs
CAP_NET_ADMIN (root): that test skips without it. No fixed sleeps: every wait is on a condition
with a generous timeout (Python under emulation is slow to start).
"""
from __future__ import annotations

import errno
import fcntl
import json
import math
import os
import signal
import socket
import struct
import threading
import time

import can
import pytest

from autopilot.config import load_config
from autopilot.runtime.clock import MonotonicClock
from drivers.can_bus import enlarge_receive_buffer, open_bus
from drivers.dronecan_codec import DATA_TYPE_IDS, EscStatus, NodeStatus, RawCommand, TransferReassembler, rps_to_raw
from drivers.sensor_link import key
from drivers.thruster_driver import ACTIVE, ThrusterDriver
from testing.hil_support import Watch, bench_overrides, session_for, spawn, stop, value

CHANNEL = os.environ.get("CAN_TEST_CHANNEL", "vcan0")
SOCKETCAN = ("can.interface=socketcan", f"can.channel={CHANNEL}")
START_TIMEOUT_S = 180.0  # a Python process importing numpy, zenoh and can: ~10 s under emulation
TIMEOUT_S = 30.0         # for what takes milliseconds natively

pytestmark = [
    pytest.mark.socketcan,
    pytest.mark.skipif(not (hasattr(socket, "AF_CAN") and os.path.exists(f"/sys/class/net/{CHANNEL}")),
                       reason=f"needs SocketCAN ({CHANNEL}): tests/test_socketcan_vm.py runs these in a VM"),
]

CAN_EFF_FLAG, CAN_RTR_FLAG, CAN_ERR_FLAG, CAN_EFF_MASK = 0x80000000, 0x40000000, 0x20000000, 0x1FFFFFFF
CAN_FRAME = struct.Struct("=IB3x8s")  # struct can_frame
SIOCGIFFLAGS, SIOCSIFFLAGS, IFF_UP = 0x8913, 0x8914, 0x1
IFREQ_FLAGS = struct.Struct("16sh")


# ---------------------------------------------------------------- tools

class RawCanMonitor:
    """candump on a thread: a raw AF_CAN socket bound to the interface, drained as frames arrive
    (a socket left unread drops frames once its receive buffer is full)."""

    def __init__(self, channel: str = CHANNEL):
        self.sock = socket.socket(socket.AF_CAN, socket.SOCK_RAW, socket.CAN_RAW)
        enlarge_receive_buffer(self.sock, 4 << 20)
        self.sock.bind((channel,))
        self.sock.settimeout(0.05)
        self.frames: list[tuple[float, int, bytes]] = []  # (monotonic time, can_id with flags, data)
        self.by_id: dict[int, list] = {}  # the same frames by can_id
        self.errors: list[int] = []  # errno of failed reads (ENETDOWN when the interface goes down)
        self._cond = threading.Condition()
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name="candump", daemon=True)
        self._thread.start()

    def _run(self) -> None:
        while not self._stop.is_set():
            try:
                raw = self.sock.recv(CAN_FRAME.size)
            except socket.timeout:
                continue
            except OSError as exc:
                with self._cond:
                    self.errors.append(exc.errno)
                    self._cond.notify_all()
                continue
            can_id, dlc, data = CAN_FRAME.unpack(raw)
            frame = (time.monotonic(), can_id, data[:dlc])
            with self._cond:
                self.frames.append(frame)
                self.by_id.setdefault(can_id, []).append(frame)
                self._cond.notify_all()

    def count(self, can_id: int | None = None) -> int:
        with self._cond:
            return len(self.frames if can_id is None else self.by_id.get(can_id, ()))

    def wait_for(self, predicate, timeout_s: float, after: int = 0, can_id: int | None = None):
        """frames[after:] (of can_id only, if given) once predicate(them) holds; None on timeout."""
        deadline = time.monotonic() + timeout_s
        with self._cond:
            while True:
                frames = (self.frames if can_id is None else self.by_id.get(can_id, []))[after:]
                if predicate(frames):
                    return frames
                remaining = deadline - time.monotonic()
                if remaining <= 0:
                    return None
                self._cond.wait(remaining)

    def close(self) -> None:
        self._stop.set()
        self._thread.join(timeout=2.0)
        self.sock.close()


def decode(frames) -> list[tuple[float, int, object]]:
    """(time, source node, message) of every DroneCAN transfer in raw frames."""
    reassembler = TransferReassembler()
    out = []
    for t, can_id, data in frames:
        assert not can_id & (CAN_RTR_FLAG | CAN_ERR_FLAG), f"unexpected RTR/error frame {can_id:#x}"
        decoded = reassembler.feed(can_id & CAN_EFF_MASK, data, bool(can_id & CAN_EFF_FLAG), t)
        if decoded is not None:
            out.append((t, decoded.source_node_id, decoded.message))
    return out


def raw_commands(frames, node_id: int = 10) -> list[tuple[float, tuple[int, ...]]]:
    return [(t, m.cmd) for t, node, m in decode(frames) if isinstance(m, RawCommand) and node == node_id]


def command_id(node_id: int) -> int:
    """The CAN id (with the extended-frame flag) of node_id's esc.RawCommand, one frame each."""
    return CAN_EFF_FLAG | 16 << 24 | DATA_TYPE_IDS["RawCommand"] << 8 | node_id


def set_link_up(name: str, up: bool) -> None:
    """`ip link set NAME up|down`, by ioctl (no iproute2 needed)."""
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        request = IFREQ_FLAGS.pack(name.encode(), 0)
        flags = IFREQ_FLAGS.unpack(fcntl.ioctl(s, SIOCGIFFLAGS, request))[1]
        flags = (flags | IFF_UP) if up else (flags & ~IFF_UP)
        fcntl.ioctl(s, SIOCSIFFLAGS, IFREQ_FLAGS.pack(name.encode(), flags))


def link_is_up(name: str) -> bool:
    with open(f"/sys/class/net/{name}/flags") as f:
        return bool(int(f.read(), 16) & IFF_UP)


def wait_until(predicate, timeout_s: float, poll_s: float = 0.02) -> bool:
    """Poll a condition on state other threads update; True once it holds."""
    deadline = time.monotonic() + timeout_s
    idle = threading.Event()
    while not predicate():
        if time.monotonic() > deadline:
            return False
        idle.wait(poll_s)
    return True


def may_change_links() -> bool:
    try:
        set_link_up(CHANNEL, True)  # a no-op on an up interface, but it needs CAP_NET_ADMIN
        return True
    except PermissionError:
        return False


@pytest.fixture
def monitor():
    mon = RawCanMonitor()
    yield mon
    mon.close()


# ---------------------------------------------------------------- the driver on the kernel's bus

def test_the_driver_sends_dronecan_rawcommand_through_socketcan(monitor):
    cfg = load_config(overrides=list(SOCKETCAN))
    bus = open_bus(cfg.can, "autopilot")
    driver = ThrusterDriver(bus, cfg.can.node_id, cfg.esc.indices, cfg.esc.full_scale_rps, MonotonicClock(),
                            esc_node_ids=cfg.esc.node_ids)
    try:
        assert type(bus).__name__ == "SocketcanBus", type(bus)
        # The guest runs as root: the whole buffer asked for, which the kernel doubles.
        assert bus.socket.getsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF) == 2 * cfg.can.rx_buffer_bytes
        assert cfg.esc.indices == (0, 1, 2, 3) and cfg.esc.full_scale_rps == 100.0 and cfg.can.node_id == 10
        commands = [(12.5, -30.0, 55.0, -99.0), (0.0, 0.0, 0.0, 0.0), (100.0, -100.0, 0.5, -0.5),
                    (250.0, -1e9, 0.01, 7.0)]
        for n in commands:
            assert driver.send(n), driver.last_send_error
        assert driver.state == ACTIVE and driver.send_errors == 0 and driver.frames_tx == len(commands)
        frames = monitor.wait_for(lambda f: len(f) >= len(commands), TIMEOUT_S)
        assert frames is not None, f"nothing on {CHANNEL}: the driver did not use SocketCAN"
        # One frame per command (4 x int14 + tail byte): 29-bit id, priority 16, RawCommand 1030, node 10.
        assert [can_id for _, can_id, _ in frames] == [CAN_EFF_FLAG | 0x1004060A] * len(commands)
        assert (16 << 24 | DATA_TYPE_IDS["RawCommand"] << 8 | 10) == 0x1004060A
        got = [cmd for _, cmd in raw_commands(frames)]
        # 8191 is full scale (100 rps), clipped there; by hand: 12.5 rps = 1023.9 -> 1024, ...
        assert got[0] == (1024, -2457, 4505, -8109)
        assert got == [tuple(rps_to_raw(n, 100.0) for n in cmd) for cmd in commands]
        assert got[2] == (8191, -8191, 41, -41) and got[3] == (8191, -8191, 1, 573)
    finally:
        driver.close()


class _Commander:
    """Sends one command every 20 ms (the ESCs stop after 0.5 s without one) until stopped."""

    def __init__(self, driver, n_rps):
        self.driver, self.n_rps = driver, n_rps
        self.done = threading.Event()
        self.thread = threading.Thread(target=self._run, daemon=True)
        self.thread.start()

    def _run(self) -> None:
        while not self.done.wait(0.02):  # the command rate, not a test wait
            self.driver.send(self.n_rps)

    def stop(self) -> None:
        self.done.set()
        self.thread.join(timeout=5.0)


# ---------------------------------------------------------------- simulator and daemon over vcan0

# Under emulation Python runs 10-30 times slower than natively: the bench runs at lower rates, with
# the failsafe timeouts widened against the stalls of a loaded host. The wires are the same.
VM_RATES = ("simulator.rate_hz=100", "simulator.truth_rate_hz=10", "sensors.position_rate_hz=50",
            "sensors.heading_rate_hz=50", "esc.status_rate_hz=10", "loop.rate_hz=50",
            "esc.status_timeout_s=2.0", "failsafe.sensor_timeout_s=2.0",
            # No ground-station link: these tests are about CAN, and the emulated CPU is scarce.
            "mavlink.endpoints=[]")
DAEMON_NODE, TEST_NODE = 10, 11  # the daemon's DroneCAN node id (the default), and this test's driver


class VcanRig:
    """`simulator run` on vcan0 for the whole module; `autopilot run --guidance circle` joins it once
    the ESC test (which commands the ESCs itself) is done. Sensors and telemetry go over Zenoh, the
    thrusters' frames over the kernel's vcan0, watched by a raw socket from before either starts."""

    def __init__(self, log_dir):
        self.overrides = bench_overrides((*SOCKETCAN, *VM_RATES))
        self.cfg = load_config(overrides=self.overrides)
        self.vessel = value(self.overrides, "link.vessel_id")
        self.log_dir = log_dir
        self.report_path = log_dir / "report.json"
        self.monitor = RawCanMonitor()
        self.simulator = spawn("simulator.cli", ["run"], self.overrides, log_dir / "simulator.log")
        self.session = session_for(value(self.overrides, "link.sensor_endpoint"),
                                   value(self.overrides, "link.telemetry_endpoint"))
        self.truth = Watch(self.session, key(self.vessel, "truth"))
        self.telemetry = Watch(self.session, key(self.vessel, "telemetry"))
        self.daemon = None
        self.daemon_report = None
        self.link_downs = 0  # how often a test took vcan0 down: each is one CAN fault episode

    def start_daemon(self):
        if self.daemon is None:
            self.daemon = spawn("autopilot.cli", ["run", "--guidance", "circle", "--report", str(self.report_path)],
                                self.overrides, self.log_dir / "autopilot.log")
        return self

    def wait_active(self) -> dict:
        """The latest telemetry, or the next, that says the daemon controls and hears every ESC."""
        sample = self.telemetry.wait_for(lambda s: s["state"] == "active" and s["armed"] and not s["warnings"] and not s["faults"],
                                         START_TIMEOUT_S, after=max(0, self.telemetry.count() - 1))
        assert sample is not None, self.logs()
        return sample

    def logs(self) -> str:
        tail = self.telemetry.samples[-1:] or "no telemetry"
        return f"last telemetry: {tail}\n" + "\n".join(
            f"--- {p.name}\n{p.read_text()[-3000:]}" for p in sorted(self.log_dir.glob("*.log")))

    def close(self) -> None:
        for process in (self.daemon, self.simulator):
            if process is not None:
                stop(process)
        self.truth.close()
        self.telemetry.close()
        self.session.close()
        self.monitor.close()


@pytest.fixture(scope="module")
def rig(tmp_path_factory):
    bench = VcanRig(tmp_path_factory.mktemp("vcan"))
    yield bench
    bench.close()
    if may_change_links():
        set_link_up(CHANNEL, True)


@pytest.fixture
def bench(rig):
    if rig.daemon_report is not None:
        pytest.fail("the daemon was already stopped by an earlier test")
    return rig.start_daemon()


def test_the_simulated_escs_answer_the_driver_from_another_process(rig):
    cfg = rig.cfg
    assert rig.daemon is None, "the ESC test must have the bus to itself"
    driver = ThrusterDriver(open_bus(cfg.can, "autopilot"), TEST_NODE, cfg.esc.indices, cfg.esc.full_scale_rps,
                            MonotonicClock(), esc_node_ids=cfg.esc.node_ids)
    driver.start()
    first_frame = rig.monitor.count()
    target = (20.0, -20.0, 10.0, -10.0)
    commander = _Commander(driver, target)

    def statuses():
        return [mailbox.get()[0] for mailbox in driver.esc_status]

    def spinning_as_told() -> bool:  # and every ESC node heard from (NodeStatus comes at 1 Hz)
        return all(isinstance(s, EscStatus) and s.rpm * n > 0 and abs(s.rpm) >= 0.5 * abs(n) * 60.0
                   for s, n in zip(statuses(), target)) and sorted(driver.node_status) == sorted(cfg.esc.node_ids)

    try:
        assert wait_until(spinning_as_told, START_TIMEOUT_S), (statuses(), driver.node_status, rig.logs())
        assert [s.esc_index for s in statuses()] == list(cfg.esc.indices)
        # The simulated battery's terminal voltage: nearly full, sagging a little under the draw.
        assert all(cfg.simulator.battery_empty_v < s.voltage_v <= cfg.simulator.battery_full_v for s in statuses())
        assert driver.send_errors == 0 and driver.recv_errors == 0
        # Joining a busy bus: at most the two trailing frames of each ESC's transfer in progress are
        # orphans (see the report check of the last test); the frames themselves are intact.
        bad = {k for k, v in driver.reassembler.counters.items() if v and k != "decoded"}
        assert bad <= {"bad_tail", "incomplete"} and driver.bad_frames <= 8 + driver.frames_rx // 100, \
            driver.reassembler.counters
        # No more commands: each ESC stops its motor after the timeout and says so (health WARNING).
        commander.stop()
        stopped_at = time.monotonic()

        def all_warn() -> bool:
            return all((m := driver.node_status[node].get())[0].health == 1 and m[1] > stopped_at
                       for node in cfg.esc.node_ids)
        assert wait_until(all_warn, TIMEOUT_S), rig.logs()
        assert wait_until(lambda: all(s.rpm == 0 for s in statuses()), TIMEOUT_S), statuses()
        # The same conversation as a third socket on vcan0 saw it: commands from us, status from 20..23.
        def heard_all(frames) -> bool:
            seen = decode(frames)
            return all({node for _, node, m in seen if isinstance(m, kind)} == set(cfg.esc.node_ids)
                       for kind in (EscStatus, NodeStatus))
        frames = rig.monitor.wait_for(heard_all, TIMEOUT_S, after=first_frame)
        assert frames is not None
        commands = {(node, m.cmd) for _, node, m in decode(frames) if isinstance(m, RawCommand)}
        assert commands == {(TEST_NODE, (1638, -1638, 819, -819))}
    finally:
        commander.stop()
        driver.close()


def test_hil_circle_over_vcan0(bench):
    start = bench.wait_active()
    t0 = start["t_s"]
    moved = {"path_m": 0.0, "last": None}

    def circled(s) -> bool:  # at least 15 s of circle, and the vessel 1 m along it (0.2 m/s)
        if s["t_s"] < t0:
            return False
        if moved["last"] is not None:
            moved["path_m"] += math.hypot(s["eta"][0] - moved["last"][0], s["eta"][1] - moved["last"][1])
        moved["last"] = s["eta"]
        return s["t_s"] >= t0 + 15.0 and moved["path_m"] > 1.0
    end = bench.truth.wait_for(circled, START_TIMEOUT_S)  # a loaded host slows the emulated plant down
    assert end is not None, f"the vessel moved {moved['path_m']:.2f} m\n{bench.logs()}"
    assert any(abs(n) > 1.0 for n in end["n_rps"]), end  # the simulated motors turn
    late = bench.telemetry.wait_for(lambda s: s["t_s"] >= end["t_s"], TIMEOUT_S)
    assert late is not None and late["state"] == "active" and not late["faults"] and not late["warnings"], late
    assert late["can_send_errors"] == 0 and late["can_frames_rx"] > 300
    assert late["can_bad_frames"] * 100 < late["can_frames_rx"], late  # see the report check at the end
    # The daemon's RawCommand frames on the kernel's vcan0, as candump sees them.
    frames = bench.monitor.wait_for(lambda f: True, 0, can_id=command_id(DAEMON_NODE))
    commands = [(t, c) for t, c in raw_commands(frames) if t >= t0]
    assert len(commands) > 100, f"{len(commands)} RawCommand frames in 15 s at 50 Hz"
    assert sum(any(c) for _, c in commands) > 0.9 * len(commands)


def test_interface_down_is_a_reported_can_fault_and_the_daemon_recovers(bench):
    if not may_change_links():
        pytest.skip(f"taking {CHANNEL} down needs CAP_NET_ADMIN (root)")
    bench.wait_active()
    before = bench.telemetry.count()
    errors_before = len(bench.monitor.errors)
    probe = can.Bus(interface="socketcan", channel=CHANNEL)  # what python-can itself says
    set_link_up(CHANNEL, False)
    bench.link_downs += 1
    try:
        # The socket's pending error (sk_err), reported once, to whichever call comes first (a
        # send consumes it too); after that every send fails on the interface's state.
        with pytest.raises(can.CanOperationError, match="Error receiving: Network is down") as received:
            probe.recv(TIMEOUT_S)
        assert received.value.error_code == errno.ENETDOWN
        went_down = time.time()
        for _ in range(100_000):  # then the frames queued before, then reads just time out: still bound
            queued = probe.recv(0.1)
            if queued is None:
                break
            assert queued.timestamp <= went_down
        for _ in range(2):
            with pytest.raises(can.CanOperationError, match="Failed to transmit: Network is down") as sent:
                probe.send(can.Message(arbitration_id=0x7E0, is_extended_id=False, data=b"down"))
            assert sent.value.error_code == errno.ENETDOWN
        down = bench.telemetry.wait_for(lambda s: "can: send failed" in s["faults"], TIMEOUT_S, after=before)
        assert down is not None, bench.logs()
        assert down["can_send_errors"] > 0 and bench.daemon.poll() is None and bench.simulator.poll() is None
        # Still down a while later: still reported, the daemon's loop still running, no esc.Status heard.
        held = bench.telemetry.wait_for(lambda s: s["t_s"] > down["t_s"] + 2.5 and len(s["warnings"]) == 4,
                                        TIMEOUT_S, after=bench.telemetry.count())
        assert held is not None and "can: send failed" in held["faults"], bench.logs()
        assert held["can_send_errors"] > down["can_send_errors"]
        assert all("silent" in w for w in held["warnings"])
        # Every socket on vcan0 was told: ENETDOWN on its next read.
        assert bench.monitor.wait_for(lambda f: errno.ENETDOWN in bench.monitor.errors[errors_before:],
                                      TIMEOUT_S) is not None
    finally:
        set_link_up(CHANNEL, True)
        probe.shutdown()
    assert bench.monitor.count(0x7E0) == 0  # the refused frames never reached the bus
    frames_after_up = bench.monitor.count(command_id(DAEMON_NODE))
    recovered = bench.telemetry.wait_for(
        lambda s: s["t_s"] > held["t_s"] and not s["faults"] and not s["warnings"] and s["state"] == "active"
        and s["can_frames_rx"] > held["can_frames_rx"], TIMEOUT_S, after=bench.telemetry.count())
    assert recovered is not None, bench.logs()  # commands go out again and the ESCs are heard again
    assert recovered["can_send_errors"] >= held["can_send_errors"]
    assert bench.monitor.wait_for(lambda f: len(f) >= 10, TIMEOUT_S, after=frames_after_up,
                                  can_id=command_id(DAEMON_NODE)) is not None
    # One episode in the log, with python-can's reason: "Network is down" (ENETDOWN), or "No buffer
    # space available" (ENOBUFS) for a frame that met the interface as it was closing.
    text = (bench.log_dir / "autopilot.log").read_text()
    faults = [line for line in text.splitlines() if "FAULT: can: send failed: Failed to transmit:" in line]
    assert len(faults) == 1 and text.count("can: recovered (") == 1, text[-3000:]


def test_sigint_stops_the_thrusters_and_the_report_counts_every_frame(bench):
    bench.wait_active()
    assert stop(bench.daemon, signal.SIGINT) == 0, bench.logs()
    bench.daemon_report = report = json.loads(bench.report_path.read_text())
    assert [f["reason"] for f in report["faults"]] == ["can: send failed"] * bench.link_downs, report["faults"]
    assert (report["can_send_errors"] > 0) == (bench.link_downs > 0)
    # Frames arrive intact (no bad CRC, toggle, length or type): the only bad frames are pieces of
    # three-frame esc.Status transfers cut short, when the daemon joined the bus in the middle of
    # one, when vcan0 went down or came back in the middle of one, or when a stall of the emulated
    # machine outlasted the 0.5 s transfer timeout. A handful, never a trend.
    # Frames the kernel dropped for a full receive buffer (the daemon starved) say why, if any are bad.
    kinds, drops = report["can_bad_frame_kinds"], report["can_rx_kernel_drops"]
    assert isinstance(drops, int) and drops >= 0, drops
    assert set(kinds) <= {"incomplete", "bad_tail"} and report["can_bad_frames"] * 100 < report["can_frames_rx"], (
        kinds, f"{drops} dropped by the kernel")
    # Every frame the daemon sent is on the wire, in full; the last commands are zero. Only the one
    # frame in flight as vcan0 went down may be lost without an error: it passed can_send()'s IFF_UP
    # check, then netif_rx() dropped its copy to the local sockets (the device was no longer running).
    sent, lost_at_most = report["can_frames_tx"], bench.link_downs

    def all_in(mine) -> bool:
        return len(mine) >= sent - lost_at_most and [c for _, c in raw_commands(mine[-3:])] == [(0, 0, 0, 0)] * 3
    frames = bench.monitor.wait_for(all_in, TIMEOUT_S, can_id=command_id(DAEMON_NODE))
    assert frames is not None, (bench.monitor.count(command_id(DAEMON_NODE)), sent)
    commands = raw_commands(frames, DAEMON_NODE)
    assert sent - lost_at_most <= len(commands) <= sent and sent > 100
    assert [c for _, c in commands[-3:]] == [(0, 0, 0, 0)] * 3, "SIGINT must leave the thrusters commanded to zero"
