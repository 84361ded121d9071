"""The adaptive NN controller (Algorithm 3, eqs. 62-67, 70), the PID baseline (73-74), the registry."""
from __future__ import annotations

import math

import numpy as np
import pytest

from autopilot.config import load_config
from autopilot.controllers import CONTROLLERS, make_controller
from autopilot.controllers.adaptive_nn import UPDATE_SIGNS, AdaptiveNNController, activation
from autopilot.controllers.pid import PIDController
from autopilot.controllers.robust import RobustAdaptiveController
from autopilot.messages import NavState, Reference
from autopilot.model import VesselModel, rotation, wrap_angle

DT = 0.01


def nav(eta, nu=(0.0, 0.0, 0.0), t=0.0) -> NavState:
    return NavState(t, np.array(eta, dtype=float), np.array(nu, dtype=float))


def ref(eta_d, t=0.0) -> Reference:
    return Reference(t, np.array(eta_d, dtype=float), np.zeros(3))


def ahead(eta, body_offset) -> list[float]:
    """eta_d = eta + R(psi) body_offset: a reference placed in the body frame."""
    d = rotation(eta[2]) @ np.array(body_offset, dtype=float)
    return [eta[0] + d[0], eta[1] + d[1], eta[2] + d[2]]


def adaptive(overrides=(), dt=DT) -> AdaptiveNNController:
    ctrl = make_controller(load_config(overrides=["controller.type=adaptive", *overrides]), dt)
    assert isinstance(ctrl, AdaptiveNNController)
    return ctrl


# ---------------------------------------------------------------------------------------------
# Activation, eq. (70)

def eq70_stable(x: np.ndarray) -> np.ndarray:
    """0.05 (1 - e^-x) / (1 + e^-x), evaluated without overflow via its odd symmetry."""
    a = np.exp(-np.abs(x))
    return np.sign(x) * 0.05 * (1.0 - a) / (1.0 + a)


def test_activation_equals_eq_70():
    x = np.concatenate([np.linspace(-40, 40, 2001), [-1e308, -1e5, -745.0, -710.0, 0.0, 1e-12,
                                                      709.0, 1e5, 1e308, np.inf, -np.inf]])
    with np.errstate(all="raise"):
        y = activation(x, 0.05)
    np.testing.assert_allclose(y, eq70_stable(x), rtol=1e-12, atol=1e-17)
    small = np.linspace(-30, 30, 601)
    np.testing.assert_allclose(activation(small, 0.05), 0.05 * (1 - np.exp(-small)) / (1 + np.exp(-small)),
                               rtol=1e-12, atol=1e-17)
    assert activation(np.array([1e308]), 0.05)[0] == 0.05
    assert activation(np.array([-1e308]), 0.05)[0] == -0.05


@pytest.mark.parametrize("gain", [0.05, 1.0, 3.0])
def test_activation_gain_is_the_amplitude(gain):
    x = np.linspace(-5, 5, 11)
    np.testing.assert_allclose(activation(x, gain), gain / 0.05 * activation(x, 0.05), rtol=1e-14)


def test_activation_is_odd_and_monotone():
    x = np.linspace(-50, 50, 1001)
    y = activation(x, 0.05)
    np.testing.assert_allclose(y, -activation(-x, 0.05), atol=0)
    assert np.all(np.diff(y) >= 0)
    assert np.all(np.abs(y) <= 0.05)


# ---------------------------------------------------------------------------------------------
# Adaptive NN controller

@pytest.mark.parametrize("neurons", [1, 7, 50, 300])
def test_weight_shape_and_command_shape(neurons):
    ctrl = adaptive([f"controller.neurons={neurons}"])
    assert ctrl.weights.shape == (neurons, 4)
    assert ctrl.input_gain.shape == (neurons, 1)
    out = ctrl.step(nav((0, 0, 0.3)), ref((0.5, 0.2, 0.4)), DT)
    assert out.n_rps.shape == (4,) and out.saturated.shape == (4,)
    assert out.tau_n.shape == (3,) and out.thrust_n.shape == (4,)


@pytest.mark.parametrize("m", [3, 5, 6])
def test_other_actuator_counts(m):
    cfg = load_config(overrides=["controller.neurons=20"])
    T = np.random.default_rng(m).normal(size=(3, m))
    ctrl = AdaptiveNNController(cfg.controller, VesselModel.from_config(cfg.vessel), T, math.inf, DT)
    assert ctrl.weights.shape == (20, m)
    out = ctrl.step(nav((0, 0, 0)), ref((1, 1, 0.1)), DT)
    out = ctrl.step(nav((0, 0, 0)), ref((1, 1, 0.1)), DT)
    assert out.n_rps.shape == (m,)
    np.testing.assert_allclose(T @ out.thrust_n, out.tau_n, atol=1e-9)


def test_input_gains_are_evenly_spread():
    ctrl = adaptive(["controller.neurons=4", "controller.input_scale_per_n=0.02"])
    np.testing.assert_allclose(ctrl.input_gain[:, 0], [0.005, 0.01, 0.015, 0.02])


@pytest.mark.parametrize("psi", [0.0, 1.57, -2.5])
def test_zero_weights_give_a_zero_first_command(psi):
    ctrl = adaptive()
    assert not ctrl.weights.any()
    out = ctrl.step(nav((3, -1, psi), (0.1, 0.02, -0.03)), ref((4, 0, psi + 0.3)), DT)
    np.testing.assert_array_equal(out.n_rps, np.zeros(4))
    assert not out.saturated.any()
    assert ctrl.weights.any()  # but it learned


def expected_step(ctrl, n, r, dt, weights):
    """Eqs. (62)-(67) recomputed from the controller's public attributes."""
    psi = float(n.eta[2])
    d = np.array([r.eta_d[0] - n.eta[0], r.eta_d[1] - n.eta[1], wrap_angle(r.eta_d[2] - psi)])
    v_d = rotation(psi).T @ d / ctrl.lookahead_s
    e_s = v_d - n.nu
    tau = ctrl.k * e_s + ctrl.model.hydro_force(n.nu)
    tau_d = ctrl.allocator.pinv @ tau
    psi_nn = ctrl.activation_gain * np.tanh(0.5 * ctrl.input_gain * tau_d)
    n_cmd = np.sum(weights * psi_nn, axis=0)
    drive = ctrl.allocator.pinv @ e_s
    w_new = weights + dt * ctrl.gamma * (ctrl.sign * psi_nn * drive - ctrl.mu * weights)
    return tau, tau_d, psi_nn, n_cmd, drive, w_new, e_s


CASES = [
    ((0.0, 0.0, 0.0), (0.0, 0.0, 0.0), (0.02, 0.01, 0.005)),
    ((5.0, -3.0, 1.57), (0.1, 0.0, 0.01), (0.03, -0.02, 0.01)),
    ((-2.0, 7.0, -2.9), (0.05, -0.02, -0.04), (0.01, 0.015, -0.02)),
    ((1.0, 1.0, 3.1), (0.0, 0.0, 0.0), (0.0, 0.0, 0.1)),  # heading error across +-pi
]


@pytest.mark.parametrize("update_sign", ["corrected", "printed"])
@pytest.mark.parametrize("eta, nu, offset", CASES)
def test_one_step_matches_the_update_formula(update_sign, eta, nu, offset):
    ctrl = adaptive(["controller.neurons=40", f"controller.update_sign={update_sign}",
                     "controller.mu=0.3", "controller.gamma=2.0"])
    assert ctrl.sign == UPDATE_SIGNS[update_sign]
    ctrl.weights[:] = np.random.default_rng(0).normal(scale=50.0, size=ctrl.weights.shape)
    w0 = ctrl.weights.copy()
    n, r = nav(eta, nu), ref(ahead(eta, offset))
    if eta[2] == 3.1:
        r = ref((eta[0], eta[1], -3.1))  # wrapped: the short way is +0.083 rad, not -6.2
    tau, tau_d, _, n_cmd, _, w_new, e_s = expected_step(ctrl, n, r, DT, w0)
    if eta[2] == 3.1:
        assert e_s[2] == pytest.approx((2 * math.pi - 6.2) / ctrl.lookahead_s)
    out = ctrl.step(n, r, DT)
    np.testing.assert_allclose(out.tau_n, tau, rtol=1e-12, atol=1e-12)
    np.testing.assert_allclose(out.thrust_n, tau_d, rtol=1e-12, atol=1e-12)
    np.testing.assert_allclose(out.n_rps, n_cmd, rtol=1e-12, atol=1e-12)
    np.testing.assert_allclose(ctrl.weights, w_new, rtol=1e-12, atol=1e-12)


@pytest.mark.parametrize("update_sign, s", [("corrected", 1.0), ("printed", -1.0)])
@pytest.mark.parametrize("eta, nu, offset", [c for c in CASES if c[1] == (0.0, 0.0, 0.0)][:1] +
                         [((5.0, -3.0, 1.57), (0.0, 0.0, 0.0), (0.03, -0.02, 0.01)),
                          ((0.0, 0.0, -2.0), (0.0, 0.0, 0.0), (-0.02, 0.03, -0.01))])
def test_sign_of_the_learning_step(update_sign, s, eta, nu, offset):
    """Corrected: n_i moves along (T+ e_s)_i; printed: against it (positive feedback)."""
    ctrl = adaptive([f"controller.update_sign={update_sign}"])
    n, r = nav(eta, nu), ref(ahead(eta, offset))
    _, _, psi_nn, _, drive, _, e_s = expected_step(ctrl, n, r, DT, ctrl.weights.copy())
    assert np.all(np.abs(drive) > 1e-6)  # every thruster has a non-zero share of the error
    ctrl.step(n, r, DT)
    # dW_ji = dt gamma s psi_ji (T+ e_s)_i: sign is s * sign(psi) * sign(drive)
    np.testing.assert_array_equal(np.sign(ctrl.weights), s * np.sign(psi_nn) * np.sign(drive))
    second = ctrl.step(n, r, DT)  # same inputs, same psi: n_i = dt gamma s drive_i sum_j psi_ji^2
    np.testing.assert_array_equal(np.sign(second.n_rps), s * np.sign(drive))
    np.testing.assert_allclose(second.n_rps, DT * ctrl.gamma * s * drive * np.sum(psi_nn**2, axis=0),
                               rtol=1e-12)


@pytest.mark.parametrize("mu, gamma", [(0.1, 1.0), (0.5, 2.0), (0.0, 1.0), (3.0, 10.0)])
def test_leakage_with_zero_speed_error(mu, gamma):
    ctrl = adaptive([f"controller.mu={mu}", f"controller.gamma={gamma}", "controller.neurons=30"])
    ctrl.weights[:] = np.random.default_rng(1).normal(size=ctrl.weights.shape)
    w0 = ctrl.weights.copy()
    eta = (2.0, -1.0, 0.7)
    nu = (0.1, -0.02, 0.03)
    # e_s = 0: the reference sits exactly where the desired-speed law (62) asks V_d = V
    eta_d = ahead(eta, np.array(nu) * ctrl.lookahead_s)
    for k in range(1, 4):
        ctrl.step(nav(eta, nu), ref(eta_d), DT)
        np.testing.assert_allclose(ctrl.weights, w0 * (1 - DT * gamma * mu) ** k, rtol=1e-9, atol=1e-13)


def test_saturation_at_the_plant_shaft_speed_limit():
    ctrl = adaptive(["plant.max_shaft_speed_rps=5"])
    assert ctrl.limit_rps == 5.0
    ctrl.weights[:] = 1e4
    out = ctrl.step(nav((0, 0, 0)), ref((1.0, 1.0, 0.5)), DT)
    raw = np.sum(1e4 * activation(ctrl.input_gain * out.thrust_n, ctrl.activation_gain), axis=0)
    assert np.all(np.abs(raw) > 5)
    np.testing.assert_array_equal(out.saturated, np.ones(4, dtype=bool))
    np.testing.assert_array_equal(out.n_rps, 5.0 * np.sign(raw))


def test_no_saturation_flag_below_the_limit():
    ctrl = adaptive(["plant.max_shaft_speed_rps=5"])
    r = ref((0.01, 0.0, 0.0))
    _, _, psi_nn, _, _, _, _ = expected_step(ctrl, nav((0, 0, 0)), r, DT, ctrl.weights)
    ctrl.weights[:] = 4.0 / np.abs(psi_nn.sum(axis=0)).max()  # largest command: 4 rps
    out = ctrl.step(nav((0, 0, 0)), r, DT)
    assert np.abs(out.n_rps).max() == pytest.approx(4.0)
    assert not out.saturated.any()


@pytest.mark.parametrize("dt", [0.01, 0.05])
def test_zero_lookahead_uses_the_loop_period(dt):
    ctrl = adaptive(["controller.lookahead_s=0"], dt=dt)
    assert ctrl.lookahead_s == dt
    out = ctrl.step(nav((0, 0, 0.5)), ref(ahead((0, 0, 0.5), (0.02, -0.01, 0.004))), dt)
    np.testing.assert_allclose(out.tau_n, ctrl.k * np.array([0.02, -0.01, 0.004]) / dt, rtol=1e-9)


def test_explicit_lookahead():
    ctrl = adaptive(["controller.lookahead_s=0.5"])
    assert ctrl.lookahead_s == 0.5
    out = ctrl.step(nav((1, 2, -1.0)), ref(ahead((1, 2, -1.0), (0.2, 0.1, -0.05))), DT)
    np.testing.assert_allclose(out.tau_n, ctrl.k * np.array([0.2, 0.1, -0.05]) / 0.5, rtol=1e-9)


def test_state_uncertainty_network():
    off = adaptive(["controller.neurons=25"])
    assert off.state_network is None
    ctrl = adaptive(["controller.neurons=25", "controller.state_uncertainty=true",
                     "controller.mu_f=0.2", "controller.gamma_f=3.0"])
    net = ctrl.state_network
    assert net is not None and net.weights.shape == (25, 3)
    assert not net.weights.any()
    eta, nu = (0.0, 0.0, 0.3), (0.2, -0.05, 0.04)
    n, r = nav(eta, nu), ref(ahead(eta, (0.03, 0.01, -0.01)))
    features = activation(net.input_gain @ np.array(nu) + net.bias, ctrl.activation_gain)
    e_s = rotation(0.3).T @ (r.eta_d - n.eta) / ctrl.lookahead_s - np.array(nu)
    first = ctrl.step(n, r, DT)
    np.testing.assert_allclose(net.weights, DT * 3.0 * np.outer(features, e_s), rtol=1e-12)
    w1 = net.weights.copy()
    second = ctrl.step(n, r, DT)
    np.testing.assert_allclose(net.weights, w1 + DT * 3.0 * (np.outer(features, e_s) - 0.2 * w1),
                               rtol=1e-12)
    # its output f_hat = W_f^T psi(V) now enters the demanded force (eq. 65)
    np.testing.assert_allclose(second.tau_n - first.tau_n, features @ w1, rtol=1e-9, atol=1e-15)
    ctrl.reset()
    assert not net.weights.any() and not ctrl.weights.any()


def test_printed_sign_also_flips_the_state_network():
    ctrl = adaptive(["controller.neurons=10", "controller.state_uncertainty=true",
                     "controller.update_sign=printed", "controller.gamma_f=1.0",
                     "controller.lookahead_s=0"])
    eta, nu = (0.0, 0.0, 0.0), (0.1, 0.0, 0.0)
    n, r = nav(eta, nu), ref((0.01, 0.0, 0.0))
    net = ctrl.state_network
    features = activation(net.input_gain @ np.array(nu) + net.bias, ctrl.activation_gain)
    e_s = np.array([0.01 / DT - 0.1, 0.0, 0.0])
    ctrl.step(n, r, DT)
    np.testing.assert_allclose(net.weights, -DT * 1.0 * np.outer(features, e_s), rtol=1e-12)


def test_reset_clears_weights():
    ctrl = adaptive()
    for _ in range(3):
        ctrl.step(nav((0, 0, 0)), ref((1, 0, 0)), DT)
    assert ctrl.weights.any()
    ctrl.reset()
    assert not ctrl.weights.any()


# ---------------------------------------------------------------------------------------------
# PID

def pid(overrides=()) -> PIDController:
    # the paper's gains, pinned so that tuning the defaults does not move these tests
    gains = ["pid.k_p=0.8", "pid.k_d=1.0", "pid.k_i=0.0", "pid.k_m=4.0"]
    ctrl = make_controller(load_config(overrides=["controller.type=pid", *gains, *overrides]), DT)
    assert isinstance(ctrl, PIDController)
    return ctrl


@pytest.mark.parametrize("psi", [0.0, 0.8, 1.57, 3.0, -1.2, -3.1])
@pytest.mark.parametrize("d", [(1.0, 0.0), (0.0, -2.0), (-0.5, 0.7)])
def test_pid_proportional_force_points_to_the_reference(psi, d):
    ctrl = pid()
    eta = (3.0, -4.0, psi)
    out = ctrl.step(nav(eta), ref((eta[0] + d[0], eta[1] + d[1], psi)), DT)
    body = out.tau_n
    assert body[2] == pytest.approx(0.0, abs=1e-12)
    # in the body frame: R(psi)^T k_p (eta_d - eta)
    np.testing.assert_allclose(body, rotation(psi).T @ (0.8 * np.array([*d, 0.0])), atol=1e-12)
    global_force = (rotation(psi) @ body)[:2]
    assert global_force @ np.array(d) > 0
    np.testing.assert_allclose(global_force, 0.8 * np.array(d), atol=1e-12)


def test_pid_heading_error_gives_yaw_moment_the_short_way():
    ctrl = pid()
    out = ctrl.step(nav((0, 0, 3.0)), ref((0, 0, -3.0)), DT)
    assert out.tau_n[2] == pytest.approx(0.8 * (2 * math.pi - 6.0))


def test_pid_derivative_and_acceleration_feedback():
    ctrl = pid()
    psi, nu1, nu2 = 0.6, np.array([0.1, 0.02, 0.01]), np.array([0.12, 0.01, 0.0])
    r = ref((0.0, 0.0, psi))
    out1 = ctrl.step(nav((0, 0, psi), nu1), r, DT)
    np.testing.assert_allclose(out1.tau_n, -1.0 * nu1, atol=1e-12)  # -K_d R^T R nu; nu_dot = 0 at start
    out2 = ctrl.step(nav((0, 0, psi), nu2), r, DT)
    np.testing.assert_allclose(out2.tau_n, -1.0 * nu2 - 4.0 * (nu2 - nu1) / DT, atol=1e-9)


@pytest.mark.parametrize("k_t_assumed", [None, (0.2, 0.2, 0.15, 0.15)])
def test_pid_uses_its_assumed_thrust_coefficients(k_t_assumed):
    overrides = [] if k_t_assumed is None else [f"pid.k_t_assumed={list(k_t_assumed)}"]
    ctrl = pid(overrides)
    k_t = np.array(k_t_assumed or (0.12, 0.12, 0.1, 0.1))
    gain = k_t * 1024.0 * np.array([0.08, 0.08, 0.05, 0.05]) ** 4
    np.testing.assert_allclose(ctrl.gain, gain, rtol=1e-12)
    out = ctrl.step(nav((0, 0, 0.4)), ref((1.0, 2.0, 1.0)), DT)
    np.testing.assert_allclose(out.n_rps, np.sign(out.thrust_n) * np.sqrt(np.abs(out.thrust_n) / gain),
                               rtol=1e-12)
    true_gain = np.array([0.08, 0.08, 0.07, 0.07]) * 1024.0 * np.array([0.08, 0.08, 0.05, 0.05]) ** 4
    assert not np.allclose(out.n_rps, np.sign(out.thrust_n) * np.sqrt(np.abs(out.thrust_n) / true_gain))
    T = np.array(load_config().thrusters.configuration)
    np.testing.assert_allclose(T @ out.thrust_n, out.tau_n, atol=1e-12)


def test_pid_saturates():
    ctrl = pid(["plant.max_shaft_speed_rps=3"])
    out = ctrl.step(nav((0, 0, 0)), ref((100.0, 0.0, 0.0)), DT)
    assert out.saturated[:2].all()
    np.testing.assert_allclose(np.abs(out.n_rps[:2]), 3.0)


def test_pid_reset():
    ctrl = pid(["pid.k_i=1.0"])
    ctrl.step(nav((0, 0, 0), (0.1, 0, 0)), ref((1.0, 0.0, 0.0)), DT)
    assert ctrl.integral.any() and ctrl.previous_nu is not None
    ctrl.reset()
    assert not ctrl.integral.any() and ctrl.previous_nu is None


# ---------------------------------------------------------------------------------------------
# Registry

@pytest.mark.parametrize("kind, cls", [("adaptive", AdaptiveNNController), ("pid", PIDController)])
def test_make_controller_picks_by_type(kind, cls):
    cfg = load_config(overrides=[f"controller.type={kind}", "plant.max_shaft_speed_rps=17"])
    ctrl = make_controller(cfg, 0.05)
    assert type(ctrl) is cls
    assert ctrl.limit_rps == 17.0
    if cls is AdaptiveNNController:
        assert ctrl.lookahead_s == 0.05


def test_registry_covers_the_config_choices():
    from autopilot.config import ControllerConfig
    from dataclasses import fields

    choices = next(f for f in fields(ControllerConfig) if f.name == "type").metadata["choices"]
    assert set(CONTROLLERS) == set(choices)
    assert load_config().controller.type == "robust"
    assert isinstance(make_controller(load_config(), DT), RobustAdaptiveController)
    assert isinstance(make_controller(load_config(overrides=["controller.type=adaptive"]), DT),
                      AdaptiveNNController)
