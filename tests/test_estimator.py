"""Estimator tests: convergence on a noisy track, angle wrapping, NaN handling, exact quotients."""
from __future__ import annotations

import math
from types import SimpleNamespace

import numpy as np
import pytest
from filterpy.common import Q_continuous_white_noise

from autopilot.estimation.decoupled import DecoupledKalmanEstimator
from autopilot.estimation.difference import DifferenceEstimator
from autopilot.estimation.filterpy_reference import KalmanEstimator
from autopilot.estimation.registry import make_estimator
from autopilot.model import wrap_angle

POS_STD_M = 0.02
HDG_STD_RAD = math.radians(0.5)
# Tuned for the 10 m / 0.2 m/s circle: its centripetal acceleration is 0.004 m/s^2, so the
# white-acceleration level must exceed that or the CV model lags the turn.
ACCEL_STD_MPS2 = 0.01
YAW_ACCEL_STD_RADPS2 = 0.005
VEL_MEAS_STD_MPS = 0.05


def make_kalman() -> KalmanEstimator:
    return KalmanEstimator(POS_STD_M, HDG_STD_RAD, ACCEL_STD_MPS2, YAW_ACCEL_STD_RADPS2,
                           VEL_MEAS_STD_MPS)


def make_decoupled() -> DecoupledKalmanEstimator:
    return DecoupledKalmanEstimator(POS_STD_M, HDG_STD_RAD, ACCEL_STD_MPS2, YAW_ACCEL_STD_RADPS2,
                                    VEL_MEAS_STD_MPS)


# The filterpy reference and the per-axis filter the runtime uses: every Kalman test runs on both.
KALMANS = [make_kalman, make_decoupled]


def rms(values) -> float:
    return float(np.sqrt(np.mean(np.square(values))))


@pytest.mark.parametrize("make", KALMANS)
def test_converges_on_noisy_circle(make):
    radius_m, speed_mps = 10.0, 0.2
    yaw_rate_radps = speed_mps / radius_m

    def truth(t_s):  # starts at the origin heading north, turning to starboard
        a = yaw_rate_radps * t_s
        return radius_m * math.sin(a), radius_m * (1.0 - math.cos(a)), a

    rng = np.random.default_rng(20240611)
    kalman, diff = make(), DifferenceEstimator()
    kalman.reset(0.0, truth(0.0))
    diff.reset(0.0, truth(0.0))
    pos_err, fix_err, speed_err, diff_speed_err, hdg_err, yaw_rate_err = [], [], [], [], [], []
    for k in range(1, 6001):  # 60 s at 100 Hz, fixes at 10 Hz
        t_s = k * 0.01
        x_m, y_m, psi_rad = truth(t_s)
        kalman.predict(t_s)
        if k % 10 == 0:
            zx, zy = x_m + rng.normal(0.0, POS_STD_M), y_m + rng.normal(0.0, POS_STD_M)
            kalman.update_position(t_s, zx, zy)
            diff.update_position(t_s, zx, zy)
        z_psi = wrap_angle(psi_rad + rng.normal(0.0, HDG_STD_RAD))
        kalman.update_heading(t_s, z_psi)
        diff.update_heading(t_s, z_psi)
        if t_s <= 20.0:  # convergence allowance
            continue
        s = kalman.state(t_s)
        pos_err.append(math.hypot(s.eta[0] - x_m, s.eta[1] - y_m))
        hdg_err.append(wrap_angle(s.eta[2] - psi_rad))
        speed_err.append(math.hypot(s.nu[0] - speed_mps, s.nu[1]))
        yaw_rate_err.append(s.nu[2] - yaw_rate_radps)
        if k % 10 == 0:
            fix_err.append(math.hypot(zx - x_m, zy - y_m))
            d = diff.state(t_s)
            diff_speed_err.append(math.hypot(d.nu[0] - speed_mps, d.nu[1]))

    assert kalman.rejected_samples == 0
    # Position: the raw fixes' RMS radial error is ~sqrt(2)*0.02 = 0.028 m; the filter must
    # beat it clearly (measured ~0.010 m over seeds 0-19, worst 0.011) and even beat the
    # per-axis sigma. 0.75x keeps ample margin while failing a filter that merely echoes fixes.
    assert rms(pos_err) < 0.75 * rms(fix_err)
    assert rms(pos_err) < POS_STD_M
    # Body speed: the raw Remark 2 quotient at 10 Hz has noise ~sqrt(2)*0.02/0.1*sqrt(2) =
    # 0.4 m/s radial, bigger than the speed itself. Asking for 10 % of the speed (RMS) and
    # 25 % worst case (measured ~0.009 and <=0.027 m/s) is a loose but meaningful bound.
    assert rms(speed_err) < 0.1 * speed_mps
    assert max(speed_err) < 0.25 * speed_mps
    assert rms(speed_err) < 0.1 * rms(diff_speed_err)
    # Heading/yaw rate: better than one compass sample; yaw rate within 25 % of 0.02 rad/s.
    assert rms(hdg_err) < HDG_STD_RAD
    assert rms(yaw_rate_err) < 0.25 * yaw_rate_radps


@pytest.mark.parametrize("make", KALMANS)
@pytest.mark.parametrize("yaw_rate_radps", [0.2, -0.2])
def test_heading_wrap_has_no_jump(yaw_rate_radps, make):
    rng = np.random.default_rng(7)
    kalman = make()
    psi0_rad = math.copysign(math.pi - 0.5, yaw_rate_radps)  # crosses +-pi after 2.5 s
    kalman.reset(0.0, (1.0, 2.0, psi0_rad))
    prev_psi_rad = psi0_rad
    for k in range(1, 501):
        t_s = k * 0.01
        true_psi_rad = psi0_rad + yaw_rate_radps * t_s
        kalman.predict(t_s)
        if k % 10 == 0:
            kalman.update_position(t_s, 1.0, 2.0)
        kalman.update_heading(t_s, wrap_angle(true_psi_rad + rng.normal(0.0, HDG_STD_RAD)))
        psi_rad = kalman.state(t_s).eta[2]
        assert -math.pi < psi_rad <= math.pi
        # true step is 0.002 rad; a wrap bug shows up as a ~2*pi or ~pi step
        assert abs(wrap_angle(psi_rad - prev_psi_rad)) < 0.05
        assert abs(wrap_angle(psi_rad - true_psi_rad)) < math.radians(3.0)
        prev_psi_rad = psi_rad
    assert abs(kalman.state(5.0).nu[2] - yaw_rate_radps) < 0.02
    assert abs(kalman.state_vector[2] - (psi0_rad + 5.0 * yaw_rate_radps)) < 0.05  # unwrapped inside


def test_wrap_angle_range():
    assert wrap_angle(math.pi) == pytest.approx(math.pi)
    assert wrap_angle(-math.pi) == pytest.approx(math.pi)
    assert wrap_angle(3 * math.pi / 2) == pytest.approx(-math.pi / 2)
    assert wrap_angle(-7.0) == pytest.approx(-7.0 + 2 * math.pi)


@pytest.mark.parametrize("factory", [*KALMANS, DifferenceEstimator])
def test_nonfinite_samples_rejected_and_counted(factory):
    est = factory()
    est.reset(0.0, (1.0, 2.0, 0.5))
    for k in range(1, 21):  # some history so the quotients are live
        t_s = 0.1 * k
        est.predict(t_s)
        est.update_position(t_s, 1.0 + 0.02 * k, 2.0)
        est.update_heading(t_s, 0.5)
    before = est.state(2.0)
    est.update_position(2.0, math.nan, 2.0)
    est.update_position(2.0, 1.4, math.inf)
    est.update_position(math.nan, 1.4, 2.0)
    est.update_heading(2.0, math.nan)
    est.update_heading(2.0, -math.inf)
    est.predict(math.inf)
    assert est.rejected_samples == 6
    after = est.state(2.0)
    assert np.all(np.isfinite(after.eta)) and np.all(np.isfinite(after.nu))
    np.testing.assert_array_equal(after.eta, before.eta)
    np.testing.assert_array_equal(after.nu, before.nu)
    # and it keeps working afterwards
    est.predict(2.1)
    est.update_position(2.1, 1.42, 2.0)
    est.update_heading(2.1, 0.5)
    assert np.all(np.isfinite(est.state(2.1).nu))


def test_difference_exact_on_straight_line():
    speed_mps, course_rad = 0.3, 0.7
    est = DifferenceEstimator()
    for k in range(5):
        t_s = 0.1 * k
        est.update_position(t_s, speed_mps * t_s * math.cos(course_rad),
                            speed_mps * t_s * math.sin(course_rad))
        est.update_heading(t_s, course_rad)
    s = est.state(0.4)
    np.testing.assert_allclose(s.nu, [speed_mps, 0.0, 0.0], atol=1e-12)
    np.testing.assert_allclose(s.eta, [0.12 * math.cos(0.7), 0.12 * math.sin(0.7), 0.7], atol=1e-12)


def test_difference_exact_on_turn_across_pi():
    # On a circle the quotient is the chord velocity: magnitude 2 R sin(w dt/2)/dt, pointing
    # w dt/2 behind the current heading. The yaw-rate quotient is exact, also across +-pi.
    radius_m, yaw_rate_radps, dt_s = 5.0, -0.1, 0.1
    psi0_rad = -math.pi + 0.02  # heading crosses -pi on the first steps
    est = DifferenceEstimator()
    for k in range(4):
        t_s = dt_s * k
        psi_rad = psi0_rad + yaw_rate_radps * t_s
        # integral of R|w| (cos psi, sin psi) dt with psi = psi0 + w t
        x_m = (radius_m * math.copysign(1, yaw_rate_radps)) * (math.sin(psi_rad) - math.sin(psi0_rad))
        y_m = (radius_m * math.copysign(1, yaw_rate_radps)) * (math.cos(psi0_rad) - math.cos(psi_rad))
        est.update_position(t_s, x_m, y_m)
        est.update_heading(t_s, wrap_angle(psi_rad))
    nu = est.state(0.3).nu
    half_step_rad = yaw_rate_radps * dt_s / 2.0
    chord_speed_mps = 2.0 * radius_m * abs(math.sin(half_step_rad)) / dt_s
    assert nu[2] == pytest.approx(yaw_rate_radps, abs=1e-9)
    assert math.hypot(nu[0], nu[1]) == pytest.approx(chord_speed_mps, abs=1e-12)
    assert math.atan2(nu[1], nu[0]) == pytest.approx(-half_step_rad, abs=1e-9)


@pytest.mark.parametrize("factory", [*KALMANS, DifferenceEstimator])
def test_body_velocity_is_rotation_into_body_frame(factory):
    psi_rad, x_dot_mps, y_dot_mps = 1.57, 0.3, 0.1  # pointing ~east, moving north-north-east
    est = factory()
    est.reset(0.0, (0.0, 0.0, psi_rad))
    for k in range(1, 301):  # noise-free, 30 s at 10 Hz: the CV filter settles exactly
        t_s = 0.1 * k
        est.predict(t_s)
        est.update_position(t_s, x_dot_mps * t_s, y_dot_mps * t_s)
        est.update_heading(t_s, psi_rad)
    nu = est.state(30.0).nu
    c, s = math.cos(psi_rad), math.sin(psi_rad)
    rot_body_from_ned = np.array([[c, -s], [s, c]]).T
    np.testing.assert_allclose(nu[:2], rot_body_from_ned @ [x_dot_mps, y_dot_mps], atol=1e-4)
    # heading ~east: north motion is sway to port (v < 0), east motion is surge
    np.testing.assert_allclose(nu[:2], [0.1, -0.3], atol=1e-3)
    assert abs(nu[2]) < 1e-4


@pytest.mark.parametrize("make", KALMANS)
def test_predict_uses_continuous_white_noise_and_skips_non_positive_dt(make):
    est = make()
    est.reset(0.0, (0.0, 0.0, 0.0))
    p0 = est.covariance
    est.predict(0.0)
    est.predict(-1.0)
    np.testing.assert_array_equal(est.covariance, p0)
    dt_s = 0.05
    f = np.eye(6)
    f[0, 3] = f[1, 4] = f[2, 5] = dt_s
    q = np.zeros((6, 6))
    for i, sd in enumerate([ACCEL_STD_MPS2, ACCEL_STD_MPS2, YAW_ACCEL_STD_RADPS2]):
        q[np.ix_([i, i + 3], [i, i + 3])] = Q_continuous_white_noise(2, dt_s, sd ** 2)
    est.predict(dt_s)
    np.testing.assert_allclose(est.covariance, f @ p0 @ f.T + q, rtol=1e-12, atol=1e-18)
    # rate invariance: two half steps give the same covariance as one whole step
    split = make()
    split.reset(0.0, (0.0, 0.0, 0.0))
    split.predict(dt_s / 2)
    split.predict(dt_s)
    np.testing.assert_allclose(split.covariance, est.covariance, rtol=1e-12, atol=1e-18)


def test_make_estimator_picks_type():
    cfg = SimpleNamespace(type="kalman", position_std_m=POS_STD_M, heading_std_rad=HDG_STD_RAD,
                          accel_std_mps2=ACCEL_STD_MPS2, yaw_accel_std_radps2=YAW_ACCEL_STD_RADPS2,
                          velocity_meas_std_mps=VEL_MEAS_STD_MPS)
    kalman = make_estimator(cfg)
    assert isinstance(kalman, DecoupledKalmanEstimator)
    assert kalman.position_std_m == POS_STD_M
    cfg.type = "kalman_filterpy"
    assert type(make_estimator(cfg)) is KalmanEstimator
    cfg.type = "difference"
    assert isinstance(make_estimator(cfg), DifferenceEstimator)
    cfg.type = "particle"
    with pytest.raises(ValueError):
        make_estimator(cfg)
