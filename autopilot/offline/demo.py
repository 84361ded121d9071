"""`autopilot demo`: the bench on one machine, driven like a ground station drives a boat.

Starts the simulator and the daemon as separate processes on loopback, then, over MAVLink as a
ground station would: uploads a mission (Experiment I's circle as a NAV_LOITER_TURNS item), arms, switches to AUTO, waits for the mission to finish, disarms; stops both processes
cleanly and writes report.json and a plot. It watches like a test rig: ground truth from the
simulator, state, reference and the current leg from the daemon's telemetry, both on Zenoh. The
daemon also sends to UDP 127.0.0.1:14550, where QGroundControl listens, to watch it live.
"""
from __future__ import annotations

import json
import math
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

from autopilot.config import load_config
from autopilot.offline.experiments.metrics import TrackingMetrics
from autopilot.offline.experiments.runner import Recording, run_closed_loop
from autopilot.offline.experiments.scenarios import EXPERIMENTS
from autopilot.guidance.legs import Arc
from autopilot.offline.gcs_client import ClientError, GroundClient
from autopilot.mission import items as mi
from autopilot.mission.items import MissionItem
from autopilot.modes import Mode
from autopilot.guidance.navigator import CIRCLE_RADIUS_M, CIRCLE_SPEED_MPS
from autopilot.common.files import write_json
from drivers.sensor_link import key
from drivers.zenoh_session import open_session

START_TIMEOUT_S = 30.0
STOP_TIMEOUT_S = 5.0
MISSION_MARGIN_S = 60.0  # beyond the circle itself: arming and joining it


class _Watcher:
    """Collects truth and telemetry samples published on Zenoh."""

    def __init__(self, session, vessel_id: str):
        self.truth: list[dict] = []
        self.telemetry: list[dict] = []
        self._subscribers = [session.declare_subscriber(key(vessel_id, "truth"), self._on(self.truth)),
                             session.declare_subscriber(key(vessel_id, "telemetry"), self._on(self.telemetry))]

    def _on(self, store):
        def callback(sample):
            try:
                obj = json.loads(sample.payload.to_bytes())
            except ValueError:
                return
            store.append(obj)

        return callback

    def close(self):
        for subscriber in self._subscribers:
            subscriber.undeclare()


def _spawn(module: str, args: list[str], log_path: Path) -> subprocess.Popen:
    log = open(log_path, "w")
    return subprocess.Popen([sys.executable, "-m", module, *args], stdout=log, stderr=subprocess.STDOUT)


def _stop(process: subprocess.Popen, name: str) -> float:
    """SIGINT, as an operator would; returns how long the clean exit took."""
    start = time.monotonic()
    if process.poll() is None:
        process.send_signal(signal.SIGINT)
        try:
            process.wait(timeout=STOP_TIMEOUT_S)
        except subprocess.TimeoutExpired:
            print(f"{name} did not stop within {STOP_TIMEOUT_S:.0f} s: killing it", file=sys.stderr)
            process.kill()
            process.wait()
    return time.monotonic() - start


def demo_mission(duration_s: float) -> list[MissionItem]:
    """Home at the start pose, speed 0.2 m/s, the 10 m circle around the origin for duration_s
    (as fractional turns): Experiment I as a ground station plans it. At the end the vessel holds
    its position (mission.done_action = loiter)."""
    def local(seq, command, x=0.0, y=0.0, **params):
        return MissionItem(seq=seq, frame=mi.FRAME_LOCAL_NED, command=command, x=round(x * 1e4), y=round(y * 1e4),
                           **params)

    turns = duration_s * CIRCLE_SPEED_MPS / (2 * math.pi * CIRCLE_RADIUS_M)
    return [local(0, mi.NAV_WAYPOINT, CIRCLE_RADIUS_M, 0.0),
            MissionItem(seq=1, frame=mi.FRAME_MISSION, command=mi.DO_CHANGE_SPEED, param2=CIRCLE_SPEED_MPS),
            local(2, mi.NAV_LOITER_TURNS, 0.0, 0.0, param1=turns, param3=CIRCLE_RADIUS_M)]


# The simulator's NMEA fixes claim HDOP 0.6; this UERE makes that the 1 cm the Zenoh path assumes.
NMEA_UERE_M = 0.0167


def sensor_setup(sensors: str, out_dir: Path) -> tuple[list[str], list[str]]:
    """(--set values, extra daemon MAVLink endpoints) that put the simulator's position and
    heading on the named wire."""
    state = out_dir / "state"
    if sensors == "zenoh":
        return [], []
    if sensors == "mavlink":  # a motion-capture system: ODOMETRY into a udpin endpoint of the daemon's
        port = _free_udp_port()
        return (["gnss.source=mavlink", "heading.source=mavlink", f"simulator.odometry_to=127.0.0.1:{port}"],
                [f"udpin:127.0.0.1:{port}"])
    if sensors == "dronecan":  # Fix2 carries its covariance (1 cm); the compass's accuracy is a setting:
        # the Zenoh path's estimator.heading_std_rad, as the simulated compass is exact but for float16.
        return ["gnss.source=dronecan", "heading.source=dronecan_mag", "heading.mag_std_rad=0.005"], []
    if sensors == "ubx":  # NAV-PVT reports its own accuracy: no UERE to choose
        return ["gnss.source=ubx_serial", f"gnss.device={state / 'gnss.pty'}", "heading.source=ubx"], []
    wire = {"nmea": ["gnss.source=nmea_serial", f"gnss.device={state / 'gnss.pty'}"],
            "nmea_udp": ["gnss.source=nmea_udp", f"gnss.udp_port={_free_udp_port()}"]}[sensors]
    return [*wire, "heading.source=nmea", f"gnss.uere_m={NMEA_UERE_M}"], []


def run_demo(duration_s: float, out_dir: Path, config: Path | None, overrides: list[str],
             sensors: str = "zenoh") -> int:
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    gcs_port = _free_udp_port()
    sensor_sets, sensor_endpoints = sensor_setup(sensors, out_dir)
    overrides = [*sensor_sets, *overrides]  # the user's own --set win
    cfg = load_config(config, overrides=overrides)
    # QGroundControl's, a motion-capture input where --sensors mavlink, and the demo's own.
    endpoints = [*cfg.mavlink.endpoints, *sensor_endpoints, f"udpout:127.0.0.1:{gcs_port}"]
    demo_sets = [f"mavlink.endpoints={json.dumps(endpoints)}", f"storage.state_dir={out_dir / 'state'}"]
    common = (["--config", str(config)] if config else []) + [a for o in [*overrides, *demo_sets] for a in ("--set", o)]
    session = open_session(connect=[cfg.link.sensor_endpoint, cfg.link.telemetry_endpoint])
    watcher = _Watcher(session, cfg.link.vessel_id)
    simulator = _spawn("simulator.cli", ["run", "--report", str(out_dir / "simulator.json"), *common],
                       out_dir / "simulator.log")
    daemon = _spawn("autopilot.cli", ["run", "--guidance", "hold", "--report", str(out_dir / "daemon.json"), *common],
                    out_dir / "autopilot.log")
    print(f"simulator (pid {simulator.pid}) and autopilot (pid {daemon.pid}) started; logs in {out_dir}/")
    print("watch it live: QGroundControl (or `mavproxy.py --master=udpin:127.0.0.1:14550`) listens on UDP 14550, "
          "where the daemon sends; it shows a Rover boat in AUTO")
    mission = demo_mission(duration_s)
    client = GroundClient(f"udpin:127.0.0.1:{gcs_port}")
    try:
        client.wait_vehicle(START_TIMEOUT_S)
        client.upload(mission)
        print(f"mission uploaded over MAVLink: {len(mission)} items (the circle for {duration_s:g} s)")
        client.arm_when_ready(START_TIMEOUT_S)
        client.set_mode(Mode.AUTO)
        print("armed, AUTO: sailing ...", flush=True)
        last = mission[-1].seq
        deadline = time.monotonic() + duration_s + MISSION_MARGIN_S
        while last not in client.reached:
            if time.monotonic() > deadline or simulator.poll() is not None or daemon.poll() is not None:
                print(f"error: the mission did not finish (items reached: {client.reached}); see {out_dir}/*.log",
                      file=sys.stderr)
                return 1
            client.recv({"MISSION_ITEM_REACHED"}, 1.0)
        print(f"mission complete: items reached {client.reached}")
        client.arm(False)
        client.wait_armed(False)  # the disarm's tick has run: its log ends disarmed, as the vessel did
    except ClientError as exc:
        print(f"error: {exc}; see {out_dir}/*.log", file=sys.stderr)
        return 1
    finally:
        client.close()
        stop_daemon_s = _stop(daemon, "autopilot")
        stop_simulator_s = _stop(simulator, "simulator")
        watcher.close()
        session.close()
    daemon_report = json.loads((out_dir / "daemon.json").read_text())
    t0_s, arc_s = _circle_start(watcher), duration_s
    report = _report(cfg, watcher, daemon_report, t0_s, arc_s)
    report.update(daemon_stop_s=stop_daemon_s, simulator_stop_s=stop_simulator_s, mission_items=len(mission),
                  items_reached=list(client.reached))
    write_json(out_dir / "report.json", report)
    _plot(cfg, watcher, t0_s, arc_s, out_dir / "circle_hil.png")
    print(f"circle position error: steady mean {report['rse_mean_m']:.4f} m (in-process, same settings: "
          f"{report['inprocess_rse_mean_m']:.4f} m); loop {report['loop_rate_hz']:g} Hz, {report['ticks']} ticks, "
          f"{report['overruns']} overruns, lateness p99 {report['tick_lateness_p99_ms']:.3f} ms; "
          f"CAN tx {report['can_frames_tx']} rx {report['can_frames_rx']}; faults {len(report['faults'])}")
    print(f"report: {out_dir / 'report.json'}, plot: {out_dir / 'circle_hil.png'}; flight log: {report['log_file']} "
          f"({report['log_records']} records, {report['log_dropped']} dropped; `autopilot log plot` draws it)")
    return 0


def _free_udp_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _circle_start(watcher) -> float:
    """When the daemon began the mission's circle (its Arc leg), from its telemetry."""
    for sample in watcher.telemetry:
        if sample.get("leg") == "Arc" and sample.get("leg_t0_s") is not None:
            return sample["leg_t0_s"]
    raise RuntimeError("the daemon's telemetry never showed the circle")


def _errors(cfg, watcher, t0_s, arc_s):
    guidance = Arc.circle(radius_m=CIRCLE_RADIUS_M, speed_mps=CIRCLE_SPEED_MPS)
    rows = []
    for sample in watcher.truth:
        t = sample["t_s"] - t0_s
        if t < 0 or t > arc_s:
            continue
        ref = guidance.reference(t)
        rows.append((t, sample["eta"], ref.eta_d, sample["n_rps"], sample["thrust_n"],
                     math.hypot(sample["eta"][0] - ref.eta_d[0], sample["eta"][1] - ref.eta_d[1])))
    return rows


def _report(cfg, watcher, daemon_report, t0_s, duration_s) -> dict:
    rows = _errors(cfg, watcher, t0_s, duration_s)
    metrics = TrackingMetrics(duration_s)
    previous_t = None
    for t, _eta, _eta_d, n_rps, _thrust, error in rows:
        metrics.add(t, error, np.array(n_rps), (t - previous_t) if previous_t is not None else 1.0)
        previous_t = t
    summary = metrics.summary()
    experiment = EXPERIMENTS["circle"]
    setup = experiment.build(duration_s, None)
    inprocess = run_closed_loop(cfg, setup.guidance, setup.eta0, duration_s).summary
    report = {key: daemon_report[key] for key in ("loop_rate_hz", "ticks", "overruns", "overrun_fraction",
                                                  "skipped_ticks", "tick_lateness_p50_ms", "tick_lateness_p99_ms",
                                                  "tick_lateness_max_ms", "can_frames_tx", "can_frames_rx",
                                                  "can_bad_frames", "sensor_samples_rx", "sensor_samples_malformed",
                                                  "faults", "warnings", "modes", "reached",
                                                  "log_file", "log_records", "log_dropped")}
    report.update(sensor_source=cfg.gnss.source, heading_source=cfg.heading.source,
                  rse_mean_m=summary["rse_steady_mean_m"], rse_steady_max_m=summary["rse_steady_max_m"],
                  rse_max_m=summary["rse_max_m"], steady_start_s=summary["steady_start_s"], duration_s=duration_s,
                  truth_samples=len(rows), inprocess_rse_mean_m=inprocess["rse_steady_mean_m"],
                  rse_ratio_to_inprocess=summary["rse_steady_mean_m"] / inprocess["rse_steady_mean_m"])
    return report


def _plot(cfg, watcher, t0_s, arc_s, path: Path) -> None:
    from autopilot.offline.experiments.plots import plot_run

    recording = Recording(period_s=1.0 / cfg.simulator.truth_rate_hz)
    for t, eta, eta_d, n_rps, thrust, error in _errors(cfg, watcher, t0_s, arc_s):
        recording.t_s.append(t)
        recording.eta.append(eta)
        recording.eta_d.append(eta_d.tolist())
        recording.n_cmd_rps.append(n_rps)
        recording.n_rps.append(n_rps)
        recording.thrust_n.append(thrust)
        recording.error_m.append(error)
    if recording.t_s:
        plot_run(recording, path, "Experiment I, hardware-in-the-loop (separate processes)", cfg.thrusters.names)
