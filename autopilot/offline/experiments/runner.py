"""The fast in-process closed loop: plant, sensors, estimator, guidance and controller on a
simulated clock (no sleeps, no sockets), as fast as the CPU allows."""
from __future__ import annotations

import math
import time
from dataclasses import dataclass, field
from typing import Callable

import numpy as np

from autopilot.controllers import make_controller
from autopilot.estimation.registry import ESTIMATORS, make_checked_estimator
from autopilot.offline.experiments.metrics import TrackingMetrics
from autopilot.offline.experiments.path_metrics import PathMetrics, PathProjector
from autopilot.guidance.governor import GovernedGuidance, make_governor
from autopilot.pipeline import ControlPipeline
from autopilot.runtime.clock import SimulatedClock
from autopilot.runtime.loop import FixedRateLoop, Task
from simulator.plant import Plant
from simulator.sensors import SensorSuite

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
    """The daemon's fixed-rate loop on a simulated clock: each tick samples the sensors, runs
    the pipeline, commands the plant and steps it by one period."""
    dt_s = 1.0 / cfg.loop.rate_hz
    plant = Plant(cfg, eta0=eta0)
    sensors = SensorSuite(cfg.sensors)
    estimator = make_checked_estimator(cfg.estimator, auto=ESTIMATORS[cfg.controller.type])
    estimator.reset(0.0, np.array(eta0, dtype=float))
    # The path, sampled before the run from the schedule the governor (if any) slows down. A
    # guidance that watches the vessel (a mission: observe) has no path before it is sailed.
    path_metrics = (None if hasattr(guidance, "observe")
                    else PathMetrics(PathProjector(guidance, 0.0, duration_s), duration_s))
    governor = make_governor(cfg)
    if governor is not None:
        guidance = GovernedGuidance(guidance, governor)
    pipeline = ControlPipeline(estimator, guidance, make_controller(cfg, dt_s))
    metrics = TrackingMetrics(duration_s)
    recording = Recording(record_period_s)
    record_every = max(1, round(record_period_s / dt_s))
    ticks = int(round(duration_s / dt_s))
    progress_every = max(1, ticks // 100)
    tick_index = 0
    beyond_capacity_ticks = 0  # the force asked for was more than the thrusters have
    diverged_at = None

    def control(t_s: float) -> None:
        nonlocal tick_index, diverged_at, beyond_capacity_ticks
        i = tick_index
        tick_index += 1
        true_eta = plant.state[:3]
        fix, heading = sensors.sample(t_s, true_eta)
        if fix is not None:
            pipeline.on_position(fix)
        if heading is not None:
            pipeline.on_heading(heading)
        _, ref, out = pipeline.tick(t_s, dt_s)
        x_d, y_d, _ = ref.eta_d.tolist()
        error_m = math.hypot(true_eta[0] - x_d, true_eta[1] - y_d)
        n_actual = list(plant.thrusters.n_rps)
        n_cmd = out.n_rps.tolist()
        if not (error_m < DIVERGED_ERROR_M and all(abs(n) < DIVERGED_SHAFT_SPEED_RPS for n in n_cmd)):
            diverged_at = t_s
            loop.stop()
            return
        metrics.add(t_s, error_m, n_actual, dt_s)
        if path_metrics is not None:
            path_metrics.add(t_s, true_eta[0], true_eta[1], t_s if governor is None else governor.path_time(t_s))
        beyond_capacity_ticks += out.beyond_capacity
        if i % record_every == 0:
            recording.t_s.append(t_s)
            recording.eta.append(list(true_eta))
            recording.eta_d.append(ref.eta_d.tolist())
            recording.n_cmd_rps.append(n_cmd)
            recording.n_rps.append(n_actual)
            recording.thrust_n.append(plant.thrust_n().tolist())
            recording.error_m.append(error_m)
        if i == ticks:
            return
        plant.command(out.n_rps)
        plant.step(dt_s)
        if progress is not None and i % progress_every == 0:
            progress(i / ticks)

    # On a simulated clock work takes no time, so no budget can be overrun.
    loop = FixedRateLoop(SimulatedClock(0.0), cfg.loop.rate_hz, [Task("control", cfg.loop.rate_hz, math.inf, control)],
                         fail_fast=True)
    wall_start = time.perf_counter()
    loop.run(max_ticks=ticks + 1)
    if progress is not None:
        progress(1.0)
    wall_s = time.perf_counter() - wall_start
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
        beyond_capacity_fraction=beyond_capacity_ticks / max(1, tick_index),
        governor="on" if governor is not None else "off",
        governor_active_fraction=0.0 if governor is None else governor.active_ticks / max(1, governor.ticks),
        **(PathMetrics.EMPTY if path_metrics is None else path_metrics.summary()),
    )
    return RunResult(summary=summary, recording=recording, diverged=diverged_at is not None, diverged_at_s=diverged_at)
