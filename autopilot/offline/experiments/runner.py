"""The fast in-process closed loop: the real daemon on its in-process ports (the plant, its
sensors, the simulated ESCs on a virtual CAN bus) on a simulated clock (no sleeps, no sockets),
as fast as the CPU allows."""
from __future__ import annotations

import logging
import math
import tempfile
import time
from dataclasses import dataclass, field
from typing import Callable

import numpy as np

from autopilot.config import with_values
from autopilot.offline.experiments.metrics import TrackingMetrics
from autopilot.offline.experiments.path_metrics import PathMetrics, PathProjector
from autopilot.runtime.clock import SimulatedClock

# A run has diverged once the vessel is this far off its reference, a shaft-speed command is this
# far beyond any thruster (ten times the ESCs' full scale), or anything is non-finite. Before the
# estimator's gates a diverging controller always ended in NaN; behind them the estimate stays
# finite, so a runaway command has to be caught by its size.
DIVERGED_ERROR_M = 50.0
DIVERGED_SHAFT_SPEED_RPS = 1000.0


@dataclass
class Recording:
    """A decimated log for plots: one row every `period_s` of simulated time."""

    period_s: float
    t_s: list = field(default_factory=list)
    eta: list = field(default_factory=list)
    eta_d: list = field(default_factory=list)
    n_cmd_rps: list = field(default_factory=list)
    n_rps: list = field(default_factory=list)
    thrust_n: list = field(default_factory=list)
    error_m: list = field(default_factory=list)

    def arrays(self) -> dict[str, np.ndarray]:
        return {name: np.array(getattr(self, name)) for name in
                ("t_s", "eta", "eta_d", "n_cmd_rps", "n_rps", "thrust_n", "error_m")}


@dataclass
class RunResult:
    summary: dict
    recording: Recording
    diverged: bool
    diverged_at_s: float | None


def run_closed_loop(cfg, guidance, eta0, duration_s: float, record_period_s: float = 0.1,
                    progress: Callable[[float], None] | None = None) -> RunResult:
    """The real daemon on its in-process ports (simulator/inprocess.py), on a simulated clock from
    t = 0: armed in GUIDED at the first tick, following `guidance` (reference(t), optionally
    observe(nav, t)); its commands reach the plant through the simulated ESCs, which decode its
    esc.RawCommand frames. Each tick is the world's part (ESCs, plant step, sensors) and the
    daemon's control task; the metrics compare the true pose with the daemon's reference."""
    from autopilot import vehicle as v
    from autopilot.modes import Mode
    from simulator.inprocess import InProcessVessel

    dt_s = 1.0 / cfg.loop.rate_hz
    with tempfile.TemporaryDirectory(prefix="experiment-") as state:
        # A state folder of its own: no stored mission or parameter of the user's comes in. No
        # flight log: an experiment keeps its own recording, and a log at 100x real time is work.
        run_cfg = with_values(cfg, {"storage.state_dir": state, "log.when": "off"}, source="experiment")
        logging.getLogger("autopilot").setLevel(logging.WARNING)
        vessel = InProcessVessel(run_cfg, guidance="hold", clock=SimulatedClock(0.0), eta0=eta0)
        try:
            return _run(vessel, guidance, duration_s, dt_s, record_period_s, progress,
                        [v.Arm(True, why="experiment"), v.SetMode(Mode.GUIDED, why="experiment"),
                         v.GuidedReference(guidance)])
        finally:
            vessel.close()


def _run(vessel, guidance, duration_s, dt_s, record_period_s, progress, start_requests) -> RunResult:
    daemon, plant = vessel.daemon, vessel.plant
    rate_hz = daemon.cfg.loop.rate_hz
    governor = daemon.navigator.governor
    # The path, sampled before the run from the schedule the governor (if any) slows down. A
    # guidance that watches the vessel (a mission: observe) has no path before it is sailed.
    path_metrics = (None if hasattr(guidance, "observe")
                    else PathMetrics(PathProjector(guidance, 0.0, duration_s), duration_s))
    metrics = TrackingMetrics(duration_s)
    recording = Recording(record_period_s)
    record_every = max(1, round(record_period_s / dt_s))
    ticks = int(round(duration_s / dt_s))
    progress_every = max(1, ticks // 100)
    diverged_at = None
    for request in start_requests:
        vessel.ground.send(request)
    wall_start = time.perf_counter()
    i = 0
    for i in range(ticks + 1):
        t_s = vessel.clock.now_s()
        vessel.world(t_s)
        daemon.control(t_s)
        if i == 0 and not (daemon.armed and daemon.navigator.mode.name == "GUIDED"):
            raise RuntimeError(f"the daemon did not start the experiment: {vessel.ground.texts()}")
        ref = daemon.last_reference
        true_eta = plant.state[:3]
        n_cmd = daemon.last_n_rps.tolist()
        x_d, y_d, _ = ref.eta_d.tolist() if ref is not None else (math.nan, math.nan, math.nan)
        error_m = math.hypot(true_eta[0] - x_d, true_eta[1] - y_d)
        if not (error_m < DIVERGED_ERROR_M and all(abs(n) < DIVERGED_SHAFT_SPEED_RPS for n in n_cmd)):
            diverged_at = t_s
            break
        n_actual = list(plant.thrusters.n_rps)
        metrics.add(t_s, error_m, n_actual, dt_s)
        if path_metrics is not None:
            path_metrics.add(t_s, true_eta[0], true_eta[1], t_s if governor is None else governor.path_time(t_s))
        if i % record_every == 0:
            recording.t_s.append(t_s)
            recording.eta.append(list(true_eta))
            recording.eta_d.append(ref.eta_d.tolist())
            recording.n_cmd_rps.append(n_cmd)
            recording.n_rps.append(n_actual)
            recording.thrust_n.append(plant.thrust_n().tolist())
            recording.error_m.append(error_m)
        vessel.clock.sleep_until((i + 1) / rate_hz)  # the loop's grid, t0 + k / rate: no drift
        if progress is not None and i % progress_every == 0:
            progress(i / ticks)
    if progress is not None:
        progress(1.0)
    wall_s = time.perf_counter() - wall_start
    estimator = daemon.pipeline.estimator
    summary = metrics.summary()
    simulated_s = diverged_at if diverged_at is not None else duration_s
    summary.update(
        duration_s=duration_s,
        control_period_s=dt_s,
        diverged=diverged_at is not None,
        diverged_at_s=diverged_at,
        wall_time_s=wall_s,
        realtime_factor=simulated_s / wall_s if wall_s > 0 else math.inf,
        estimator_rejected_samples=estimator.rejected_samples,
        estimator_gate_rejections={"position": estimator.position.rejected, "heading": estimator.heading.rejected,
                                   "resets": estimator.position.resets + estimator.heading.resets
                                   + estimator.inconsistent_resets},
        # ticks whose force demand was more than the thrusters have
        beyond_capacity_fraction=daemon.commander.beyond_capacity_ticks / max(1, i + 1),
        governor="on" if governor is not None else "off",
        governor_active_fraction=0.0 if governor is None else governor.active_ticks / max(1, governor.ticks),
        daemon_faults=[f["reason"] for f in daemon.faults],
        daemon_commands_sent=daemon.commands_sent,
        **(PathMetrics.EMPTY if path_metrics is None else path_metrics.summary()),
    )
    return RunResult(summary=summary, recording=recording, diverged=diverged_at is not None, diverged_at_s=diverged_at)
