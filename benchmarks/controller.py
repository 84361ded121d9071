"""Per-call cost of the control algorithms, on the inputs of a real closed-loop run.

- controller step: guidance reference + the adaptive NN controller (N = 300, 4 thrusters:
  desired speed, force law, pseudo-inverse allocation, network, saturation, weight update), as
  the pipeline calls them once a tick;
- estimator update: one tick's estimator work (fuse a position fix with its quotient and a
  heading, each predicting to its stamp, then predict to the tick and read the state), for the
  per-axis filter the daemon uses and for filterpy's KalmanFilter (the reference), and the same
  pair for the known-input filter with bias (the robust controller's).

Both are timed inside the loop of Experiment I's circle at the defaults (plant, sensors,
estimator, controller in-process), so weights, errors and covariances are those of real
operation, not of a cold start.
"""
from __future__ import annotations

import time

import numpy as np

from autopilot.config import load_config
from autopilot.controllers import make_controller
from autopilot.estimation.registry import ESTIMATORS
from autopilot.estimation.decoupled_input import DecoupledInputKalmanEstimator
from autopilot.estimation.filterpy_reference import InputKalmanEstimator, KalmanEstimator
from autopilot.estimation.registry import make_estimator
from autopilot.offline.experiments.scenarios import EXPERIMENTS
from benchmarks.common import Context, Figure, median, percentile
from simulator.plant import Plant
from simulator.sensors import SensorSuite

SECONDS = {"full": 120.0, "quick": 30.0, "smoke": 5.0}   # simulated seconds of the circle
WARMUP_S = 2.0                                           # the first ticks are not timed


def _estimator_tick(estimator, t_s: float, fix, heading):
    """One tick's estimator work, as ControlPipeline does it: fuse the new samples, predict to
    the tick, read the state."""
    if fix is not None:
        estimator.update_position(fix.t_s, fix.x_n_m, fix.y_e_m)
    if heading is not None:
        estimator.update_heading(heading.t_s, heading.psi_rad)
    estimator.predict(t_s)
    return estimator.state(t_s)


def _circle_run(cfg, seconds: float):
    """Run the circle in-process, timing the estimator's and the controller's part of each tick;
    returns (estimator us, controller us, the sensor samples fed in, per tick)."""
    dt_s = 1.0 / cfg.loop.rate_hz
    setup = EXPERIMENTS["circle"].build(seconds, None)
    plant, sensors = Plant(cfg, eta0=setup.eta0), SensorSuite(cfg.sensors)
    estimator = make_estimator(cfg.estimator, auto=ESTIMATORS[cfg.controller.type])
    estimator.reset(0.0, np.array(setup.eta0))
    controller, guidance = make_controller(cfg, dt_s), setup.guidance
    clock = time.perf_counter
    est_us, ctl_us, samples = [], [], []
    for k in range(int(round(seconds / dt_s))):
        t_s = k * dt_s
        fix, heading = sensors.sample(t_s, plant.state[:3])
        start = clock()
        nav = _estimator_tick(estimator, t_s, fix, heading)
        middle = clock()
        ref = guidance.reference(t_s)
        out = controller.step(nav, ref, dt_s)
        end = clock()
        if t_s >= WARMUP_S:
            est_us.append((middle - start) * 1e6)
            ctl_us.append((end - middle) * 1e6)
        samples.append((t_s, fix, heading))
        plant.command(out.n_rps)
        plant.step(dt_s)
    return est_us, ctl_us, samples, type(estimator).__name__


def _replay_us(estimator, samples) -> list[float]:
    """The same per-tick estimator work on recorded samples, for another implementation."""
    clock = time.perf_counter
    estimator.reset(0.0, (samples[0][1].x_n_m, samples[0][1].y_e_m, samples[0][2].psi_rad))
    out = []
    for t_s, fix, heading in samples:
        start = clock()
        _estimator_tick(estimator, t_s, fix, heading)
        if t_s >= WARMUP_S:
            out.append((clock() - start) * 1e6)
    return out


def run(ctx: Context) -> list[Figure]:
    # The figure is the adaptive NN's step (N = 300): pinned, whatever the default is.
    cfg = load_config(overrides=["controller.type=adaptive"])
    seconds = SECONDS[ctx.mode]
    est_us, ctl_us, samples, estimator_class = _circle_run(cfg, seconds)
    e = cfg.estimator
    tuning = (e.position_std_m, e.heading_std_rad, e.accel_std_mps2, e.yaw_accel_std_radps2, e.velocity_meas_std_mps)
    filterpy_us = _replay_us(KalmanEstimator(*tuning), samples)
    # The input filters replay the same samples with the input at zero (its value costs nothing).
    input_tuning = (*tuning, e.bias_std_mps2, e.yaw_bias_std_radps2)
    input_us = _replay_us(DecoupledInputKalmanEstimator(*input_tuning), samples)
    input_filterpy_us = _replay_us(InputKalmanEstimator(*input_tuning), samples)
    n = len(ctl_us)
    where = f"{n} ticks of the in-process circle (adaptive NN, N = {cfg.controller.neurons})"
    return [
        Figure("controller_step_us_median", median(ctl_us), "us",
               f"guidance + adaptive NN step incl. allocation and saturation; median of {where}"),
        Figure("controller_step_us_p99", percentile(ctl_us, 0.99), "us", f"99th percentile of the same {n} steps"),
        Figure("estimator_update_us_median", median(est_us), "us",
               f"{estimator_class} (estimator.type = {cfg.estimator.type}: the adaptive NN's; the robust "
               f"controller's is the estimator_input figure): fix + heading "
               f"+ predict + state per tick; median of {where}"),
        Figure("estimator_update_us_p99", percentile(est_us, 0.99), "us", "99th percentile of the same"),
        Figure("estimator_filterpy_update_us_median", median(filterpy_us), "us",
               "the same work on filterpy's KalmanFilter (estimator.type = kalman_filterpy, the reference), "
               "on the same recorded samples"),
        Figure("estimator_input_update_us_median", median(input_us), "us",
               "the same work for the known-input filter with bias, per axis in scalars (estimator.type = "
               "kalman_input, the robust controller's), on the same recorded samples"),
        Figure("estimator_input_filterpy_update_us_median", median(input_filterpy_us), "us",
               "the same on filterpy's KalmanFilter (estimator.type = kalman_input_filterpy, its reference)"),
    ]
