"""The daemon's memory: resident set size (VmRSS from /proc) once it is controlling, and after a
long run (10 minutes in full mode), sampled along the way to show it does not grow.

The same bench as benchmarks/hil.py (simulator + daemon on loopback, the circle at 100 Hz).
"""
from __future__ import annotations

import json
import time

from benchmarks.common import Context, Figure, rss_mb
from drivers.sensor_link import key
from testing.hil_support import START_TIMEOUT_S, Watch, bench_overrides, session_for, spawn, stop, value

SECONDS = {"full": 600.0, "quick": 60.0, "smoke": 3.0}
SAMPLE_EVERY_S = {"full": 15.0, "quick": 5.0, "smoke": 1.0}
SETTLE_S = 2.0    # after the first active telemetry: the controller has run, imports are done


def _slope_mib_per_h(samples) -> float:
    """Least-squares slope of RSS over time, second half of the run (after warm-up), MiB/h."""
    half = samples[len(samples) // 2:]
    if len(half) < 2:
        return float("nan")
    n = len(half)
    mt = sum(t for t, _ in half) / n
    mr = sum(r for _, r in half) / n
    var = sum((t - mt) ** 2 for t, _ in half)
    return sum((t - mt) * (r - mr) for t, r in half) / var * 3600.0 if var else float("nan")


def run(ctx: Context) -> list[Figure]:
    seconds, every = SECONDS[ctx.mode], SAMPLE_EVERY_S[ctx.mode]
    work = ctx.work_dir / "memory"
    work.mkdir(parents=True, exist_ok=True)
    overrides = bench_overrides()
    vessel = value(overrides, "link.vessel_id")
    session = session_for(value(overrides, "link.sensor_endpoint"), value(overrides, "link.telemetry_endpoint"))
    telemetry = Watch(session, key(vessel, "telemetry"))
    report_path = work / "daemon.json"
    simulator = spawn("simulator.cli", ["run"], overrides, work / "simulator.log")
    daemon = spawn("autopilot.cli", ["run", "--guidance", "circle", "--report", str(report_path)], overrides,
                   work / "autopilot.log")
    samples = []
    try:
        if telemetry.wait_for(lambda s: s["state"] == "active", START_TIMEOUT_S) is None:
            raise RuntimeError(f"the daemon did not become active; see {work}/*.log")
        time.sleep(SETTLE_S)
        start = time.monotonic()
        while True:
            elapsed = time.monotonic() - start
            rss = rss_mb(daemon.pid)
            if rss is None or daemon.poll() is not None:
                raise RuntimeError(f"the daemon exited during the memory run; see {work}/autopilot.log")
            samples.append((elapsed, rss))
            if elapsed >= seconds:
                break
            time.sleep(min(every, max(0.0, seconds - elapsed)))
    finally:
        stop(daemon)
        stop(simulator)
        telemetry.close()
        session.close()
    report = json.loads(report_path.read_text()) if report_path.exists() else {}
    ctx.table("daemon_rss", [{"t_s": t, "rss_mib": r} for t, r in samples])
    note = "" if seconds == 600.0 else f"{ctx.mode} mode: after {seconds:g} s, not 10 minutes"
    rss_values = [r for _, r in samples]
    return [
        Figure("daemon_rss_mb_start", samples[0][1], "MiB",
               f"VmRSS of `autopilot run` {SETTLE_S:g} s after it first reports active (circle, 100 Hz)"),
        Figure("daemon_rss_mb_10min", samples[-1][1], "MiB",
               f"VmRSS after {samples[-1][0]:.0f} s more of the same run", note),
        Figure("daemon_rss_mb_max", max(rss_values), "MiB", f"largest of {len(samples)} samples, every {every:g} s"),
        Figure("daemon_rss_growth_mb_per_h", _slope_mib_per_h(samples), "MiB/h",
               "least-squares slope over the second half of the run (0 = no growth)"),
        Figure("memory_run_overrun_fraction", report.get("overrun_fraction"), "fraction",
               f"overrun ticks over the whole memory run ({report.get('ticks')} ticks)"),
        Figure("memory_run_lateness_p99_ms", report.get("tick_lateness_p99_ms"), "ms",
               "tick lateness 99th percentile over the whole memory run"),
        Figure("memory_run_faults", len(report["faults"]) if "faults" in report else None, "episodes",
               "fault episodes during the memory run (0: it controlled throughout)"),
    ]
