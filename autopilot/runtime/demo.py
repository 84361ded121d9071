"""`autopilot demo`: the bench on one machine. Starts the simulator and the daemon as separate
processes on loopback, flies Experiment I's circle for a while, stops both cleanly, and writes
report.json and a plot. It watches like a test rig: ground truth from the simulator, state and
reference from the daemon's telemetry, both on Zenoh.
"""
from __future__ import annotations

import json
import math
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np

from autopilot.config import load_config
from autopilot.experiments.metrics import TrackingMetrics
from autopilot.experiments.runner import Recording, run_closed_loop
from autopilot.experiments.scenarios import EXPERIMENTS
from autopilot.guidance import CircleGuidance
from autopilot.runtime.process import write_json
from drivers.sensor_link import key
from drivers.zenoh_session import open_session

START_TIMEOUT_S = 30.0
STOP_TIMEOUT_S = 5.0


class _Watcher:
    """Collects truth and telemetry samples published on Zenoh."""

    def __init__(self, session, vessel_id: str):
        self.truth: list[dict] = []
        self.telemetry: list[dict] = []
        self.active = threading.Event()
        self._subscribers = [session.declare_subscriber(key(vessel_id, "truth"), self._on(self.truth)),
                             session.declare_subscriber(key(vessel_id, "telemetry"), self._on(self.telemetry))]

    def _on(self, store):
        def callback(sample):
            try:
                obj = json.loads(sample.payload.to_bytes())
            except ValueError:
                return
            store.append(obj)
            if store is self.telemetry and obj.get("state") == "active":
                self.active.set()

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


def run_demo(duration_s: float, out_dir: Path, config: Path | None, overrides: list[str]) -> int:
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    cfg = load_config(config, overrides=overrides)
    common = (["--config", str(config)] if config else []) + [a for o in overrides for a in ("--set", o)]
    session = open_session(connect=[cfg.link.sensor_endpoint, cfg.link.telemetry_endpoint])
    watcher = _Watcher(session, cfg.link.vessel_id)
    simulator = _spawn("simulator.cli", ["run", "--report", str(out_dir / "simulator.json"), *common],
                       out_dir / "simulator.log")
    daemon = _spawn("autopilot.cli", ["run", "--guidance", "circle", "--report", str(out_dir / "daemon.json"), *common],
                    out_dir / "autopilot.log")
    print(f"simulator (pid {simulator.pid}) and autopilot (pid {daemon.pid}) started; logs in {out_dir}/")
    try:
        if not watcher.active.wait(START_TIMEOUT_S):
            print(f"error: the daemon did not become active within {START_TIMEOUT_S:.0f} s; see {out_dir}/*.log",
                  file=sys.stderr)
            return 1
        print(f"circle running for {duration_s:g} s ...", flush=True)
        deadline = time.monotonic() + duration_s
        while time.monotonic() < deadline:
            if simulator.poll() is not None or daemon.poll() is not None:
                print("error: a process exited early; see the logs", file=sys.stderr)
                return 1
            time.sleep(0.2)
    finally:
        stop_daemon_s = _stop(daemon, "autopilot")
        stop_simulator_s = _stop(simulator, "simulator")
        watcher.close()
        session.close()
    daemon_report = json.loads((out_dir / "daemon.json").read_text())
    report = _report(cfg, watcher, daemon_report, duration_s)
    report.update(daemon_stop_s=stop_daemon_s, simulator_stop_s=stop_simulator_s)
    write_json(out_dir / "report.json", report)
    _plot(cfg, watcher, daemon_report, out_dir / "circle_hil.png")
    print(f"position error: steady mean {report['rse_mean_m']:.4f} m (in-process, same settings: "
          f"{report['inprocess_rse_mean_m']:.4f} m); loop {report['loop_rate_hz']:g} Hz, {report['ticks']} ticks, "
          f"{report['overruns']} overruns, lateness p99 {report['tick_lateness_p99_ms']:.3f} ms; "
          f"CAN tx {report['can_frames_tx']} rx {report['can_frames_rx']}; faults {len(report['faults'])}")
    print(f"report: {out_dir / 'report.json'}, plot: {out_dir / 'circle_hil.png'}")
    return 0


def _errors(cfg, watcher, t0_s):
    guidance = CircleGuidance(radius_m=10.0, speed_mps=0.2)
    rows = []
    for sample in watcher.truth:
        t = sample["t_s"] - t0_s
        if t < 0:
            continue
        ref = guidance.reference(t)
        rows.append((t, sample["eta"], ref.eta_d, sample["n_rps"], sample["thrust_n"],
                     math.hypot(sample["eta"][0] - ref.eta_d[0], sample["eta"][1] - ref.eta_d[1])))
    return rows


def _report(cfg, watcher, daemon_report, duration_s) -> dict:
    t0_s = daemon_report["guidance_t0_s"]
    rows = _errors(cfg, watcher, t0_s)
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
                                                  "faults", "warnings")}
    report.update(rse_mean_m=summary["rse_steady_mean_m"], rse_steady_max_m=summary["rse_steady_max_m"],
                  rse_max_m=summary["rse_max_m"], steady_start_s=summary["steady_start_s"], duration_s=duration_s,
                  truth_samples=len(rows), inprocess_rse_mean_m=inprocess["rse_steady_mean_m"],
                  rse_ratio_to_inprocess=summary["rse_steady_mean_m"] / inprocess["rse_steady_mean_m"])
    return report


def _plot(cfg, watcher, daemon_report, path: Path) -> None:
    from autopilot.experiments.plots import plot_run

    recording = Recording(period_s=1.0 / cfg.simulator.truth_rate_hz)
    for t, eta, eta_d, n_rps, thrust, error in _errors(cfg, watcher, daemon_report["guidance_t0_s"]):
        recording.t_s.append(t)
        recording.eta.append(eta)
        recording.eta_d.append(eta_d.tolist())
        recording.n_cmd_rps.append(n_rps)
        recording.n_rps.append(n_rps)
        recording.thrust_n.append(thrust)
        recording.error_m.append(error)
    if recording.t_s:
        plot_run(recording, path, "Experiment I, hardware-in-the-loop (separate processes)", cfg.thrusters.names)
