"""Thrust allocation (eq. 17 with the T of eq. 69), saturation and the thrust <-> shaft-speed map."""
from __future__ import annotations

import warnings

import numpy as np
import pytest

from autopilot.allocation import PseudoInverseAllocator, saturate, thrust_to_shaft_speed
from autopilot.config import load_config
from autopilot.model import propeller_thrust_n

T_EQ69 = np.array([[1.0, 1.0, 0.0, 0.0], [0.0, 0.0, 1.0, 1.0], [-0.1, 0.1, 0.2, 0.5]])


def random_full_rank(m: int, seed: int) -> np.ndarray:
    rng = np.random.default_rng(seed)
    while True:
        T = rng.normal(size=(3, m))
        if np.linalg.matrix_rank(T) == 3 and np.linalg.cond(T) < 1e3:
            return T


CONFIGURATIONS = [pytest.param(T_EQ69, id="eq69")] + [
    pytest.param(random_full_rank(m, seed), id=f"random3x{m}-{seed}")
    for m in (3, 4, 5, 8) for seed in (0, 1)
]


def test_default_config_is_eq_69():
    np.testing.assert_array_equal(np.array(load_config().thrusters.configuration), T_EQ69)


@pytest.mark.parametrize("T", CONFIGURATIONS)
def test_pseudo_inverse_is_a_right_inverse(T):
    alloc = PseudoInverseAllocator(T)
    assert alloc.pinv.shape == (T.shape[1], 3)
    np.testing.assert_allclose(T @ alloc.pinv, np.eye(3), atol=1e-12)
    np.testing.assert_allclose(alloc.pinv, np.linalg.pinv(T), atol=1e-10)


@pytest.mark.parametrize("T", CONFIGURATIONS)
def test_allocate_gives_exactly_the_demanded_force_with_least_norm(T):
    alloc = PseudoInverseAllocator(T)
    rng = np.random.default_rng(42)
    for tau in [np.zeros(3), np.array([1.0, 0.0, 0.0]), np.array([0.0, -2.0, 0.3]),
                *rng.normal(scale=5.0, size=(20, 3))]:
        f = alloc.allocate(tau)
        assert f.shape == (T.shape[1],)
        np.testing.assert_allclose(T @ f, tau, atol=1e-10)
        # least norm: orthogonal to the null space of T
        null = np.linalg.svd(T)[2][3:]
        np.testing.assert_allclose(null @ f, 0.0, atol=1e-10)


def test_allocation_of_eq69_by_hand():
    # Pure surge splits evenly over the two main propellers and needs no side thrust.
    f = PseudoInverseAllocator(T_EQ69).allocate(np.array([2.0, 0.0, 0.0]))
    np.testing.assert_allclose(f, [1.0, 1.0, 0.0, 0.0], atol=1e-12)


def test_allocator_accepts_lists():
    alloc = PseudoInverseAllocator(T_EQ69.tolist())
    np.testing.assert_allclose(alloc.configuration, T_EQ69)


@pytest.mark.parametrize("n, limit, expected, clipped", [
    ([1.0, -2.0, 3.0, -4.0], 10.0, [1.0, -2.0, 3.0, -4.0], [False] * 4),
    ([15.0, -15.0, 10.0, -10.0], 10.0, [10.0, -10.0, 10.0, -10.0], [True, True, False, False]),
    ([10.000001, -1e9, 0.0, 9.99], 10.0, [10.0, -10.0, 0.0, 9.99], [True, True, False, False]),
    ([np.nan, np.inf, -np.inf, 5.0], 3.0, [0.0, 0.0, 0.0, 3.0], [True, True, True, True]),
    ([1e6, -1e6], np.inf, [1e6, -1e6], [False, False]),
])
def test_saturate(n, limit, expected, clipped):
    out, flags = saturate(np.array(n), limit)
    np.testing.assert_array_equal(out, expected)
    np.testing.assert_array_equal(flags, clipped)
    assert flags.dtype == bool
    assert np.all(np.isfinite(out))


def test_saturate_scalar_and_vectorised_paths_agree_bit_for_bit():
    # Up to 16 thrusters saturate() loops over floats; larger or 2-D arrays go through numpy.
    rng = np.random.default_rng(4)
    for _ in range(500):
        n = rng.normal(0.0, 40.0, 4)
        n[rng.random(4) < 0.1] = rng.choice([np.nan, np.inf, -np.inf, 0.0, -0.0, 30.0, -30.0])
        limit = float(rng.choice([30.0, 5.0, np.inf]))
        out, flags = saturate(n, limit)
        out2, flags2 = saturate(n.reshape(1, -1), limit)
        assert out.tobytes() == out2[0].tobytes()
        np.testing.assert_array_equal(flags, flags2[0])
        assert out.dtype == out2.dtype and flags.dtype == flags2.dtype == bool


def test_saturate_does_not_modify_its_input():
    n = np.array([np.nan, 20.0])
    saturate(n, 10.0)
    assert np.isnan(n[0]) and n[1] == 20.0


@pytest.fixture(scope="module")
def gains():
    t = load_config().thrusters
    k_t, d = np.array(t.k_t), np.array(t.diameter_m)
    return k_t, d, k_t * 1024.0 * d**4


@pytest.mark.parametrize("thrust", [[0.0, 0.0, 0.0, 0.0], [1.0, -1.0, 0.2, -0.2],
                                    [3.5, 0.01, -0.7, 1e-9], [-10.0, 10.0, 0.0, 5.0]])
def test_thrust_to_shaft_speed_inverts_propeller_thrust(gains, thrust):
    k_t, d, gain = gains
    thrust = np.array(thrust)
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        n = thrust_to_shaft_speed(thrust, gain)
    np.testing.assert_allclose(propeller_thrust_n(k_t, 1024.0, d, n), thrust, rtol=1e-12, atol=1e-18)
    np.testing.assert_array_equal(np.sign(n), np.sign(thrust))


def test_shaft_speed_round_trip(gains):
    k_t, d, gain = gains
    n = np.array([12.0, -7.5, 0.0, 33.0])
    np.testing.assert_allclose(thrust_to_shaft_speed(propeller_thrust_n(k_t, 1024.0, d, n), gain), n,
                               rtol=1e-12, atol=0)


def test_thrust_to_shaft_speed_by_hand():
    # T = 0.08 * 1024 * 0.08^4 * n^2 = 0.33554432 N at n = 10 rps
    gain = 0.08 * 1024.0 * 0.08**4
    assert gain * 100 == pytest.approx(0.33554432, rel=1e-12)
    np.testing.assert_allclose(thrust_to_shaft_speed(np.array([0.33554432, -0.33554432]),
                                                     np.array([gain, gain])), [10.0, -10.0], rtol=1e-12)
