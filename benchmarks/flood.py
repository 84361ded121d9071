"""The ground link under a flood: control-loop lateness and the ground station's round trip, without
and with 10,000 datagrams/s of random bytes, random valid messages and mission abuse.

Two runs of the same set-up in one group: `simulator run` and `autopilot run --guidance circle`
as processes on loopback, the daemon sending MAVLink to a ground station in this process, which
asks PARAM_REQUEST_READ every 50 ms and times each PARAM_VALUE; in the second run
`benchmarks/flood_sender.py` floods the daemon's MAVLink port from a process and a port of its
own. Lateness is the daemon report's tick lateness p99 (the whole run); the round trip is the
95th percentile of the ground station's requests (a request unanswered within 1 s counts as 1 s).
"""
from __future__ import annotations

import json
import os
import select
import socket
import subprocess
import sys
import time

from benchmarks.common import ROOT, Context, Figure, percentile
from testing.hil_support import START_TIMEOUT_S, bench_overrides, free_udp_port, spawn, stop

os.environ.setdefault("MAVLINK20", "1")
from pymavlink.dialects.v20 import ardupilotmega as mv  # noqa: E402

SECONDS = {"full": 20.0, "quick": 10.0, "smoke": 3.0}
FLOOD_PER_S = 10_000
FLOOD_PORTS = int(os.environ.get("FLOOD_PORTS", "1"))  # source ports of the flood (1: the figures' set-up)
REQUEST_PERIOD_S = 0.05
REPLY_TIMEOUT_S = 1.0
EXIT_GRACE_S = 90.0


class _GroundStation:
    def __init__(self, port: int):
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.bind(("127.0.0.1", port))
        self.mav = mv.MAVLink(None, srcSystem=255, srcComponent=190)
        self.mav.robust_parsing = True
        self.vehicle: tuple | None = None

    def wait_vehicle(self, timeout_s: float) -> tuple:
        ready, _, _ = select.select([self.sock], [], [], timeout_s)
        if not ready:
            raise RuntimeError("no MAVLink from the daemon")
        _, self.vehicle = self.sock.recvfrom(65535)
        return self.vehicle

    def round_trip_s(self, index: int) -> float:
        self.sock.sendto(self.mav.param_request_read_encode(1, 1, b"", index).pack(self.mav), self.vehicle)
        start = time.perf_counter()
        while (left := start + REPLY_TIMEOUT_S - time.perf_counter()) > 0:
            ready, _, _ = select.select([self.sock], [], [], left)
            if not ready:
                break
            data, _ = self.sock.recvfrom(65535)
            for msg in self.mav.parse_buffer(data) or []:
                if msg.get_type() == "PARAM_VALUE" and msg.param_index == index:
                    return time.perf_counter() - start
        return REPLY_TIMEOUT_S

    def close(self) -> None:
        self.sock.close()


def _run(ctx: Context, flood: bool, seconds: float) -> tuple[dict, list[float], str]:
    work = ctx.work_dir / "flood"
    work.mkdir(parents=True, exist_ok=True)
    tag = "flood" if flood else "noflood"
    port = free_udp_port()
    gcs = _GroundStation(port)
    overrides = bench_overrides([f'mavlink.endpoints=["udpout:127.0.0.1:{port}"]'], state_dir=work / f"state_{tag}")
    report_path = work / f"daemon_{tag}.json"
    report_path.unlink(missing_ok=True)
    simulator = spawn("simulator.cli", ["run"], overrides, work / f"simulator_{tag}.log")
    daemon = spawn("autopilot.cli", ["run", "--guidance", "circle", "--duration", f"{seconds:g}", "--report",
                                     str(report_path)], overrides, work / f"autopilot_{tag}.log")
    flooder, rtts, flood_out = None, [], ""
    try:
        vehicle = gcs.wait_vehicle(START_TIMEOUT_S)
        if flood:
            flooder = subprocess.Popen([sys.executable, "-m", "benchmarks.flood_sender", f"{vehicle[0]}:{vehicle[1]}",
                                        str(FLOOD_PER_S), f"{seconds:g}", str(FLOOD_PORTS)], cwd=ROOT, stdout=subprocess.PIPE, text=True)
        deadline = time.monotonic() + seconds + EXIT_GRACE_S
        index = 0
        while daemon.poll() is None and time.monotonic() < deadline:
            rtts.append(gcs.round_trip_s(index % 10))
            index += 1
            time.sleep(REQUEST_PERIOD_S)
    finally:
        if flooder is not None:
            try:
                flood_out = flooder.communicate(timeout=30)[0].strip()
            except subprocess.TimeoutExpired:
                flooder.kill()
        stop(daemon)
        stop(simulator)
        gcs.close()
    if not report_path.exists():
        raise RuntimeError(f"the daemon wrote no report; see {work}/autopilot_{tag}.log")
    return json.loads(report_path.read_text()), rtts, flood_out


def run(ctx: Context) -> list[Figure]:
    seconds = SECONDS[ctx.mode]
    figures = []
    for flood in (False, True):
        report, rtts, sent = _run(ctx, flood, seconds)
        prefix = "flood" if flood else "noflood"
        load = open("/proc/loadavg").read().split()[0] if os.path.exists("/proc/loadavg") else "?"
        how = (f"`autopilot run --guidance circle` {seconds:g} s against `simulator run`"
               + (f", {FLOOD_PER_S} datagrams/s from benchmarks/flood_sender.py on {FLOOD_PORTS} port(s)"
                  if flood else ", no flood"))
        note = f"load average {load} after the run" + (f"; {sent}" if sent else "")
        link = report.get("mavlink") or {}
        ctx.log(f"  {prefix}: lateness p99 {report['tick_lateness_p99_ms']:.3f} ms, overruns {report['overruns']}, "
                f"GCS round trip p95 {1e3 * percentile(rtts, 0.95):.2f} ms ({len(rtts)} requests); "
                f"dropped unparsed {link.get('mavlink_rx_over_budget')}; {note}")
        figures += [
            Figure(f"{prefix}_lateness_p99_ms", report["tick_lateness_p99_ms"], "ms", how + "; daemon report", note),
            Figure(f"{prefix}_overruns", report["overruns"], "", how + "; daemon report", note),
            Figure(f"{prefix}_gcs_rtt_p95_ms", 1e3 * percentile(rtts, 0.95) if rtts else None, "ms",
                   how + "; PARAM_REQUEST_READ every 50 ms to its PARAM_VALUE, p95", note),
            Figure(f"{prefix}_rx_over_budget", link.get("mavlink_rx_over_budget"), "datagrams",
                   how + "; dropped before parsing (receive budget)", note),
        ]
    return figures
