"""Shared rig for the hardware-in-the-loop tests: real processes on loopback, each test on its
own ports and vessel id, watched over Zenoh like a ground tool would."""
from __future__ import annotations

import json
import math
import os
import queue
import random
import signal
import socket
import subprocess
import sys
import tempfile
import threading
import time
import uuid
from pathlib import Path

import can

from drivers.sensor_link import encode, key, sensor_key
from drivers.zenoh_session import open_session

ROOT = Path(__file__).resolve().parents[1]
START_TIMEOUT_S = 60.0  # generous: a loaded 2-core machine starts Python slowly


def _ephemeral_low() -> int:
    try:
        return int(Path("/proc/sys/net/ipv4/ip_local_port_range").read_text().split()[0])
    except (OSError, ValueError, IndexError):
        return 32768


def _free(kind: int) -> int:
    """A port free now, below the kernel's ephemeral range. bind(0) gives one from that range, which
    the kernel may hand to any outgoing connection (a Zenoh client's) before the test's process binds
    it: "Address already in use" in a CI run."""
    low = _ephemeral_low()
    rng = random.SystemRandom()
    for _ in range(100):
        port = rng.randrange(max(1024, low - 12000), low)
        with socket.socket(socket.AF_INET, kind) as s:
            try:
                s.bind(("127.0.0.1", port))
            except OSError:
                continue
            return port
    with socket.socket(socket.AF_INET, kind) as s:  # no luck below the range: the kernel's choice
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def free_port() -> int:
    return _free(socket.SOCK_STREAM)


def free_udp_port() -> int:
    return _free(socket.SOCK_DGRAM)


def bench_overrides(extra=(), state_dir: Path | None = None) -> list[str]:
    """--set values giving this rig its own endpoints, vessel id, ground-station port and state
    folder (so no test sees another's mission or parameters)."""
    state_dir = state_dir or Path(tempfile.mkdtemp(prefix="autopilot-state-"))
    return [f"link.sensor_endpoint=tcp/127.0.0.1:{free_port()}",
            f"link.telemetry_endpoint=tcp/127.0.0.1:{free_port()}",
            f"can.zenoh_endpoint=tcp/127.0.0.1:{free_port()}",
            f"link.vessel_id=test-{uuid.uuid4().hex[:8]}",
            f'mavlink.endpoints=["udpout:127.0.0.1:{free_udp_port()}"]',
            f"storage.state_dir={state_dir}", *extra]


def value(overrides, key: str) -> str:
    return next(o.split("=", 1)[1] for o in reversed(overrides) if o.startswith(key + "="))


def spawn(module: str, args, overrides, log_path: Path, env_extra=None, preexec_fn=None) -> subprocess.Popen:
    """`python -m module args --set ...` with output to log_path; preexec_fn runs in the child
    before exec (the benchmarks use it to start a process under SCHED_FIFO)."""
    sets = [a for o in overrides for a in ("--set", o)]
    log = open(log_path, "w")
    env = dict(os.environ, PYTHONUNBUFFERED="1", **(env_extra or {}))
    return subprocess.Popen([sys.executable, "-m", module, *args, *sets], stdout=log, stderr=subprocess.STDOUT,
                            cwd=ROOT, env=env, preexec_fn=preexec_fn)


def longest_stall_s(report: dict) -> float:
    """The longest a process (its --report) went without starting a tick on time: the longest gap
    between tick starts, a tick that began late, or one whose work ran long. After a long tick the
    loop skips the ticks it missed and the next one starts on the grid, so lateness alone does not
    show it (a 4 s control task in the VM came with a lateness of 76 ms)."""
    lateness_ms = report.get("tick_lateness_max_ms", report.get("lateness_ms_max", 0.0))
    gap_ms = report.get("tick_start_gap_max_ms", report.get("start_gap_ms_max", 0.0))
    work_ms = max([report.get("work_ms_max", 0.0), *(t["max_ms"] for t in report.get("tasks", {}).values())])
    return max(lateness_ms, gap_ms, work_ms) / 1e3


def stop(process: subprocess.Popen, sig=signal.SIGINT, timeout_s: float = 10.0) -> int:
    if process.poll() is None:
        process.send_signal(sig)
        try:
            process.wait(timeout=timeout_s)
        except subprocess.TimeoutExpired:
            process.kill()
            process.wait()
    return process.returncode


class Watch:
    """Subscribes to JSON samples on a key; tests wait on predicates, never on sleeps."""

    def __init__(self, session, key_expr: str):
        self.samples: list[dict] = []
        self._cond = threading.Condition()
        self._subscriber = session.declare_subscriber(key_expr, self._on)

    def _on(self, sample) -> None:
        try:
            obj = json.loads(sample.payload.to_bytes())
        except ValueError:
            return
        with self._cond:
            self.samples.append(obj)
            self._cond.notify_all()

    def wait_for(self, predicate, timeout_s: float, after: int = 0):
        """The first sample (from index `after` on) satisfying predicate, or None on timeout."""
        deadline = time.monotonic() + timeout_s
        with self._cond:
            index = after
            while True:
                while index < len(self.samples):
                    if predicate(self.samples[index]):
                        return self.samples[index]
                    index += 1
                remaining = deadline - time.monotonic()
                if remaining <= 0:
                    return None
                self._cond.wait(remaining)

    def count(self) -> int:
        with self._cond:
            return len(self.samples)

    def close(self) -> None:
        self._subscriber.undeclare()


class FrameCollector:
    """Reads a python-can bus on a thread, keeping every frame with its arrival time."""

    def __init__(self, bus):
        self.bus = bus
        self.frames: queue.Queue = queue.Queue()
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, daemon=True)
        self._thread.start()

    def _run(self) -> None:
        while not self._stop.is_set():
            msg = self.bus.recv(timeout=0.05)
            if msg is not None:
                self.frames.put((time.monotonic(), msg))

    def drain(self) -> list:
        out = []
        while True:
            try:
                out.append(self.frames.get_nowait())
            except queue.Empty:
                return out

    def close(self) -> None:
        self._stop.set()
        self._thread.join(timeout=2.0)
        self.bus.shutdown()


def session_for(*endpoints: str):
    return open_session(connect=list(endpoints))


class SensorSource:
    """The test as a sensor bridge: publishes position and heading at about 50 Hz."""

    def __init__(self, session, vessel):
        self.position = session.declare_publisher(sensor_key(vessel, "position"))
        self.heading = session.declare_publisher(sensor_key(vessel, "heading"))
        self.nan = threading.Event()
        self.done = threading.Event()
        self.thread = threading.Thread(target=self._run, daemon=True)

    def _run(self) -> None:
        while not self.done.wait(0.02):  # the sample rate of this fake sensor, not a test wait
            now = time.monotonic()
            x = math.nan if self.nan.is_set() else 10.0
            self.position.put(encode({"t_s": now, "x_n_m": x, "y_e_m": 0.0}))
            self.heading.put(encode({"t_s": now, "psi_rad": 1.57}))


class Bench:
    """One simulator, one daemon, and the tools a bench engineer would attach."""

    def __init__(self, tmp_path, guidance="circle", with_simulator=True, extra=(), daemon_env=None, daemon_args=()):
        self.overrides = bench_overrides(extra, state_dir=tmp_path / "state")
        self.guidance, self.with_simulator = guidance, with_simulator
        self.vessel = value(self.overrides, "link.vessel_id")
        sensor_ep = value(self.overrides, "link.sensor_endpoint")
        telemetry_ep = value(self.overrides, "link.telemetry_endpoint")
        self.can_ep = value(self.overrides, "can.zenoh_endpoint")
        self.simulator = None
        if with_simulator:
            self.simulator_report = tmp_path / "simulator.json"
            self.simulator = spawn("simulator.cli", ["run", "--report", str(self.simulator_report)], self.overrides,
                                   tmp_path / "simulator.log")
            self.session = session_for(sensor_ep, telemetry_ep)
        else:  # the test itself is the sensor source
            self.session = open_session(listen=[sensor_ep], connect=[telemetry_ep])
        self.daemon = spawn("autopilot.cli", ["run", "--guidance", guidance, *daemon_args], self.overrides,
                            tmp_path / "autopilot.log",
                            env_extra=daemon_env)
        self.truth = Watch(self.session, key(self.vessel, "truth"))
        self.telemetry = Watch(self.session, key(self.vessel, "telemetry"))
        bus = can.Bus(interface="zenoh", channel="hil0", connect=[self.can_ep])
        assert bus.wait_for_peers(START_TIMEOUT_S), "no CAN peer: the daemon did not start"
        self.monitor = FrameCollector(bus)
        self.log_dir = tmp_path

    def wait_active(self) -> dict:
        """Controlling: with ESCs to answer (the simulator's), a start mode arms once its checks pass."""
        armed = self.guidance != "hold" and self.with_simulator
        sample = self.telemetry.wait_for(lambda s: s["state"] == "active" and s["armed"] >= armed, START_TIMEOUT_S)
        assert sample is not None, self.logs()
        return sample

    def stop_simulator(self) -> dict:
        """SIGINT to the simulator; its report (loop statistics: how late its ticks started)."""
        assert stop(self.simulator, signal.SIGINT) == 0, self.logs()
        return json.loads(self.simulator_report.read_text())

    def logs(self) -> str:
        return "\n".join(f"--- {p.name}\n{p.read_text()[-3000:]}" for p in sorted(self.log_dir.glob("*.log")))

    def close(self) -> None:
        for process in (self.daemon, self.simulator):
            if process is not None:
                stop(process)
        self.monitor.close()
        self.truth.close()
        self.telemetry.close()
        self.session.close()
