"""State estimation: pose and body-frame velocity from position fixes and compass headings.

The controller needs eta and nu; the paper's Remark 2 derives speed by the difference quotient
of position. `KalmanEstimator` fuses that quotient into a constant-velocity Kalman filter
(filterpy); `DifferenceEstimator` is the raw quotient, kept as a baseline and fallback.

Pure algorithm: no clocks, time arrives as arguments (seconds, monotonic). Non-finite inputs
are dropped and counted in `rejected_samples`; deciding what a dropout means is the
runtime's failsafe's job, the estimator only guarantees that NaN never enters its state.
"""
from __future__ import annotations

import math

import numpy as np
from filterpy.kalman import KalmanFilter

from autopilot.messages import NavState

_TWO_PI = 2.0 * math.pi
# F/Q/R are reused while dt stays within this relative tolerance: timestamps formed as k*0.01
# differ by a few ulp tick to tick, and exact float equality would rebuild every call.
_DT_REL_TOL = 1e-6
# Covariance of a "known pose" reset: the vessel is assumed roughly at rest, not exactly.
_RESET_SPEED_STD_MPS = 0.5
_RESET_YAW_RATE_STD_RADPS = 0.2
# Before any reset the pose is unknown; a wide prior lets the first measurements take over.
_UNKNOWN_POSITION_STD_M = 1.0e3
_UNKNOWN_HEADING_STD_RAD = math.pi


def wrap_angle_rad(angle_rad: float) -> float:
    """Wrap to (-pi, pi] (pi maps to pi, -pi maps to pi)."""
    return math.pi - (math.pi - angle_rad) % _TWO_PI


def _body_velocity(psi_rad: float, x_dot_mps: float, y_dot_mps: float, r_radps: float) -> np.ndarray:
    """nu = [R(psi)^T [x_dot, y_dot], r]: local north-east velocity into surge/sway."""
    c, s = math.cos(psi_rad), math.sin(psi_rad)
    return np.array([c * x_dot_mps + s * y_dot_mps, -s * x_dot_mps + c * y_dot_mps, r_radps])


class KalmanEstimator:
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
        self.position_std_m = float(position_std_m)
        self.heading_std_rad = float(heading_std_rad)
        self.velocity_meas_std_mps = float(velocity_meas_std_mps)
        self.rejected_samples = 0
        self._kf = KalmanFilter(dim_x=6, dim_z=4)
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
        # Measurement models, preallocated; z buffers are safe to reuse (filterpy deep-copies z).
        self._H_pos = np.zeros((2, 6))
        self._H_pos[0, 0] = self._H_pos[1, 1] = 1.0
        self._H_pos_vel = np.zeros((4, 6))
        self._H_pos_vel[0, 0] = self._H_pos_vel[1, 1] = 1.0
        self._H_pos_vel[2, 3] = self._H_pos_vel[3, 4] = 1.0
        self._H_psi = np.zeros((1, 6))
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
        self._kf.x = np.zeros((6, 1))
        self._kf.P = np.diag([_UNKNOWN_POSITION_STD_M ** 2] * 2 + [_UNKNOWN_HEADING_STD_RAD ** 2]
                             + [_RESET_SPEED_STD_MPS ** 2] * 2 + [_RESET_YAW_RATE_STD_RADPS ** 2])

    def reset(self, t_s: float, eta) -> None:
        """Start at a known pose [x_n_m, y_e_m, psi_rad] with zero velocity."""
        x_n_m, y_e_m, psi_rad = (float(v) for v in eta)
        if not all(math.isfinite(v) for v in (t_s, x_n_m, y_e_m, psi_rad)):
            raise ValueError(f"reset needs a finite time and pose, got t={t_s}, eta={eta}")
        self._kf.x = np.array([[x_n_m], [y_e_m], [psi_rad], [0.0], [0.0], [0.0]])
        self._kf.P = np.diag([self.position_std_m ** 2] * 2 + [self.heading_std_rad ** 2]
                             + [_RESET_SPEED_STD_MPS ** 2] * 2 + [_RESET_YAW_RATE_STD_RADPS ** 2])
        self._t_s = float(t_s)
        self._last_fix = None

    def predict(self, t_s: float) -> None:
        """Propagate to t_s; a non-positive step is a no-op (stale or repeated time)."""
        if not math.isfinite(t_s):
            self.rejected_samples += 1
            return
        if self._t_s is None:
            self._t_s = t_s
            return
        dt_s = t_s - self._t_s
        if dt_s <= 0.0:
            return
        if not abs(dt_s - self._dt_model_s) <= _DT_REL_TOL * dt_s:  # also true for the nan start
            F, Q = self._kf.F, self._kf.Q
            F[0, 3] = F[1, 4] = F[2, 5] = dt_s
            np.multiply(self._q_pp, dt_s ** 3 / 3.0, out=Q)
            Q += self._q_pv * (dt_s ** 2 / 2.0)
            Q += self._q_vv * dt_s
            self._dt_model_s = dt_s
        self._kf.predict()
        self._t_s = t_s

    def update_position(self, t_s: float, x_n_m: float, y_e_m: float) -> None:
        """Fuse a position fix and, from the second fix on, its difference quotient (Remark 2).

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
        last = self._last_fix
        dt_fix_s = t_s - last[0] if last is not None else 0.0
        if dt_fix_s > 0.0:
            if not abs(dt_fix_s - self._dt_R_s) <= _DT_REL_TOL * dt_fix_s:
                vel_var = max(self.velocity_meas_std_mps ** 2,
                              2.0 * self.position_std_m ** 2 / dt_fix_s ** 2)
                self._R_pos_vel[2, 2] = self._R_pos_vel[3, 3] = vel_var
                self._dt_R_s = dt_fix_s
            z = self._z_pos_vel
            z[0, 0], z[1, 0] = x_n_m, y_e_m
            z[2, 0] = (x_n_m - last[1]) / dt_fix_s
            z[3, 0] = (y_e_m - last[2]) / dt_fix_s
            self._kf.update(z, R=self._R_pos_vel, H=self._H_pos_vel)
        else:  # first fix, or a repeated timestamp: no usable quotient
            z = self._z_pos
            z[0, 0], z[1, 0] = x_n_m, y_e_m
            self._kf.update(z, R=self._R_pos, H=self._H_pos)
        self._last_fix = (t_s, x_n_m, y_e_m)

    def update_heading(self, t_s: float, psi_rad: float) -> None:
        """Fuse a compass heading (any wrapping); the state's psi stays continuous."""
        if not (math.isfinite(t_s) and math.isfinite(psi_rad)):
            self.rejected_samples += 1
            return
        self.predict(t_s)
        psi_state_rad = self._kf.x[2, 0]
        # filterpy forms the residual as z - Hx, so move z to the 2*pi branch nearest the
        # state: the residual is then the wrapped one and psi never jumps across +-pi.
        self._z_psi[0, 0] = psi_state_rad + wrap_angle_rad(psi_rad - psi_state_rad)
        self._kf.update(self._z_psi, R=self._R_psi, H=self._H_psi)

    def state(self, t_s: float) -> NavState:
        """The estimate at t_s, extrapolated at constant velocity (never backwards); no mutation."""
        x_n_m, y_e_m, psi_rad, x_dot, y_dot, psi_dot = self._kf.x[:, 0].tolist()
        t_state_s = self._t_s if self._t_s is not None else t_s
        if math.isfinite(t_s) and t_s > t_state_s:
            dt_s = t_s - t_state_s
            x_n_m += x_dot * dt_s
            y_e_m += y_dot * dt_s
            psi_rad += psi_dot * dt_s
            t_state_s = t_s
        return NavState(t_s=t_state_s, eta=np.array([x_n_m, y_e_m, wrap_angle_rad(psi_rad)]),
                        nu=_body_velocity(psi_rad, x_dot, y_dot, psi_dot))

    @property
    def covariance(self) -> np.ndarray:
        """Copy of the 6x6 state covariance (for logging and tests)."""
        return self._kf.P.copy()


class DifferenceEstimator:
    """Raw Remark 2: latest measurements for pose, difference quotients for speed."""

    def __init__(self) -> None:
        self.rejected_samples = 0
        self.reset(0.0, (0.0, 0.0, 0.0))
        self._t_s = None

    def reset(self, t_s: float, eta) -> None:
        """Start at a pose with zero velocity; quotients need two fresh samples after this."""
        x_n_m, y_e_m, psi_rad = (float(v) for v in eta)
        if not all(math.isfinite(v) for v in (t_s, x_n_m, y_e_m, psi_rad)):
            raise ValueError(f"reset needs a finite time and pose, got t={t_s}, eta={eta}")
        self._t_s: float | None = float(t_s)
        self._x_n_m, self._y_e_m, self._psi_rad = x_n_m, y_e_m, wrap_angle_rad(psi_rad)
        self._x_dot_mps = self._y_dot_mps = self._r_radps = 0.0
        self._t_fix_s: float | None = None
        self._t_psi_s: float | None = None

    def predict(self, t_s: float) -> None:
        """Nothing to propagate; only tracks time and rejects non-finite stamps."""
        if not math.isfinite(t_s):
            self.rejected_samples += 1
        elif self._t_s is None or t_s > self._t_s:
            self._t_s = t_s

    def update_position(self, t_s: float, x_n_m: float, y_e_m: float) -> None:
        if not (math.isfinite(t_s) and math.isfinite(x_n_m) and math.isfinite(y_e_m)):
            self.rejected_samples += 1
            return
        if self._t_fix_s is not None and t_s > self._t_fix_s:
            dt_s = t_s - self._t_fix_s
            self._x_dot_mps = (x_n_m - self._x_n_m) / dt_s
            self._y_dot_mps = (y_e_m - self._y_e_m) / dt_s
        self._x_n_m, self._y_e_m, self._t_fix_s = x_n_m, y_e_m, t_s
        self.predict(t_s)

    def update_heading(self, t_s: float, psi_rad: float) -> None:
        if not (math.isfinite(t_s) and math.isfinite(psi_rad)):
            self.rejected_samples += 1
            return
        if self._t_psi_s is not None and t_s > self._t_psi_s:
            self._r_radps = wrap_angle_rad(psi_rad - self._psi_rad) / (t_s - self._t_psi_s)
        self._psi_rad, self._t_psi_s = wrap_angle_rad(psi_rad), t_s
        self.predict(t_s)

    def state(self, t_s: float) -> NavState:
        return NavState(t_s=t_s, eta=np.array([self._x_n_m, self._y_e_m, self._psi_rad]),
                        nu=_body_velocity(self._psi_rad, self._x_dot_mps, self._y_dot_mps,
                                          self._r_radps))


def make_estimator(cfg) -> KalmanEstimator | DifferenceEstimator:
    """Build the estimator named by cfg.type ("kalman" or "difference"); attribute access only."""
    kind = str(cfg.type).strip().lower()
    if kind == "kalman":
        return KalmanEstimator(position_std_m=cfg.position_std_m, heading_std_rad=cfg.heading_std_rad,
                               accel_std_mps2=cfg.accel_std_mps2,
                               yaw_accel_std_radps2=cfg.yaw_accel_std_radps2,
                               velocity_meas_std_mps=cfg.velocity_meas_std_mps)
    if kind == "difference":
        return DifferenceEstimator()
    raise ValueError(f"unknown estimator type {cfg.type!r}; expected 'kalman' or 'difference'")
