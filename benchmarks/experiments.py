"""The in-process experiments (autopilot/offline/experiments/runner.py) as benchmarks, and how their
cost grows.

- circle: Experiment I, 400 s; real-time factor = simulated s / wall s (best of a few runs:
  the typical speed on a machine shared with other work);
- river: Experiment III, the whole synthetic voyage (~6400 s), wall time;
- growth with the neuron count N (50 to 2000): wall time per tick of station keeping (dp; the
  circle diverges at N = 2000 with the default gains, the station does not);
- growth with duration: CPU time (linear expected) and Python heap (tracemalloc) peak, split
  into the recorded log (rows every 0.1 s, kept for plots) and everything else, which must
  not grow with run length.
"""
from __future__ import annotations

import gc
import time
import tracemalloc

from autopilot.config import load_config
from autopilot.offline.experiments.runner import run_closed_loop
from autopilot.offline.experiments.scenarios import EXPERIMENTS
from benchmarks.common import Context, Figure

CIRCLE = {"full": (400.0, 3), "quick": (400.0, 1), "smoke": (10.0, 1)}       # (simulated s, repeats)
RIVER_S = {"full": None, "quick": 640.0, "smoke": 20.0}                    # None: the whole voyage
NEURONS = (50, 100, 300, 1000, 2000)
NEURON_RUN_S = {"full": 100.0, "quick": 40.0, "smoke": 2.0}
DURATIONS_S = {"full": (100.0, 200.0, 400.0, 800.0), "quick": (50.0, 100.0, 200.0), "smoke": (2.0, 4.0)}


def _run(name: str, duration_s: float | None, overrides=(), controller: str = "adaptive"):
    """One experiment run; its summary gains cpu_time_s (this process's CPU time over the run:
    unlike the wall time, it does not count the time other processes had the CPU). The keyed
    figures are the paper-faithful adaptive NN's (the controller whose cost the issue sizes, and
    whose neuron count the growth table varies); the robust default is measured beside them."""
    experiment = EXPERIMENTS[name]
    cfg = load_config(overrides=[f"controller.type={controller}", *overrides], presets=experiment.presets)
    setup = experiment.build(duration_s, None)
    cpu_start = time.process_time()
    result = run_closed_loop(cfg, setup.guidance, setup.eta0, setup.duration_s)
    result.summary["cpu_time_s"] = time.process_time() - cpu_start
    return result


def _heap_profile(duration_s: float) -> dict:
    """tracemalloc over one circle: peak, the log's share (freed with the result), the rest."""
    gc.collect()
    tracemalloc.start()
    base = tracemalloc.get_traced_memory()[0]
    result = _run("circle", duration_s)
    with_log = tracemalloc.get_traced_memory()[0]
    peak = tracemalloc.get_traced_memory()[1]
    rows = len(result.recording.t_s)
    del result
    gc.collect()
    without_log = tracemalloc.get_traced_memory()[0]
    tracemalloc.stop()
    log_b = with_log - without_log
    return {"log_rows": rows, "heap_peak_mib": (peak - base) / 2**20, "log_mib": log_b / 2**20,
            "heap_peak_beyond_log_mib": (peak - base - log_b) / 2**20}


def run(ctx: Context) -> list[Figure]:
    mode = ctx.mode
    circle_s, repeats = CIRCLE[mode]
    circles = [_run("circle", circle_s) for _ in range(repeats)]
    best = min(circles, key=lambda r: r.summary["wall_time_s"])
    ctx.log(f"  circle: {[round(r.summary['wall_time_s'], 2) for r in circles]} s wall")

    robust_circle = _run("circle", circle_s, controller="robust")
    robust_river = _run("river", RIVER_S[mode], controller="robust")
    ctx.log(f"  robust: circle {robust_circle.summary['wall_time_s']:.2f} s, river {robust_river.summary['wall_time_s']:.1f} s wall")

    river = _run("river", RIVER_S[mode])
    river_sim_s = river.summary["duration_s"]
    river_wall = river.summary["wall_time_s"]
    full_river_s = EXPERIMENTS["river"].build(None, None).duration_s
    river_note = "" if RIVER_S[mode] is None else (
        f"{mode} mode: the first {river_sim_s:g} s only, wall time scaled to the whole {full_river_s:.0f} s")
    river_wall_full = river_wall * full_river_s / river_sim_s

    neuron_rows = []
    for n in NEURONS:
        r = _run("dp", NEURON_RUN_S[mode], [f"controller.neurons={n}"]).summary
        simulated_s = r["diverged_at_s"] if r["diverged"] else r["duration_s"]
        ticks = simulated_s / r["control_period_s"]
        neuron_rows.append({"neurons": n, "simulated_s": simulated_s, "diverged": r["diverged"],
                            "wall_s": r["wall_time_s"], "us_per_tick": r["wall_time_s"] / ticks * 1e6,
                            "cpu_us_per_tick": r["cpu_time_s"] / ticks * 1e6,
                            "realtime_factor": r["realtime_factor"]})
    ctx.table("cost_vs_neurons", neuron_rows)

    duration_rows = []
    for d in DURATIONS_S[mode]:
        r = _run("circle", d).summary
        duration_rows.append({"simulated_s": d, "wall_s": r["wall_time_s"], "cpu_s": r["cpu_time_s"],
                              "cpu_us_per_simulated_s": r["cpu_time_s"] / d * 1e6, **_heap_profile(d)})
    ctx.table("cost_vs_duration", duration_rows)

    first, last = duration_rows[0], duration_rows[-1]
    return [
        Figure("circle_realtime_factor", best.summary["realtime_factor"], "x",
               f"`autopilot experiment circle`: {circle_s:g} s simulated / wall s, best of {repeats}",
               "" if circle_s == 400.0 else f"{mode} mode: {circle_s:g} s instead of 400 s"),
        Figure("circle_wall_s", best.summary["wall_time_s"], "s", "wall time of that run"),
        Figure("circle_cpu_s", best.summary["cpu_time_s"], "s", "its CPU time"),
        Figure("circle_rse_steady_mean_m", best.summary["rse_steady_mean_m"], "m",
               "its steady mean position error (the README's 0.066 m: the speed-ups must not change it)"),
        Figure("river_wall_s", river_wall_full, "s",
               f"`autopilot experiment river`: wall time of the {full_river_s:.0f} s voyage", river_note),
        Figure("river_realtime_factor", river_sim_s / river_wall, "x", "simulated s / wall s of the same run"),
        Figure("river_cpu_s", river.summary["cpu_time_s"] * full_river_s / river_sim_s, "s",
               "CPU time of the same run (what the wall time would be on an idle core)", river_note),
        Figure("river_rse_steady_mean_m", river.summary["rse_steady_mean_m"] if RIVER_S[mode] is None else None,
               "m", "its steady mean position error (README: 0.075 m)",
               "" if RIVER_S[mode] is None else "not a full voyage in this mode"),
        Figure("circle_realtime_factor_robust", robust_circle.summary["realtime_factor"], "x",
               "the same circle with the robust controller (the daemon's default), one run"),
        Figure("river_wall_s_robust", robust_river.summary["wall_time_s"] * full_river_s / river_sim_s, "s",
               "the river voyage with the robust controller (the daemon's default; ideal plant, kalman_input)",
               river_note),
        Figure("river_rse_steady_mean_m_robust",
               robust_river.summary["rse_steady_mean_m"] if RIVER_S[mode] is None else None, "m",
               "its steady mean position error (README: 0.0013 m, the paper's ideal river)",
               "" if RIVER_S[mode] is None else "not a full voyage in this mode"),
        Figure("cost_n2000_over_n300", _ratio(neuron_rows, 2000, 300), "x",
               "CPU time per tick with N = 2000 neurons / with N = 300 (station keeping; table cost_vs_neurons)"),
        Figure("cost_per_simulated_s_growth", last["cpu_us_per_simulated_s"] / first["cpu_us_per_simulated_s"],
               "x", f"CPU time per simulated second at {last['simulated_s']:g} s / at {first['simulated_s']:g} s "
                    "(1 = linear in duration; table cost_vs_duration)"),
        Figure("heap_beyond_log_growth_mib", last["heap_peak_beyond_log_mib"] - first["heap_peak_beyond_log_mib"],
               "MiB", f"Python heap peak less the recorded log, {last['simulated_s']:g} s run minus "
                      f"{first['simulated_s']:g} s run (0 = memory does not grow with run length)"),
    ]


def _ratio(rows, a: int, b: int) -> float:
    by_n = {row["neurons"]: row["cpu_us_per_tick"] for row in rows}
    return by_n[a] / by_n[b]


def format_tables(tables: dict) -> list[str]:
    lines = []
    if "cost_vs_neurons" in tables:
        lines += ["", "cost against neuron count N (station keeping, dp):",
                  f"  {'N':>6} {'simulated s':>12} {'wall s':>8} {'us/tick':>9} {'cpu us/tick':>12} {'x real time':>12}"]
        lines += [f"  {r['neurons']:>6} {r['simulated_s']:>12g} {r['wall_s']:>8.2f} {r['us_per_tick']:>9.1f} "
                  f"{r['cpu_us_per_tick']:>12.1f} {r['realtime_factor']:>12.0f}"
                  + ("  (diverged)" if r["diverged"] else "") for r in tables["cost_vs_neurons"]]
    if "cost_vs_duration" in tables:
        lines += ["", "cost against duration (circle; heap = tracemalloc, log = the recorded rows for plots):",
                  f"  {'simulated s':>12} {'wall s':>8} {'cpu s':>7} {'cpu us/sim s':>13} {'log rows':>9} "
                  f"{'log MiB':>8} {'heap peak MiB':>14} {'peak beyond log':>16}"]
        lines += [f"  {r['simulated_s']:>12g} {r['wall_s']:>8.2f} {r['cpu_s']:>7.2f} {r['cpu_us_per_simulated_s']:>13.0f} "
                  f"{r['log_rows']:>9} {r['log_mib']:>8.2f} {r['heap_peak_mib']:>14.2f} "
                  f"{r['heap_peak_beyond_log_mib']:>16.2f}" for r in tables["cost_vs_duration"]]
    return lines
