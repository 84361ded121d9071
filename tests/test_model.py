"""Vessel model (eqs. 4-12), the plant's free and forced motion, and the true thrusters.

Hand values come from Table 1 of the paper (Skjetne et al. 2004's Cybership II), written
out here as literals so that a changed default or a changed formula both show up.

Energy finding (checked in the energy section below): the linear damping matrix D_L of Table 1
is not symmetric (Y_r = -7.25 against N_v = 0.0313) and its symmetric part is indefinite,
eigenvalues about [-2.2501, 0.722, 5.0391]. So V^T D V < 0 for small sway/yaw of opposite sign
(r/v in (-3.672, -0.1274) for the linear part; with D_NL the negative region exists only for
|(v, r)| < about 0.3896), and the kinetic energy of a free-decaying hull can rise. It rises
exactly where V^T D V < 0, it can even exceed its starting value, and yet the hull always comes
to rest: the linearised sway-yaw dynamics are Hurwitz.
"""
from __future__ import annotations

import math

import numpy as np
import pytest
from scipy.optimize import brentq

from autopilot.config import load_config
from autopilot.model import (VesselModel, propeller_thrust_n, rotation, thrust_configuration,
                             wrap_angle)
from simulator.plant import Plant
from simulator.thrusters import ThrusterBank

# Table 1 (and N_rdot = -1.0, which Table 1 lacks), as literals.
M_KG, XG_M, IZ = 23.8, 0.046, 1.76
XUD, YVD, YRD, NVD, NRD = -2.0, -10.0, 0.0, 0.0, -1.0
XU, YV, YR, NV, NR = -0.722, -0.889, -7.25, 0.0313, -1.9
XUU, XUUU, YVV, YRV, YVR, YRR = -1.327, -5.866, -36.472, -0.805, -0.845, -3.45
NVV, NRV, NVR, NRR = 3.956, 0.13, 0.08, -0.75
RHO = 1024.0
GAIN_MAIN = 0.08 * RHO * 0.08**4  # K_T rho D^4 of the port/starboard propellers, N/rps^2
GAIN_SIDE = 0.07 * RHO * 0.05**4  # stern and bow thrusters


@pytest.fixture(scope="module")
def cfg():
    return load_config()


@pytest.fixture(scope="module")
def model(cfg):
    return VesselModel.from_config(cfg.vessel)


def hand_damping(V) -> np.ndarray:
    """Eqs. (9)-(10): D_s(V) = D_L + D_NL(V), from the Table 1 literals."""
    u, v, r = V
    d11 = XUU * abs(u) + XUUU * u * u
    d22 = YVV * abs(v) + YRV * abs(r)
    d23 = YVR * abs(v) + YRR * abs(r)
    d32 = NVV * abs(v) + NRV * abs(r)
    d33 = NVR * abs(v) + NRR * abs(r)
    d_l = np.array([[-XU, 0, 0], [0, -YV, -YR], [0, -NV, -NR]])
    d_nl = np.array([[-d11, 0, 0], [0, -d22, -d23], [0, -d32, -d33]])
    return d_l + d_nl


def hand_coriolis(V) -> np.ndarray:
    """Eqs. (7)-(8) with c13 = Y_vdot v + (N_vdot + Y_rdot) r / 2, c23 = -X_udot u."""
    u, v, r = V
    a = M_KG * (XG_M * r + v)
    c_rb = np.array([[0, 0, -a], [0, 0, M_KG * u], [a, -M_KG * u, 0]])
    c13, c23 = YVD * v + 0.5 * (NVD + YRD) * r, -XUD * u
    c_a = np.array([[0, 0, c13], [0, 0, c23], [-c13, -c23, 0]])
    return c_rb + c_a


def random_velocities(n: int, seed: int) -> np.ndarray:
    return np.random.default_rng(seed).uniform(-1.0, 1.0, (n, 3)) * np.array([1.5, 0.6, 1.0])


# ---------------------------------------------------------------------------------------------
# Matrices

def test_mass_matrix_from_table_1(model):
    expected = np.array([[25.8, 0.0, 0.0], [0.0, 33.8, 1.0948], [0.0, 1.0948, 2.76]])
    np.testing.assert_allclose(model.mass_matrix(), expected, rtol=0, atol=1e-12)
    np.testing.assert_allclose(model.rigid_body_mass(),
                               [[23.8, 0, 0], [0, 23.8, 1.0948], [0, 1.0948, 1.76]], atol=1e-12)
    np.testing.assert_allclose(model.added_mass(), np.diag([2.0, 10.0, 1.0]), atol=1e-12)
    assert np.all(np.linalg.eigvalsh(model.mass_matrix()) > 0)


def test_mass_scale_scales_mass_terms_only(cfg):
    scaled = VesselModel.from_config(cfg.vessel, mass_scale=2.0, damping_scale=3.0)
    nominal = VesselModel.from_config(cfg.vessel)
    np.testing.assert_allclose(scaled.mass_matrix(), 2.0 * nominal.mass_matrix(), atol=1e-12)
    V = np.array([0.3, -0.2, 0.1])
    np.testing.assert_allclose(scaled.damping(V), 3.0 * nominal.damping(V), atol=1e-12)
    assert scaled.x_g_m == nominal.x_g_m


@pytest.mark.parametrize("V", [(0.0, 0.0, 0.0), (0.3, -0.2, 0.1), (-0.5, 0.4, -0.7),
                               (1.2, 0.05, 0.3), (0.0, -0.1, 0.0)])
def test_coriolis_matches_eqs_7_8_and_is_skew_symmetric(model, V):
    C = model.coriolis(np.array(V))
    np.testing.assert_allclose(C, hand_coriolis(V), atol=1e-12)
    np.testing.assert_allclose(C, -C.T, atol=1e-12)


def test_coriolis_is_skew_symmetric_for_random_velocities(model):
    for V in random_velocities(200, seed=11):
        C = model.coriolis(V)
        np.testing.assert_allclose(C + C.T, 0.0, atol=1e-12)
        assert abs(V @ C @ V) < 1e-12


def test_damping_at_a_hand_computed_velocity(model):
    # V = [0.3, -0.2, 0.1], by hand from eqs. (9)-(10):
    # D11 = 0.722 + 1.327*0.3 + 5.866*0.09              = 1.64804
    # D22 = 0.889 + 36.472*0.2 + 0.805*0.1              = 8.2639
    # D23 = 7.25 + 0.845*0.2 + 3.45*0.1                 = 7.764
    # D32 = -0.0313 - 3.956*0.2 - 0.13*0.1              = -0.8355
    # D33 = 1.9 - 0.08*0.2 + 0.75*0.1                   = 1.959
    expected = np.array([[1.64804, 0, 0], [0, 8.2639, 7.764], [0, -0.8355, 1.959]])
    np.testing.assert_allclose(model.damping(np.array([0.3, -0.2, 0.1])), expected, atol=1e-12)


@pytest.mark.parametrize("V", [(0.0, 0.0, 0.0), (0.3, -0.2, 0.1), (-0.5, 0.4, -0.7),
                               (1.2, 0.05, 0.3), (-0.01, -0.3, 0.9)])
def test_damping_matches_eqs_9_10(model, V):
    np.testing.assert_allclose(model.damping(np.array(V)), hand_damping(V), atol=1e-12)


def test_hydro_force_equals_matrix_form(model):
    for V in random_velocities(300, seed=5):
        expected = model.coriolis(V) @ V + model.damping(V) @ V
        np.testing.assert_allclose(model.hydro_force(V), expected, rtol=1e-12, atol=1e-12)
        fx, fy, fn = model.damping_force(*V)
        np.testing.assert_allclose([fx, fy, fn], model.damping(V) @ V, rtol=1e-12, atol=1e-12)


def test_kinetic_energy(model):
    V = np.array([0.3, -0.2, 0.1])
    assert model.kinetic_energy_j(V) == pytest.approx(0.5 * V @ model.mass_matrix() @ V, rel=1e-14)
    assert model.kinetic_energy_j(np.array([1.0, 0.0, 0.0])) == pytest.approx(12.9)


@pytest.mark.parametrize("psi", [0.0, 0.3, math.pi / 2, -2.0, math.pi, 7.5, -100.0])
def test_rotation_is_orthonormal(psi):
    R = rotation(psi)
    np.testing.assert_allclose(R.T @ R, np.eye(3), atol=1e-14)
    assert np.linalg.det(R) == pytest.approx(1.0)
    np.testing.assert_allclose(R @ rotation(-psi), np.eye(3), atol=1e-14)
    np.testing.assert_allclose(rotation(psi) @ rotation(0.4), rotation(psi + 0.4), atol=1e-12)
    # body surge maps to the heading direction (x north, y east, psi from north to east)
    np.testing.assert_allclose(R @ [1.0, 0.0, 0.0], [math.cos(psi), math.sin(psi), 0.0], atol=1e-14)


@pytest.mark.parametrize("angle, expected", [
    (0.0, 0.0), (1.0, 1.0), (-1.0, -1.0), (math.pi, math.pi), (-math.pi, math.pi),
    (2 * math.pi, 0.0), (-2 * math.pi, 0.0), (7.0, 7.0 - 2 * math.pi),
    (-7.0, -7.0 + 2 * math.pi), (3 * math.pi / 2, -math.pi / 2), (-3 * math.pi / 2, math.pi / 2),
    (100.0, 100.0 - 32 * math.pi), (1e-300, 1e-300),
])
def test_wrap_angle(angle, expected):
    assert wrap_angle(angle) == pytest.approx(expected, abs=1e-12)


def test_wrap_angle_range_and_congruence():
    for a in np.random.default_rng(3).uniform(-1000, 1000, 2000):
        w = wrap_angle(float(a))
        assert -math.pi < w <= math.pi
        assert math.cos(w) == pytest.approx(math.cos(a), abs=1e-9)
        assert math.sin(w) == pytest.approx(math.sin(a), abs=1e-9)


def test_thrust_configuration_shape():
    T = thrust_configuration([[1, 1, 0, 0], [0, 0, 1, 1], [-0.1, 0.1, 0.2, 0.5]])
    assert T.shape == (3, 4)
    with pytest.raises(ValueError, match="3 rows"):
        thrust_configuration([[1, 1], [0, 0]])


# ---------------------------------------------------------------------------------------------
# Energy. dE/dt = V^T M V_dot = -V^T C V - V^T D V = -V^T D V, since C is skew-symmetric.

def test_linear_damping_is_not_symmetric_and_its_symmetric_part_is_indefinite(model):
    d_l = model.damping(np.zeros(3))
    np.testing.assert_allclose(d_l, [[0.722, 0, 0], [0, 0.889, 7.25], [0, -0.0313, 1.9]], atol=1e-12)
    assert not np.allclose(d_l, d_l.T)
    eig = np.linalg.eigvalsh(0.5 * (d_l + d_l.T))
    np.testing.assert_allclose(eig, [-2.250076, 0.722, 5.039076], atol=1e-5)
    # v, r: V^T D_L V = 0.889 v^2 + (7.25 - 0.0313) v r + 1.9 r^2, < 0 iff r/v lies between
    # the roots of 1.9 x^2 + 7.2187 x + 0.889.
    lo, hi = sorted(np.roots([1.9, 7.25 - 0.0313, 0.889]).real)
    assert lo == pytest.approx(-3.67189, abs=1e-4) and hi == pytest.approx(-0.127426, abs=1e-5)
    for ratio, negative in [(-4.0, False), (-3.6, True), (-1.0, True), (-0.2, True), (-0.1, False),
                            (0.0, False), (1.0, False), (5.0, False)]:
        V = np.array([0.0, 1.0, ratio])
        assert (V @ d_l @ V < 0) == negative, ratio


@pytest.mark.parametrize("radius, negative_somewhere", [
    (1e-4, True), (0.01, True), (0.1, True), (0.2, True), (0.38, True),
    (0.40, False), (0.5, False), (1.0, False), (3.0, False),
])
def test_full_damping_dissipates_on_every_direction_only_above_about_0_39(model, radius,
                                                                           negative_somewhere):
    # The quadratic terms grow with speed and outweigh the indefinite linear part for
    # |(v, r)| > 0.3896 (bisection, not asserted more tightly than this table).
    theta = np.linspace(0.0, 2 * math.pi, 7201)
    q = min(float(V @ model.damping(V) @ V) for V in
            radius * np.stack([np.zeros_like(theta), np.cos(theta), np.sin(theta)], axis=1))
    assert (q < 0) == negative_somewhere


def plant_free_decay(cfg, nu0, duration_s: float, dt_s: float = 0.01) -> np.ndarray:
    """The plant's velocities every dt_s with no thrust and no current."""
    plant = Plant(cfg, nu0=nu0)
    plant.command([0.0] * 4)
    nus = [plant.nu]
    for _ in range(int(round(duration_s / dt_s))):
        plant.step(dt_s)
        nus.append(plant.nu)
    return np.array(nus)


def batch_free_decay(cfg, model, nu0s, duration_s: float, dt_s: float = 0.01) -> np.ndarray:
    """The same for many starting velocities at once, shape (steps + 1, cases, 3): the plant's
    RK4 at its integration step on the model's C(V) V + D(V) V, one array operation for all the
    cases (the plant's scalar step would take 1 s a case for 120 s). Held to the plant below."""
    (a, b, c), (d, e, f), (g, k, m) = (-np.linalg.inv(model.mass_matrix())).tolist()
    substeps = max(1, math.ceil(dt_s / cfg.plant.integration_step_s - 1e-9))
    h = dt_s / substeps

    def nu_dot(u, v, r):
        x, y, n = model.hydro_force_xyn(u, v, r)
        return a * x + b * y + c * n, d * x + e * y + f * n, g * x + k * y + m * n

    u, v, r = (np.array(column, dtype=float) for column in zip(*nu0s))
    out = [np.stack((u, v, r), axis=1)]
    for _ in range(int(round(duration_s / dt_s))):
        for _ in range(substeps):
            u1, v1, r1 = nu_dot(u, v, r)
            u2, v2, r2 = nu_dot(u + 0.5 * h * u1, v + 0.5 * h * v1, r + 0.5 * h * r1)
            u3, v3, r3 = nu_dot(u + 0.5 * h * u2, v + 0.5 * h * v2, r + 0.5 * h * r2)
            u4, v4, r4 = nu_dot(u + h * u3, v + h * v3, r + h * r3)
            w = h / 6.0
            u, v, r = (u + w * (u1 + 2.0 * u2 + 2.0 * u3 + u4), v + w * (v1 + 2.0 * v2 + 2.0 * v3 + v4),
                       r + w * (r1 + 2.0 * r2 + 2.0 * r3 + r4))
        out.append(np.stack((u, v, r), axis=1))
    return np.array(out)


def decay_of(model, nus: np.ndarray):
    """Velocities, energy E = V^T M V / 2 and Q = V^T D V at each step of one case."""
    energy = 0.5 * np.einsum("ti,ij,tj->t", nus, model.mass_matrix(), nus)
    return nus, energy, damping_power(model, nus)


def damping_power(model, nus: np.ndarray) -> np.ndarray:
    """V^T D(V) V for each row of nus (D(V) V written out works on arrays too)."""
    forces = np.array(model.damping_force(nus[:, 0], nus[:, 1], nus[:, 2]))
    return np.einsum("it,ti->t", forces, nus)


def test_damping_power_helper_matches_the_matrix_form(model):
    nus = random_velocities(50, seed=9)
    np.testing.assert_allclose(damping_power(model, nus), [V @ model.damping(V) @ V for V in nus],
                               rtol=1e-12, atol=1e-15)


def assert_rises_only_where_damping_is_negative(energy, q):
    """Each rise of E over one step has Q < 0 at an end of that step; Q < 0 at both ends => rise."""
    rise = np.diff(energy) > 0
    q_min, q_max = np.minimum(q[:-1], q[1:]), np.maximum(q[:-1], q[1:])
    assert not np.any(rise & (q_min >= 0)), "energy rose over a step where V^T D V >= 0"
    assert not np.any(~rise & (q_max < 0)), "energy fell over a step where V^T D V < 0"


_MAGNITUDES = (0.001, 0.05, 0.3, 1.0, 2.0)
_MONOTONE_CASES = (
    [pytest.param((s * a, 0.0, 0.0), id=f"surge{s * a:+g}") for a in _MAGNITUDES for s in (1, -1)]
    + [pytest.param((0.0, s * a, 0.0), id=f"sway{s * a:+g}") for a in _MAGNITUDES for s in (1, -1)]
    + [pytest.param((0.0, s * a, s * a * k), id=f"sway{s * a:+g}_yaw{s * a * k:+g}")
       for a in (0.01, 0.1, 0.5, 1.5) for k in (0.1, 1.0, 2.0) for s in (1, -1)]
)


@pytest.mark.parametrize("nu0", _MONOTONE_CASES)
def test_free_decay_energy_never_grows(decays, nu0):
    """Pure surge, pure sway, and same-sign sway/yaw with r/v <= 2 (rad/s per m/s)."""
    nus, energy, q = decays(nu0, 60.0)
    assert np.all(np.diff(energy) <= 0.0), f"max rise {np.diff(energy).max():.3e} J"
    assert np.all(q >= 0.0)
    assert energy[-1] < 0.2 * energy[0]


_RISING_CASES = [
    pytest.param((0.0, 0.0, 0.001), id="pure-yaw-0.001"),
    pytest.param((0.0, 0.0, 0.1), id="pure-yaw-0.1"),
    pytest.param((0.0, 0.0, 0.5), id="pure-yaw-0.5"),
    pytest.param((0.0, 0.01, 0.1), id="same-sign-yaw-dominant"),   # r/v = 10
    pytest.param((0.0, 0.05, 0.3), id="same-sign-r/v=6"),
    pytest.param((0.0, 0.1, -0.1), id="opposite-sign-0.1"),
    pytest.param((0.0, 0.01, -0.01), id="opposite-sign-0.01"),
]


@pytest.mark.parametrize("nu0", _RISING_CASES)
def test_free_decay_energy_can_rise_but_only_where_damping_is_negative(decays, nu0):
    """The honest counterpart: pure yaw drives sway through Y_r into the V^T D V < 0 region."""
    nus, energy, q = decays(nu0, 60.0)
    assert np.any(np.diff(energy) > 0), "expected a transient rise of kinetic energy"
    assert q.min() < 0
    assert_rises_only_where_damping_is_negative(energy, q)
    assert energy[-1] < 0.05 * energy[0]


def test_free_decay_energy_can_exceed_its_initial_value(decays):
    # Opposite-sign sway and yaw, small: V^T D V < 0 from the start, E climbs ~24% above E(0).
    _, energy, q = decays((0.0, 0.01, -0.01), 10.0)
    assert q[0] < 0
    assert energy.max() / energy[0] == pytest.approx(1.2369, abs=2e-3)


@pytest.mark.parametrize("nu0, thrust_rps", [
    ((0.4, 0.15, -0.35), (0.0, 0.0, 0.0, 0.0)),
    ((0.0, 0.02, -0.02), (0.0, 0.0, 0.0, 0.0)),
    ((0.1, -0.2, 0.3), (8.0, 6.0, -5.0, 4.0)),
])
def test_energy_balance(cfg, nu0, thrust_rps):
    """Central difference of E against -V^T D V (+ V^T tau, the thrusters' power)."""
    h = cfg.plant.integration_step_s
    plant = Plant(cfg, nu0=nu0)
    plant.command(thrust_rps)
    T = np.array(cfg.thrusters.configuration)
    m = plant.model.mass_matrix()
    nus, power = [plant.nu], []
    for _ in range(4000):  # 20 s
        power.append(plant.nu @ (T @ plant.thrust_n()))
        plant.step(h)
        nus.append(plant.nu)
    nus = np.array(nus)
    energy = 0.5 * np.einsum("ti,ij,tj->t", nus, m, nus)
    de_dt = (energy[2:] - energy[:-2]) / (2 * h)
    q = damping_power(plant.model, nus[1:-1])
    expected = np.array(power[1:]) - q
    scale = np.abs(expected).max()
    assert scale > 0
    np.testing.assert_allclose(de_dt, expected, rtol=0, atol=1e-4 * scale)


def test_linearised_free_dynamics_are_hurwitz(model):
    a = -np.linalg.solve(model.mass_matrix(), model.damping(np.zeros(3)))
    eig = np.sort(np.linalg.eigvals(a).real)
    np.testing.assert_allclose(eig, [-0.603728, -0.034463, -0.027984], atol=1e-5)
    assert np.all(eig < 0)


_STABILITY_CASES = (
    [pytest.param(tuple(V), id=f"random{i}") for i, V in enumerate(random_velocities(6, seed=2024))]
    + [pytest.param(V, id=f"opposite{V}") for V in
       [(0.0, 0.3, -0.3), (0.2, 0.1, -0.4), (-0.5, -0.05, 0.1), (0.0, 0.002, -0.003)]]
)


DECAY_S = 120.0


@pytest.fixture(scope="module")
def decays(cfg):
    """(nu0, duration_s) -> decay_of its first duration_s of one DECAY_S batch of every case here."""
    cases = [tuple(c.values[0]) for c in (*_MONOTONE_CASES, *_RISING_CASES, *_STABILITY_CASES)]
    dt_s = 0.01
    model = Plant(cfg).model  # the plant's own, for the integration and the energy alike
    batch = batch_free_decay(cfg, model, cases, DECAY_S, dt_s)
    return lambda nu0, duration_s: decay_of(model, batch[:int(round(duration_s / dt_s)) + 1, cases.index(tuple(nu0))])


def test_the_batch_decay_is_the_plants(cfg, decays):
    """The batch integrator is the plant's, to rounding, over the whole run (one case of each kind)."""
    for nu0 in ((0.0, 0.05, 0.3), (0.2, 0.1, -0.4), (-1.0, 0.0, 0.0)):
        np.testing.assert_allclose(decays(nu0, DECAY_S)[0], plant_free_decay(cfg, nu0, DECAY_S), rtol=0, atol=1e-12)


@pytest.mark.parametrize("nu0", _STABILITY_CASES)
def test_free_decay_comes_to_rest_from_any_velocity(decays, nu0):
    nus, energy, q = decays(nu0, 120.0)
    assert np.abs(nus[-1]).max() < 0.01
    assert energy[-1] < 1e-3 * energy[0]
    assert energy.max() < 1.5 * energy[0]
    assert_rises_only_where_damping_is_negative(energy, q)


# ---------------------------------------------------------------------------------------------
# Plant

def _surge_damping(u: float) -> float:
    return XU * u + XUU * abs(u) * u + XUUU * u**3


@pytest.mark.parametrize("n_rps, overrides", [
    (10.0, []), (20.0, []), (-15.0, ["plant.reverse_ratio=0.5"]), (12.0, ["plant.thrust_scale=1.3"]),
])
def test_constant_thrust_reaches_steady_surge_speed(n_rps, overrides):
    cfg = load_config(overrides=overrides)
    sign_gain = cfg.plant.thrust_scale * (1.0 if n_rps > 0 else cfg.plant.reverse_ratio)
    thrust = 2 * sign_gain * GAIN_MAIN * abs(n_rps) * n_rps
    u_expected = brentq(lambda u: _surge_damping(u) + thrust, -5.0, 5.0, xtol=1e-14)
    plant = Plant(cfg)
    plant.command([n_rps, n_rps, 0.0, 0.0])
    for _ in range(800):  # 80 s
        plant.step(0.1)
    u, v, r = plant.nu
    assert u == pytest.approx(u_expected, abs=1e-5)
    assert abs(v) < 1e-9 and abs(r) < 1e-9
    assert np.sum(plant.thrust_n()[:2]) == pytest.approx(thrust, rel=1e-12)


def _derivative_from_the_model(plant: Plant, psi, u, v, r):
    """The plant equation (simulator/plant.py docstring) composed from VesselModel's methods."""
    model = plant.model
    c, s = math.cos(psi), math.sin(psi)
    u_c = c * plant.current_n_mps + s * plant.current_e_mps
    v_c = -s * plant.current_n_mps + c * plant.current_e_mps
    u_r, v_r = u - u_c, v - v_c
    rb = model.coriolis_rigid_body_force(u, v, r)
    ca = model.coriolis_added_mass_force(u_r, v_r, r)
    dm = model.damping_force(u_r, v_r, r)
    tx = ty = tn = 0.0  # T f from each thruster's thrust, summed in column order
    for f, (cx, cy, cn) in zip(plant.thrusters.thrust_n(u_r, v_r, r), plant.thrusters.columns):
        tx, ty, tn = tx + cx * f, ty + cy * f, tn + cn * f
    added = model.added_mass()
    ma = (added[0, 0] * r * v_c, added[1, 1] * (-r * u_c), added[2, 1] * (-r * u_c))
    fx = tx + c * plant.force_x_n + s * plant.force_y_n - rb[0] - ca[0] - dm[0] + ma[0]
    fy = ty - s * plant.force_x_n + c * plant.force_y_n - rb[1] - ca[1] - dm[1] + ma[1]
    fn = tn + plant.moment_nm - rb[2] - ca[2] - dm[2] + ma[2]
    mi = np.linalg.inv(model.mass_matrix()).tolist()
    return (c * u - s * v, s * u + c * v, r, *(row[0] * fx + row[1] * fy + row[2] * fn for row in mi))


@pytest.mark.parametrize("overrides", [
    [], ["current.velocity_mps=[0.1,-0.05]", "disturbance.force_n=[0.1,-0.1,0.02]", "plant.mass_scale=1.2"],
    ["plant.kt_zero_advance_ratio=1.0", "plant.reverse_ratio=0.5", "current.velocity_mps=[0.1,0.1]"]])
def test_the_plants_written_out_derivative_is_the_models_bit_for_bit(overrides):
    plant = Plant(load_config(overrides=overrides))
    rng = np.random.default_rng(3)
    for _ in range(200):
        plant.command(rng.normal(0.0, 20.0, 4))
        plant.thrusters.advance(1.0)
        psi, u, v, r = rng.uniform(-4.0, 4.0), *rng.normal(0.0, 0.2, 3)
        expected = _derivative_from_the_model(plant, psi, u, v, r)
        assert plant._derivative(psi, u, v, r, None) == expected
        if not plant.thrusters.inflow_dependent:  # the thrust force held over a step
            assert plant._derivative(psi, u, v, r, plant.thrusters.force_xyn(0.0, 0.0, 0.0)) == expected


def _trajectory(step_s: float) -> np.ndarray:
    cfg = load_config(overrides=[f"plant.integration_step_s={step_s}"])
    plant = Plant(cfg, eta0=(1.0, -2.0, 0.4), nu0=(0.1, 0.02, -0.05))
    plant.command([10.0, 8.0, 5.0, -6.0])
    for _ in range(2000):  # 20 s
        plant.step(0.01)
    return np.array(plant.state)


def test_rk4_halving_the_step_changes_the_trajectory_by_less_than_a_micrometre():
    coarse, fine = _trajectory(0.005), _trajectory(0.0025)
    assert math.hypot(*(coarse[:2] - fine[:2])) < 1e-6
    assert abs(coarse[2] - fine[2]) < 1e-6
    assert math.hypot(*(coarse[:2] - np.array([1.0, -2.0]))) > 1.0  # it did move


def test_plant_step_uses_substeps_of_at_most_the_integration_step(cfg):
    a, b = Plant(cfg, nu0=(0.3, 0.1, 0.2)), Plant(cfg, nu0=(0.3, 0.1, 0.2))
    a.step(0.05)
    for _ in range(10):
        b.step(0.005)
    np.testing.assert_allclose(a.state, b.state, rtol=0, atol=1e-15)
    assert a.t_s == pytest.approx(0.05)


@pytest.mark.parametrize("psi0", [0.0, 1.57, -2.5])
def test_vessel_moving_with_the_water_stays_with_it(psi0):
    vc = np.array([0.1, 0.1])
    cfg = load_config(overrides=[f"current.velocity_mps=[{vc[0]}, {vc[1]}]"])
    nu_c = rotation(psi0).T @ np.array([*vc, 0.0])
    plant = Plant(cfg, eta0=(0.0, 0.0, psi0), nu0=tuple(nu_c))
    plant.command([0.0] * 4)
    for _ in range(100):
        plant.step(0.1)
    np.testing.assert_allclose(plant.nu, nu_c, atol=1e-12)
    np.testing.assert_allclose(plant.eta[:2], 10.0 * vc, atol=1e-10)


@pytest.mark.parametrize("psi0, vc", [(0.0, (0.1, 0.1)), (1.57, (-0.2, 0.05)), (-2.5, (0.1, 0.1))])
def test_unpowered_vessel_drifts_with_the_current(psi0, vc):
    cfg = load_config(overrides=[f"current.velocity_mps=[{vc[0]}, {vc[1]}]"])
    plant = Plant(cfg, eta0=(0.0, 0.0, psi0))
    plant.command([0.0] * 4)
    errors = []
    for t_end in (100.0, 150.0):
        while plant.t_s < t_end - 1e-9:
            plant.step(0.1)
        rate = (rotation(plant.state[2]) @ plant.nu)[:2]
        errors.append(float(np.hypot(*(rate - np.array(vc)))))
    assert errors[1] < 2e-3
    assert errors[1] < 0.5 * errors[0]  # still converging, not just close by chance


@pytest.mark.parametrize("vc", [(0.1, 0.1), (-0.3, 0.2)])
@pytest.mark.parametrize("overrides", [[], ["plant.kt_zero_advance_ratio=1.0"],
                                       ["vessel.y_rdot=-0.4", "vessel.n_vdot=-0.4",
                                        "plant.mass_scale=1.3"]])
def test_motion_through_the_water_does_not_depend_on_the_current(vc, overrides):
    """Galilean invariance: in a uniform current the hull moves through the water exactly as in
    still water (this exercises the M_A nu_c_dot term, which matters once the hull turns)."""
    psi0, nu0 = 0.7, np.array([0.2, -0.05, 0.3])
    still = Plant(load_config(overrides=overrides), eta0=(0.0, 0.0, psi0), nu0=tuple(nu0))
    drift = np.array([*vc, 0.0])
    moving = Plant(load_config(overrides=[*overrides, f"current.velocity_mps=[{vc[0]}, {vc[1]}]"]),
                   eta0=(0.0, 0.0, psi0), nu0=tuple(nu0 + rotation(psi0).T @ drift))
    for p in (still, moving):
        p.command([10.0, 8.0, -5.0, 6.0])
    for _ in range(2000):  # 20 s, turning more than a radian
        still.step(0.01)
        moving.step(0.01)
    assert abs(still.eta[2] - psi0) > 1.0
    np.testing.assert_allclose(moving.eta - 20.0 * drift, still.eta, rtol=0, atol=1e-10)
    np.testing.assert_allclose(moving.nu - rotation(moving.eta[2]).T @ drift, still.nu, rtol=0,
                               atol=1e-12)


@pytest.mark.parametrize("psi0", [0.0, 0.7, 1.57, 3.0, -2.0])
def test_disturbance_force_acts_in_the_global_frame(psi0):
    force = np.array([0.1, -0.2])
    cfg = load_config(overrides=["disturbance.force_n=[0.1, -0.2, 0.0]"])
    plant = Plant(cfg, eta0=(0.0, 0.0, psi0))
    plant.command([0.0] * 4)
    h = 0.01
    plant.step(h)
    # From rest: the global-frame momentum R M V grows at the rate of the global force.
    momentum_rate = rotation(psi0) @ plant.model.mass_matrix() @ plant.nu / h
    np.testing.assert_allclose(momentum_rate[:2], force, rtol=0, atol=2e-3 * np.hypot(*force))
    while plant.t_s < 3.0 - 1e-9:
        plant.step(0.05)
    d = plant.eta[:2]
    angle = math.degrees(math.acos(d @ force / np.linalg.norm(d) / np.linalg.norm(force)))
    assert angle < 10.0  # M is not isotropic (25.8 vs 33.8 kg), so not exactly parallel


def test_disturbance_moment_turns_the_vessel():
    cfg = load_config(overrides=["disturbance.force_n=[0.0, 0.0, 0.05]"])
    plant = Plant(cfg, eta0=(0.0, 0.0, 1.0))
    plant.command([0.0] * 4)
    for _ in range(100):
        plant.step(0.01)
    assert plant.nu[2] > 0 and plant.eta[2] > 1.0


# ---------------------------------------------------------------------------------------------
# Thrusters

def bank(overrides=()) -> ThrusterBank:
    cfg = load_config(overrides=list(overrides))
    return ThrusterBank(cfg.thrusters, cfg.plant, cfg.vessel.rho_kgpm3)


GAINS = np.array([GAIN_MAIN, GAIN_MAIN, GAIN_SIDE, GAIN_SIDE])


@pytest.mark.parametrize("n", [(0, 0, 0, 0), (10, -10, 5, -5), (1.5, 30, -22, 0.1), (-40, 3, 0, 7)])
@pytest.mark.parametrize("velocity", [(0, 0, 0), (0.5, -0.2, 0.3)])
def test_ideal_thrust_is_kt_rho_d4_n_abs_n(n, velocity):
    b = bank()
    b.command(n)
    b.advance(0.01)
    n = np.array(n, dtype=float)
    expected = GAINS * np.abs(n) * n
    np.testing.assert_allclose(b.thrust_n(*velocity), expected, rtol=1e-12, atol=0)
    cfg = load_config()
    np.testing.assert_allclose(
        propeller_thrust_n(np.array(cfg.thrusters.k_t), RHO, np.array(cfg.thrusters.diameter_m), n),
        expected, rtol=1e-12)


def test_plant_reports_the_thrust(cfg):
    plant = Plant(cfg)
    plant.command([10, -10, 5, -5])
    plant.step(0.01)
    np.testing.assert_allclose(plant.thrust_n(), GAINS * np.array([100, -100, 25, -25]), rtol=1e-12)


def test_thrust_scale():
    b = bank(["plant.thrust_scale=1.5"])
    b.command([10, -10, 5, -5])
    b.advance(0.01)
    np.testing.assert_allclose(b.thrust_n(0, 0, 0), 1.5 * GAINS * np.array([100, -100, 25, -25]),
                               rtol=1e-12)


@pytest.mark.parametrize("ratio", [0.0, 0.5, 1.0, 1.7])
def test_reverse_ratio_scales_reverse_thrust_only(ratio):
    b = bank([f"plant.reverse_ratio={ratio}"])
    b.command([10, -10, 5, -5])
    b.advance(0.01)
    expected = GAINS * np.array([100, -100 * ratio, 25, -25 * ratio])
    np.testing.assert_allclose(b.thrust_n(0, 0, 0), expected, rtol=1e-12, atol=1e-15)


@pytest.mark.parametrize("command, expected", [
    ((5, -5, 19.9, -20), (5, -5, 19.9, -20)),
    ((30, -50, 20.0001, 1e9), (20, -20, 20, 20)),
    ((float("inf"), -float("inf"), 0, 0), (20, -20, 0, 0)),
])
def test_max_shaft_speed_clips(command, expected):
    b = bank(["plant.max_shaft_speed_rps=20"])
    b.command(command)
    b.advance(0.01)
    np.testing.assert_allclose(b.shaft_speeds(), expected)
    np.testing.assert_allclose(b.thrust_n(0, 0, 0), GAINS * np.abs(expected) * np.array(expected),
                               rtol=1e-12)


def test_no_limit_by_default():
    b = bank()
    b.command([1e4, -1e4, 0, 0])
    b.advance(0.01)
    np.testing.assert_allclose(b.shaft_speeds(), [1e4, -1e4, 0, 0])


@pytest.mark.parametrize("tau_s", [0.05, 0.1, 0.5])
def test_first_order_lag(tau_s):
    cfg = load_config(overrides=[f"plant.motor_time_constant_s={tau_s}"])
    plant = Plant(cfg)
    plant.command([10.0, -10.0, 4.0, 0.0])
    steps = int(round(tau_s / 0.005))
    for _ in range(steps):
        plant.step(0.005)
    frac = 1 - math.exp(-1)  # 63.2%
    np.testing.assert_allclose(plant.thrusters.shaft_speeds(), np.array([10, -10, 4, 0]) * frac,
                               rtol=1e-12, atol=1e-15)
    assert frac == pytest.approx(0.632, abs=5e-4)
    # one big step of a bank gives the same exact exponential
    b = bank([f"plant.motor_time_constant_s={tau_s}"])
    b.command([10.0, -10.0, 4.0, 0.0])
    b.advance(tau_s)
    np.testing.assert_allclose(b.shaft_speeds(), np.array([10, -10, 4, 0]) * frac, rtol=1e-12)
    for _ in range(40):
        b.advance(tau_s)
    np.testing.assert_allclose(b.shaft_speeds(), [10, -10, 4, 0], rtol=1e-12)


def test_zero_time_constant_means_no_lag():
    b = bank()
    b.command([7.0, 0.0, -3.0, 1.0])
    b.advance(1e-6)
    np.testing.assert_allclose(b.shaft_speeds(), [7.0, 0.0, -3.0, 1.0])


def _speed_for_advance_ratio(j: float, n: float, d: float, wake: float = 0.1) -> float:
    return j * abs(n) * d / (1.0 - wake)


@pytest.mark.parametrize("j, ratio", [(0.0, 1.0), (0.25, 0.75), (0.5, 0.5), (0.9, 0.1), (1.0, 0.0),
                                      (1.5, 0.0), (-0.5, 1.0)])
def test_kt_falls_linearly_with_advance_ratio(j, ratio):
    b = bank(["plant.kt_zero_advance_ratio=1.0", "plant.wake_fraction=0.1"])
    n = 10.0
    b.command([n, n, n, n])
    b.advance(0.01)
    bollard = np.array(b.thrust_n(0.0, 0.0, 0.0))
    # surge propellers see u, the side thrusters v (their columns are [1,0,l] and [0,1,l])
    thrust_surge = b.thrust_n(_speed_for_advance_ratio(j, n, 0.08), 0.0, 0.0)
    thrust_sway = b.thrust_n(0.0, _speed_for_advance_ratio(j, n, 0.05), 0.0)
    np.testing.assert_allclose(thrust_surge[:2], ratio * bollard[:2], rtol=1e-12, atol=1e-15)
    np.testing.assert_allclose(thrust_sway[2:], ratio * bollard[2:], rtol=1e-12, atol=1e-15)
    np.testing.assert_allclose(thrust_surge[2:], bollard[2:], rtol=1e-12)  # no sway inflow


def test_half_thrust_at_advance_ratio_one_half():
    b = bank(["plant.kt_zero_advance_ratio=1.0", "plant.wake_fraction=0.1"])
    b.command([10.0, 0.0, 0.0, 0.0])
    b.advance(0.01)
    u = 0.5 * 10.0 * 0.08 / 0.9  # J = (1 - w) u / (n D) = 0.5
    assert b.thrust_n(u, 0.0, 0.0)[0] == pytest.approx(0.5 * GAIN_MAIN * 100.0, rel=1e-12)


def test_reverse_thrust_unloads_when_moving_astern():
    b = bank(["plant.kt_zero_advance_ratio=1.0", "plant.wake_fraction=0.1",
              "plant.reverse_ratio=0.5"])
    b.command([-10.0, 0.0, 0.0, 0.0])
    b.advance(0.01)
    u = -0.5 * 10.0 * 0.08 / 0.9
    reverse_bollard = -0.5 * GAIN_MAIN * 100.0
    assert b.thrust_n(0.0, 0.0, 0.0)[0] == pytest.approx(reverse_bollard, rel=1e-12)
    assert b.thrust_n(u, 0.0, 0.0)[0] == pytest.approx(0.5 * reverse_bollard, rel=1e-12)
    assert b.thrust_n(-u, 0.0, 0.0)[0] == pytest.approx(reverse_bollard, rel=1e-12)


def test_yaw_rate_adds_inflow_through_the_lever_arm():
    b = bank(["plant.kt_zero_advance_ratio=1.0", "plant.wake_fraction=0.1"])
    b.command([10.0, 10.0, 0.0, 0.0])
    b.advance(0.01)
    va = 0.5 * 10.0 * 0.08 / 0.9
    # axial speed of thruster i is its column . [u, v, r]; port lever -0.1, starboard +0.1
    port, starboard = b.thrust_n(0.0, 0.0, -va / 0.1)[:2]
    assert port == pytest.approx(0.5 * GAIN_MAIN * 100.0, rel=1e-12)
    assert starboard == pytest.approx(GAIN_MAIN * 100.0, rel=1e-12)


def test_plant_uses_water_relative_speed_for_advance_ratio():
    # Moving with the current at the J = 0.5 speed: no relative inflow, full bollard thrust.
    u = 0.5 * 10.0 * 0.08 / 0.9
    cfg = load_config(overrides=["plant.kt_zero_advance_ratio=1.0",
                                 f"current.velocity_mps=[{u}, 0.0]"])
    plant = Plant(cfg, nu0=(u, 0.0, 0.0))
    plant.command([10.0, 0.0, 0.0, 0.0])
    plant.step(0.005)
    assert plant.thrust_n()[0] == pytest.approx(GAIN_MAIN * 100.0, rel=1e-3)
    still = Plant(load_config(overrides=["plant.kt_zero_advance_ratio=1.0"]), nu0=(u, 0.0, 0.0))
    still.command([10.0, 0.0, 0.0, 0.0])
    still.step(0.005)
    assert still.thrust_n()[0] == pytest.approx(0.5 * GAIN_MAIN * 100.0, rel=2e-3)


@pytest.mark.parametrize("commands", [[1.0, 2.0], [1.0, 2.0, 3.0, 4.0, 5.0], []])
def test_thruster_bank_rejects_the_wrong_number_of_commands(cfg, commands):
    plant = Plant(cfg)
    with pytest.raises(ValueError, match="expected 4 shaft-speed commands"):
        plant.command(commands)
    assert plant.thrusters.target_rps == [0.0] * 4
