"""`autopilot fleet --vessels N --duration S --out DIR`: N vessels over one router, watched from one
shore station, on this machine (docs/fleet.md).

Each vessel is a simulator and a daemon, both clients of the router as the vessel's own user; the
access control keeps each under its own vessel/<id>/. Vessel n is `vessel.number = n` (its id,
system id and state folder follow), starts 30 m east of the one before, and gets its own mission
over MAVLink: circles for odd numbers, squares for even ones, each around its own start. Every
daemon also sends to the ground-station port (14550: QGroundControl sees all N as separate systems).
The shore station subscribes to every vessel's telemetry through the router for the figure and the
tracking error; the daemons' reports give ticks, overruns and faults. DIR gets fleet.json and
fleet.png.
"""
from __future__ import annotations

import json
import math
import os
import secrets
import signal
import socket
import subprocess
import sys
import threading
import time
from pathlib import Path

import zenoh

from autopilot.common.files import write_json
from autopilot.config import load_config
from autopilot.fleet.acl import SHORE_USER, acl_text
from autopilot.mission import items as mi
from autopilot.modes import Mode
from autopilot.offline.gcs_client import ClientError, GroundClient
from drivers.zenoh_session import Security, zenoh_config

SPACING_M = 30.0
RADIUS_M = 2.5  # a lap of the circle in about 80 s at the default 0.2 m/s
START_TIMEOUT_S = 90.0


def _free_port(kind=socket.SOCK_STREAM) -> int:
    with socket.socket(socket.AF_INET, kind) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def mission_for(number: int, centre_n_m: float, centre_e_m: float) -> list[mi.MissionItem]:
    """Circles (odd vessels) or a repeated square (even ones) around a vessel's own start."""
    def local(seq, command, x_m, y_m, **params):
        return mi.MissionItem(seq=seq, frame=mi.FRAME_LOCAL_NED, command=command, x=round(x_m * 1e4),
                              y=round(y_m * 1e4), **params)
    home = local(0, mi.NAV_WAYPOINT, centre_n_m, centre_e_m)
    if number % 2:
        return [home, local(1, mi.NAV_LOITER_TURNS, centre_n_m, centre_e_m, param1=100.0, param3=RADIUS_M)]
    corners = [(RADIUS_M, RADIUS_M), (RADIUS_M, -RADIUS_M), (-RADIUS_M, -RADIUS_M), (-RADIUS_M, RADIUS_M)]
    square = [local(i + 1, mi.NAV_WAYPOINT, centre_n_m + dn, centre_e_m + de) for i, (dn, de) in enumerate(corners)]
    return [home, *square, local(5, mi.DO_JUMP, 0.0, 0.0, param1=1.0, param2=-1.0)]


class _Shore:
    """The shore station: every vessel's samples through the router (counted), its telemetry kept."""

    def __init__(self, router: str, password: str):
        self.session = zenoh.open(zenoh_config(connect=[router], mode="client",
                                               security=Security(user=SHORE_USER, password=password)))
        self.tracks: dict[str, list[dict]] = {}
        self.samples = 0  # every vessel/** sample the router delivered here
        self._lock = threading.Lock()
        self._sub = self.session.declare_subscriber("vessel/**", self._on)

    def _on(self, sample) -> None:
        key = str(sample.key_expr)
        self.samples += 1  # one callback thread: no lock needed for the count
        if not key.endswith("/telemetry"):
            return
        vessel = key.split("/")[1]
        try:
            row = json.loads(sample.payload.to_bytes())
        except ValueError:
            return
        with self._lock:
            self.tracks.setdefault(vessel, []).append(row)

    def close(self) -> None:
        self._sub.undeclare()
        self.session.close()


def _spawn(module: str, args: list[str], sets: list[str], log: Path) -> subprocess.Popen:
    argv = [sys.executable, "-m", module, *args, *[a for s in sets for a in ("--set", s)]]
    return subprocess.Popen(argv, stdout=open(log, "w"), stderr=subprocess.STDOUT,
                            env=dict(os.environ, PYTHONUNBUFFERED="1"))


def _stop(process: subprocess.Popen, timeout_s: float = 15.0) -> int:
    if process.poll() is None:
        process.send_signal(signal.SIGINT)
        try:
            return process.wait(timeout_s)
        except subprocess.TimeoutExpired:
            process.kill()
    return process.wait()


def _wait_log(path: Path, text: str, process: subprocess.Popen, timeout_s: float) -> None:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if text in path.read_text(errors="replace"):
            return
        if process.poll() is not None:
            raise RuntimeError(f"{path.name}: exited before '{text}':\n{path.read_text()[-2000:]}")
        time.sleep(0.1)
    raise RuntimeError(f"{path.name}: no '{text}' within {timeout_s:g} s")


def rse_mean_m(rows: list[dict], skip_s: float) -> float:
    """Mean position error |eta - eta_d| of the telemetry after the first skip_s seconds (joining)."""
    rows = [r for r in rows if r.get("eta_d") is not None and r.get("eta") is not None]
    if not rows:
        return math.nan
    t0 = rows[0]["t_s"]
    errors = [math.hypot(r["eta"][0] - r["eta_d"][0], r["eta"][1] - r["eta_d"][1]) for r in rows
              if r["t_s"] - t0 >= skip_s and all(math.isfinite(v) for v in (*r["eta"][:2], *r["eta_d"][:2]))]
    return sum(errors) / len(errors) if errors else math.nan


def plot_fleet(tracks: dict[str, list[dict]], path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(8, 6))
    for vessel, rows in sorted(tracks.items()):
        rows = [r for r in rows if r.get("eta")]
        ax.plot([r["eta"][1] for r in rows], [r["eta"][0] for r in rows], label=vessel)
        ref = [r for r in rows if r.get("eta_d")]
        ax.plot([r["eta_d"][1] for r in ref], [r["eta_d"][0] for r in ref], "k:", linewidth=0.6)
    ax.set_xlabel("east y_e [m]")
    ax.set_ylabel("north x_n [m]")
    ax.set_aspect("equal", adjustable="datalim")
    ax.set_title(f"Fleet: {len(tracks)} vessels through one router (dotted: references)")
    ax.legend(loc="best", fontsize="small")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def run_fleet(n_vessels: int, duration_s: float, out_dir: Path, config=None, overrides=(),
              gcs_port: int = 14550) -> int:
    """The command: run, write DIR/fleet.json and DIR/fleet.png, print one line per vessel."""
    try:
        payload = fleet_run(n_vessels, duration_s, out_dir, config, overrides, gcs_port)
    except (ClientError, RuntimeError) as exc:  # a vehicle that never answered, a process that died
        print(f"error: {exc}", file=sys.stderr)
        return 1
    for r in payload["vessels"]:
        print(f"{r['vessel']}: system {r['system_id']}, mean error {r['rse_mean_m']:.3f} m, {r['ticks']} ticks, "
              f"{r['overruns']} overruns, lateness p99 {r['lateness_p99_ms']:.3f} ms, {len(r['faults'])} faults")
    print(f"router: {payload['router_cpu_fraction']:.1%} of a core, {payload['router_messages_per_s']:.0f} "
          f"vessel samples/s delivered to the shore, {payload['router_denied_total']} refused")
    print(f"fleet: {Path(out_dir) / 'fleet.json'}, {Path(out_dir) / 'fleet.png'}")
    return 0


def fleet_run(n_vessels: int, duration_s: float, out_dir: Path, config=None, overrides=(),
              gcs_port: int = 14550) -> dict:
    """Run the fleet; its payload (also DIR/fleet.json)."""
    if not 1 <= n_vessels <= 254:
        raise ValueError(f"--vessels must be 1-254, got {n_vessels}")
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    cfgs = [load_config(config, overrides=[*overrides, f"vessel.number={n}"]) for n in range(1, n_vessels + 1)]
    ids = [c.link.vessel_id for c in cfgs]
    # Credentials for this run only: random passwords, files readable by this user alone.
    secret_dir = out_dir / "credentials"
    secret_dir.mkdir(exist_ok=True)
    os.chmod(secret_dir, 0o700)
    passwords = {user: secrets.token_hex(16) for user in (*ids, SHORE_USER)}
    (secret_dir / "users.txt").write_text("".join(f"{u}:{p}\n" for u, p in passwords.items()))
    for user, password in passwords.items():
        (secret_dir / f"{user}.password").write_text(password + "\n")
    (secret_dir / "acl.json5").write_text(acl_text(ids))
    router_ep = f"tcp/127.0.0.1:{_free_port()}"
    processes: list[subprocess.Popen] = []
    clients: list[GroundClient] = []
    shore = None
    try:
        router_log = out_dir / "router.log"
        router = _spawn("autopilot.cli", ["router", "--report", str(out_dir / "router.json")],
                        [f'router.listen=["{router_ep}"]', f"router.users_file={secret_dir / 'users.txt'}",
                         f"router.acl_file={secret_dir / 'acl.json5'}"], router_log)
        processes.append(router)
        _wait_log(router_log, "listening on", router, START_TIMEOUT_S)
        print(f"router: {router_ep} (credentials in {secret_dir})", flush=True)
        shore = _Shore(router_ep, passwords[SHORE_USER])
        vessels = []
        for n, cfg in enumerate(cfgs, start=1):
            vid, east_m = cfg.link.vessel_id, SPACING_M * (n - 1)
            own_port = _free_udp_port()
            sets = [*overrides, f"vessel.number={n}", f"link.router={router_ep}", f"link.user={vid}",
                    f"link.password_file={secret_dir / f'{vid}.password'}",
                    f"can.zenoh_endpoint=tcp/127.0.0.1:{_free_port()}", f"can.channel=fleet-{vid}",
                    f'mavlink.endpoints=["udpout:127.0.0.1:{gcs_port}", "udpout:127.0.0.1:{own_port}"]',
                    f"storage.state_dir={out_dir / 'state' / vid}",
                    f"simulator.initial_pose=[{RADIUS_M}, {east_m}, 1.57]"]
            sim = _spawn("simulator.cli", ["run"], sets, out_dir / f"{vid}-simulator.log")
            daemon_log, report = out_dir / f"{vid}-daemon.log", out_dir / f"{vid}-daemon.json"
            daemon = _spawn("autopilot.cli", ["run", "--report", str(report)], sets, daemon_log)
            processes += [sim, daemon]
            vessels.append({"n": n, "id": vid, "system_id": cfg.mavlink.system_id, "port": own_port,
                            "daemon": daemon, "log": daemon_log, "report": report, "centre": (0.0, east_m)})
        for v in vessels:  # each its own mission, over MAVLink, as a ground station uploads it
            gcs = GroundClient(f"udpin:127.0.0.1:{v['port']}")
            clients.append(gcs)  # open for the run: its heartbeats keep the GCS failsafe quiet
            gcs.wait_vehicle(START_TIMEOUT_S)
            gcs.upload(mission_for(v["n"], *v["centre"]))
            gcs.arm_when_ready(START_TIMEOUT_S)
            gcs.set_mode(Mode.AUTO)
            print(f"vessel {v['id']} (system {v['system_id']}): {'circles' if v['n'] % 2 else 'squares'} "
                  f"around (0, {v['centre'][1]:g}) m, AUTO", flush=True)
        samples0, t0 = shore.samples, time.monotonic()
        t_end = t0 + duration_s
        while time.monotonic() < t_end:
            for v in vessels:
                if v["daemon"].poll() is not None:
                    raise RuntimeError(f"{v['id']}'s daemon exited:\n{v['log'].read_text()[-2000:]}")
            time.sleep(min(1.0, max(0.0, t_end - time.monotonic())))
        messages_per_s = (shore.samples - samples0) / (time.monotonic() - t0)
        results = []
        for v in vessels:
            _stop(v["daemon"])
            report = json.loads(v["report"].read_text())
            results.append({"vessel": v["id"], "system_id": v["system_id"],
                            "rse_mean_m": rse_mean_m(shore.tracks.get(v["id"], []), skip_s=min(20.0, duration_s / 3)),
                            "ticks": report["ticks"], "overruns": report["overruns"],
                            "overrun_fraction": report["overrun_fraction"],
                            "lateness_p99_ms": report["tick_lateness_p99_ms"],
                            "cpu_fraction_of_one_core": report["cpu_fraction_of_one_core"],
                            "faults": report["faults"], "telemetry_samples": len(shore.tracks.get(v["id"], []))})
    finally:
        for gcs in clients:
            gcs.close()
        if shore is not None:
            shore.close()
        for process in reversed(processes):
            _stop(process)
    router_report = json.loads((out_dir / "router.json").read_text()) if (out_dir / "router.json").exists() else {}
    payload = {"vessels": results, "duration_s": duration_s, "router": router_ep,
               "router_denied_total": router_report.get("denied_total"), "router_cpu_s": router_report.get("cpu_s"),
               "router_cpu_fraction": router_report.get("cpu_s", math.nan) / max(router_report.get("uptime_s", 1.0), 1e-9),
               "router_messages_per_s": messages_per_s}
    write_json(out_dir / "fleet.json", payload)
    plot_fleet(shore.tracks, out_dir / "fleet.png")
    return payload


def _free_udp_port() -> int:
    return _free_port(socket.SOCK_DGRAM)
