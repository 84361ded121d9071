"""The filterpy references: the constant-velocity and known-input Kalman filters on filterpy's
general `KalmanFilter`, which the per-axis filters (decoupled.py, decoupled_input.py) are tested
against to 1e-12. Selected as "kalman_filterpy" and "kalman_input_filterpy"; several times slower.
"""
from __future__ import annotations

import math

import numpy as np

from autopilot.estimation.common import (
    DEFAULT_BIAS_STD_MPS2,
    DEFAULT_YAW_BIAS_STD_RADPS2,
    DT_REL_TOL,
    RESET_BIAS_STD_MPS2,
    RESET_SPEED_STD_MPS,
    RESET_YAW_BIAS_STD_RADPS2,
    RESET_YAW_RATE_STD_RADPS,
    UNKNOWN_HEADING_STD_RAD,
    UNKNOWN_POSITION_STD_M,
    FilterClock,
    checked_pose,
    constant_velocity_state,
    input_state,
    input_variance,
    quotient_variance,
)
from autopilot.messages import NavState
from autopilot.model import wrap_angle


class _PoseFixKalman(FilterClock):
    """What the filterpy Kalman estimators share: the measurement side.

    The state vector starts with [x, y, psi, x_dot, y_dot, psi_dot] (local frame); what follows
    and how it moves (`predict`, `reset`, `state`) is the subclass's model. Position fixes come
    with their Remark 2 difference quotient, headings are fused on the branch nearest the state.
    """

    def __init__(self, dim_x: int, position_std_m: float, heading_std_rad: float,
                 velocity_meas_std_mps: float) -> None:
        self.position_std_m = float(position_std_m)
        self.heading_std_rad = float(heading_std_rad)
        self.velocity_meas_std_mps = float(velocity_meas_std_mps)
        self.rejected_samples = 0
        # Imported here, not at the top: filterpy brings scipy (about 1 s and 60 MiB), which a
        # daemon running the per-axis filter (autopilot/estimation/decoupled.py) does not need.
        from filterpy.kalman import KalmanFilter

        self._kf = KalmanFilter(dim_x=dim_x, dim_z=4)
        # Measurement models, preallocated; z buffers are safe to reuse (filterpy deep-copies z).
        self._H_pos = np.zeros((2, dim_x))
        self._H_pos[0, 0] = self._H_pos[1, 1] = 1.0
        self._H_pos_vel = np.zeros((4, dim_x))
        self._H_pos_vel[0, 0] = self._H_pos_vel[1, 1] = 1.0
        self._H_pos_vel[2, 3] = self._H_pos_vel[3, 4] = 1.0
        self._H_psi = np.zeros((1, dim_x))
        self._H_psi[0, 2] = 1.0
        pos_var_m2 = self.position_std_m ** 2
        self._R_pos = np.diag([pos_var_m2, pos_var_m2])
        self._R_pos_vel = np.diag([pos_var_m2, pos_var_m2, 0.0, 0.0])
        self._dt_R_s = math.nan  # fix interval that _R_pos_vel currently holds
        self._R_psi = np.array([[self.heading_std_rad ** 2]])
        self._z_pos = np.zeros((2, 1))
        self._z_pos_vel = np.zeros((4, 1))
        self._z_psi = np.zeros((1, 1))
        self._t_s: float | None = None
        self._last_fix: tuple[float, float, float] | None = None  # (t_s, x_n_m, y_e_m)

    def predict(self, t_s: float) -> None:
        raise NotImplementedError

    def update_position(self, t_s: float, x_n_m: float, y_e_m: float, std_m: float = math.nan) -> None:
        """Fuse a position fix and, from the second fix on, its difference quotient (Remark 2).
        std_m is the fix's reported accuracy; NaN (or not positive) means position_std_m.

        The quotient (p - p_prev)/dt is a velocity measurement with variance
        max(velocity_meas_std^2, 2 position_std^2 / dt^2): it is built from two noisy fixes,
        and at 10 Hz with cm-level noise that floor dominates, so it cannot overrule the
        position channel. (It also carries no information beyond the two fixes; the inflated
        variance is what keeps the double counting harmless.)
        """
        if not (math.isfinite(t_s) and math.isfinite(x_n_m) and math.isfinite(y_e_m)):
            self.rejected_samples += 1
            return
        self.predict(t_s)
        reported = 0.0 < std_m < math.inf  # the fix's own accuracy (NaN fails)
        last = self._last_fix
        dt_fix_s = t_s - last[0] if last is not None else 0.0
        if dt_fix_s > 0.0:
            if reported:
                var = std_m * std_m
                vel_var = quotient_variance(self.velocity_meas_std_mps, std_m, dt_fix_s)
                R = np.diag([var, var, vel_var, vel_var])
            else:
                if not abs(dt_fix_s - self._dt_R_s) <= DT_REL_TOL * dt_fix_s:
                    vel_var = quotient_variance(self.velocity_meas_std_mps, self.position_std_m, dt_fix_s)
                    self._R_pos_vel[2, 2] = self._R_pos_vel[3, 3] = vel_var
                    self._dt_R_s = dt_fix_s
                R = self._R_pos_vel
            z = self._z_pos_vel
            z[0, 0], z[1, 0] = x_n_m, y_e_m
            z[2, 0] = (x_n_m - last[1]) / dt_fix_s
            z[3, 0] = (y_e_m - last[2]) / dt_fix_s
            self._kf.update(z, R=R, H=self._H_pos_vel)
        else:  # first fix, or a repeated timestamp: no usable quotient
            z = self._z_pos
            z[0, 0], z[1, 0] = x_n_m, y_e_m
            R = np.diag([std_m * std_m] * 2) if reported else self._R_pos
            self._kf.update(z, R=R, H=self._H_pos)
        self._last_fix = (t_s, x_n_m, y_e_m)

    def update_heading(self, t_s: float, psi_rad: float, std_rad: float = math.nan) -> None:
        """Fuse a compass heading (any wrapping); the state's psi stays continuous. std_rad: its
        reported accuracy (NaN or not positive: the configured heading_std_rad)."""
        if not (math.isfinite(t_s) and math.isfinite(psi_rad)):
            self.rejected_samples += 1
            return
        self.predict(t_s)
        psi_state_rad = self._kf.x[2, 0]
        # filterpy forms the residual as z - Hx, so move z to the 2*pi branch nearest the
        # state: the residual is then the wrapped one and psi never jumps across +-pi.
        self._z_psi[0, 0] = psi_state_rad + wrap_angle(psi_rad - psi_state_rad)
        R = self._R_psi if not 0.0 < std_rad < math.inf else np.array([[std_rad * std_rad]])
        self._kf.update(self._z_psi, R=R, H=self._H_psi)

    def pose(self) -> tuple[float, float, float]:
        """[x_n_m, y_e_m, psi_rad] at the filter's own time (psi unwrapped)."""
        x = self._kf.x
        return float(x[0, 0]), float(x[1, 0]), float(x[2, 0])

    def pose_variances(self) -> tuple[float, float, float]:
        """Variances of `pose()` [m^2, m^2, rad^2]: what an innovation gate compares against."""
        P = self._kf.P
        return float(P[0, 0]), float(P[1, 1]), float(P[2, 2])

    @property
    def covariance(self) -> np.ndarray:
        """Copy of the state covariance (6x6 or 9x9, for logging and tests)."""
        return self._kf.P.copy()

    @property
    def state_vector(self) -> np.ndarray:
        """Copy of the state vector (6 or 9 entries, for logging and tests)."""
        return self._kf.x[:, 0].copy()


class KalmanEstimator(_PoseFixKalman):
    """Constant-velocity Kalman filter on [x, y, psi, x_dot, y_dot, psi_dot] (local frame).

    Process noise is continuous white acceleration, discretised exactly for the CV model:
    per axis Q = q [[dt^3/3, dt^2/2], [dt^2/2, dt]] with q = accel_std^2 * 1 s, i.e. the
    velocity random walk grows by accel_std per sqrt(second). Chosen over the piecewise-
    constant `Q_discrete_white_noise` because it does not depend on how often predict runs
    (updates also predict to their own timestamp, so step sizes vary): two predicts of dt/2
    give exactly the covariance of one of dt.
    """

    def __init__(self, position_std_m: float, heading_std_rad: float, accel_std_mps2: float,
                 yaw_accel_std_radps2: float, velocity_meas_std_mps: float) -> None:
        super().__init__(6, position_std_m, heading_std_rad, velocity_meas_std_mps)
        # Per-axis white-acceleration intensity, laid out on the 6x6 block structure so that
        # Q(dt) = dt^3/3 * _q_pp + dt^2/2 * _q_pv + dt * _q_vv costs three scaled adds.
        q = np.array([accel_std_mps2, accel_std_mps2, yaw_accel_std_radps2], dtype=float) ** 2
        self._q_pp = np.zeros((6, 6))
        self._q_pv = np.zeros((6, 6))
        self._q_vv = np.zeros((6, 6))
        for i in range(3):
            self._q_pp[i, i] = q[i]
            self._q_pv[i, i + 3] = self._q_pv[i + 3, i] = q[i]
            self._q_vv[i + 3, i + 3] = q[i]
        self._kf.F = np.eye(6)
        self._kf.Q = np.zeros((6, 6))
        self._dt_model_s = math.nan  # dt that F/Q currently hold
        self._kf.x = np.zeros((6, 1))
        self._kf.P = np.diag([UNKNOWN_POSITION_STD_M ** 2] * 2 + [UNKNOWN_HEADING_STD_RAD ** 2]
                             + [RESET_SPEED_STD_MPS ** 2] * 2 + [RESET_YAW_RATE_STD_RADPS ** 2])

    def reset(self, t_s: float, eta) -> None:
        """Start at a known pose [x_n_m, y_e_m, psi_rad] with zero velocity."""
        x_n_m, y_e_m, psi_rad = checked_pose(t_s, eta)
        self._kf.x = np.array([[x_n_m], [y_e_m], [psi_rad], [0.0], [0.0], [0.0]])
        self._kf.P = np.diag([self.position_std_m ** 2] * 2 + [self.heading_std_rad ** 2]
                             + [RESET_SPEED_STD_MPS ** 2] * 2 + [RESET_YAW_RATE_STD_RADPS ** 2])
        self._t_s = float(t_s)
        self._last_fix = None

    def predict(self, t_s: float) -> None:
        """Propagate to t_s; a non-positive step is a no-op (stale or repeated time)."""
        dt_s = self._step_s(t_s)
        if dt_s is None:
            return
        if self._model_changed(dt_s):
            F, Q = self._kf.F, self._kf.Q
            F[0, 3] = F[1, 4] = F[2, 5] = dt_s
            np.multiply(self._q_pp, dt_s ** 3 / 3.0, out=Q)
            Q += self._q_pv * (dt_s ** 2 / 2.0)
            Q += self._q_vv * dt_s
            self._dt_model_s = dt_s
        self._kf.predict()
        self._t_s = t_s

    def state(self, t_s: float) -> NavState:
        """The estimate at t_s, extrapolated at constant velocity (never backwards); no mutation."""
        return constant_velocity_state(self._t_s, t_s, *self._kf.x[:, 0].tolist())



class InputKalmanEstimator(_PoseFixKalman):
    """Kalman filter with the commanded acceleration as a known input and a bias acceleration.

    State [x, y, psi, x_dot, y_dot, psi_dot, b_x, b_y, b_psi] in the local frame. Per axis the
    model is p' = v, v' = a_cmd + b + w_a, b' = w_b: the controller's commanded acceleration
    a_cmd (`set_input`, local frame, held constant until the next call) drives the velocity,
    and the bias b (current and stream force, model and thrust error; m/s^2 or rad/s^2) is a
    random walk. w_a is white acceleration with intensity accel_std^2 * 1 s, exactly as in
    KalmanEstimator; w_b is white jerk with intensity bias_std^2 * 1 s, so the bias wanders by
    bias_std per sqrt(second). Exact discretisation over a step T, per axis on [p, v, b]:

        F = [[1, T, T^2/2], [0, 1, T], [0, 0, 1]],   B = [T^2/2, T, 0]^T  (zero-order hold),
        Q = q_a [[T^3/3, T^2/2, 0], [T^2/2, T, 0], [0, 0, 0]]
          + q_b [[T^5/20, T^4/8, T^3/6], [T^4/8, T^3/3, T^2/2], [T^3/6, T^2/2, T]],

    so, as in KalmanEstimator, the result does not depend on how often predict runs while the
    input is unchanged. Position fixes (with the Remark 2 quotient) and headings are fused
    exactly as in KalmanEstimator.
    """

    def __init__(self, position_std_m: float, heading_std_rad: float, accel_std_mps2: float,
                 yaw_accel_std_radps2: float, velocity_meas_std_mps: float,
                 bias_std_mps2_per_sqrt_s: float = DEFAULT_BIAS_STD_MPS2,
                 yaw_bias_std: float = DEFAULT_YAW_BIAS_STD_RADPS2) -> None:
        super().__init__(9, position_std_m, heading_std_rad, velocity_meas_std_mps)
        self.bias_std_mps2_per_sqrt_s = float(bias_std_mps2_per_sqrt_s)
        self.yaw_bias_std = float(yaw_bias_std)
        q_a = np.array([accel_std_mps2, accel_std_mps2, yaw_accel_std_radps2], dtype=float) ** 2
        q_b = np.array([self.bias_std_mps2_per_sqrt_s] * 2 + [self.yaw_bias_std]) ** 2
        # Q(T) = sum_k T^k M_k for k = 1..5, with the per-axis coefficients above folded into
        # M_k; stored as rows of a (5, 81) matrix so a rebuild is one small product.
        basis = np.zeros((5, 9, 9))
        for i in range(3):
            p, v, b = i, i + 3, i + 6
            basis[0, v, v] += q_a[i]                                  # T
            basis[0, b, b] += q_b[i]
            basis[1, p, v] = basis[1, v, p] = q_a[i] / 2.0            # T^2
            basis[1, v, b] = basis[1, b, v] = q_b[i] / 2.0
            basis[2, p, p] += q_a[i] / 3.0                            # T^3
            basis[2, v, v] += q_b[i] / 3.0
            basis[2, p, b] = basis[2, b, p] = q_b[i] / 6.0
            basis[3, p, v] = basis[3, v, p] = q_b[i] / 8.0            # T^4
            basis[4, p, p] = q_b[i] / 20.0                            # T^5
        self._q_basis = basis.reshape(5, 81)
        self._q_exponents = np.arange(1.0, 6.0)
        self._kf.F = np.eye(9)
        self._kf.B = np.zeros((9, 3))
        self._kf.Q = np.zeros((9, 9))
        self._q_flat = self._kf.Q.reshape(81)  # a view: rebuilt in place
        # F entries equal to T (p <- v, v <- b) and T^2/2 (p <- b); B entries T^2/2 and T.
        self._F_T = (np.arange(6), np.arange(3, 9))
        self._F_half_T2 = (np.arange(3), np.arange(6, 9))
        self._B_half_T2 = (np.arange(3), np.arange(3))
        self._B_T = (np.arange(3, 6), np.arange(3))
        self._dt_model_s = math.nan  # dt that F/B/Q currently hold
        self._u = np.zeros((3, 1))  # commanded acceleration, zero-order hold
        self._u_var = None  # its variance per axis, None: exact
        self._kf.x = np.zeros((9, 1))
        self._kf.P = np.diag([UNKNOWN_POSITION_STD_M ** 2] * 2 + [UNKNOWN_HEADING_STD_RAD ** 2]
                             + self._reset_velocity_bias_variances())

    @staticmethod
    def _reset_velocity_bias_variances() -> list[float]:
        return ([RESET_SPEED_STD_MPS ** 2] * 2 + [RESET_YAW_RATE_STD_RADPS ** 2]
                + [RESET_BIAS_STD_MPS2 ** 2] * 2 + [RESET_YAW_BIAS_STD_RADPS2 ** 2])

    def reset(self, t_s: float, eta) -> None:
        """Start at a known pose [x_n_m, y_e_m, psi_rad] with zero velocity, bias and input.

        The input is cleared too: a command from before the reset (a fault, say) says nothing
        about the vessel now; the controller's next `set_input` supplies a fresh one.
        """
        x_n_m, y_e_m, psi_rad = (float(v) for v in eta)
        if not all(math.isfinite(v) for v in (t_s, x_n_m, y_e_m, psi_rad)):
            raise ValueError(f"reset needs a finite time and pose, got t={t_s}, eta={eta}")
        self._kf.x = np.zeros((9, 1))
        self._kf.x[:3, 0] = x_n_m, y_e_m, psi_rad
        self._kf.P = np.diag([self.position_std_m ** 2] * 2 + [self.heading_std_rad ** 2]
                             + self._reset_velocity_bias_variances())
        self._u[:, 0] = 0.0
        self._u_var = None
        self._t_s = float(t_s)
        self._last_fix = None

    def set_input(self, accel_ned, accel_std_ned=None) -> None:
        """Commanded acceleration [a_x m/s^2, a_y m/s^2, a_psi rad/s^2] in the local frame.

        Held from the filter's current time until the next call (zero-order hold): call it
        after `predict(t)`/`state(t)` with the command that applies from t on. A non-finite
        value is rejected and counted, and the previous input stays in force.
        accel_std_ned, if given, is the input's 1-sigma error per axis: while it holds, each
        step adds it as white acceleration (intensity std^2 * 1 s, like accel_std) to Q.
        """
        a_x, a_y, a_psi = (float(v) for v in accel_ned)
        if not (math.isfinite(a_x) and math.isfinite(a_y) and math.isfinite(a_psi)):
            self.rejected_samples += 1
            return
        var = input_variance(accel_std_ned)
        if var is False:
            self.rejected_samples += 1
            return
        u = self._u
        u[0, 0], u[1, 0], u[2, 0] = a_x, a_y, a_psi
        self._u_var = var

    def bias(self) -> np.ndarray:
        """Copy of the bias estimate [b_x m/s^2, b_y m/s^2, b_psi rad/s^2] (local frame)."""
        return self._kf.x[6:9, 0].copy()

    def predict(self, t_s: float) -> None:
        """Propagate to t_s under the held input; a non-positive step is a no-op."""
        dt_s = self._step_s(t_s)
        if dt_s is None:
            return
        if self._model_changed(dt_s):
            half_dt2 = 0.5 * dt_s * dt_s
            F, B = self._kf.F, self._kf.B
            F[self._F_T] = dt_s
            F[self._F_half_T2] = half_dt2
            B[self._B_half_T2] = half_dt2
            B[self._B_T] = dt_s
            np.dot(np.power(dt_s, self._q_exponents), self._q_basis, out=self._q_flat)
            self._dt_model_s = dt_s
        if self._u_var is None:
            self._kf.predict(u=self._u)
        else:
            q = self._kf.Q.copy()
            for i, var in enumerate(self._u_var):
                p, v = i, i + 3
                q[p, p] += var * dt_s ** 3 / 3.0
                q[p, v] += var * dt_s ** 2 / 2.0
                q[v, p] += var * dt_s ** 2 / 2.0
                q[v, v] += var * dt_s
            self._kf.predict(u=self._u, Q=q)
        self._t_s = t_s

    def state(self, t_s: float) -> NavState:
        """The estimate at t_s, extrapolated under input plus bias (never backwards); no mutation."""
        x = self._kf.x[:, 0].tolist()
        return input_state(self._t_s, t_s, x[0:3], x[3:6], x[6:9], self._u[:, 0].tolist())


