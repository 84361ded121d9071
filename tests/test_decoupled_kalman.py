"""The per-axis Kalman filter the runtime uses is filterpy's filter (KalmanEstimator), to 1e-12.

One long random sequence drives both side by side: fixes at irregular intervals, missing fixes,
NaN and infinite values, reported accuracies (or none), repeated and stale timestamps, non-finite times, headings wrapping
across +-pi, fix rates changing (the quotient's variance is rebuilt) and resets. After every
call the state vectors, covariances and NavState outputs must agree.
"""
from __future__ import annotations

import math

import numpy as np
import pytest

from autopilot.estimation.decoupled import DecoupledKalmanEstimator
from autopilot.estimation.filterpy_reference import KalmanEstimator
from autopilot.model import wrap_angle
from testing.agreement import Agreement
from testing.sensor_support import reported_std

# (position_std_m, heading_std_rad, accel_std_mps2, yaw_accel_std_radps2, velocity_meas_std_mps)
SETTINGS = [(0.01, 0.005, 0.2, 0.2, 0.05),          # the defaults (configs/cybership2.toml)
            (0.02, math.radians(0.5), 0.01, 0.005, 0.05)]
RTOL = 1e-12
STEPS = 10000


@pytest.mark.parametrize("settings", SETTINGS)
def test_matches_filterpy_on_a_long_random_sequence(settings):
    rng = np.random.default_rng(20240611)
    ref, fast = KalmanEstimator(*settings), DecoupledKalmanEstimator(*settings)
    both = (ref, fast)
    # Relative to each quantity's own size, with 1 as the floor: psi and positions of order
    # 1-10 carry absolute rounding of ~1e-15 into rates of order 1e-3.
    agree = Agreement()
    t_s, x_m, y_m, psi_rad = 0.0, 10.0, 0.0, 1.57
    fix_period_s = 0.01
    for step in range(STEPS):
        # time: mostly the fix period, sometimes a repeat, a step back, a gap or a new rate
        roll = rng.random()
        if roll < 0.02:
            dt_s = 0.0
        elif roll < 0.03:
            dt_s = -0.01
        elif roll < 0.04:
            dt_s = float(rng.uniform(0.05, 0.5))
        else:
            dt_s = fix_period_s
        if rng.random() < 0.001:
            fix_period_s = float(rng.choice([0.01, 0.05, 0.1]))
        t_s += dt_s
        x_m += 0.3 * dt_s * math.cos(psi_rad)
        y_m += 0.3 * dt_s * math.sin(psi_rad)
        psi_rad += 0.05 * dt_s
        t_call = t_s if rng.random() > 0.002 else math.nan

        for est in both:
            est.predict(t_call)
        if rng.random() < 0.8:  # a fix, sometimes invalid
            zx = x_m + rng.normal(0.0, settings[0])
            zy = y_m + rng.normal(0.0, settings[0])
            if rng.random() < 0.02:
                zx = math.nan
            elif rng.random() < 0.01:
                zy = math.inf
            std_m = reported_std(rng, settings[0])
            for est in both:
                est.update_position(t_call, zx, zy, std_m)
        if rng.random() < 0.9:  # a heading, any wrapping, sometimes NaN
            z_psi = wrap_angle(psi_rad + rng.normal(0.0, settings[1]))
            if rng.random() < 0.02:
                z_psi = math.nan
            elif rng.random() < 0.05:
                z_psi += 2.0 * math.pi * rng.choice([-1, 1])
            std_rad = reported_std(rng, settings[1])
            for est in both:
                est.update_heading(t_call, z_psi, std_rad)
        if rng.random() < 0.0005:
            for est in both:
                est.reset(t_s, (x_m, y_m, psi_rad))

        agree.add("state vector", step, fast.state_vector, ref.state_vector)
        agree.add("covariance", step, fast.covariance, ref.covariance)
        t_query = t_s + float(rng.uniform(0.0, 0.02))
        a, b = fast.state(t_query), ref.state(t_query)
        assert a.t_s == b.t_s
        agree.add("eta", step, a.eta, b.eta)
        agree.add("nu", step, a.nu, b.nu)
    agree.check(RTOL)
    assert agree.steps("nu") == STEPS
    assert fast.rejected_samples == ref.rejected_samples > 0


def test_off_axis_covariance_of_filterpy_stays_exactly_zero():
    """The premise of the decoupling: filterpy's 6x6 covariance never couples two axes."""
    ref = KalmanEstimator(*SETTINGS[0])
    ref.reset(0.0, (10.0, 0.0, 1.57))
    rng = np.random.default_rng(1)
    for k in range(1, 2001):
        t_s = 0.01 * k
        ref.predict(t_s)
        ref.update_position(t_s, 10.0 + rng.normal(0.0, 0.01), 0.003 * k)
        ref.update_heading(t_s, wrap_angle(1.57 + 0.001 * k))
    cov = ref.covariance
    axis_of = np.array([0, 1, 2, 0, 1, 2])
    off_axis = axis_of[:, None] != axis_of[None, :]
    assert np.all(cov[off_axis] == 0.0)
