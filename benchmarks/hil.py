"""Hardware-in-the-loop timing: real `simulator run` and `autopilot run` processes on loopback,
as testing/hil_support.py runs them (own free ports and vessel id via --set, explicit
tcp/127.0.0.1 Zenoh endpoints, scouting off), flying Experiment I's circle.

From the daemon's --report: tick lateness (wake-up minus deadline) p50/p99/max and the share
of overrun ticks, at loop.rate_hz = 100 and 200 Hz, and the sensor-to-command latency (a
sample's own stamp to the esc.RawCommand that answers it; autopilot/runtime/latency.py).

Each rate runs twice: with default scheduling, as the tests start the processes, and with the
daemon under SCHED_FIFO at priority 50, as configs/systemd/autopilot.service runs it on the
vessel (needs root or CAP_SYS_NICE; otherwise only the first, and the second is null with
the reason). On a machine shared with other busy processes the difference is the point:
lateness is the scheduler's, not the code's.
"""
from __future__ import annotations

import json
import os
import subprocess
import sys
import time

from benchmarks.common import Context, Figure
from testing.hil_support import bench_overrides, spawn, stop

SECONDS = {"full": 60.0, "quick": 20.0, "smoke": 3.0}
RATES_HZ = (100, 200)
EXIT_GRACE_S = 90.0   # start-up on a loaded machine, plus the report
# configs/systemd/autopilot.service runs the daemon with CPUSchedulingPolicy=fifo and
# CPUSchedulingPriority=50: the whole process (every thread) under SCHED_FIFO at 50.
FIFO_PRIORITY = 50


def _fifo() -> None:  # in the child, before exec
    os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(FIFO_PRIORITY))


def fifo_available() -> str:
    """'' if this process may start children under SCHED_FIFO, else why not."""
    if not hasattr(os, "sched_setscheduler"):
        return "no sched_setscheduler on this platform"
    try:
        result = subprocess.run([sys.executable, "-c", "pass"], preexec_fn=_fifo, capture_output=True)
    except (OSError, subprocess.SubprocessError) as exc:
        return f"SCHED_FIFO refused: {exc}"
    return "" if result.returncode == 0 else "SCHED_FIFO refused"


def run_bench(work_dir, rate_hz: float, seconds: float, extra=(), fifo: bool = False) -> dict:
    """One daemon run of `seconds` against a simulator; returns the daemon's report. With fifo
    the daemon runs under SCHED_FIFO as its systemd unit starts it; the simulator never does."""
    work_dir.mkdir(parents=True, exist_ok=True)
    tag = f"{rate_hz:g}hz" + ("_fifo" if fifo else "")
    overrides = bench_overrides([f"loop.rate_hz={rate_hz}", *extra])
    report_path = work_dir / f"daemon_{tag}.json"
    report_path.unlink(missing_ok=True)
    simulator = spawn("simulator.cli", ["run"], overrides, work_dir / f"simulator_{tag}.log")
    daemon = spawn("autopilot.cli", ["run", "--guidance", "circle", "--duration", f"{seconds:g}",
                                     "--report", str(report_path)], overrides, work_dir / f"autopilot_{tag}.log",
                   preexec_fn=_fifo if fifo else None)
    try:
        deadline = time.monotonic() + seconds + EXIT_GRACE_S
        while daemon.poll() is None and time.monotonic() < deadline:
            time.sleep(0.2)
    finally:
        stop(daemon)
        stop(simulator)
    if not report_path.exists():
        raise RuntimeError(f"the daemon wrote no report; see {work_dir}/autopilot_{tag}.log")
    report = json.loads(report_path.read_text())
    if not report["commands_sent"]:
        raise RuntimeError(f"the daemon never controlled (state {report['state']}); see {work_dir}/*_{tag}.log")
    return report


def _figures(r: dict, prefix: str, how: str, note: str) -> list[Figure]:
    control = r["tasks"].get("control", {})
    return [
        Figure(f"{prefix}_lateness_p50_ms", r["tick_lateness_p50_ms"], "ms", f"tick lateness median: {how}", note),
        Figure(f"{prefix}_lateness_p99_ms", r["tick_lateness_p99_ms"], "ms", "tick lateness 99th percentile, same run"),
        Figure(f"{prefix}_lateness_max_ms", r["tick_lateness_max_ms"], "ms", "largest tick lateness, same run"),
        Figure(f"{prefix}_overrun_fraction", r["overrun_fraction"], "fraction",
               f"ticks whose work ran past the next deadline ({r['overruns']} of {r['ticks']})"),
        Figure(f"{prefix}_control_task_ms_mean", control.get("mean_ms"), "ms", "mean duration of the control task"),
    ]


def run(ctx: Context) -> list[Figure]:
    seconds = SECONDS[ctx.mode]
    note = "" if seconds == 60.0 else f"{ctx.mode} mode: {seconds:g} s runs instead of 60 s"
    # Smoke mode (the test suite) skips the SCHED_FIFO runs: two fewer process pairs to start.
    refused = "not run in smoke mode" if ctx.mode == "smoke" else fifo_available()
    figures = []
    for rate in RATES_HZ:
        for fifo in ((False, True) if not refused else (False,)):
            r = run_bench(ctx.work_dir / "hil", rate, seconds, fifo=fifo)
            sched = "SCHED_FIFO 50 (as the systemd unit)" if fifo else "default scheduling (as the tests)"
            ctx.log(f"  {rate} Hz, {sched}: {r['ticks']} ticks, {r['overruns']} overruns, lateness p50/p99/max "
                    f"{r['tick_lateness_p50_ms']:.3f}/{r['tick_lateness_p99_ms']:.3f}/{r['tick_lateness_max_ms']:.3f} ms")
            how = f"`autopilot run` at {rate} Hz, {sched}, against `simulator run`, {seconds:g} s, circle; daemon report"
            figures += _figures(r, f"hil_{rate}hz" + ("_fifo" if fifo else ""), how, note)
            if fifo:
                figures += [Figure(f"hil_{rate}hz_fifo_sensor_to_command_ms_p50", r.get("sensor_to_command_ms_p50"), "ms",
                                   f"sensor-to-command latency, median, {rate} Hz run with the daemon under SCHED_FIFO"),
                            Figure(f"hil_{rate}hz_fifo_sensor_to_command_ms_p99", r.get("sensor_to_command_ms_p99"), "ms",
                                   "the same, 99th percentile (the simulator's own scheduling is still the default)")]
                continue
            latency_note = "" if "sensor_to_command_ms_p99" in r else "this daemon does not report it"
            if rate == 100:
                figures += [
                    Figure("sensor_to_command_ms_p50", r.get("sensor_to_command_ms_p50"), "ms",
                           "sensor sample stamp to the esc.RawCommand answering it, median (100 Hz run): link + "
                           "wait for the next tick (up to 10 ms) + the tick's work", latency_note),
                    Figure("sensor_to_command_ms_p99", r.get("sensor_to_command_ms_p99"), "ms",
                           f"the same, 99th percentile over {r.get('sensor_to_command_samples')} samples",
                           latency_note),
                    Figure("sensor_to_command_ms_max", r.get("sensor_to_command_ms_max"), "ms", "the same, largest"),
                    Figure("arrival_to_command_ms_p50", r.get("arrival_to_command_ms_p50"), "ms",
                           "the daemon's part of it: from the sample's arrival in its mailbox, median"),
                    Figure("arrival_to_command_ms_p99", r.get("arrival_to_command_ms_p99"), "ms",
                           "the same, 99th percentile"),
                    Figure("hil_100hz_daemon_cpu_fraction", r.get("cpu_fraction_of_one_core"), "of one core",
                           "the daemon's process CPU time / wall time while its loop ran (100 Hz run); the "
                           "deployed ARM board is about 3-4x slower per core", "" if "cpu_fraction_of_one_core" in r
                           else "this daemon does not report it"),
                    Figure("hil_100hz_triggered_ticks", r.get("triggered_ticks"), "ticks",
                           f"ticks started early by a fresh position fix (of {r['ticks']})"),
                ]
            else:
                figures.append(Figure(f"hil_{rate}hz_sensor_to_command_ms_p50", r.get("sensor_to_command_ms_p50"),
                                      "ms", "sensor-to-command latency, median, 200 Hz run"))
                figures.append(Figure(f"hil_{rate}hz_sensor_to_command_ms_p99", r.get("sensor_to_command_ms_p99"),
                                      "ms", "sensor-to-command latency, 99th percentile, 200 Hz run"))
    if refused:
        figures.append(Figure("hil_100hz_fifo_lateness_p99_ms", None, "ms", "the daemon under SCHED_FIFO", refused))
    return figures
