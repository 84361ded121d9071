"""The constant-velocity Kalman filter of `KalmanEstimator`, run as three 2-state filters.

`KalmanEstimator` (autopilot/estimation/filterpy_reference.py) is the reference: filterpy's `KalmanFilter` on
[x, y, psi, x_dot, y_dot, psi_dot]. Its F and Q only couple each axis's position with its own
rate, its measurements (position with the Remark 2 quotient, heading) each see one axis, R is
diagonal and every prior P is diagonal. So P stays block-diagonal for ever (the cross-axis
entries are exact zeros in filterpy too) and the 6-state filter *is* three independent filters
on (x, x_dot), (y, y_dot), (psi, psi_dot). This class runs them with each 2x2 covariance as
three floats and the predict/update equations written out, which is the same filter at a
fraction of the cost: filterpy's update spends ~70 us on general matrix code (deep copies,
LAPACK inverse of S, Joseph form) that a 2x2 block needs none of.

It is not bit-identical to filterpy (a different but equivalent order of floating-point
operations): tests/test_decoupled_kalman.py runs both on a long random sequence with dropouts,
NaN fixes, repeated and stale stamps and resets and requires agreement to 1e-12 (relative).

Update forms used (per axis, prior covariance [[a, b], [b, c]]):
- position and velocity measured together, R = diag(r_p, r_v), H = I:
      S = P + R, det = |S|, K = P S^-1, P+ = (I - K) P = R S^-1 P, i.e.
      P+ = [[r_p (a (c + r_v) - b^2), r_p r_v b], [r_p r_v b, r_v (c (a + r_p) - b^2)]] / det;
  equal (in exact arithmetic) to filterpy's Joseph form for the optimal gain, and exactly
  symmetric here by construction.
- position alone (a first fix, headings), H = [1, 0], variance r:
      K = [a, b] / (a + r), P+ = [[a r, b r], [b r, c (a + r) - b^2]] / (a + r).
"""
from __future__ import annotations

import math

import numpy as np

from autopilot.estimation.common import (
    DT_REL_TOL,
    RESET_SPEED_STD_MPS,
    RESET_YAW_RATE_STD_RADPS,
    UNKNOWN_HEADING_STD_RAD,
    UNKNOWN_POSITION_STD_M,
    FilterClock,
    checked_pose,
    constant_velocity_state,
    measurement_variance,
    quotient_variance,
)
from autopilot.messages import NavState
from autopilot.model import wrap_angle

_X, _Y, _PSI = 0, 1, 2


class PerAxisFixes(FilterClock):
    """What both per-axis filters do with a sample: reject it if not finite, predict to its
    stamp, and fuse it axis by axis through the subclass's `_update_position_rate(i, z_p, z_v,
    r_p, r_v)` (a fix and its difference quotient) and `_update_position_only(i, z, r)` (a first
    fix, a heading). Needs p, _last_fix, _dt_R_s, _vel_var, _pos_var_m2, _psi_var_rad2."""

    def update_position(self, t_s: float, x_n_m: float, y_e_m: float, std_m: float = math.nan) -> None:
        """Fuse a position fix and, from the second fix on, its difference quotient (Remark 2);
        see `_PoseFixKalman.update_position` for the quotient's variance. std_m: the fix's
        reported accuracy (NaN or not positive: the configured position_std_m)."""
        if not (math.isfinite(t_s) and math.isfinite(x_n_m) and math.isfinite(y_e_m)):
            self.rejected_samples += 1
            return
        self.predict(t_s)
        reported = 0.0 < std_m < math.inf  # (NaN fails)
        r_p = std_m * std_m if reported else self._pos_var_m2
        last = self._last_fix
        dt_fix_s = t_s - last[0] if last is not None else 0.0
        if dt_fix_s > 0.0:
            if reported:  # its own quotient variance; the cached one is for the configured noise
                r_v = quotient_variance(self.velocity_meas_std_mps, std_m, dt_fix_s)
            else:
                if not abs(dt_fix_s - self._dt_R_s) <= DT_REL_TOL * dt_fix_s:
                    self._vel_var = quotient_variance(self.velocity_meas_std_mps, self.position_std_m, dt_fix_s)
                    self._dt_R_s = dt_fix_s
                r_v = self._vel_var
            self._update_position_rate(_X, x_n_m, (x_n_m - last[1]) / dt_fix_s, r_p, r_v)
            self._update_position_rate(_Y, y_e_m, (y_e_m - last[2]) / dt_fix_s, r_p, r_v)
        else:  # first fix, or a repeated timestamp: no usable quotient
            self._update_position_only(_X, x_n_m, r_p)
            self._update_position_only(_Y, y_e_m, r_p)
        self._last_fix = (t_s, x_n_m, y_e_m)

    def update_heading(self, t_s: float, psi_rad: float, std_rad: float = math.nan) -> None:
        """Fuse a compass heading (any wrapping); the state's psi stays continuous. std_rad: its
        reported accuracy (NaN or not positive: the configured heading_std_rad)."""
        if not (math.isfinite(t_s) and math.isfinite(psi_rad)):
            self.rejected_samples += 1
            return
        self.predict(t_s)
        psi_state_rad = self.p[_PSI]
        # The measurement on the 2*pi branch nearest the state, exactly as the filterpy references.
        z = psi_state_rad + wrap_angle(psi_rad - psi_state_rad)
        self._update_position_only(_PSI, z, measurement_variance(std_rad, self._psi_var_rad2))

    def pose(self) -> tuple[float, float, float]:
        """[x_n_m, y_e_m, psi_rad] at the filter's own time (psi unwrapped)."""
        return self.p[_X], self.p[_Y], self.p[_PSI]

    def pose_variances(self) -> tuple[float, float, float]:
        """Variances of `pose()` [m^2, m^2, rad^2]: what an innovation gate compares against."""
        return self.paa[_X], self.paa[_Y], self.paa[_PSI]


class DecoupledKalmanEstimator(PerAxisFixes):
    """Same constructor, methods and results as `KalmanEstimator`; per-axis scalar arithmetic.

    Per axis i (x, y, psi): position p[i], rate v[i], covariance [[paa[i], pab[i]],
    [pab[i], pbb[i]]]. Lists of three floats: indexing a list is far cheaper than a numpy
    element, and there is nothing here to vectorise.
    """

    def __init__(self, position_std_m: float, heading_std_rad: float, accel_std_mps2: float,
                 yaw_accel_std_radps2: float, velocity_meas_std_mps: float) -> None:
        self.position_std_m = float(position_std_m)
        self.heading_std_rad = float(heading_std_rad)
        self.velocity_meas_std_mps = float(velocity_meas_std_mps)
        self.rejected_samples = 0
        # White-acceleration intensities (per axis), as in KalmanEstimator.
        self._q = [float(accel_std_mps2) ** 2, float(accel_std_mps2) ** 2, float(yaw_accel_std_radps2) ** 2]
        self._pos_var_m2 = self.position_std_m ** 2
        self._psi_var_rad2 = self.heading_std_rad ** 2
        # Cached model for one step dt (rebuilt beyond DT_REL_TOL, as KalmanEstimator does):
        # the step itself and per axis Q = [[q dt^3/3, q dt^2/2], [q dt^2/2, q dt]].
        self._dt_model_s = math.nan
        self._f_dt_s = 0.0
        self._q_pp = [0.0] * 3
        self._q_pv = [0.0] * 3
        self._q_vv = [0.0] * 3
        self._vel_var = 0.0          # quotient variance for the fix interval _dt_R_s
        self._dt_R_s = math.nan
        self._t_s: float | None = None
        self._last_fix: tuple[float, float, float] | None = None  # (t_s, x_n_m, y_e_m)
        self.p = [0.0, 0.0, 0.0]
        self.v = [0.0, 0.0, 0.0]
        self.paa = [UNKNOWN_POSITION_STD_M ** 2, UNKNOWN_POSITION_STD_M ** 2, UNKNOWN_HEADING_STD_RAD ** 2]
        self.pab = [0.0, 0.0, 0.0]
        self.pbb = [RESET_SPEED_STD_MPS ** 2, RESET_SPEED_STD_MPS ** 2, RESET_YAW_RATE_STD_RADPS ** 2]

    def reset(self, t_s: float, eta) -> None:
        """Start at a known pose [x_n_m, y_e_m, psi_rad] with zero velocity."""
        self.p = list(checked_pose(t_s, eta))
        self.v = [0.0, 0.0, 0.0]
        self.paa = [self._pos_var_m2, self._pos_var_m2, self._psi_var_rad2]
        self.pab = [0.0, 0.0, 0.0]
        self.pbb = [RESET_SPEED_STD_MPS ** 2, RESET_SPEED_STD_MPS ** 2, RESET_YAW_RATE_STD_RADPS ** 2]
        self._t_s = float(t_s)
        self._last_fix = None

    # -- propagation ---------------------------------------------------------------------------
    def predict(self, t_s: float) -> None:
        """Propagate to t_s; a non-positive step is a no-op (stale or repeated time)."""
        dt_s = self._step_s(t_s)
        if dt_s is None:
            return
        if self._model_changed(dt_s):
            self._f_dt_s = dt_s
            pp, pv, vv = dt_s ** 3 / 3.0, dt_s ** 2 / 2.0, dt_s
            self._q_pp = [q * pp for q in self._q]
            self._q_pv = [q * pv for q in self._q]
            self._q_vv = [q * vv for q in self._q]
            self._dt_model_s = dt_s
        T = self._f_dt_s
        p, v, paa, pab, pbb = self.p, self.v, self.paa, self.pab, self.pbb
        q_pp, q_pv, q_vv = self._q_pp, self._q_pv, self._q_vv
        for i in (_X, _Y, _PSI):
            a, b, c = paa[i], pab[i], pbb[i]
            # F P F^T + Q with F = [[1, T], [0, 1]]
            b_fwd = b + T * c
            paa[i] = a + T * b + T * b_fwd + q_pp[i]
            pab[i] = b_fwd + q_pv[i]
            pbb[i] = c + q_vv[i]
            p[i] += T * v[i]
        self._t_s = t_s

    # -- measurements (update_position, update_heading: PerAxisFixes) ----------------------------
    def _update_position_rate(self, i: int, z_p: float, z_v: float, r_p: float, r_v: float) -> None:
        a, b, c = self.paa[i], self.pab[i], self.pbb[i]
        y_p, y_v = z_p - self.p[i], z_v - self.v[i]
        s_a, s_c = a + r_p, c + r_v
        inv_det = 1.0 / (s_a * s_c - b * b)
        m_a = (a * s_c - b * b) * inv_det   # K[0, 0]; also P+[0, 0] / r_p
        m_c = (c * s_a - b * b) * inv_det   # K[1, 1]; also P+[1, 1] / r_v
        b_over = b * inv_det
        self.p[i] += m_a * y_p + (b_over * r_p) * y_v
        self.v[i] += (b_over * r_v) * y_p + m_c * y_v
        self.paa[i] = r_p * m_a
        self.pab[i] = r_p * r_v * b_over
        self.pbb[i] = r_v * m_c

    def _update_position_only(self, i: int, z_p: float, r_p: float) -> None:
        a, b, c = self.paa[i], self.pab[i], self.pbb[i]
        inv_s = 1.0 / (a + r_p)
        y = z_p - self.p[i]
        self.p[i] += a * inv_s * y
        self.v[i] += b * inv_s * y
        self.paa[i] = a * r_p * inv_s
        self.pab[i] = b * r_p * inv_s
        self.pbb[i] = c - b * b * inv_s

    # -- output ------------------------------------------------------------------------------------
    def state(self, t_s: float) -> NavState:
        """The estimate at t_s, extrapolated at constant velocity (never backwards); no mutation."""
        return constant_velocity_state(self._t_s, t_s, *self.p, *self.v)

    @property
    def state_vector(self) -> np.ndarray:
        """[x, y, psi, x_dot, y_dot, psi_dot], laid out as KalmanEstimator's."""
        return np.array([*self.p, *self.v])

    @property
    def covariance(self) -> np.ndarray:
        """The 6x6 covariance KalmanEstimator would hold (zeros between the axes)."""
        cov = np.zeros((6, 6))
        for i in (_X, _Y, _PSI):
            cov[i, i], cov[i, i + 3], cov[i + 3, i + 3] = self.paa[i], self.pab[i], self.pbb[i]
            cov[i + 3, i] = self.pab[i]
        return cov
