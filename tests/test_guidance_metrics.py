"""Guidance references (eqs. 71-72, station keeping, tracks) and the tracking metrics."""
from __future__ import annotations

import math

import numpy as np
import pytest

from autopilot.offline.experiments.metrics import (SETTLED_ERROR_M, STEADY_START_S, TrackingMetrics,
                                           steady_start_s)
from autopilot.offline.experiments.scenarios import EXPERIMENTS
from autopilot.guidance.legs import Arc, Hold
from autopilot.guidance.track import Track, TrackReference

# ---------------------------------------------------------------------------------------------
# Circle, Experiment I

TIMES = np.linspace(0.0, 700.0, 1401)  # more than two laps (one lap is 2 pi a / b = 314 s)


@pytest.fixture
def circle():
    return Arc.circle(radius_m=10.0, speed_mps=0.2)


def test_circle_starts_at_the_papers_initial_pose(circle):
    r = circle.reference(0.0)
    np.testing.assert_allclose(r.eta_d, [10.0, 0.0, 1.57], atol=1e-3)
    assert r.eta_d[2] == pytest.approx(math.pi / 2, abs=1e-15)
    assert r.t_s == 0.0
    setup = EXPERIMENTS["circle"].build(None, None)
    assert setup.eta0 == (10.0, 0.0, 1.57) and setup.duration_s == 400.0


def test_circle_radius_speed_and_heading(circle):
    for t in TIMES:
        r = circle.reference(float(t))
        x, y, psi = r.eta_d
        x_dot, y_dot, psi_dot = r.eta_d_dot
        assert math.hypot(x, y) == pytest.approx(10.0, abs=1e-12)
        assert math.hypot(x_dot, y_dot) == pytest.approx(0.2, abs=1e-14)
        assert psi == pytest.approx(math.atan2(y_dot, x_dot), abs=1e-14)
        assert psi_dot == pytest.approx(0.02, abs=1e-15)
        # tangent: velocity perpendicular to the radius, counter-clockwise (x north, y east)
        assert x * x_dot + y * y_dot == pytest.approx(0.0, abs=1e-12)
        assert x * y_dot - y * x_dot > 0


def test_circle_rate_is_the_derivative_of_the_pose(circle):
    h = 1e-4
    for t in TIMES[1:]:
        lo, hi = circle.reference(float(t) - h).eta_d, circle.reference(float(t) + h).eta_d
        fd = (hi - lo) / (2 * h)
        fd[2] = math.remainder(hi[2] - lo[2], 2 * math.pi) / (2 * h)  # heading wraps at +-pi
        np.testing.assert_allclose(fd, circle.reference(float(t)).eta_d_dot, atol=1e-8)


@pytest.mark.parametrize("radius, speed, center", [(5.0, 0.5, (1.0, -2.0)), (20.0, 0.1, (0.0, 0.0))])
def test_circle_other_parameters(radius, speed, center):
    g = Arc.circle(radius, speed, center)
    for t in np.linspace(0, 500, 101):
        r = g.reference(float(t))
        assert math.hypot(r.eta_d[0] - center[0], r.eta_d[1] - center[1]) == pytest.approx(radius)
        assert math.hypot(*r.eta_d_dot[:2]) == pytest.approx(speed)
        assert r.eta_d_dot[2] == pytest.approx(speed / radius)


def test_station_keeping_is_constant():
    pose = (0.0, 0.0, 1.57)
    g = Hold(pose)
    for t in (0.0, 1.0, 123.4, 1e5):
        r = g.reference(t)
        np.testing.assert_array_equal(r.eta_d, pose)
        np.testing.assert_array_equal(r.eta_d_dot, np.zeros(3))
        assert r.t_s == t
    g.reference(0.0).eta_d[0] = 99.0  # a caller mutating its copy does not move the station
    np.testing.assert_array_equal(g.reference(1.0).eta_d, pose)


def test_track_guidance_wraps_track_reference():
    t = np.arange(0.0, 121.0, 5.0)
    a = 2 * math.pi * t / 120.0
    track = Track(t, 4.0 * np.sin(a), 4.0 * (1 - np.cos(a)), "loop")
    guidance, reference = TrackReference(track), TrackReference(track)
    for ts in np.concatenate([[-5.0], np.linspace(0.0, 120.0, 241), [130.0]]):
        r = guidance.reference(float(ts))
        eta_d, eta_d_dot = reference.sample(float(ts))
        assert r.t_s == ts
        np.testing.assert_array_equal(r.eta_d, eta_d)
        np.testing.assert_array_equal(r.eta_d_dot, eta_d_dot)


# ---------------------------------------------------------------------------------------------
# Metrics

@pytest.mark.parametrize("duration, start", [(10.0, 2.5), (30.0, 7.5), (399.0, 99.75),
                                             (400.0, 100.0), (401.0, 100.0), (6400.0, 100.0)])
def test_steady_start(duration, start):
    assert steady_start_s(duration) == pytest.approx(start)
    assert TrackingMetrics(duration).steady_from_s == pytest.approx(start)
    assert STEADY_START_S == 100.0


def feed(errors, dt=0.1, n=None, duration=None):
    """Feed error samples at t = k dt; returns the summary."""
    duration = duration if duration is not None else dt * (len(errors) - 1)
    m = TrackingMetrics(duration)
    for k, e in enumerate(errors):
        m.add(k * dt, e, np.zeros(4) if n is None else n(k * dt), dt)
    return m.summary()


@pytest.mark.parametrize("errors, settling", [
    ([0.1, 0.2, 0.1, 0.0], 0.0),                 # never above the band
    ([0.25, 0.25, 0.1], 0.0),                    # on the band is not above it
    ([1.0, 0.5, 0.3, 0.2, 0.1], 0.2),            # last above at t = 0.2
    ([0.1, 0.3, 0.1, 0.4, 0.2, 0.2], 0.3),       # re-entering counts: last above at t = 0.3
    ([1.0, 0.1, 0.1, 0.3], None),                # ends above
    ([0.1, 0.1, 0.26], None),
    ([0.1, float("nan")], None),                 # non-finite end
])
def test_settling_time(errors, settling):
    s = feed(errors)
    if settling is None:
        assert s["settling_time_s"] is None
    else:
        assert s["settling_time_s"] == pytest.approx(settling)
    assert SETTLED_ERROR_M == 0.25


def test_error_statistics():
    # 41 samples over 4 s: steady from 1.0 s (= 0.25 * 4)
    t = np.arange(41) * 0.1
    errors = 0.5 + 0.1 * np.sin(t)
    s = feed(list(errors))
    steady = errors[t >= 1.0 - 1e-9]
    assert s["steady_start_s"] == pytest.approx(1.0)
    assert s["rse_steady_mean_m"] == pytest.approx(steady.mean(), rel=1e-12)
    assert s["rse_steady_max_m"] == pytest.approx(steady.max(), rel=1e-12)
    assert s["rse_max_m"] == pytest.approx(errors.max(), rel=1e-12)


def test_steady_max_ignores_the_transient():
    s = feed([5.0, 0.1, 0.2, 0.1, 0.1], dt=1.0)  # steady from 1.0 s
    assert s["rse_max_m"] == 5.0
    assert s["rse_steady_max_m"] == 0.2
    assert s["rse_steady_mean_m"] == pytest.approx(0.125)


@pytest.mark.parametrize("slopes", [(2.0, 2.0, 2.0, 2.0), (1.0, -3.0, 0.5, 0.0), (10.0, 0.0, 0.0, 0.0)])
def test_shaft_acceleration_of_a_ramp(slopes):
    slopes = np.array(slopes)
    s = feed([0.0] * 201, dt=0.01, n=lambda t: 5.0 + slopes * t)
    assert s["shaft_accel_mean_rps2"] == pytest.approx(np.mean(np.abs(slopes)), rel=1e-9)
    assert s["shaft_speed_abs_max_rps"] == pytest.approx(np.max(np.abs(5.0 + slopes * 2.0)), rel=1e-12)


def test_shaft_acceleration_counts_only_the_steady_part():
    # n jumps by 100 rps in the transient, then ramps at 1 rps/s from the steady start on.
    s = feed([0.0] * 101, dt=0.1, n=lambda t: np.full(4, 100.0 if t >= 0.5 else 0.0) + max(0.0, t - 2.5),
             duration=10.0)
    assert s["steady_start_s"] == 2.5
    assert s["shaft_accel_mean_rps2"] == pytest.approx(1.0 * 75 / 76, rel=1e-9)  # first steady step is flat


def test_empty_and_single_sample_summaries():
    s = TrackingMetrics(10.0).summary()
    assert math.isnan(s["rse_steady_mean_m"]) and math.isnan(s["rse_steady_max_m"])
    assert math.isnan(s["shaft_accel_mean_rps2"]) and s["settling_time_s"] is None
    one = feed([0.1], duration=0.0)
    assert one["rse_steady_mean_m"] == pytest.approx(0.1) and math.isnan(one["shaft_accel_mean_rps2"])
