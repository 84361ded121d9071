"""The per-axis known-input Kalman filter is filterpy's filter (InputKalmanEstimator), to 1e-12.

Long random sequences drive both side by side as the pipeline does (samples, predict, state,
then the next commanded acceleration): fixes at changing rates and irregular intervals, missing
fixes, NaN and infinite values and inputs, repeated and stale timestamps, non-finite times,
headings wrapping across +-pi, an unknown bias (a steady current) to learn, and resets. After
every call the state vectors, covariances, biases and NavState outputs must agree.
"""
from __future__ import annotations

import math

import numpy as np
import pytest

from autopilot.estimation.decoupled_input import DecoupledInputKalmanEstimator
from autopilot.estimation.filterpy_reference import InputKalmanEstimator
from autopilot.model import wrap_angle
from testing.agreement import Agreement
from testing.sensor_support import reported_std

# (position_std_m, heading_std_rad, accel_std_mps2, yaw_accel_std_radps2, velocity_meas_std_mps,
#  bias_std_mps2_per_sqrt_s, yaw_bias_std)
SETTINGS = [(0.01, 0.005, 0.2, 0.2, 0.05, 0.01, 0.01),                  # the defaults
            (0.02, math.radians(0.5), 0.001, 0.005, 0.05, 0.0005, 0.0005)]  # tests/test_input_estimator.py
RTOL = 1e-12
STEPS = 10000
CURRENT_ACCEL_MPS2 = (0.002, -0.001)  # the truth's unmodelled acceleration, learned as bias


def _record(agree: Agreement, fast, ref, step: int, rng) -> None:
    # As tests/test_decoupled_kalman.py: relative to each quantity's own size with 1 as the
    # floor, and the covariance relative to its largest entry (checked at the run's end).
    agree.add("state vector", step, fast.state_vector, ref.state_vector)
    agree.add("covariance", step, fast.covariance, ref.covariance)
    agree.add("bias", step, fast.bias(), ref.bias())
    t_query = (ref._t_s or 0.0) + float(rng.uniform(0.0, 0.05))
    a, b = fast.state(t_query), ref.state(t_query)
    assert a.t_s == b.t_s
    for name in ("eta", "nu", "accel_bias_ned"):
        agree.add(name, step, getattr(a, name), getattr(b, name))
    assert fast.rejected_samples == ref.rejected_samples


@pytest.mark.parametrize("settings", SETTINGS)
def test_matches_filterpy_on_a_long_random_sequence(settings):
    rng = np.random.default_rng(20240612)
    ref, fast = InputKalmanEstimator(*settings), DecoupledInputKalmanEstimator(*settings)
    both = (ref, fast)
    agree = Agreement()
    pos_std_m, hdg_std_rad = settings[0], settings[1]
    t_s, x_m, y_m, psi_rad = 0.0, 10.0, 0.0, 1.57
    speed_mps, yaw_rate_radps = 0.3, 0.05
    fix_every = 10  # loop ticks per position fix
    for step in range(STEPS):
        # time: mostly 10 ms, sometimes a repeat, a step back, a gap; the fix rate changes
        roll = rng.random()
        if roll < 0.02:
            dt_s = 0.0
        elif roll < 0.03:
            dt_s = -0.01
        elif roll < 0.04:
            dt_s = float(rng.uniform(0.05, 0.5))
        else:
            dt_s = 0.01
        if rng.random() < 0.002:
            fix_every = int(rng.choice([1, 5, 10, 20]))
        t_s += dt_s
        x_m += speed_mps * dt_s * math.cos(psi_rad)
        y_m += speed_mps * dt_s * math.sin(psi_rad)
        psi_rad += yaw_rate_radps * dt_s
        t_call = t_s if rng.random() > 0.002 else math.nan

        if step % fix_every == 0 and rng.random() < 0.9:  # a fix, sometimes invalid
            zx, zy = x_m + rng.normal(0.0, pos_std_m), y_m + rng.normal(0.0, pos_std_m)
            if rng.random() < 0.02:
                zx = math.nan
            elif rng.random() < 0.01:
                zy = math.inf
            std_m = reported_std(rng, pos_std_m)
            for est in both:
                est.update_position(t_call, zx, zy, std_m)
        if rng.random() < 0.9:  # a heading, any wrapping, sometimes NaN
            z_psi = wrap_angle(psi_rad + rng.normal(0.0, hdg_std_rad))
            if rng.random() < 0.02:
                z_psi = math.nan
            elif rng.random() < 0.05:
                z_psi += 2.0 * math.pi * rng.choice([-1, 1])
            std_rad = reported_std(rng, hdg_std_rad)
            for est in both:
                est.update_heading(t_call, z_psi, std_rad)
        for est in both:
            est.predict(t_call)
        _record(agree, fast, ref, step, rng)

        # the next command: the circle's centripetal acceleration minus the current, plus noise;
        # sometimes non-finite (rejected, the previous one stays), sometimes off (zero)
        a_c = speed_mps * yaw_rate_radps
        accel = np.array([-a_c * math.sin(psi_rad) - CURRENT_ACCEL_MPS2[0],
                          a_c * math.cos(psi_rad) - CURRENT_ACCEL_MPS2[1], 0.0]) + rng.normal(0.0, 0.01, 3)
        if rng.random() < 0.01:
            accel[int(rng.integers(3))] = rng.choice([math.nan, math.inf])
        elif rng.random() < 0.01:
            accel[:] = 0.0
        for est in both:
            est.set_input(accel)
        if rng.random() < 0.0005:
            for est in both:
                est.reset(t_s, (x_m, y_m, psi_rad))
        _record(agree, fast, ref, step, rng)
    agree.check(RTOL)
    assert agree.steps("nu") == 2 * STEPS
    assert fast.rejected_samples == ref.rejected_samples > 0
    # the run did exercise the bias: the current was learned (within a few mm/s^2)
    assert np.all(np.abs(fast.bias()[:2] - CURRENT_ACCEL_MPS2) < 5e-3)


def test_off_axis_covariance_of_filterpy_stays_exactly_zero():
    """The premise of the decoupling: filterpy's 9x9 covariance never couples two axes, with an
    input acting on all of them."""
    ref = InputKalmanEstimator(*SETTINGS[0])
    ref.reset(0.0, (10.0, 0.0, 1.57))
    rng = np.random.default_rng(1)
    for k in range(1, 2001):
        t_s = 0.01 * k
        ref.predict(t_s)
        if k % 10 == 0:
            ref.update_position(t_s, 10.0 + rng.normal(0.0, 0.01), 0.003 * k)
        ref.update_heading(t_s, wrap_angle(1.57 + 0.001 * k))
        ref.set_input(rng.normal(0.0, 0.05, 3))
    cov = ref.covariance
    axis_of = np.arange(9) % 3
    off_axis = axis_of[:, None] != axis_of[None, :]
    assert np.all(cov[off_axis] == 0.0)


def test_same_errors_and_rejections_as_filterpy():
    ref, fast = InputKalmanEstimator(*SETTINGS[0]), DecoupledInputKalmanEstimator(*SETTINGS[0])
    for est in (ref, fast):
        with pytest.raises(ValueError):
            est.reset(math.nan, (0.0, 0.0, 0.0))
        with pytest.raises(ValueError):
            est.reset(0.0, (0.0, math.inf, 0.0))
        est.set_input((math.nan, 0.0, 0.0))
        est.predict(math.inf)
        est.update_position(1.0, math.nan, 0.0)
        est.update_heading(math.nan, 0.0)
        assert est.rejected_samples == 4
        assert est._t_s is None  # nothing non-finite started the clock
        nav = est.state(2.0)  # before any sample: the prior, at the asked time
        assert nav.t_s == 2.0 and np.all(nav.eta == 0.0) and np.all(nav.accel_bias_ned == 0.0)
    agree = Agreement()
    agree.add("covariance", 0, fast.covariance, ref.covariance)
    agree.check(RTOL)
