"""The known-input Kalman filter of `InputKalmanEstimator`, run as three 3-state filters.

`InputKalmanEstimator` (autopilot/estimation/filterpy_reference.py) is the reference: filterpy's `KalmanFilter` on
[x, y, psi, x_dot, y_dot, psi_dot, b_x, b_y, b_psi] with the commanded acceleration as input.
Its F, B and Q only couple each axis's position, rate and bias with each other, its
measurements (position with the Remark 2 quotient, heading) each see one axis, R is diagonal
and every prior P is diagonal. So P stays block-diagonal for ever (the cross-axis entries are
exact zeros in filterpy too) and the 9-state filter *is* three independent filters on
(x, x_dot, b_x), (y, y_dot, b_y), (psi, psi_dot, b_psi). This class runs them with each 3x3
covariance as six floats and the equations written out: the same filter as the daemon's
default estimator (for the robust controller) without filterpy's general 9x9 matrix code.

It is not bit-identical to filterpy (a different but equivalent order of floating-point
operations): tests/test_decoupled_input_kalman.py runs both on long random sequences and
requires agreement to 1e-12 (relative).

Update forms used (per axis, prior covariance [[aa, ab, ac], [ab, bb, bc], [ac, bc, cc]] on
[position, rate, bias]):
- position and rate measured together, R = diag(r_p, r_v): with S = [[aa + r_p, ab],
  [ab, bb + r_v]], the measured 2x2 block is as in DecoupledKalmanEstimator (P+ = R S^-1 P),
  the bias row's gain is k = [ac, bc] S^-1, its covariance with the measured pair k R and its
  variance cc - k . [ac, bc];
- position alone (a first fix, headings), variance r: K = [aa, ab, ac] / (aa + r) and
  P+ = P - K [aa, ab, ac], with the position row written as r [aa, ab, ac] / (aa + r).
These equal filterpy's Joseph form for the optimal gain in exact arithmetic and avoid the
cancellation of P - K S K^T in the measured entries (a prior of 1e6 m^2 meets 1e-4 m^2 fixes).
"""
from __future__ import annotations

import math

import numpy as np

from autopilot.estimation.common import (
    DEFAULT_BIAS_STD_MPS2,
    DEFAULT_YAW_BIAS_STD_RADPS2,
    RESET_BIAS_STD_MPS2,
    RESET_SPEED_STD_MPS,
    RESET_YAW_BIAS_STD_RADPS2,
    RESET_YAW_RATE_STD_RADPS,
    UNKNOWN_HEADING_STD_RAD,
    UNKNOWN_POSITION_STD_M,
    checked_pose,
    input_state,
    input_variance,
    is_float_vector,
)
from autopilot.estimation.decoupled import PerAxisFixes
from autopilot.messages import NavState

_X, _Y, _PSI = 0, 1, 2
_AXES = (_X, _Y, _PSI)
_INF = math.inf


class DecoupledInputKalmanEstimator(PerAxisFixes):
    """Same constructor, methods and results as `InputKalmanEstimator`; per-axis scalar arithmetic.

    Per axis i (x, y, psi): position p[i], rate v[i], bias acceleration b[i]; covariance
    [[paa, pab, pac], [pab, pbb, pbc], [pac, pbc, pcc]] (a = position, b = rate, c = bias), each
    entry a list of three floats as in DecoupledKalmanEstimator.
    """

    def __init__(self, position_std_m: float, heading_std_rad: float, accel_std_mps2: float,
                 yaw_accel_std_radps2: float, velocity_meas_std_mps: float,
                 bias_std_mps2_per_sqrt_s: float = DEFAULT_BIAS_STD_MPS2,
                 yaw_bias_std: float = DEFAULT_YAW_BIAS_STD_RADPS2) -> None:
        self.position_std_m = float(position_std_m)
        self.heading_std_rad = float(heading_std_rad)
        self.velocity_meas_std_mps = float(velocity_meas_std_mps)
        self.bias_std_mps2_per_sqrt_s = float(bias_std_mps2_per_sqrt_s)
        self.yaw_bias_std = float(yaw_bias_std)
        self.rejected_samples = 0
        # White-acceleration (q_a) and white-jerk (q_b) intensities per axis, as in InputKalmanEstimator.
        self._q_a = [float(accel_std_mps2) ** 2, float(accel_std_mps2) ** 2, float(yaw_accel_std_radps2) ** 2]
        self._q_b = [self.bias_std_mps2_per_sqrt_s ** 2] * 2 + [self.yaw_bias_std ** 2]
        self._pos_var_m2 = self.position_std_m ** 2
        self._psi_var_rad2 = self.heading_std_rad ** 2
        # Cached model for one step T (rebuilt beyond DT_REL_TOL, as InputKalmanEstimator does):
        # the step, T^2/2 (F's and B's second-order entries) and per axis the six entries of Q.
        self._dt_model_s = math.nan
        self._f_dt_s = 0.0
        self._f_half_dt2_s2 = 0.0
        self._q_aa = [0.0] * 3
        self._q_ab = [0.0] * 3
        self._q_ac = [0.0] * 3
        self._q_bb = [0.0] * 3
        self._q_bc = [0.0] * 3
        self._q_cc = [0.0] * 3
        self._vel_var = 0.0          # quotient variance for the fix interval _dt_R_s
        self._dt_R_s = math.nan
        self._t_s: float | None = None
        self._last_fix: tuple[float, float, float] | None = None  # (t_s, x_n_m, y_e_m)
        self._u = [0.0, 0.0, 0.0]   # commanded acceleration, zero-order hold
        self._u_var = None          # its variance per axis ((m/s^2)^2 * 1 s), None: exact
        self._set_prior((0.0, 0.0, 0.0), [UNKNOWN_POSITION_STD_M ** 2] * 2 + [UNKNOWN_HEADING_STD_RAD ** 2])

    def _set_prior(self, pose, pose_var) -> None:
        """Pose with the given variances; zero rate and bias with the reset variances."""
        self.p = list(pose)
        self.v = [0.0, 0.0, 0.0]
        self.b = [0.0, 0.0, 0.0]
        self.paa = list(pose_var)
        self.pab = [0.0, 0.0, 0.0]
        self.pac = [0.0, 0.0, 0.0]
        self.pbb = [RESET_SPEED_STD_MPS ** 2] * 2 + [RESET_YAW_RATE_STD_RADPS ** 2]
        self.pbc = [0.0, 0.0, 0.0]
        self.pcc = [RESET_BIAS_STD_MPS2 ** 2] * 2 + [RESET_YAW_BIAS_STD_RADPS2 ** 2]

    def reset(self, t_s: float, eta) -> None:
        """Start at a known pose [x_n_m, y_e_m, psi_rad] with zero velocity, bias and input
        (see `InputKalmanEstimator.reset` for why the input is cleared)."""
        self._set_prior(checked_pose(t_s, eta), [self._pos_var_m2, self._pos_var_m2, self._psi_var_rad2])
        self._u = [0.0, 0.0, 0.0]
        self._u_var = None
        self._t_s = float(t_s)
        self._last_fix = None

    def set_input(self, accel_ned, accel_std_ned=None) -> None:
        """Commanded acceleration [a_x m/s^2, a_y m/s^2, a_psi rad/s^2] in the local frame, held
        until the next call, and optionally its 1-sigma error per axis; a non-finite value or a
        negative error is rejected and counted (see `InputKalmanEstimator.set_input`)."""
        a_x, a_y, a_psi = accel_ned.tolist() if is_float_vector(accel_ned) else (float(v) for v in accel_ned)
        if not (-_INF < a_x < _INF and -_INF < a_y < _INF and -_INF < a_psi < _INF):  # (NaN fails)
            self.rejected_samples += 1
            return
        var = input_variance(accel_std_ned)
        if var is False:
            self.rejected_samples += 1
            return
        self._u = [a_x, a_y, a_psi]
        self._u_var = var

    def bias(self) -> np.ndarray:
        """Copy of the bias estimate [b_x m/s^2, b_y m/s^2, b_psi rad/s^2] (local frame)."""
        return np.array(self.b)

    # -- propagation ---------------------------------------------------------------------------
    def predict(self, t_s: float) -> None:
        """Propagate to t_s under the held input; a non-positive step is a no-op."""
        dt_s = self._step_s(t_s)
        if dt_s is None:
            return
        if self._model_changed(dt_s):
            self._rebuild_model(dt_s)
        T, h = self._f_dt_s, self._f_half_dt2_s2
        p, v, b, u = self.p, self.v, self.b, self._u
        paa, pab, pac, pbb, pbc, pcc = self.paa, self.pab, self.pac, self.pbb, self.pbc, self.pcc
        q_aa, q_ab, q_ac = self._q_aa, self._q_ab, self._q_ac
        q_bb, q_bc, q_cc = self._q_bb, self._q_bc, self._q_cc
        u_var = self._u_var
        if u_var is not None:
            t3_3, t2_2 = T * T * T / 3.0, T * T / 2.0
        for i in _AXES:
            aa, ab, ac, bb, bc, cc = paa[i], pab[i], pac[i], pbb[i], pbc[i], pcc[i]
            # F P F^T + Q with F = [[1, T, h], [0, 1, T], [0, 0, 1]]: first the rows of F P
            # (position row *_p, rate row *_v), then times F^T.
            a_p, b_p, c_p = aa + T * ab + h * ac, ab + T * bb + h * bc, ac + T * bc + h * cc
            b_v, c_v = bb + T * bc, bc + T * cc
            paa[i] = a_p + T * b_p + h * c_p + q_aa[i]
            pab[i] = b_p + T * c_p + q_ab[i]
            pac[i] = c_p + q_ac[i]
            pbb[i] = b_v + T * c_v + q_bb[i]
            pbc[i] = c_v + q_bc[i]
            pcc[i] = cc + q_cc[i]
            if u_var is not None:  # the input's own error: more white acceleration this step
                q = u_var[i]
                paa[i] += q * t3_3
                pab[i] += q * t2_2
                pbb[i] += q * T
            # x <- F x + B u with B = [h, T, 0]: input and bias act alike
            accel = b[i] + u[i]
            p[i] += T * v[i] + h * accel
            v[i] += T * accel
        self._t_s = t_s

    def _rebuild_model(self, dt_s: float) -> None:
        """T, T^2/2 and Q(T) = q_a [[T^3/3, T^2/2, 0], [T^2/2, T, 0], [0, 0, 0]]
        + q_b [[T^5/20, T^4/8, T^3/6], [T^4/8, T^3/3, T^2/2], [T^3/6, T^2/2, T]] per axis."""
        t2, t3 = dt_s * dt_s, dt_s ** 3
        t4, t5 = dt_s ** 4, dt_s ** 5
        q_a, q_b = self._q_a, self._q_b
        self._q_aa = [q_a[i] * t3 / 3.0 + q_b[i] * t5 / 20.0 for i in _AXES]
        self._q_ab = [q_a[i] * t2 / 2.0 + q_b[i] * t4 / 8.0 for i in _AXES]
        self._q_ac = [q_b[i] * t3 / 6.0 for i in _AXES]
        self._q_bb = [q_a[i] * dt_s + q_b[i] * t3 / 3.0 for i in _AXES]
        self._q_bc = [q_b[i] * t2 / 2.0 for i in _AXES]
        self._q_cc = [q_b[i] * dt_s for i in _AXES]
        self._f_dt_s = dt_s
        self._f_half_dt2_s2 = 0.5 * t2
        self._dt_model_s = dt_s

    # -- measurements (update_position, update_heading: PerAxisFixes) ----------------------------
    def _update_position_rate(self, i: int, z_p: float, z_v: float, r_p: float, r_v: float) -> None:
        aa, ab, ac, bb, bc, cc = self.paa[i], self.pab[i], self.pac[i], self.pbb[i], self.pbc[i], self.pcc[i]
        y_p, y_v = z_p - self.p[i], z_v - self.v[i]
        s_a, s_b = aa + r_p, bb + r_v
        inv_det = 1.0 / (s_a * s_b - ab * ab)
        m_a = (aa * s_b - ab * ab) * inv_det  # K[0, 0]; also P+[0, 0] / r_p
        m_b = (bb * s_a - ab * ab) * inv_det  # K[1, 1]; also P+[1, 1] / r_v
        ab_over = ab * inv_det
        k_cp = (ac * s_b - bc * ab) * inv_det  # the bias row of K = P H^T S^-1
        k_cv = (bc * s_a - ac * ab) * inv_det
        self.p[i] += m_a * y_p + (ab_over * r_p) * y_v
        self.v[i] += (ab_over * r_v) * y_p + m_b * y_v
        self.b[i] += k_cp * y_p + k_cv * y_v
        self.paa[i] = r_p * m_a
        self.pab[i] = r_p * r_v * ab_over
        self.pbb[i] = r_v * m_b
        self.pac[i] = k_cp * r_p
        self.pbc[i] = k_cv * r_v
        self.pcc[i] = cc - (k_cp * ac + k_cv * bc)

    def _update_position_only(self, i: int, z_p: float, r_p: float) -> None:
        aa, ab, ac = self.paa[i], self.pab[i], self.pac[i]
        inv_s = 1.0 / (aa + r_p)
        y = z_p - self.p[i]
        k_a, k_b, k_c = aa * inv_s, ab * inv_s, ac * inv_s
        self.p[i] += k_a * y
        self.v[i] += k_b * y
        self.b[i] += k_c * y
        self.paa[i] = aa * r_p * inv_s
        self.pab[i] = ab * r_p * inv_s
        self.pac[i] = ac * r_p * inv_s
        self.pbb[i] -= k_b * ab
        self.pbc[i] -= k_b * ac
        self.pcc[i] -= k_c * ac

    # -- output ------------------------------------------------------------------------------------
    def state(self, t_s: float) -> NavState:
        """The estimate at t_s, extrapolated under input plus bias (never backwards); no mutation."""
        return input_state(self._t_s, t_s, self.p, self.v, self.b, self._u)

    @property
    def state_vector(self) -> np.ndarray:
        """[x, y, psi, x_dot, y_dot, psi_dot, b_x, b_y, b_psi], laid out as InputKalmanEstimator's."""
        return np.array([*self.p, *self.v, *self.b])

    @property
    def covariance(self) -> np.ndarray:
        """The 9x9 covariance InputKalmanEstimator would hold (zeros between the axes)."""
        cov = np.zeros((9, 9))
        for i in _AXES:
            p, v, b = i, i + 3, i + 6
            cov[p, p], cov[v, v], cov[b, b] = self.paa[i], self.pbb[i], self.pcc[i]
            cov[p, v] = cov[v, p] = self.pab[i]
            cov[p, b] = cov[b, p] = self.pac[i]
            cov[v, b] = cov[b, v] = self.pbc[i]
        return cov
