"""Thrust allocation within per-thruster limits: ConstrainedAllocator and thrust_limits.

References are independent of the allocator: scipy's BVLS for the weighted bounded least squares,
a least-distance program solved with scipy's NNLS (Lawson & Hanson, ch. 23) for the least-norm
exact allocation, and a grid search over the box.
"""
from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy.optimize import lsq_linear, nnls

from autopilot.allocation import (Allocation, ConstrainedAllocator, PseudoInverseAllocator,
                                  thrust_limits)
from autopilot.config import load_config

T_EQ69 = np.array([[1.0, 1.0, 0.0, 0.0], [0.0, 0.0, 1.0, 1.0], [-0.1, 0.1, 0.2, 0.5]])
# The brief's example limits, N: main propellers (port, starboard), tunnel thrusters (stern, bow).
LOWER = np.array([-0.5, -0.5, -0.2, -0.2])
UPPER = np.array([1.3, 1.3, 0.4, 0.4])
WEIGHTS = np.array([1.0, 1.0, 4.0])


def random_full_rank(m: int, seed: int) -> np.ndarray:
    rng = np.random.default_rng(seed)
    while True:
        T = rng.normal(size=(3, m))
        if np.linalg.matrix_rank(T) == 3 and np.linalg.cond(T) < 1e3:
            return T


CONFIGS = {"eq69": T_EQ69, **{f"random3x{m}": random_full_rank(m, m) for m in (3, 4, 5, 8)}}
ALLOCATORS = {name: ConstrainedAllocator(T) for name, T in CONFIGS.items()}


def weighted_cost(T, f, tau, weights=WEIGHTS):
    e = T @ f - tau
    return float(np.sum(weights * e * e))


def bvls_reference(T, tau, lower, upper, weights=WEIGHTS):
    """scipy's bounded-variable least squares on the weighted problem; (f, cost).

    scipy wants lower < upper, so thrusters with lower == upper are substituted first."""
    s = np.sqrt(weights)
    f = np.where(lower == upper, lower, 0.0)
    free = lower < upper
    if free.any():
        res = lsq_linear(s[:, None] * T[:, free], s * (tau - T @ f), bounds=(lower[free], upper[free]),
                         method="bvls", tol=1e-15)
        f[free] = np.clip(res.x, lower[free], upper[free])
    return f, weighted_cost(T, f, tau, weights)


def least_norm_exact_reference(T, tau, lower, upper):
    """min ||f|| s.t. T f = tau, lower <= f <= upper, or None if no such f.

    f = f0 + N z; min ||z|| s.t. G z >= h is a least-distance program, solved through NNLS.
    """
    f0 = np.linalg.pinv(T) @ tau
    N = np.linalg.svd(T)[2][3:].T
    k = N.shape[1]
    if k == 0:
        return f0 if np.all((f0 >= lower - 1e-12) & (f0 <= upper + 1e-12)) else None
    G, h = [], []
    for i in range(T.shape[1]):
        if np.isfinite(lower[i]):
            G.append(N[i])
            h.append(lower[i] - f0[i])
        if np.isfinite(upper[i]):
            G.append(-N[i])
            h.append(f0[i] - upper[i])
    if not G:
        return f0
    G, h = np.array(G), np.array(h)
    E = np.vstack([G.T, h[None, :]])
    target = np.zeros(k + 1)
    target[-1] = 1.0
    u, _ = nnls(E, target, maxiter=2000)
    r = E @ u - target
    if np.linalg.norm(r) < 1e-10:
        return None
    return f0 + N @ (-r[:k] / r[k])


def grid_search_cost(T, tau, lower, upper, points=21, levels=4):
    """The smallest weighted cost over a grid on the box, refined around the best point."""
    lo, hi = lower.copy(), upper.copy()
    best_cost, best = np.inf, None
    for _ in range(levels):
        axes = [np.linspace(a, b, points) for a, b in zip(lo, hi)]
        grid = np.stack(np.meshgrid(*axes, indexing="ij"), axis=-1).reshape(-1, len(lo))
        e = grid @ T.T - tau
        cost = np.sum(WEIGHTS * e * e, axis=1)
        k = int(np.argmin(cost))
        if cost[k] < best_cost:
            best_cost, best = float(cost[k]), grid[k]
        step = (hi - lo) / (points - 1)
        lo, hi = np.maximum(best - 2 * step, lower), np.minimum(best + 2 * step, upper)
    return best_cost


def assert_well_formed(result, T, tau, lower, upper):
    f = result.thrust_n
    assert isinstance(result, Allocation)
    assert f.shape == (T.shape[1],) and result.achieved_tau.shape == (3,) and result.shortfall.shape == (3,)
    assert np.all(np.isfinite(f))
    assert np.all(f >= lower - 1e-12) and np.all(f <= upper + 1e-12)
    np.testing.assert_allclose(result.achieved_tau, T @ f, rtol=0, atol=1e-12 * (1 + np.abs(f).max()))
    np.testing.assert_array_equal(result.shortfall, tau - result.achieved_tau)
    assert type(result.feasible) is bool


# -- 1. nothing saturates: exactly the pseudo-inverse --------------------------------------------

TAUS = [np.zeros(3), np.array([1.0, 0.0, 0.0]), np.array([0.0, -2.0, 0.3]), np.array([0.2, 0.1, -0.05]),
        *np.random.default_rng(3).normal(scale=3.0, size=(8, 3))]


@pytest.mark.parametrize("name", CONFIGS)
@pytest.mark.parametrize("tau", TAUS, ids=[f"tau{i}" for i in range(len(TAUS))])
def test_equals_the_pseudo_inverse_when_nothing_saturates(name, tau):
    T = CONFIGS[name]
    expected = PseudoInverseAllocator(T).allocate(tau)
    m = T.shape[1]
    for lower, upper in [(-np.abs(expected) - 0.1, np.abs(expected) + 0.1),  # finite, loose
                         (np.full(m, -np.inf), np.full(m, np.inf)),
                         (np.minimum(expected, 0.0), np.maximum(expected, 0.0))]:  # touching
        result = ALLOCATORS[name].allocate(tau, lower, upper)
        np.testing.assert_array_equal(result.thrust_n, expected)  # bit for bit
        assert result.feasible
        np.testing.assert_allclose(result.shortfall, 0.0, atol=1e-12)
        assert_well_formed(result, T, tau, lower, upper)


def test_unsaturated_large_demand_with_infinite_limits():
    tau = np.array([1e6, -3e5, 2e4])
    result = ALLOCATORS["eq69"].allocate(tau, np.full(4, -np.inf), np.full(4, np.inf))
    np.testing.assert_array_equal(result.thrust_n, PseudoInverseAllocator(T_EQ69).allocate(tau))
    assert result.feasible


# -- 2. the null space meets demands the pseudo-inverse would clip -----------------------------

@pytest.mark.parametrize("tau, expected", [
    # Sway + yaw: T^+ asks the stern thruster for 0.508 N > 0.4 N. Moving along the null space
    # [3, -3, -2, 2] until the stern thruster is at its limit meets the demand exactly.
    ([0.0, 0.6, 0.12], [0.3, -0.3, 0.4, 0.2]),
    # Surge + sway + yaw: T^+ gives the stern thruster 0.554 N.
    ([0.5, 0.6, 0.1], [0.65, -0.15, 0.4, 0.2]),
    # Astern: T^+ asks the stern thruster for -0.277 N, below its -0.2 N.
    ([0.0, -0.3, -0.05], [-0.2, 0.2, -0.2, -0.1]),
])
def test_null_space_meets_a_demand_the_pseudo_inverse_clips(tau, expected):
    tau = np.array(tau)
    f0 = PseudoInverseAllocator(T_EQ69).allocate(tau)
    assert np.any((f0 < LOWER) | (f0 > UPPER)), "the pseudo-inverse must saturate in this case"
    clipped = np.clip(f0, LOWER, UPPER)
    assert np.abs(T_EQ69 @ clipped - tau).max() > 0.01, "clipping T^+ would miss the demand"

    result = ALLOCATORS["eq69"].allocate(tau, LOWER, UPPER)
    assert result.feasible
    assert_well_formed(result, T_EQ69, tau, LOWER, UPPER)
    np.testing.assert_allclose(result.achieved_tau, tau, atol=1e-14)
    np.testing.assert_allclose(result.shortfall, 0.0, atol=1e-14)
    np.testing.assert_allclose(result.thrust_n, expected, atol=1e-14)
    # It differs from T^+ by a null-space move only, and is the least-norm exact solution.
    null = np.linalg.svd(T_EQ69)[2][3]
    step = result.thrust_n - f0
    np.testing.assert_allclose(step, (step @ null) * null, atol=1e-14)
    np.testing.assert_allclose(result.thrust_n, least_norm_exact_reference(T_EQ69, tau, LOWER, UPPER),
                               atol=1e-12)


def test_null_space_example_by_hand():
    # T^+ [0, 0.6, 0.12] = [0.1385, -0.1385, 0.5077, 0.0923]; + t [3, -3, -2, 2] with the
    # smallest t that brings the stern thruster to 0.4 N: t = 0.0538.
    result = ALLOCATORS["eq69"].allocate([0.0, 0.6, 0.12], LOWER, UPPER)
    np.testing.assert_allclose(result.thrust_n, [0.3, -0.3, 0.4, 0.2], atol=1e-14)


@st.composite
def feasible_problems(draw, names=tuple(CONFIGS)):
    """(name, tau, lower, upper) with tau = T f for some f within the limits."""
    name = draw(st.sampled_from(names))
    m = CONFIGS[name].shape[1]
    scale = draw(st.sampled_from([0.01, 1.0, 100.0]))
    lower = -scale * np.array(draw(st.lists(st.floats(0.05, 2.0), min_size=m, max_size=m)))
    upper = scale * np.array(draw(st.lists(st.floats(0.05, 2.0), min_size=m, max_size=m)))
    # a point of the box, interior or on its faces (hypothesis likes 0 and 1)
    u = np.array(draw(st.lists(st.floats(0.0, 1.0), min_size=m, max_size=m)))
    f_true = lower + u * (upper - lower)
    return name, CONFIGS[name] @ f_true, lower, upper, f_true


@settings(max_examples=300, deadline=None, derandomize=True)
@given(feasible_problems())
def test_feasible_demands_are_met_exactly_with_least_norm(problem):
    name, tau, lower, upper, f_true = problem
    T = CONFIGS[name]
    result = ALLOCATORS[name].allocate(tau, lower, upper)
    assert_well_formed(result, T, tau, lower, upper)
    scale = np.abs(f_true).max() + np.abs(tau).max()
    assert result.feasible
    np.testing.assert_allclose(result.achieved_tau, tau, atol=1e-11 * scale)
    assert np.linalg.norm(result.thrust_n) <= np.linalg.norm(f_true) * (1 + 1e-12) + 1e-12 * scale
    reference = least_norm_exact_reference(T, tau, lower, upper)
    # NNLS can miss a demand exactly on the capacity boundary, or land just outside the box at a
    # degenerate vertex: only an in-box reference is a reference.
    if reference is not None and not np.all((reference >= lower - 1e-9 * scale) & (reference <= upper + 1e-9 * scale)):
        reference = None
    if reference is not None:
        # 5 or more thrusters go through the regularised active set: least norm to ~1e-7.
        assert np.linalg.norm(result.thrust_n) <= np.linalg.norm(reference) * (1 + 1e-6) + 1e-12 * scale
        np.testing.assert_allclose(result.thrust_n, reference, atol=1e-6 * scale)


# -- 3. beyond capacity -------------------------------------------------------------------------

@pytest.mark.parametrize("tau, expected_f, expected_shortfall", [
    # More sway than the two tunnel thrusters' 0.8 N: they give their all, the main
    # propellers cancel their yaw and give the surge.
    ([0.5, 1.0, 0.3], [0.15, 0.35, 0.4, 0.4], [0.0, 0.2, 0.0]),
    # Asymmetric limits: full astern is only 2 x 0.5 N, full ahead 2 x 1.3 N.
    ([-1.5, 0.0, 0.0], [-0.5, -0.5, 0.0, 0.0], [-0.5, 0.0, 0.0]),
    ([3.0, 0.0, 0.0], [1.3, 1.3, 0.0, 0.0], [0.4, 0.0, 0.0]),
    # Sway astern: both tunnel thrusters at -0.2 N, and the port propeller at its -0.5 N
    # cannot cancel all their yaw; the rest is a weighted compromise of surge and yaw.
    ([0.0, -0.5, 0.0], [-0.5, 0.5 + 0.2 / 13, -0.2, -0.2], [-0.2 / 13, -0.1, 0.5 / 13]),
    ([3.0, 1.0, -1.0], None, None),
    ([-2.0, -1.0, 0.5], None, None),
    ([0.0, 0.0, 2.0], None, None),
])
def test_beyond_capacity_gives_the_best_force_within_the_limits(tau, expected_f, expected_shortfall):
    tau = np.array(tau)
    result = ALLOCATORS["eq69"].allocate(tau, LOWER, UPPER)
    assert not result.feasible
    assert_well_formed(result, T_EQ69, tau, LOWER, UPPER)
    cost = weighted_cost(T_EQ69, result.thrust_n, tau)
    _, reference_cost = bvls_reference(T_EQ69, tau, LOWER, UPPER)
    assert cost == pytest.approx(reference_cost, rel=1e-9, abs=1e-15)
    grid_cost = grid_search_cost(T_EQ69, tau, LOWER, UPPER)
    assert cost <= grid_cost + 1e-12  # nothing on the grid does better ...
    assert grid_cost <= cost + 1e-6   # ... and the refined grid gets close to it
    if expected_f is not None:
        np.testing.assert_allclose(result.thrust_n, expected_f, atol=1e-12)
        np.testing.assert_allclose(result.shortfall, expected_shortfall, atol=1e-12)


def test_yaw_weight_changes_how_an_infeasible_demand_is_shared():
    # Sway astern beyond capacity (the case above): surge and yaw errors are traded, and with
    # more weight on yaw, less of the yaw goes unmet and more of the surge.
    tau = np.array([0.0, -0.5, 0.0])
    heavy = ConstrainedAllocator(T_EQ69).allocate(tau, LOWER, UPPER)
    light = ConstrainedAllocator(T_EQ69, dof_weights=(1.0, 1.0, 0.1)).allocate(tau, LOWER, UPPER)
    assert not heavy.feasible and not light.feasible
    assert abs(heavy.shortfall[2]) < abs(light.shortfall[2])
    assert abs(heavy.shortfall[0]) > abs(light.shortfall[0])


@st.composite
def limits(draw, m, allow_unusual=False):
    """(lower, upper): asymmetric, sometimes 0 (no reverse / failed thruster) or infinite."""
    kind = st.sampled_from(["finite", "finite", "finite", "zero", "inf"])
    lower, upper = np.empty(m), np.empty(m)
    for i in range(m):
        lo_kind, hi_kind = draw(kind), draw(kind)
        lower[i] = {"finite": -draw(st.floats(1e-3, 5.0)), "zero": 0.0, "inf": -np.inf}[lo_kind]
        upper[i] = {"finite": draw(st.floats(1e-3, 5.0)), "zero": 0.0, "inf": np.inf}[hi_kind]
        if allow_unusual and draw(st.booleans()) and draw(st.booleans()):
            # a box that does not contain 0 (a thruster that must keep some thrust)
            a, b = sorted(draw(st.lists(st.floats(-3.0, 3.0), min_size=2, max_size=2)))
            lower[i], upper[i] = a, b
    return lower, upper


@st.composite
def problems(draw, allow_unusual=False):
    name = draw(st.sampled_from(tuple(CONFIGS)))
    m = CONFIGS[name].shape[1]
    lower, upper = draw(limits(m, allow_unusual))
    magnitude = draw(st.sampled_from([1e-3, 0.1, 1.0, 10.0, 1e3]))
    # Physical demands: zero or at least a micro-unit; subnormal forces only test rounding.
    component = st.one_of(st.just(0.0), st.floats(1e-6, 1.0), st.floats(-1.0, -1e-6))
    tau = magnitude * np.array(draw(st.lists(component, min_size=3, max_size=3)))
    return name, tau, lower, upper


@settings(max_examples=400, deadline=None, derandomize=True)
@given(problems())
def test_matches_scipy_bvls_on_random_problems(problem):
    name, tau, lower, upper = problem
    T = CONFIGS[name]
    result = ALLOCATORS[name].allocate(tau, lower, upper)
    assert_well_formed(result, T, tau, lower, upper)
    cost = weighted_cost(T, result.thrust_n, tau)
    f_ref, ref_cost = bvls_reference(T, tau, lower, upper)
    scale = float(np.sum(WEIGHTS * tau * tau)) + 1e-300
    assert abs(cost - ref_cost) <= 1e-9 * scale
    # The achieved force is unique at the optimum: J(f) - J* >= ||W^1/2 T (f - f*)||^2.
    tol = math.sqrt(1e-9 * scale) + 1e-9 * np.abs(tau).max()
    np.testing.assert_allclose(result.achieved_tau, T @ f_ref, atol=tol)
    if result.feasible:
        assert np.abs(result.shortfall).max() <= 1e-11 * (np.abs(tau).max() + np.abs(result.thrust_n).max())


@settings(max_examples=500, deadline=None, derandomize=True)
@given(problems(allow_unusual=True))
def test_never_exceeds_the_limits_and_never_nan(problem):
    name, tau, lower, upper = problem
    T = CONFIGS[name]
    result = ALLOCATORS[name].allocate(tau, lower, upper)
    assert_well_formed(result, T, tau, lower, upper)
    assert np.all(result.thrust_n >= lower) and np.all(result.thrust_n <= upper)  # even exactly
    # deterministic
    again = ALLOCATORS[name].allocate(tau, lower, upper)
    np.testing.assert_array_equal(again.thrust_n, result.thrust_n)


def test_failed_thruster_is_held_at_zero():
    lower, upper = LOWER.copy(), UPPER.copy()
    lower[3] = upper[3] = 0.0  # bow thruster out
    tau = np.array([0.2, 0.3, 0.1])
    result = ALLOCATORS["eq69"].allocate(tau, lower, upper)
    assert result.thrust_n[3] == 0.0
    # three thrusters left for three DOF: the exact solution, if within limits, is unique
    f = np.linalg.solve(T_EQ69[:, :3], tau)
    assert np.all((f >= lower[:3]) & (f <= upper[:3]))
    assert result.feasible
    np.testing.assert_allclose(result.thrust_n[:3], f, atol=1e-14)


def test_one_sided_infinite_limits():
    # Thrusters that cannot reverse but have no upper limit: pure yaw is impossible exactly
    # (it needs opposite thrusts on each pair), and the weighted compromise matches BVLS.
    lower, upper = np.zeros(4), np.full(4, np.inf)
    tau = np.array([0.0, 0.0, 1.0])
    result = ALLOCATORS["eq69"].allocate(tau, lower, upper)
    assert not result.feasible
    assert np.all(result.thrust_n >= 0.0)
    _, reference_cost = bvls_reference(T_EQ69, tau, lower, upper)
    assert weighted_cost(T_EQ69, result.thrust_n, tau) == pytest.approx(reference_cost, rel=1e-9)
    # With forward surge to spare, the same yaw is met exactly.
    tau = np.array([4.0, 2.0, 0.5])
    result = ALLOCATORS["eq69"].allocate(tau, lower, upper)
    assert result.feasible and np.all(result.thrust_n >= 0.0)
    np.testing.assert_allclose(result.achieved_tau, tau, atol=1e-13)


def test_does_not_modify_its_inputs_and_result_is_frozen():
    tau, lower, upper = np.array([0.5, 1.0, 0.3]), LOWER.copy(), UPPER.copy()
    result = ALLOCATORS["eq69"].allocate(tau, lower, upper)
    np.testing.assert_array_equal(tau, [0.5, 1.0, 0.3])
    np.testing.assert_array_equal(lower, LOWER)
    np.testing.assert_array_equal(upper, UPPER)
    with pytest.raises(dataclasses.FrozenInstanceError):
        result.feasible = True
    with pytest.raises(ValueError):
        result.thrust_n[0] = 0.0  # read-only


def test_accepts_lists():
    result = ALLOCATORS["eq69"].allocate([0.0, 0.6, 0.12], LOWER.tolist(), UPPER.tolist())
    np.testing.assert_allclose(result.thrust_n, [0.3, -0.3, 0.4, 0.2], atol=1e-14)


# -- 4. errors ----------------------------------------------------------------------------------

@pytest.mark.parametrize("tau, lower, upper", [
    ([np.nan, 0.0, 0.0], LOWER, UPPER),
    ([0.0, np.inf, 0.0], LOWER, UPPER),
    ([0.0, 0.0, -np.inf], LOWER, UPPER),
    ([0.0, 0.0, 0.0], [0.1, -0.5, -0.2, -0.2], [0.0, 1.3, 0.4, 0.4]),  # lower > upper
    ([0.0, 0.0, 0.0], [-0.5, -0.5, np.nan, -0.2], UPPER),
    ([0.0, 0.0, 0.0], LOWER, [1.3, np.nan, 0.4, 0.4]),
    ([0.0, 0.0, 0.0], [np.inf] * 4, [np.inf] * 4),  # empty box
    ([0.0, 0.0, 0.0], [-np.inf] * 4, [-np.inf] * 4),
    ([0.0, 0.0], LOWER, UPPER),  # wrong shapes
    ([0.0, 0.0, 0.0], LOWER[:3], UPPER[:3]),
    ([0.0, 0.0, 0.0], 0.0, 1.0),
])
def test_invalid_inputs_raise(tau, lower, upper):
    with pytest.raises(ValueError):
        ALLOCATORS["eq69"].allocate(np.array(tau), lower, upper)


@pytest.mark.parametrize("configuration, weights", [
    (np.ones((3, 4)), (1.0, 1.0, 4.0)),              # rank 1
    ([[1.0, 1.0, 0.0, 0.0], [0.0, 0.0, 1.0, 1.0], [1.0, 1.0, 1.0, 1.0]], (1.0, 1.0, 4.0)),  # rank 2
    (T_EQ69[:2], (1.0, 1.0, 4.0)),                   # not 3 rows
    (T_EQ69[:, :2], (1.0, 1.0, 4.0)),                # fewer than 3 thrusters
    (np.where(T_EQ69 == 0.5, np.nan, T_EQ69), (1.0, 1.0, 4.0)),
    (T_EQ69, (1.0, 0.0, 4.0)),
    (T_EQ69, (1.0, -1.0, 4.0)),
    (T_EQ69, (1.0, 1.0)),
    (T_EQ69, (1.0, np.inf, 1.0)),
])
def test_invalid_configuration_raises(configuration, weights):
    with pytest.raises(ValueError):
        ConstrainedAllocator(configuration, dof_weights=weights)


# -- 5. thrust limits and Cybership II's capacity ----------------------------------------------

def test_thrust_limits_by_hand():
    lower, upper = thrust_limits([2.0, 1.0], [1.0, 0.5], 3.0)
    np.testing.assert_array_equal(lower, [-9.0, -4.5])
    np.testing.assert_array_equal(upper, [18.0, 9.0])
    lower, upper = thrust_limits([2.0, 1.0, 0.0], [1.0, 0.0, 0.0], [np.inf, np.inf, np.inf])
    np.testing.assert_array_equal(lower, [-np.inf, 0.0, 0.0])
    np.testing.assert_array_equal(upper, [np.inf, np.inf, 0.0])
    assert not np.any(np.signbit(thrust_limits([1.0], [0.0], [0.0])[0]))  # +0, not -0
    lower, upper = thrust_limits(1.0, 1.0, [0.0, 2.0])
    np.testing.assert_array_equal(lower, [0.0, -4.0])


@pytest.mark.parametrize("forward, reverse, max_rps", [
    ([-1.0], [1.0], 1.0), ([1.0], [-1.0], 1.0), ([np.nan], [1.0], 1.0), ([np.inf], [1.0], 1.0),
    ([1.0], [1.0], -1.0), ([1.0], [1.0], np.nan),
])
def test_thrust_limits_rejects_bad_input(forward, reverse, max_rps):
    with pytest.raises(ValueError):
        thrust_limits(forward, reverse, max_rps)


def cybership_limits(max_rps=30.0, reverse_ratio=0.5):
    """Thrust limits from the configured K_T and D at the shaft-speed limit; reverse K_T is
    taken as half the forward one (an assumption of these tests: astern is weaker)."""
    t = load_config().thrusters
    gain = np.array(t.k_t) * 1024.0 * np.array(t.diameter_m) ** 4
    return thrust_limits(gain, reverse_ratio * gain, max_rps)


def test_cybership_tunnel_thruster_capacity():
    # K_T rho D^4 n^2 = 0.07 * 1024 * 0.05^4 * 30^2 = 0.4032 N
    tunnel = 0.07 * 1024.0 * 0.05**4 * 30.0**2
    assert tunnel == pytest.approx(0.4032, rel=1e-12)
    lower, upper = cybership_limits()
    assert upper[2] == pytest.approx(tunnel, rel=1e-12) and upper[3] == pytest.approx(tunnel, rel=1e-12)
    assert lower[2] == pytest.approx(-0.5 * tunnel, rel=1e-12)
    # main propellers: 0.08 * 1024 * 0.08^4 * 900 = 3.02 N
    assert upper[0] == pytest.approx(0.08 * 1024.0 * 0.08**4 * 900.0, rel=1e-12)


def test_cybership_pure_sway_of_one_newton_is_beyond_capacity():
    lower, upper = cybership_limits()
    tunnel = upper[2]
    alloc = ConstrainedAllocator(np.array(load_config().thrusters.configuration))
    result = alloc.allocate([0.0, 1.0, 0.0], lower, upper)
    assert not result.feasible
    assert_well_formed(result, T_EQ69, np.array([0.0, 1.0, 0.0]), lower, upper)
    # Both tunnel thrusters flat out (0.81 N of sway); the main propellers cancel their yaw
    # (0.7 m x 0.4032 N), which needs 1.41 N astern on one of them: within the 1.51 N it has.
    np.testing.assert_allclose(result.thrust_n[2:], [tunnel, tunnel], atol=1e-12)
    np.testing.assert_allclose(result.achieved_tau, [0.0, 2 * tunnel, 0.0], atol=1e-12)
    np.testing.assert_allclose(result.shortfall, [0.0, 1.0 - 2 * tunnel, 0.0], atol=1e-12)
    np.testing.assert_allclose(result.thrust_n[:2], [3.5 * tunnel, -3.5 * tunnel], atol=1e-12)
    # 0.8 N of sway is just within capacity.
    assert alloc.allocate([0.0, 0.8, 0.0], lower, upper).feasible


def test_grid_search_helper_finds_a_known_optimum():
    # Guard the reference itself: the unconstrained optimum inside a box is found to 1e-6.
    tau = T_EQ69 @ np.array([0.1, 0.2, -0.05, 0.1])
    assert grid_search_cost(T_EQ69, tau, LOWER, UPPER) < 1e-6


def test_least_norm_reference_agrees_with_a_scan_of_the_null_line():
    # Guard the NNLS reference on eq. 69 (one null dimension): scan the null line densely.
    tau = np.array([0.0, 0.6, 0.12])
    f0 = np.linalg.pinv(T_EQ69) @ tau
    null = np.linalg.svd(T_EQ69)[2][3]
    z = np.linspace(-2, 2, 400001)
    candidates = f0[None, :] + z[:, None] * null[None, :]
    ok = np.all((candidates >= LOWER) & (candidates <= UPPER), axis=1)
    best = candidates[ok][np.argmin(np.linalg.norm(candidates[ok], axis=1))]
    np.testing.assert_allclose(least_norm_exact_reference(T_EQ69, tau, LOWER, UPPER), best, atol=1e-4)


def test_all_free_set_operators_are_precomputed():
    # No factorisation happens on the control tick for m <= 8.
    for name, alloc in ALLOCATORS.items():
        assert len(alloc._ops) == 2 ** CONFIGS[name].shape[1]


# -- 6. the float entry point (the robust controller's, once a tick) ---------------------------

@settings(max_examples=400, deadline=None, derandomize=True)
@given(problems(allow_unusual=True))
def test_allocate_floats_is_allocate_to_rounding(problem):
    name, tau, lower, upper = problem
    allocator = ALLOCATORS[name]
    reference = allocator.allocate(tau, lower, upper)
    thrust, achieved, feasible = allocator.allocate_floats(tau.tolist(), lower.tolist(), upper.tolist())
    assert all(type(v) is float for v in thrust + achieved)
    assert feasible == reference.feasible
    f = np.array(thrust)
    assert np.all(f >= lower) and np.all(f <= upper)  # even exactly
    scale = np.abs(tau).max() + np.abs(reference.thrust_n).max() + 1e-300
    # The same method; only the products with T round differently (a few ulp).
    np.testing.assert_allclose(f, reference.thrust_n, rtol=0.0, atol=1e-12 * scale)
    np.testing.assert_allclose(achieved, reference.achieved_tau, rtol=0.0, atol=1e-12 * scale)


@pytest.mark.parametrize("tau, lower, upper", [
    ([np.nan, 0.0, 0.0], LOWER, UPPER),
    ([0.0, np.inf, 0.0], LOWER, UPPER),
    ([0.0, 0.0, 0.0], [0.1, -0.5, -0.2, -0.2], [0.0, 1.3, 0.4, 0.4]),  # lower > upper
    ([0.0, 0.0, 0.0], [-0.5, -0.5, np.nan, -0.2], UPPER),
    ([0.0, 0.0, 0.0], [np.inf] * 4, [np.inf] * 4),  # empty box
    ([0.0, 0.0], LOWER, UPPER),  # wrong sizes
    ([0.0, 0.0, 0.0], LOWER[:3], UPPER[:3]),
    ([0.0, 0.0, 0.0], 0.0, 1.0),
])
def test_allocate_floats_rejects_what_allocate_rejects(tau, lower, upper):
    as_list = (lambda v: v.tolist() if isinstance(v, np.ndarray) else v)
    with pytest.raises(ValueError):
        ALLOCATORS["eq69"].allocate_floats(as_list(tau), as_list(lower), as_list(upper))
