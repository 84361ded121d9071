"""A vessel for the ground-station tests: `simulator run` and `autopilot run` as real processes,
the daemon sending MAVLink to ports of the test's own on loopback, and clients on those ports."""
from __future__ import annotations

import json
import random
import select
import socket
import threading
from pathlib import Path

from autopilot.offline.gcs_client import GroundClient
from testing.hil_support import START_TIMEOUT_S, bench_overrides, free_udp_port, spawn, stop


class Vessel:
    def __init__(self, tmp_path: Path, ports: int = 1, extra=(), state_dir: Path | None = None, simulator=True):
        self.tmp_path = Path(tmp_path)
        self.state_dir = state_dir or self.tmp_path / "state"
        self.ports = [free_udp_port() for _ in range(ports)]
        endpoints = ", ".join(f'"udpout:127.0.0.1:{p}"' for p in self.ports)
        self.overrides = bench_overrides([f"mavlink.endpoints=[{endpoints}]", *extra], state_dir=self.state_dir)
        self.simulator = spawn("simulator.cli", ["run"], self.overrides, self.tmp_path / "simulator.log") if simulator else None
        self.daemon = None
        self.runs = 0
        self.start_daemon()

    def start_daemon(self) -> None:
        self.runs += 1
        self.report = self.tmp_path / f"daemon{self.runs}.json"
        self.daemon = spawn("autopilot.cli", ["run", "--report", str(self.report)], self.overrides,
                            self.tmp_path / f"autopilot{self.runs}.log")

    def stop_daemon(self) -> dict:
        assert stop(self.daemon) == 0, self.logs()
        return json.loads(self.report.read_text())

    def client(self, port_index: int = 0, **kwargs) -> GroundClient:
        client = GroundClient(f"udpin:127.0.0.1:{self.ports[port_index]}", **kwargs)
        client.wait_vehicle(START_TIMEOUT_S)
        return client

    def logs(self) -> str:
        return "\n".join(f"--- {p.name}\n{p.read_text()[-4000:]}" for p in sorted(self.tmp_path.glob("*.log")))

    def close(self) -> None:
        for process in (self.daemon, self.simulator):
            if process is not None:
                stop(process)


class LossyRelay:
    """Sits between the daemon and a ground station on UDP and drops a share of the datagrams in
    each direction (seeded, so a failure can be replayed)."""

    def __init__(self, listen_port: int, client_port: int, drop: float = 0.2, seed: int = 7):
        self.vehicle_side = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.vehicle_side.bind(("127.0.0.1", listen_port))  # where the daemon sends (its udpout)
        self.client_side = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.client_side.bind(("127.0.0.1", 0))
        self.client_address = ("127.0.0.1", client_port)
        self.vehicle_address = None
        self.drop, self.rng = drop, random.Random(seed)
        self.passed = self.dropped = 0
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, daemon=True)
        self._thread.start()

    def _run(self) -> None:
        socks = [self.vehicle_side, self.client_side]
        while not self._stop.is_set():
            ready, _, _ = select.select(socks, [], [], 0.05)
            for sock in ready:
                data, address = sock.recvfrom(65535)
                if sock is self.vehicle_side:
                    self.vehicle_address = address
                    destination, out = self.client_address, self.client_side
                else:
                    destination, out = self.vehicle_address, self.vehicle_side
                if destination is None or self.rng.random() < self.drop:
                    self.dropped += 1
                    continue
                self.passed += 1
                out.sendto(data, destination)

    def close(self) -> None:
        self._stop.set()
        self._thread.join(timeout=2.0)
        self.vehicle_side.close()
        self.client_side.close()
