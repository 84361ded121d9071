"""InputKalmanEstimator tests: a known input beats the constant-velocity filter, an unknown
constant acceleration is learned as bias, exact discretisation, NaN handling, heading wrap, and
the factory."""
from __future__ import annotations

import math
from types import SimpleNamespace

import numpy as np
import pytest
from filterpy.common import Q_continuous_white_noise

from autopilot.estimation.filterpy_reference import InputKalmanEstimator, KalmanEstimator
from autopilot.estimation.registry import make_estimator
from autopilot.model import wrap_angle

# Sensors as in tests/test_estimator.py (realistic: 0.02 m fixes at 10 Hz, 0.5 deg compass at
# 100 Hz); the loop runs predict/state/set_input at 20 Hz.
POS_STD_M = 0.02
HDG_STD_RAD = math.radians(0.5)
VEL_MEAS_STD_MPS = 0.05
YAW_ACCEL_STD_RADPS2 = 0.005
# The plain CV filter's tuning from tests/test_estimator.py (its white acceleration has to cover
# the 0.004 m/s^2 centripetal acceleration of the circle).
CV_ACCEL_STD_MPS2 = 0.01
# With the acceleration given as input, the white acceleration only has to cover what the
# input misses, and the bias wanders slowly; both therefore sit well below the CV level.
IN_ACCEL_STD_MPS2 = 0.001
BIAS_STD = 0.0005  # m/s^2 and rad/s^2 per sqrt(s)

TICK_S = 0.01  # simulation and compass rate
FIX_EVERY = 10  # position fixes at 10 Hz
LOOP_EVERY = 5  # predict / state / set_input at 20 Hz


def make_input_kalman() -> InputKalmanEstimator:
    return InputKalmanEstimator(POS_STD_M, HDG_STD_RAD, IN_ACCEL_STD_MPS2, YAW_ACCEL_STD_RADPS2,
                                VEL_MEAS_STD_MPS, bias_std_mps2_per_sqrt_s=BIAS_STD,
                                yaw_bias_std=BIAS_STD)


def rms(values) -> float:
    return float(np.sqrt(np.mean(np.square(values))))


def body_velocity_error(nav, psi_rad: float, v_ned) -> float:
    c, s = math.cos(psi_rad), math.sin(psi_rad)
    u_true, v_true = c * v_ned[0] + s * v_ned[1], -s * v_ned[0] + c * v_ned[1]
    return math.hypot(nav.nu[0] - u_true, nav.nu[1] - v_true)


@pytest.mark.parametrize("cv_accel_std_mps2", [CV_ACCEL_STD_MPS2, 0.005])
def test_known_input_beats_constant_velocity_filter_on_circle(cv_accel_std_mps2):
    # A point mass driven exactly by the held input: every loop tick the input is the
    # centripetal acceleration for a 10 m circle at 0.2 m/s (to starboard), and the truth
    # integrates that zero-order-held input exactly, so the input is the true acceleration.
    # 0.005 m/s^2 is about the best CV tuning here (a scan over 0.001..0.02 on 10 seeds gave
    # RMS 0.0078 m/s at 0.005-0.007, 0.0088 at 0.01), so the comparison is not against a
    # mistuned baseline.
    radius_m, speed_mps = 10.0, 0.2
    yaw_rate_radps = speed_mps / radius_m
    rng = np.random.default_rng(20240611)
    inp = make_input_kalman()
    cv = KalmanEstimator(POS_STD_M, HDG_STD_RAD, cv_accel_std_mps2, YAW_ACCEL_STD_RADPS2,
                         VEL_MEAS_STD_MPS)
    inp.reset(0.0, (0.0, 0.0, 0.0))
    cv.reset(0.0, (0.0, 0.0, 0.0))
    p, v, a = np.zeros(2), np.array([speed_mps, 0.0]), np.zeros(2)
    inp_err, cv_err, biases = [], [], []
    for k in range(1, 6001):  # 60 s
        t_s = k * TICK_S
        p = p + v * TICK_S + 0.5 * a * TICK_S ** 2
        v = v + a * TICK_S
        psi_rad = yaw_rate_radps * t_s  # = the course of v to well below the compass noise
        if k % FIX_EVERY == 0:
            zx, zy = p + rng.normal(0.0, POS_STD_M, 2)
            inp.update_position(t_s, zx, zy)
            cv.update_position(t_s, zx, zy)
        z_psi = wrap_angle(psi_rad + rng.normal(0.0, HDG_STD_RAD))
        inp.update_heading(t_s, z_psi)
        cv.update_heading(t_s, z_psi)
        if k % LOOP_EVERY:
            continue
        inp.predict(t_s)
        cv.predict(t_s)
        nav_inp, nav_cv = inp.state(t_s), cv.state(t_s)
        a = yaw_rate_radps * np.array([-v[1], v[0]])  # v turned 90 deg to starboard, times r
        inp.set_input((a[0], a[1], 0.0))
        if t_s > 20.0:  # convergence allowance (both start at rest)
            inp_err.append(body_velocity_error(nav_inp, psi_rad, v))
            cv_err.append(body_velocity_error(nav_cv, psi_rad, v))
            biases.append(inp.bias())

    assert inp.rejected_samples == 0 and cv.rejected_samples == 0
    inp_rms, cv_rms = rms(inp_err), rms(cv_err)
    # Measured (seed above): input 0.0033 m/s vs CV 0.0091 (accel 0.01) / 0.0080 (0.005);
    # over seeds 0-19 the ratio stayed within 0.33-0.47.
    assert inp_rms < 0.6 * cv_rms, (f"velocity RMS: input filter {inp_rms:.4f} m/s, "
                                    f"CV filter (accel_std {cv_accel_std_mps2}) {cv_rms:.4f} m/s")
    assert max(inp_err) < max(cv_err)
    # the input is exact, so the bias has nothing to explain
    assert np.all(np.abs(np.array(biases)[:, :2]) < 0.002)


def test_constant_unknown_acceleration_is_learned_as_bias():
    accel_mps2 = 0.005  # north, e.g. a stream force; the controller says nothing about it
    psi_rad = 0.3  # heading off north: the bias lives in the local frame, not the body frame
    rng = np.random.default_rng(42)
    est = make_input_kalman()
    est.reset(0.0, (0.0, 0.0, psi_rad))
    pos_err = []
    for k in range(1, 12001):  # 120 s: 36 m travelled, 0.6 m/s reached
        t_s = k * TICK_S
        x_m = 0.5 * accel_mps2 * t_s ** 2
        if k % FIX_EVERY == 0:
            est.update_position(t_s, x_m + rng.normal(0.0, POS_STD_M), rng.normal(0.0, POS_STD_M))
        est.update_heading(t_s, psi_rad + rng.normal(0.0, HDG_STD_RAD))
        if k % LOOP_EVERY == 0:
            est.predict(t_s)
            nav = est.state(t_s)
            est.set_input((0.0, 0.0, 0.0))
            pos_err.append((t_s, math.hypot(nav.eta[0] - x_m, nav.eta[1])))

    bias = est.bias()
    assert bias.shape == (3,)
    # measured b_x = 0.00446 here (11 % low); seeds 0-19 stayed within 12 %
    assert abs(bias[0] - accel_mps2) < 0.3 * accel_mps2, f"bias {bias}"
    assert abs(bias[1]) < 0.3 * accel_mps2 and abs(bias[2]) < 0.002, f"bias {bias}"
    # position stays bounded while the speed grows to 0.6 m/s (measured here: max 0.034 m,
    # 0.018 m after 20 s; seeds 0-19: 0.084 m and 0.022 m)
    assert max(e for _, e in pos_err) < 0.15
    assert max(e for t, e in pos_err if t > 20.0) < 2.5 * POS_STD_M
    nav = est.state(120.0)
    v_ned = accel_mps2 * 120.0
    assert body_velocity_error(nav, psi_rad, (v_ned, 0.0)) < 0.01
    # the state it hands the controller carries the same bias (integral action for it)
    np.testing.assert_array_equal(nav.accel_bias_ned, bias)


def test_predict_is_the_exact_discretisation_and_rate_invariant():
    est = make_input_kalman()
    est.reset(0.0, (1.0, 2.0, 0.5))
    p0 = est.covariance
    est.predict(0.0)
    est.predict(-1.0)
    np.testing.assert_array_equal(est.covariance, p0)
    a_cmd = np.array([0.03, -0.02, 0.01])
    est.set_input(a_cmd)
    dt_s = 0.05
    f, b, q = np.eye(9), np.zeros((9, 3)), np.zeros((9, 9))
    for i, (sd_a, sd_b) in enumerate([(IN_ACCEL_STD_MPS2, BIAS_STD), (IN_ACCEL_STD_MPS2, BIAS_STD),
                                      (YAW_ACCEL_STD_RADPS2, BIAS_STD)]):
        axis = [i, i + 3, i + 6]
        f[np.ix_(axis, axis)] = [[1.0, dt_s, dt_s ** 2 / 2], [0.0, 1.0, dt_s], [0.0, 0.0, 1.0]]
        b[i, i], b[i + 3, i] = dt_s ** 2 / 2, dt_s
        q[np.ix_(axis, axis)] = Q_continuous_white_noise(3, dt_s, sd_b ** 2)
        q[np.ix_(axis[:2], axis[:2])] += Q_continuous_white_noise(2, dt_s, sd_a ** 2)
    x0 = np.array([1.0, 2.0, 0.5, 0, 0, 0, 0, 0, 0])
    predicted = est.state(dt_s)  # extrapolation uses the same model, without mutating
    est.predict(dt_s)
    np.testing.assert_allclose(est._kf.x[:, 0], f @ x0 + b @ a_cmd, rtol=1e-12, atol=1e-15)
    np.testing.assert_allclose(est.covariance, f @ p0 @ f.T + q, rtol=1e-12, atol=1e-20)
    after = est.state(dt_s)
    np.testing.assert_allclose(predicted.eta, after.eta, rtol=1e-12, atol=1e-15)
    np.testing.assert_allclose(predicted.nu, after.nu, rtol=1e-12, atol=1e-15)
    # rate invariance under a held input: two half steps equal one whole step
    split = make_input_kalman()
    split.reset(0.0, (1.0, 2.0, 0.5))
    split.set_input(a_cmd)
    split.predict(dt_s / 2)
    split.predict(dt_s)
    np.testing.assert_allclose(split._kf.x, est._kf.x, rtol=1e-12, atol=1e-15)
    np.testing.assert_allclose(split.covariance, est.covariance, rtol=1e-12, atol=1e-20)


def test_nonfinite_samples_rejected_and_counted():
    est, twin = make_input_kalman(), make_input_kalman()
    for e in (est, twin):
        e.reset(0.0, (1.0, 2.0, 0.5))
    for k in range(1, 21):  # some history so the quotients are live
        t_s = 0.1 * k
        for e in (est, twin):
            e.predict(t_s)
            e.update_position(t_s, 1.0 + 0.02 * k, 2.0)
            e.update_heading(t_s, 0.5)
            e.set_input((0.01, -0.005, 0.002))
    before = est.state(2.0)
    est.update_position(2.0, math.nan, 2.0)
    est.update_position(2.0, 1.4, math.inf)
    est.update_position(math.nan, 1.4, 2.0)
    est.update_heading(2.0, math.nan)
    est.update_heading(2.0, -math.inf)
    est.predict(math.inf)
    est.set_input((math.nan, 0.0, 0.0))
    est.set_input(np.array([0.0, 0.0, -math.inf]))
    assert est.rejected_samples == 8
    assert twin.rejected_samples == 0
    after = est.state(2.0)
    assert np.all(np.isfinite(after.eta)) and np.all(np.isfinite(after.nu))
    assert np.all(np.isfinite(est.bias()))
    np.testing.assert_array_equal(after.eta, before.eta)
    np.testing.assert_array_equal(after.nu, before.nu)
    # the previous input stays in force: the twin never saw the bad samples
    for e in (est, twin):
        e.predict(2.1)
        e.update_position(2.1, 1.42, 2.0)
        e.update_heading(2.1, 0.5)
    np.testing.assert_array_equal(est._kf.x, twin._kf.x)
    np.testing.assert_array_equal(est.covariance, twin.covariance)
    assert np.all(np.isfinite(est.state(2.1).nu))
    with pytest.raises(ValueError):
        est.set_input((0.0, 0.0))


@pytest.mark.parametrize("yaw_rate_radps, yaw_accel_radps2",
                         [(0.2, 0.0), (-0.2, 0.0), (0.0, 0.08), (0.0, -0.08)])
def test_heading_wrap_has_no_jump(yaw_rate_radps, yaw_accel_radps2):
    # Either a steady turn (input zero) or a turn driven by a known yaw-acceleration input from
    # rest; both cross +-pi (after 2.5 s, resp. 3.5 s).
    turn_sign = math.copysign(1.0, yaw_rate_radps + yaw_accel_radps2)
    rng = np.random.default_rng(7)
    est = make_input_kalman()
    psi0_rad = turn_sign * (math.pi - 0.5)
    est.reset(0.0, (1.0, 2.0, psi0_rad))
    est.set_input((0.0, 0.0, yaw_accel_radps2))

    def true_psi(t_s):
        return psi0_rad + yaw_rate_radps * t_s + 0.5 * yaw_accel_radps2 * t_s ** 2

    prev_psi_rad = psi0_rad
    for k in range(1, 501):
        t_s = k * TICK_S
        est.predict(t_s)
        if k % FIX_EVERY == 0:
            est.update_position(t_s, 1.0, 2.0)
        est.update_heading(t_s, wrap_angle(true_psi(t_s) + rng.normal(0.0, HDG_STD_RAD)))
        psi_rad = est.state(t_s).eta[2]
        assert -math.pi < psi_rad <= math.pi
        # true step is at most 0.004 rad; a wrap bug shows up as a ~2*pi or ~pi step
        assert abs(wrap_angle(psi_rad - prev_psi_rad)) < 0.05
        assert abs(wrap_angle(psi_rad - true_psi(t_s))) < math.radians(3.0)
        prev_psi_rad = psi_rad
    true_rate_radps = yaw_rate_radps + yaw_accel_radps2 * 5.0
    assert abs(est.state(5.0).nu[2] - true_rate_radps) < 0.02
    assert abs(est._kf.x[2, 0] - true_psi(5.0)) < 0.05  # unwrapped inside


def test_make_estimator_picks_input_kalman():
    """Type "kalman_input" is the per-axis scalar filter, "kalman_input_filterpy" its filterpy reference."""
    from autopilot.estimation.decoupled_input import DecoupledInputKalmanEstimator

    sensors = dict(position_std_m=POS_STD_M, heading_std_rad=HDG_STD_RAD, accel_std_mps2=IN_ACCEL_STD_MPS2,
                   yaw_accel_std_radps2=YAW_ACCEL_STD_RADPS2, velocity_meas_std_mps=VEL_MEAS_STD_MPS)
    for kind, expected in (("kalman_input", DecoupledInputKalmanEstimator),
                           ("kalman_input_filterpy", InputKalmanEstimator)):
        est = make_estimator(SimpleNamespace(type=kind, **sensors))  # bias keys absent: defaults
        assert type(est) is expected
        assert est.position_std_m == POS_STD_M
        assert est.bias_std_mps2_per_sqrt_s == 0.01 and est.yaw_bias_std == 0.01
        est = make_estimator(SimpleNamespace(type=f" {kind.title()} ", bias_std_mps2=0.002,
                                             yaw_bias_std_radps2=0.003, **sensors))
        assert type(est) is expected
        assert est.bias_std_mps2_per_sqrt_s == 0.002 and est.yaw_bias_std == 0.003
    cfg = SimpleNamespace(type="kalman_filterpy", **sensors)
    assert type(make_estimator(cfg)) is KalmanEstimator


def test_auto_estimator_is_the_controllers_own():
    """`estimator.type = "auto"` (the default): the robust controller gets the bias filter its
    integral action needs; the paper's controller and the PID keep the constant-velocity one."""
    from autopilot.config import load_config
    from autopilot.controllers import CONTROLLERS
    from autopilot.estimation.registry import ESTIMATORS, estimator_for
    from autopilot.estimation.decoupled_input import DecoupledInputKalmanEstimator
    from autopilot.estimation.decoupled import DecoupledKalmanEstimator

    assert load_config().estimator.type == "auto" and set(ESTIMATORS) == set(CONTROLLERS)
    for controller, expected in (("robust", DecoupledInputKalmanEstimator),
                                 ("adaptive", DecoupledKalmanEstimator), ("pid", DecoupledKalmanEstimator)):
        cfg = load_config(overrides=[f"controller.type={controller}"])
        assert type(make_estimator(cfg.estimator, auto=ESTIMATORS[controller])) is expected
    assert estimator_for(load_config(overrides=["controller.type=robust"])) == "kalman_input"
    # An explicit choice wins over the controller's.
    cfg = load_config(overrides=["controller.type=robust", "estimator.type=kalman"])
    assert estimator_for(cfg) == "kalman"
    assert isinstance(make_estimator(cfg.estimator, auto=ESTIMATORS["robust"]), DecoupledKalmanEstimator)
