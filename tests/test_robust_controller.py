"""The robust adaptive controller: its known thruster map, bounds, anti-windup, integral action,
weathervaning, the linearised closed loop, Cybership II's station-keeping capacity, and the
measured claims docs/experiments.md quotes for it (full-length runs, in parallel)."""
from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest

from autopilot.config import load_config
from autopilot.controllers import make_controller
from autopilot.controllers.robust import KnownThrusterMap
from autopilot.offline.experiments import capacity
from autopilot.offline.experiments.runner import run_closed_loop
from autopilot.offline.experiments.scenarios import EXPERIMENTS, REPO_CONFIGS
from autopilot.messages import NavState, Reference
from autopilot.model import VesselModel
from simulator.thrusters import ThrusterBank
from testing import batch

REALISTIC = REPO_CONFIGS / "realistic.toml"


def controller(overrides=(), config=None):
    cfg = load_config(config, overrides=["controller.type=robust", *overrides])
    return cfg, make_controller(cfg, 1.0 / cfg.loop.rate_hz)


def nav(eta=(0.0, 0.0, 0.0), nu=(0.0, 0.0, 0.0), bias=None):
    return NavState(0.0, np.array(eta, dtype=float), np.array(nu, dtype=float),
                    None if bias is None else np.array(bias, dtype=float))


# What kalman_input hands over at rest in still water; a NavState without it has no bias estimate.
ZERO_BIAS = (0.0, 0.0, 0.0)


def ref(eta_d, heading_free=False):
    return Reference(0.0, np.array(eta_d, dtype=float), np.zeros(3), heading_free=heading_free)


# --- the known thruster map (Corollary 1's g'^-1) ------------------------------------------

def realistic_thruster_map():
    cfg = load_config(REALISTIC)
    gain = np.array(cfg.robust.k_t_nominal) * cfg.vessel.rho_kgpm3 * np.array(cfg.thrusters.diameter_m) ** 4
    return cfg, KnownThrusterMap(gain, cfg.thrusters.diameter_m, cfg.robust.kt_zero_advance_ratio,
                                 cfg.robust.wake_fraction)


def test_known_map_inverts_the_open_water_curve_the_simulator_uses():
    # A plant whose propellers are exactly the controller's nominal ones (K_T = the paper's
    # 0.12 / 0.1, symmetric, J0 and w as assumed): the map's shaft speeds must give the thrust
    # asked for, through the simulator's own thrust model, in any inflow.
    cfg, known = realistic_thruster_map()
    plant = load_config(REALISTIC, overrides=[
        f"thrusters.k_t={list(cfg.robust.k_t_nominal)}", "plant.reverse_ratio=1.0",
        f"plant.kt_zero_advance_ratio={cfg.robust.kt_zero_advance_ratio}",
        f"plant.wake_fraction={cfg.robust.wake_fraction}", "plant.max_shaft_speed_rps=inf"])
    bank = ThrusterBank(plant.thrusters, plant.plant, plant.vessel.rho_kgpm3)
    rng = np.random.default_rng(7)
    for _ in range(200):
        nu_r = rng.normal(0.0, [0.3, 0.1, 0.1])
        thrust = rng.normal(0.0, 1.0, 4) * np.array([2.0, 2.0, 0.3, 0.3])
        unloading = known.unloading_rps(bank.configuration.T @ nu_r)
        n, _ = known.shaft_speed(thrust, unloading, np.ones(4), np.ones(4))
        bank.n_rps = list(n)
        np.testing.assert_allclose(bank.thrust_n(*nu_r), thrust, rtol=1e-9, atol=1e-12)


def test_known_map_has_no_thrust_in_its_dead_zone_and_constant_k_t_without_advance():
    _, known = realistic_thruster_map()
    # 0.48 m/s ahead: the main propellers' blades unload below u0 = 0.9 * 0.48 / 0.08 = 5.4 rps.
    unloading = known.unloading_rps(np.array([0.48, 0.48, 0.0, 0.0]))
    assert unloading[:2] == pytest.approx([5.4, 5.4])
    n, _ = known.shaft_speed(np.array([1e-9, -1e-9, 0.0, 0.0]), unloading, np.ones(4), np.ones(4))
    assert n[0] == pytest.approx(5.4, abs=1e-3)  # the smallest ahead thrust needs the dead zone's edge
    assert n[1] == pytest.approx(0.0, abs=1e-3)  # astern the inflow loads the blade: no dead zone
    constant = KnownThrusterMap(known.gain, [0.08, 0.08, 0.05, 0.05], math.inf, 0.1)
    n, _ = constant.shaft_speed(np.array([1.0, -1.0, 0.1, -0.1]), constant.unloading_rps(np.full(4, 0.5)),
                                np.full(4, 2.0), np.full(4, 0.5))
    np.testing.assert_allclose(np.abs(n), [2.0, 0.5, 2.0, 0.5] * np.sqrt(np.array([1.0, 1.0, 0.1, 0.1]) / known.gain))


def test_learning_feature_is_the_derivative_of_shaft_speed_by_the_learned_gain():
    _, known = realistic_thruster_map()
    thrust = np.array([1.2, -0.8, 0.2, -0.1])
    unloading = known.unloading_rps(np.array([0.3, -0.2, 0.05, -0.05]))
    a_f, a_r = np.array([1.1, 0.9, 1.3, 0.7]), np.array([1.5, 1.2, 0.8, 1.9])
    _, slope = known.shaft_speed(thrust, unloading, a_f, a_r)
    h = 1e-6
    plus, _ = known.shaft_speed(thrust, unloading, a_f + h, a_r + h)
    minus, _ = known.shaft_speed(thrust, unloading, a_f - h, a_r - h)
    np.testing.assert_allclose(slope, (plus - minus) / (2 * h), rtol=1e-6)
    assert np.all(np.sign(slope) == np.sign(thrust))


def test_limits_are_the_maps_thrust_at_the_shaft_speed_limit():
    _, known = realistic_thruster_map()
    unloading = known.unloading_rps(np.array([0.48, -0.2, 0.1, 0.0]))
    a_f, a_r = np.array([1.2, 1.0, 1.2, 1.0]), np.array([1.7, 1.0, 1.7, 1.0])
    lower, upper = known.limits(unloading, a_f, a_r, 30.0)
    n_up, _ = known.shaft_speed(upper, unloading, a_f, a_r)
    n_lo, _ = known.shaft_speed(lower, unloading, a_f, a_r)
    np.testing.assert_allclose(n_up, 30.0)
    np.testing.assert_allclose(n_lo, -30.0)


# --- bounds and anti-windup -----------------------------------------------------------------

def test_learned_gains_stay_in_their_box():
    cfg, c = controller(["robust.gamma=50"])
    rng = np.random.default_rng(3)
    for _ in range(2000):
        c.step(nav(nu=rng.normal(0, 1.0, 3), bias=ZERO_BIAS), ref(rng.normal(0, 20.0, 3)), 0.05)
    for gains in (c.gain_forward, c.gain_reverse):
        assert np.all(gains >= cfg.robust.gain_min) and np.all(gains <= cfg.robust.gain_max)
    assert np.any(c.gain_forward == cfg.robust.gain_max) or np.any(c.gain_forward == cfg.robust.gain_min)


@pytest.mark.parametrize("constrained", [True, False])
def test_commands_never_exceed_the_shaft_speed_limit_and_a_clipped_thruster_does_not_learn(constrained):
    _, c = controller([f"robust.constrained_allocation={str(constrained).lower()}", "plant.max_shaft_speed_rps=30",
                       "robust.gamma=1"])
    before = c.gain_forward.copy(), c.gain_reverse.copy()
    out = c.step(nav(bias=ZERO_BIAS), ref((0.0, 50.0, 0.0)), 0.05)  # 50 m to starboard: far beyond capacity
    assert np.all(np.abs(out.n_rps) <= 30.0)
    assert out.saturated.any()
    for gains, previous in zip((c.gain_forward, c.gain_reverse), before):
        np.testing.assert_array_equal(gains[out.saturated], previous[out.saturated])
    if constrained:
        assert c.demand_beyond_capacity


def test_unsaturated_allocation_is_the_pseudo_inverse():
    _, constrained = controller(["robust.constrained_allocation=true"])
    _, plain = controller(["robust.constrained_allocation=false"])
    a = constrained.step(nav(), ref((0.05, 0.02, 0.01)), 0.05)
    b = plain.step(nav(), ref((0.05, 0.02, 0.01)), 0.05)
    np.testing.assert_allclose(a.thrust_n, b.thrust_n, rtol=1e-12, atol=1e-15)
    assert not a.saturated.any()


def test_the_commanded_acceleration_is_m_inverse_tau_at_rest():
    cfg, c = controller()
    out = c.step(nav(eta=(0.0, 0.0, math.pi / 2)), ref((1.0, 0.0, math.pi / 2)), 0.05)
    a_body = np.linalg.solve(c.mass, out.tau_n)
    # At rest the body frame is only rotated: heading north-east 90 deg means body x points east.
    np.testing.assert_allclose(out.accel_cmd_ned, [-a_body[1], a_body[0], a_body[2]], atol=1e-12)


def test_no_gain_learns_from_a_demand_beyond_capacity():
    _, c = controller(["plant.max_shaft_speed_rps=30", "robust.gamma=1"])
    before = c.gain_forward.copy(), c.gain_reverse.copy()
    for _ in range(20):
        c.step(nav(bias=ZERO_BIAS), ref((0.0, 50.0, 0.0)), 0.05)
    assert c.demand_beyond_capacity
    np.testing.assert_array_equal(c.gain_forward, before[0])
    np.testing.assert_array_equal(c.gain_reverse, before[1])


def test_a_heading_error_beyond_the_recovery_limit_asks_to_stop_until_it_is_back():
    cfg, c = controller()
    _, off = controller(["robust.heading_recovery_rad=0"])
    limit = cfg.robust.heading_recovery_rad
    moving = dict(nu=(0.2, -0.1, 0.0), bias=ZERO_BIAS)
    ahead = ref((5.0, 0.0, 0.0))  # 5 m ahead: a speed demand ahead
    lost = nav(eta=(0.0, 0.0, 1.5 * limit), **moving)
    # Braking: the surge demand is against the motion, although the reference is ahead.
    assert off.step(lost, ahead, 0.01).tau_n[0] > 0.0 and not off.recovering_heading
    assert c.step(lost, ahead, 0.01).tau_n[0] < 0.0
    assert c.recovering_heading
    c.step(nav(eta=(0.0, 0.0, 0.75 * limit), **moving), ahead, 0.01)
    assert c.recovering_heading  # hysteresis: only under half the limit is it back
    c.step(nav(eta=(0.0, 0.0, 0.25 * limit), **moving), ahead, 0.01)
    assert not c.recovering_heading


def test_the_gains_learn_only_with_a_bias_estimate():
    # A small error within capacity: with the bias (integral action) the gains move; without it a
    # standing force would be learned as thrust error, so they stay.
    _, with_bias = controller(["robust.gamma=1"])
    _, without = controller(["robust.gamma=1"])
    for _ in range(20):
        with_bias.step(nav(bias=ZERO_BIAS), ref((0.3, 0.2, 0.05)), 0.05)
        without.step(nav(), ref((0.3, 0.2, 0.05)), 0.05)
    assert np.any(with_bias.gain_forward != 1.0) or np.any(with_bias.gain_reverse != 1.0)
    np.testing.assert_array_equal(without.gain_forward, np.ones(4))
    np.testing.assert_array_equal(without.gain_reverse, np.ones(4))


# --- reporting a demand beyond capacity --------------------------------------------------------

def test_the_daemon_says_when_the_demand_is_beyond_the_thrusters(caplog):
    from testing.closed_loop_daemon import run_ticks  # a real Daemon's control() in closed loop, virtual CAN

    from autopilot.vehicle import Arm

    episode_on = []

    def probe(d):
        episode_on.append(d.commander.capacity_since_s is not None)
        if len(episode_on) == 400:  # 4 s in: disarm; thrusters off, so no demand at all
            d.requests.put(Arm(False))

    # 2 rps: the circle's start is far beyond what the thrusters have.
    _, daemon = run_ticks(7.0, ["plant.max_shaft_speed_rps=2"], on_tick=probe)
    assert daemon.commander.beyond_capacity_ticks > 0 and daemon.commander.capacity_episodes >= 1
    assert any(episode_on[:400])
    # The episode ends once the demand has been gone for CAPACITY_CLEAR_S (1 s), disarmed or not.
    assert not any(episode_on[-100:]) and not daemon.armed
    assert "Thrust: demand beyond thruster capacity" in caplog.text
    # Said once per episode, not once per tick.
    assert caplog.text.count("demand beyond thruster capacity") == daemon.commander.capacity_episodes
    # Without a shaft-speed limit the demand always fits.
    _, calm = run_ticks(2.0)
    assert calm.commander.beyond_capacity_ticks == 0 and calm.commander.capacity_episodes == 0


@pytest.mark.scenario
def test_experiments_report_the_share_of_ticks_beyond_capacity(claims):
    assert claims["ideal river/robust"]["beyond_capacity_fraction"] == 0.0  # no shaft-speed limit
    assert 0.0 < claims["thrust x0.7"]["beyond_capacity_fraction"] < 1.0


# --- integral action through the estimator's bias -------------------------------------------

@pytest.mark.parametrize("psi", [0.0, 1.57, -2.5])
def test_the_bias_force_is_subtracted_after_the_filter(psi):
    bias = np.array([0.004, -0.011, 0.03])  # local frame, m/s^2 and rad/s^2
    _, with_bias = controller()
    _, without = controller()
    state = dict(eta=(0.3, -0.2, psi), nu=(0.05, 0.01, 0.002))
    for _ in range(3):  # also after the filter has run
        a = with_bias.step(nav(**state, bias=bias), ref((0.0, 0.0, psi)), 0.05)
        b = without.step(nav(**state), ref((0.0, 0.0, psi)), 0.05)
    c, s = math.cos(psi), math.sin(psi)
    expected = -with_bias.mass @ np.array([c * bias[0] + s * bias[1], -s * bias[0] + c * bias[1], bias[2]])
    np.testing.assert_allclose(a.tau_n - b.tau_n, expected, rtol=1e-12, atol=1e-15)
    # and the estimator is told the acceleration that now includes the compensation
    np.testing.assert_allclose(a.accel_cmd_ned - b.accel_cmd_ned, -bias, atol=1e-12)


def test_without_the_switch_the_bias_is_ignored():
    _, on = controller()
    _, off = controller(["robust.bias_feedforward=false"])
    a = off.step(nav(bias=(0.01, 0.01, 0.01)), ref((1.0, 0.0, 0.0)), 0.05)
    b = on.step(nav(), ref((1.0, 0.0, 0.0)), 0.05)
    np.testing.assert_array_equal(a.tau_n, b.tau_n)


# --- weathervaning ----------------------------------------------------------------------------

@pytest.mark.parametrize("heading, expected", [
    (0.3, math.pi / 2),             # the bow is nearer the demanded force (east): bow east
    (-math.pi / 2 + 0.3, -math.pi / 2),  # the stern is nearer: stern east, the propellers push astern
])
def test_weathervaning_turns_the_nearer_end_towards_the_demanded_force_at_the_rate_limit(heading, expected):
    cfg, c = controller(["robust.weathervane_filter_s=0"])
    # The station lies 5 m east: the force the vessel must make points east. The vessel turns as
    # it is asked (its heading is the weathervane heading of the step before).
    psi = heading
    for _ in range(200):
        c.step(nav(eta=(0.0, 0.0, psi)), ref((0.0, 5.0, 0.0), heading_free=True), 0.05)
        psi = c.weathervane_psi
    turned = psi - heading
    assert 0.0 < abs(turned) <= 200 * 0.05 * cfg.robust.weathervane_rate_radps + 1e-9
    assert math.copysign(1.0, turned) == math.copysign(1.0, expected - heading)
    for _ in range(3000):
        c.step(nav(eta=(0.0, 0.0, psi)), ref((0.0, 5.0, 0.0), heading_free=True), 0.05)
        psi = c.weathervane_psi
    assert psi == pytest.approx(expected, abs=0.02)


def test_weathervaning_approaches_a_near_heading_proportionally_not_bang_bang():
    # 0.1 rad from the force direction the heading moves by 0.5 dt / T_f of the gap per step
    # (an integrator behind the force filter, damped), not at the rate limit.
    cfg, c = controller(["robust.weathervane_filter_s=20"])
    psi = math.pi / 2 - 0.1  # the demanded force points east (pi/2)
    for _ in range(2):  # the first step only starts the force filter, from the vessel's heading
        c.step(nav(eta=(0.0, 0.0, psi)), ref((0.0, 5.0, 0.0), heading_free=True), 0.05)
    turned = c.weathervane_psi - psi
    gap = math.atan2(c.weathervane_force[1], c.weathervane_force[0]) - psi  # to the filtered force
    assert 0.05 < gap < 0.2
    assert turned == pytest.approx(gap * 0.5 * 0.05 / 20.0, rel=1e-9)
    assert turned < 0.5 * cfg.robust.weathervane_rate_radps * 0.05


def test_bow_only_weathervaning_turns_the_bow_the_long_way():
    _, c = controller(["robust.weathervane_filter_s=0", "robust.weathervane_either_end=false"])
    psi = -math.pi / 2 + 0.3
    for _ in range(6000):
        c.step(nav(eta=(0.0, 0.0, psi)), ref((0.0, 5.0, 0.0), heading_free=True), 0.05)
        psi = c.weathervane_psi
    assert psi == pytest.approx(math.pi / 2, abs=0.02)


# --- the linearised closed loop ---------------------------------------------------------------
# The force law on a straight line at speed u0 with the nominal hull, thrust exact up to a gain
# kappa (what the learned map leaves) behind a first-order thrust lag tau_m; estimates exact.
# State: reference minus pose (local frame), nu, the filtered demand, the thrust.

def _closed_loop_rhs(x, u0, p, kappa, tau_m, model, M, M_inv):
    xi, nu, tf, th = x[:3], x[3:6], x[6:9], x[9:12]
    psi = -xi[2]
    c, s = math.cos(psi), math.sin(psi)
    v_ff = np.array([c * u0, -s * u0, 0.0])
    e_body = np.array([c * xi[0] + s * xi[1], -s * xi[0] + c * xi[1], xi[2]])
    e_s = v_ff + e_body / np.array([p.lookahead_s, p.lookahead_s, p.heading_lookahead_s]) - nu
    a_ff = np.array([nu[2] * v_ff[1], -nu[2] * v_ff[0], 0.0])  # d/dt of R^T eta_d_dot
    raw = M @ (np.array([p.k_v, p.k_v, p.heading_k_v]) * e_s + a_ff) + model.hydro_force(nu)
    filters = np.array([p.force_filter_s, p.force_filter_s, p.moment_filter_s])
    eta_dot = np.array([c * nu[0] - s * nu[1], s * nu[0] + c * nu[1], nu[2]])
    return np.concatenate([np.array([u0, 0.0, 0.0]) - eta_dot, M_inv @ (th - model.hydro_force(nu)),
                           (raw - tf) / filters, (kappa * tf - th) / tau_m])


def closed_loop_max_real_part(p, u0, kappa, tau_m=0.1):
    model = VesselModel.from_config(load_config().vessel)
    M = model.mass_matrix()
    M_inv = np.linalg.inv(M)
    args = (u0, p, kappa, tau_m, model, M, M_inv)
    hull = model.hydro_force(np.array([u0, 0.0, 0.0]))
    def jacobian(x):
        return np.column_stack([(_closed_loop_rhs(x + d, *args) - _closed_loop_rhs(x - d, *args)) / 2e-7
                                for d in np.eye(12) * 1e-7])

    # Equilibrium: with kappa != 1 a steady along-track error carries the thrust error (the
    # estimator's bias removes it in the real loop); Newton from the kappa = 1 point.
    x = np.concatenate([np.zeros(3), [u0, 0.0, 0.0], hull, hull])
    for _ in range(50):
        step = np.linalg.solve(jacobian(x), -_closed_loop_rhs(x, *args))
        x += step
        if np.max(np.abs(step)) < 1e-13:
            break
    assert np.max(np.abs(_closed_loop_rhs(x, *args))) < 1e-10
    return float(np.max(np.linalg.eigvals(jacobian(x)).real))


@pytest.mark.parametrize("u0", [0.0, 0.2, 0.48])
@pytest.mark.parametrize("kappa", [0.5, 1.0, 1.5])
def test_the_linearised_closed_loop_is_stable_from_rest_to_the_rivers_top_speed(u0, kappa):
    p = load_config().robust
    assert closed_loop_max_real_part(p, u0, kappa) < -0.05


def test_one_slow_filter_on_the_yaw_moment_is_not_stable_at_speed():
    # Why the yaw moment has its own short filter: the hull is directionally unstable at speed
    # (Munk moment), and a 1.6 s lag in the heading loop leaves it without margin.
    p = dataclasses.replace(load_config().robust, force_filter_s=1.6, moment_filter_s=1.6, lookahead_s=3.0)
    assert closed_loop_max_real_part(p, 0.48, 1.0) > 0.05
    assert closed_loop_max_real_part(p, 0.0, 1.0) < -0.05


# --- Cybership II's capacity in the dp current (docs) ---------------------------------------

def test_station_keeping_at_1_57_rad_is_within_capacity_only_through_the_null_space():
    cfg = load_config(REALISTIC)
    c = capacity.capacity(cfg, [0.1, 0.1], 1.57)
    # The flow of 0.1 m/s on the bow quarter and 0.1 m/s on the beam: 0.45 N of sway and 0.12 N m
    # that turns the bow away.
    np.testing.assert_allclose(c.tau_n, [-0.091, 0.453, -0.123], atol=0.001)
    # Each tunnel thruster has 0.379 N ahead (K_T(J) at 0.1 m/s inflow) and 0.202 N astern.
    np.testing.assert_allclose(c.upper_n[2:], 0.379, atol=0.001)
    np.testing.assert_allclose(c.lower_n[2:], -0.2016, atol=0.001)
    # T+ asks 0.88 N of the stern thruster: 2.3 times what it has.
    assert c.pinv_thrust_n[2] == pytest.approx(0.875, abs=0.002)
    assert c.margin_pinv == pytest.approx(0.43, abs=0.01)
    # Through the null space the demand fits with 13% to spare (the main propellers make the
    # yaw moment); in current speed that is 6.6%.
    assert c.margin_null_space == pytest.approx(1.13, abs=0.01)
    assert capacity.largest_current_scale(cfg, [0.1, 0.1], 1.57) == pytest.approx(1.066, abs=0.005)


@pytest.mark.parametrize("psi, feasible", [(0.785, True), (-2.356, True), (1.31, True), (2.09, False),
                                           (-0.785, False), (0.0, False)])
def test_only_headings_near_the_current_are_within_capacity(psi, feasible):
    c = capacity.capacity(load_config(REALISTIC), [0.1, 0.1], psi)
    assert (c.margin_null_space >= 1.0) == feasible
    assert c.margin_pinv <= c.margin_null_space * (1 + 1e-6)


# --- the docs' figures, re-measured -------------------------------------------------------------

# The paper's ideal river voyage is cut at 2000 s (of 6400): past the stretch at its top speed,
# 0.48 m/s, from about 1200 s, where a version that learned without integral action diverged.
IDEAL_RIVER_S = 2000.0

RUNS = {
    # The rivers (6400 s, about a minute; 2000 s, half a minute) first, beside all the others.
    "river": ("river", REALISTIC, ["controller.type=robust"]),
    "ideal river/robust": ("river", None, ["controller.type=robust"], IDEAL_RIVER_S),
    "ideal river/adaptive": ("river", None, ["controller.type=adaptive"], IDEAL_RIVER_S),
    "realistic": ("circle", REALISTIC, ["controller.type=robust"]),
    "thrust x0.7": ("circle", REALISTIC, ["controller.type=robust", "plant.thrust_scale=0.7"]),
    "thrust x1.5": ("circle", REALISTIC, ["controller.type=robust", "plant.thrust_scale=1.5"]),
    "reverse 0.3": ("circle", REALISTIC, ["controller.type=robust", "plant.reverse_ratio=0.3"]),
    "dp": ("dp", REALISTIC, ["controller.type=robust"]),
    "dp-weathervane": ("dp-weathervane", REALISTIC, ["controller.type=robust"]),
    # A heavy hull on weak thrusters (200 s, as in the robustness grid), with and without the
    # heading recovery.
    "heavy hull": ("circle", REALISTIC, ["controller.type=robust", "plant.thrust_scale=0.5",
                                         "plant.mass_scale=1.5"], 200.0),
    "heavy hull, no recovery": ("circle", REALISTIC, ["controller.type=robust", "plant.thrust_scale=0.5",
                                                      "plant.mass_scale=1.5", "robust.heading_recovery_rad=0"], 200.0),
    # No shaft-speed limit: a bang-bang weathervane once limit-cycled here and drove the learning.
    "ideal dp-weathervane": ("dp-weathervane", None, ["controller.type=robust"]),
}


def _run(job):
    name, config, overrides, *duration_s = job
    experiment = EXPERIMENTS[name]
    cfg = load_config(config, overrides=overrides, presets=experiment.presets)
    setup = experiment.build(duration_s[0] if duration_s else None, None)
    return run_closed_loop(cfg, setup.guidance, setup.eta0, setup.duration_s).summary


@pytest.fixture(scope="module")
def claims():
    return batch.results(__name__, RUNS, _run)


@pytest.mark.scenario
def test_a_heavy_hull_on_weak_thrusters_brakes_to_recover_its_heading(claims):
    # Without the recovery every thruster goes to the heading, the hull's yaw moment at speed
    # still turns it away, and the asymmetric ahead/astern thrust keeps it going: lost.
    assert claims["heavy hull, no recovery"]["path_error_mean_m"] > 1.0
    assert claims["heavy hull"]["path_error_mean_m"] < 0.2


@pytest.mark.scenario
def test_realistic_circle_meets_its_targets(claims):
    run = claims["realistic"]
    assert not run["diverged"]
    assert run["rse_steady_mean_m"] <= 0.05
    assert run["shaft_accel_mean_rps2"] <= 5.0


@pytest.mark.scenario
@pytest.mark.parametrize("name", ["thrust x0.7", "thrust x1.5", "reverse 0.3"])
def test_it_learns_a_wrong_thruster_map_online(claims, name):
    assert not claims[name]["diverged"]
    assert claims[name]["rse_steady_mean_m"] <= 0.10


@pytest.mark.scenario
def test_on_the_papers_ideal_river_it_is_no_worse_than_the_paper_faithful_controller(claims):
    # The paper's circle: tests/test_paper_claims.py, which runs the paper-faithful one there anyway.
    robust, adaptive = claims["ideal river/robust"], claims["ideal river/adaptive"]
    assert not robust["diverged"] and not adaptive["diverged"]
    assert robust["rse_steady_mean_m"] <= adaptive["rse_steady_mean_m"]


@pytest.mark.scenario
def test_realistic_station_keeping_with_the_heading_free_holds_within_5_cm(claims):
    run = claims["dp-weathervane"]
    assert not run["diverged"]
    assert run["rse_steady_mean_m"] <= 0.05


@pytest.mark.scenario
def test_ideal_station_keeping_with_the_heading_free_settles(claims):
    run = claims["ideal dp-weathervane"]
    assert not run["diverged"]
    assert run["rse_steady_mean_m"] <= 0.01 and run["shaft_accel_mean_rps2"] <= 1.0


@pytest.mark.scenario
def test_realistic_station_keeping_at_1_57_rad_holds_what_the_capacity_allows(claims):
    # The demand is within capacity (13% to spare, test above): the station can be held to the
    # sensors' noise; docs/experiments.md's figure is 0.010 m.
    run = claims["dp"]
    assert not run["diverged"]
    assert run["rse_steady_mean_m"] <= 0.03


@pytest.mark.scenario
def test_realistic_river_voyage_completes_within_10_cm(claims):
    run = claims["river"]
    assert not run["diverged"] and run["duration_s"] > 6000.0
    assert run["rse_steady_mean_m"] <= 0.10


def test_only_the_input_kalman_filter_hands_the_controller_a_bias():
    from autopilot.estimation.registry import ESTIMATORS
    from autopilot.estimation.registry import make_estimator

    # The defaults (robust, estimator "auto") and the realistic preset get the bias; the paper's
    # controller keeps its constant-velocity filter.
    for config, controller_type, has_bias in ((None, "robust", True), (REALISTIC, "robust", True),
                                              (None, "adaptive", False)):
        cfg = load_config(config, overrides=[f"controller.type={controller_type}"])
        est = make_estimator(cfg.estimator, auto=ESTIMATORS[controller_type])
        est.reset(0.0, (0.0, 0.0, 0.0))
        est.predict(0.05)
        assert (est.state(0.05).accel_bias_ned is not None) == has_bias
