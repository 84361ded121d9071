"""Thrust allocation for fixed (non-rotatable) actuators: eq. 17, within thrust limits, saturation."""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np


class PseudoInverseAllocator:
    """tau_ac = T^T (T T^T)^-1 tau: the least-norm thrust vector that gives tau exactly."""

    def __init__(self, configuration: np.ndarray):
        self.configuration = np.asarray(configuration, dtype=float)
        self.pinv = self.configuration.T @ np.linalg.inv(self.configuration @ self.configuration.T)

    def allocate(self, tau: np.ndarray) -> np.ndarray:
        require_finite_demand(tau)
        return self.pinv @ tau


class NonFiniteDemand(ValueError):
    """A force demand with NaN or inf in it: a fault for the caller (zero thrust), never thrust."""


def require_finite_demand(tau) -> None:
    x, y, n = (float(v) for v in tau)
    if not (math.isfinite(x) and math.isfinite(y) and math.isfinite(n)):
        raise NonFiniteDemand(f"tau must be finite, got [{x}, {y}, {n}]")


def thrust_to_shaft_speed(thrust_n: np.ndarray, gain_n_per_rps2: np.ndarray) -> np.ndarray:
    """Invert T = gain |n| n, with gain = K_T rho D^4 (the known-thruster map)."""
    return np.sign(thrust_n) * np.sqrt(np.abs(thrust_n) / gain_n_per_rps2)


def saturate(n_rps: np.ndarray, limit_rps: float) -> tuple[np.ndarray, np.ndarray]:
    """Clip shaft speeds to +-limit; also return which thrusters were clipped.

    Non-finite commands become 0 and count as clipped: a thruster must never be sent NaN or inf,
    and the caller must hear that its demand was not met.
    """
    n_rps = np.asarray(n_rps, dtype=float)
    if n_rps.ndim == 1 and n_rps.size <= _SCALAR_SATURATE_MAX:
        # One float per thruster: a Python loop beats eight numpy calls, same values
        # (min/max of two floats are exact, as np.minimum/np.maximum are).
        out, clipped = [], []
        for n in n_rps.tolist():
            if not math.isfinite(n):
                out.append(0.0)
                clipped.append(True)
            else:
                out.append(min(max(n, -limit_rps), limit_rps))
                clipped.append(abs(n) > limit_rps)
        return np.array(out), np.array(clipped, dtype=bool)
    finite = np.isfinite(n_rps)
    n = np.where(finite, n_rps, 0.0)
    clipped = ~finite | (np.abs(n) > limit_rps)
    return np.minimum(np.maximum(n, -limit_rps), limit_rps), clipped


_SCALAR_SATURATE_MAX = 16  # thrusters; larger arrays take the vectorised path


# --------------------------------------------------------------------------------------------
# Allocation within per-thruster thrust limits
# --------------------------------------------------------------------------------------------

@dataclass(frozen=True, slots=True)
class Allocation:
    """The result of one `ConstrainedAllocator.allocate` call (the arrays are read-only).

    thrust_n:     (m,) per-thruster thrust, N; always within the limits it was given.
    achieved_tau: (3,) T @ thrust_n = [X N, Y N, N N m], the force the vessel gets.
    feasible:     the demand was met exactly (to rounding) within the limits.
    shortfall:    (3,) tau - achieved_tau; zero to rounding when feasible.
    """

    thrust_n: np.ndarray
    achieved_tau: np.ndarray
    feasible: bool
    shortfall: np.ndarray


def thrust_limits(gain_forward_n_per_rps2, gain_reverse_n_per_rps2, max_rps) -> tuple[np.ndarray, np.ndarray]:
    """Per-thruster thrust limits (lower_n, upper_n) at the shaft-speed limit.

    Thrust is gain_forward * n^2 ahead and -gain_reverse * n^2 astern (gain = K_T rho D^4; the
    reverse K_T is usually smaller), so |n| <= max_rps gives
    [-gain_reverse * max_rps^2, +gain_forward * max_rps^2]. The arguments broadcast (one value
    per thruster, or one for all). Gains must be finite and >= 0; max_rps >= 0, may be inf
    (the limit is then -inf / +inf, except that a zero gain gives exactly 0).
    """
    forward, reverse, n = np.broadcast_arrays(np.asarray(gain_forward_n_per_rps2, dtype=float),
                                              np.asarray(gain_reverse_n_per_rps2, dtype=float),
                                              np.asarray(max_rps, dtype=float))
    if not (np.all(np.isfinite(forward)) and np.all(np.isfinite(reverse))
            and np.all(forward >= 0.0) and np.all(reverse >= 0.0)):
        raise ValueError("thruster gains must be finite and >= 0")
    if not np.all(n >= 0.0):  # also rejects NaN
        raise ValueError("max_rps must be >= 0 (inf allowed)")
    n2 = n * n
    lower, upper = np.zeros(n.shape), np.zeros(n.shape)
    np.multiply(forward, n2, out=upper, where=forward != 0.0)  # 0 gain at inf rps stays 0, not NaN
    np.multiply(-reverse, n2, out=lower, where=reverse != 0.0)
    return lower, upper


_INF = math.inf


def _sized(values, n: int) -> bool:
    return hasattr(values, "__len__") and len(values) == n


class ConstrainedAllocator:
    """Thrust allocation within per-thruster limits lower_n <= f <= upper_n, lexicographically:

    1. If some f within the limits gives T f = tau exactly, return the one with the smallest
       ||f||. If the pseudo-inverse f0 = T^T (T T^T)^-1 tau (eq. 17) is within the limits,
       that is f0, bit for bit what `PseudoInverseAllocator` returns. Otherwise the exact
       solutions are f0 + N z (N an orthonormal basis of the null space of T; f0 is orthogonal
       to it, so ||f||^2 = ||f0||^2 + ||z||^2). With one spare thruster (m = 4, Cybership II)
       z is a scalar, the z that keep every thruster within its limits form an interval, and
       the answer is the point of that interval nearest 0. With more spare thrusters the solver
       of step 2 finds it, and it is then polished to an exact solution.
    2. Otherwise (demand beyond capacity): minimise sum_d w_d (T f - tau)_d^2 over the box and,
       among the minimisers, take the smallest ||f||; `feasible` is False.

    Step 2 is an exact primal active-set method for bounded least squares, with a tiny
    Tikhonov term (`REGULARISATION` of ||W^1/2 T||_2^2 times ||f||^2) that makes the problem
    strictly convex, so that iterates, multipliers and the answer are unique. At the end the
    free thrusters are recomputed without the term (minimum-norm least squares for the final
    active set), so the objective is the exact optimum and the tie-break the minimum norm. The
    solve operator of every free set depends only on T and the weights, so all 2^m of them are
    precomputed (m <= 8; lazily above that), and an iteration is a few 3-vector products in
    plain Python: for m <= 8 that beats numpy's per-call overhead, and scipy (not a runtime
    dependency) is not needed. Typically 1-4 iterations.

    dof_weights weigh the squared force error in [X, Y, N]. Surge and sway errors are in N but
    the yaw error in N m, and Cybership II's lever arms are at most 0.5 m (eq. 69), so yaw
    moments are small numbers: 0.1 N m is a fifth of what the bow thruster makes at full 0.4 N.
    With unit weights a beyond-capacity allocation would give up yaw far too cheaply; 4 =
    (1 / 0.5 m)^2 prices a yaw error like the force error that would cause it at the bow
    thruster's 0.5 m arm. The robust controller uses 1e4 (robust.allocation_yaw_weight): the
    heading first, because a hull turned beam-on to the current cannot be held by any
    allocation (docs/robust_controller.md). Only beyond-capacity allocations depend on the
    weights; the class's own default stays the neutral 4.
    """

    #: "Exactly": a demand that misses the capacity boundary by less than this (relative) is met.
    FEASIBILITY_RTOL = 1e-12
    #: Tikhonov term of the bounded least squares, relative to ||W^1/2 T||_2^2.
    REGULARISATION = 1e-9
    _PRECOMPUTE_MAX_THRUSTERS = 8

    def __init__(self, configuration, dof_weights=(1.0, 1.0, 4.0)):
        T = np.array(configuration, dtype=float)
        if T.ndim != 2 or T.shape[0] != 3 or T.shape[1] < 3:
            raise ValueError(f"thrust configuration must be 3 x m with m >= 3, got shape {T.shape}")
        if not np.all(np.isfinite(T)):
            raise ValueError("thrust configuration must be finite")
        weights = np.array(dof_weights, dtype=float)
        if weights.shape != (3,) or not np.all(np.isfinite(weights)) or not np.all(weights > 0.0):
            raise ValueError(f"dof_weights must be 3 finite positive numbers, got {dof_weights!r}")
        m = T.shape[1]
        _, s, vt = np.linalg.svd(T)
        if s[-1] <= s[0] * m * np.finfo(float).eps:
            raise ValueError("thrust configuration must have rank 3 (surge, sway and yaw controllable)")
        T.flags.writeable = False

        self.configuration = T
        self.dof_weights = weights
        self.n_thrusters = m
        #: orthonormal basis (columns) of the null space of T: thrust changes that change no force
        self.null_space = vt[3:].T.copy()
        # Same expression as PseudoInverseAllocator, so that unsaturated results are identical.
        self._pinv = T.T @ np.linalg.inv(T @ T.T)
        self._pinv_rows = tuple(tuple(row) for row in self._pinv.tolist())
        self._t_cols = tuple(tuple(col) for col in T.T.tolist())

        if m == 4:
            n = self.null_space[:, 0]
            moves = np.abs(n) > 1e-12 * np.max(np.abs(n))  # else: thruster not in the null space
            self._null_line = tuple((float(n_i), 1.0 / float(n_i) if mv else 0.0, bool(mv))
                                    for n_i, mv in zip(n, moves))

        self._sqrt_w = tuple(math.sqrt(w) for w in weights)
        A = np.sqrt(weights)[:, None] * T  # the weighted problem: ||A f - b||^2 with b = sqrt(w) tau
        self._A = A
        self._eps = self.REGULARISATION * float(np.linalg.norm(A, 2)) ** 2
        self._a_cols = tuple(tuple(float(x) for x in A[:, i]) for i in range(m))
        self._a_norm_inf = float(np.max(np.sum(np.abs(A), axis=1)))
        self._h_norm_inf = float(np.max(np.sum(np.abs(A.T @ A), axis=1))) + self._eps
        self._ops: dict[int, tuple] = {}
        if m <= self._PRECOMPUTE_MAX_THRUSTERS:
            for key in range(1 << m):
                self._free_set_operators(key)
        self._max_iterations = 6 * m + 20

    # -- public --------------------------------------------------------------------------------

    def allocate(self, tau, lower_n, upper_n) -> Allocation:
        """Thrust within [lower_n, upper_n] whose force is closest to tau (see the class doc).

        tau = [X N, Y N, N N m] must be finite. lower_n and upper_n are (m,) arrays with
        lower_n <= upper_n; entries may be infinite (lower_n = -inf, upper_n = +inf: no limit),
        lower_n == upper_n holds a thruster (0, 0 for a failed one), and 0 need not be inside.
        Raises ValueError on malformed input; never returns NaN or a thrust outside the limits.
        """
        m = self.n_thrusters
        tau = np.asarray(tau, dtype=float)
        lower = np.asarray(lower_n, dtype=float)
        upper = np.asarray(upper_n, dtype=float)
        if tau.shape != (3,):
            raise ValueError(f"tau must have shape (3,), got {tau.shape}")
        if lower.shape != (m,) or upper.shape != (m,):
            raise ValueError(f"thrust limits must have shape ({m},), got {lower.shape} and {upper.shape}")
        require_finite_demand(tau)
        t = tau.tolist()
        lo, hi = lower.tolist(), upper.tolist()
        for l_i, u_i in zip(lo, hi):
            if not (l_i <= u_i and l_i < _INF and u_i > -_INF):  # (NaN fails every comparison)
                raise ValueError(f"thrust limits need lower <= upper, lower < inf and upper > -inf; "
                                 f"got {lower} and {upper}")

        f0 = self._pinv @ tau
        f0l = f0.tolist()
        if all(l_i <= x <= u_i for l_i, x, u_i in zip(lo, f0l, hi)):
            return self._result(tau, f0, True)
        f, feasible = self._beyond_pseudo_inverse(t, f0l, lo, hi)
        return self._result(tau, np.array(f), feasible)

    def allocate_floats(self, tau, lower_n, upper_n) -> tuple[list, list, bool]:
        """`allocate` for a caller that works in floats (a control loop at 100 Hz, where numpy's
        per-call overhead costs more than the arithmetic): tau a sequence of 3 floats, the
        limits sequences of m floats. Returns (thrust_n, achieved_tau, feasible) as lists. The
        products with T are summed in plain floats, so the answer equals `allocate`'s to a few
        ulp (numpy's matrix-vector products round differently), not bit for bit."""
        m = self.n_thrusters
        if not (_sized(tau, 3) and _sized(lower_n, m) and _sized(upper_n, m)):
            raise ValueError(f"tau must have 3 entries and the thrust limits {m} each, got {tau!r}, "
                             f"{lower_n!r} and {upper_n!r}")
        t0, t1, t2 = tau
        if not (-_INF < t0 < _INF and -_INF < t1 < _INF and -_INF < t2 < _INF):  # (NaN fails)
            raise NonFiniteDemand(f"tau must be finite, got [{t0}, {t1}, {t2}]")
        f, inside = [], True
        for (a, b, c), l_i, u_i in zip(self._pinv_rows, lower_n, upper_n):
            if not (l_i <= u_i and l_i < _INF and u_i > -_INF):
                raise ValueError(f"thrust limits need lower <= upper, lower < inf and upper > -inf; "
                                 f"got {list(lower_n)} and {list(upper_n)}")
            x = a * t0 + b * t1 + c * t2
            inside = inside and l_i <= x <= u_i
            f.append(x)
        feasible = True
        if not inside:
            f, feasible = self._beyond_pseudo_inverse((t0, t1, t2), f, list(lower_n), list(upper_n))
        x = y = n = 0.0
        for (c0, c1, c2), f_i in zip(self._t_cols, f):
            x += c0 * f_i
            y += c1 * f_i
            n += c2 * f_i
        return f, [x, y, n], feasible

    # -- internals -----------------------------------------------------------------------------

    def _beyond_pseudo_inverse(self, tau, f0, lo, hi) -> tuple[list, bool]:
        """f0 leaves the box: the least-norm exact solution within it, else the least squares."""
        if self.n_thrusters == 4:
            f = self._along_null_line(f0, lo, hi)
            if f is not None:
                return f, True
        return self._bounded_least_squares(tau, f0, lo, hi)

    def _result(self, tau, f, feasible) -> Allocation:
        achieved = self.configuration @ f
        shortfall = tau - achieved
        f.flags.writeable = False
        achieved.flags.writeable = False
        shortfall.flags.writeable = False
        return Allocation(f, achieved, feasible, shortfall)

    def _along_null_line(self, f0, lo, hi):
        """One spare thruster: the least-norm exact solution f0 + n z within the box, or None."""
        z_lo, z_hi = -_INF, _INF
        for x, l_i, u_i, (_, inv, moves) in zip(f0, lo, hi, self._null_line):
            if moves:
                a, b = (l_i - x) * inv, (u_i - x) * inv
                if a > b:
                    a, b = b, a
                if a > z_lo:
                    z_lo = a
                if b < z_hi:
                    z_hi = b
            elif not l_i <= x <= u_i:
                return None
        if z_lo <= z_hi:
            z = min(max(0.0, z_lo), z_hi)
        elif z_lo - z_hi <= self.FEASIBILITY_RTOL * (abs(z_lo) + abs(z_hi) + max(map(abs, f0))):
            z = 0.5 * (z_lo + z_hi)  # empty only by rounding: the demand is on the capacity boundary
        else:
            return None
        return [min(max(x + n_i * z, l_i), u_i)
                for x, l_i, u_i, (n_i, _, _) in zip(f0, lo, hi, self._null_line)]

    def _free_set_operators(self, key: int):
        """For the free set `key` (bit i set = thruster i free): (indices, M_reg, M_exact).

        With the other thrusters fixed, the free thrusts minimising ||A_F f_F - r||^2 +
        eps ||f_F||^2 are M_reg r, and the minimum-norm minimisers of ||A_F f_F - r||^2 are
        M_exact r (the pseudo-inverse of A_F). Both come from one SVD, stable at any rank. Rows
        are tuples of 3 floats.
        """
        ops = self._ops.get(key)
        if ops is None:
            idx = tuple(i for i in range(self.n_thrusters) if key >> i & 1)
            if not idx:
                ops = ((), (), ())
            else:
                u, s, vt = np.linalg.svd(self._A[:, list(idx)], full_matrices=False)
                keep = s > s[0] * max(3, len(idx)) * np.finfo(float).eps
                inv_exact = np.where(keep, 1.0 / np.where(keep, s, 1.0), 0.0)
                m_reg = (vt.T * (s / (s * s + self._eps))) @ u.T
                m_exact = (vt.T * inv_exact) @ u.T
                ops = (idx, tuple(map(tuple, m_reg.tolist())), tuple(map(tuple, m_exact.tolist())))
            self._ops[key] = ops
        return ops

    def _residual_fixed(self, b, f, work):
        """r = b - sum over held thrusters i of A[:, i] f_i."""
        r0, r1, r2 = b
        for (c0, c1, c2), x, held in zip(self._a_cols, f, work):
            if held:
                r0 -= c0 * x
                r1 -= c1 * x
                r2 -= c2 * x
        return r0, r1, r2

    def _residual(self, b, f):
        """A f - b."""
        e0, e1, e2 = -b[0], -b[1], -b[2]
        for (c0, c1, c2), x in zip(self._a_cols, f):
            e0 += c0 * x
            e1 += c1 * x
            e2 += c2 * x
        return e0, e1, e2

    def _bounded_least_squares(self, tau, f0, lo, hi):
        """min ||A f - b||^2 + eps ||f||^2 over the box (primal active set), then polish.

        The working set holds the thrusters kept at a bound. Each iteration solves for the free
        ones with the held ones fixed; if that solution leaves the box, step towards it until
        the first bound blocks (that thruster joins the working set); if not, take it and
        release the held bound whose multiplier has the wrong sign, or stop if none has.
        Returns (f as a list, feasible). f is within the box exactly.
        """
        m, eps, cols = self.n_thrusters, self._eps, self._a_cols
        b = tuple(w * x for w, x in zip(self._sqrt_w, tau))
        f = [min(max(x, l_i), u_i) for x, l_i, u_i in zip(f0, lo, hi)]
        fixed = [l_i == u_i for l_i, u_i in zip(lo, hi)]
        work = [fx or x != y for fx, x, y in zip(fixed, f, f0)]
        key = sum(1 << i for i in range(m) if not work[i])
        g_tol = 1e-12 * (self._h_norm_inf * max(map(abs, f))
                         + self._a_norm_inf * max(abs(b[0]), abs(b[1]), abs(b[2])))

        for _ in range(self._max_iterations):
            idx, m_reg, _ = self._ops.get(key) or self._free_set_operators(key)
            r0, r1, r2 = self._residual_fixed(b, f, work)
            target = [p0 * r0 + p1 * r1 + p2 * r2 for p0, p1, p2 in m_reg]
            alpha, blocking, bound = 1.0, -1, 0.0
            for i, t in zip(idx, target):
                if t > hi[i]:
                    ratio, edge = (hi[i] - f[i]) / (t - f[i]), hi[i]
                elif t < lo[i]:
                    ratio, edge = (lo[i] - f[i]) / (t - f[i]), lo[i]
                else:
                    continue
                if blocking < 0 or ratio < alpha:
                    alpha, blocking, bound = ratio, i, edge
            if blocking >= 0:
                alpha = max(alpha, 0.0)
                for i, t in zip(idx, target):
                    f[i] = min(max(f[i] + alpha * (t - f[i]), lo[i]), hi[i])
                f[blocking] = bound
                work[blocking] = True
                key &= ~(1 << blocking)
                continue
            for i, t in zip(idx, target):
                f[i] = t
            # Multipliers of the held bounds: the gradient g = A^T (A f - b) + eps f must push
            # each held thruster into its bound (g >= 0 at a lower bound, <= 0 at an upper one).
            e0, e1, e2 = self._residual(b, f)
            release, worst = -1, -g_tol
            for i in range(m):
                if work[i] and not fixed[i]:
                    c0, c1, c2 = cols[i]
                    g = c0 * e0 + c1 * e1 + c2 * e2 + eps * f[i]
                    lam = -g if f[i] >= hi[i] else g
                    if lam < worst:
                        release, worst = i, lam
            if release < 0:
                break
            work[release] = False
            key |= 1 << release

        # Polish: the same active set without the regularisation (minimum-norm least squares).
        idx, _, m_exact = self._ops.get(key) or self._free_set_operators(key)
        e = self._residual(b, f)
        cost = e[0] * e[0] + e[1] * e[1] + e[2] * e[2]
        if idx:
            r0, r1, r2 = self._residual_fixed(b, f, work)
            target = [p0 * r0 + p1 * r1 + p2 * r2 for p0, p1, p2 in m_exact]
            slack = 1e-9 * (max(map(abs, target)) + max(map(abs, f)))
            if all(lo[i] - slack <= t <= hi[i] + slack for i, t in zip(idx, target)):
                polished = list(f)
                for i, t in zip(idx, target):
                    polished[i] = min(max(t, lo[i]), hi[i])
                ep = self._residual(b, polished)
                cost_p = ep[0] * ep[0] + ep[1] * ep[1] + ep[2] * ep[2]
                if cost_p <= cost:
                    f, cost = polished, cost_p
        scale = math.sqrt(b[0] * b[0] + b[1] * b[1] + b[2] * b[2]) + self._a_norm_inf * max(map(abs, f))
        return f, math.sqrt(cost) <= self.FEASIBILITY_RTOL * scale
