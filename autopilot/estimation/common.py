"""What every estimator shares: the filter clock, the state constructors, the variance rules.

Pure algorithm: no clocks, time arrives as arguments (seconds, monotonic).
"""
from __future__ import annotations

import math

import numpy as np

from autopilot.messages import NavState
from autopilot.model import wrap_angle

# F/Q/R are reused while dt stays within this relative tolerance: timestamps formed as k*0.01
# differ by a few ulp tick to tick, and exact float equality would rebuild every call.
DT_REL_TOL = 1e-6
# Covariance of a "known pose" reset: the vessel is assumed roughly at rest, not exactly.
RESET_SPEED_STD_MPS = 0.5
RESET_YAW_RATE_STD_RADPS = 0.2
# InputKalmanEstimator's prior on the bias accelerations (at reset and before it): zero mean,
# wide enough that the fixes, not the prior, set the estimate within a minute or so.
RESET_BIAS_STD_MPS2 = 0.02
RESET_YAW_BIAS_STD_RADPS2 = 0.02
# InputKalmanEstimator's bias random-walk rates when the configuration names none (per sqrt(s)).
DEFAULT_BIAS_STD_MPS2 = 0.01
DEFAULT_YAW_BIAS_STD_RADPS2 = 0.01
# Before any reset the pose is unknown; a wide prior lets the first measurements take over.
UNKNOWN_POSITION_STD_M = 1.0e3
UNKNOWN_HEADING_STD_RAD = math.pi


def measurement_variance(std: float, default_var: float) -> float:
    """A sample's reported accuracy as a variance, or default_var when it reports none (NaN, not
    positive, infinite): the one rule every filter and the gate apply."""
    return std * std if 0.0 < std < math.inf else default_var


def body_velocity(psi_rad: float, x_dot_mps: float, y_dot_mps: float, r_radps: float) -> np.ndarray:
    """nu = [R(psi)^T [x_dot, y_dot], r]: local north-east velocity into surge/sway."""
    c, s = math.cos(psi_rad), math.sin(psi_rad)
    return np.array([c * x_dot_mps + s * y_dot_mps, -s * x_dot_mps + c * y_dot_mps, r_radps])


def quotient_variance(velocity_meas_std_mps: float, position_std_m: float, dt_fix_s: float) -> float:
    """Variance of the Remark 2 quotient over a fix interval: at least twice the fixes' variance
    over dt^2 (see `_PoseFixKalman.update_position`)."""
    return max(velocity_meas_std_mps ** 2, 2.0 * position_std_m ** 2 / dt_fix_s ** 2)


def checked_pose(t_s: float, eta) -> tuple[float, float, float]:
    """A reset's pose [x_n_m, y_e_m, psi_rad] as floats; ValueError unless time and pose are finite."""
    x_n_m, y_e_m, psi_rad = (float(v) for v in eta)
    if not all(math.isfinite(v) for v in (t_s, x_n_m, y_e_m, psi_rad)):
        raise ValueError(f"reset needs a finite time and pose, got t={t_s}, eta={eta}")
    return x_n_m, y_e_m, psi_rad


def constant_velocity_state(t_state_s: float | None, t_s: float, x_n_m: float, y_e_m: float, psi_rad: float,
                             x_dot: float, y_dot: float, psi_dot: float) -> NavState:
    """The NavState at t_s of a state held at t_state_s, extrapolated at constant velocity
    (never backwards)."""
    t_state_s = t_state_s if t_state_s is not None else t_s
    if math.isfinite(t_s) and t_s > t_state_s:
        dt_s = t_s - t_state_s
        x_n_m += x_dot * dt_s
        y_e_m += y_dot * dt_s
        psi_rad += psi_dot * dt_s
        t_state_s = t_s
    return NavState(t_s=t_state_s, eta=np.array([x_n_m, y_e_m, wrap_angle(psi_rad)]),
                    nu=body_velocity(psi_rad, x_dot, y_dot, psi_dot))


def input_state(t_state_s: float | None, t_s: float, pose, rate, bias, accel) -> NavState:
    """The NavState at t_s of a known-input filter's state [pose, rate, bias] held at t_state_s,
    extrapolated under the held input plus the bias (never backwards)."""
    x_n_m, y_e_m, psi_rad = pose
    x_dot, y_dot, psi_dot = rate
    b_x, b_y, b_psi = bias
    t_state_s = t_state_s if t_state_s is not None else t_s
    if math.isfinite(t_s) and t_s > t_state_s:
        dt_s = t_s - t_state_s
        a_x, a_y, a_psi = accel
        a_x, a_y, a_psi = a_x + b_x, a_y + b_y, a_psi + b_psi
        half_dt2 = 0.5 * dt_s * dt_s
        x_n_m += x_dot * dt_s + a_x * half_dt2
        y_e_m += y_dot * dt_s + a_y * half_dt2
        psi_rad += psi_dot * dt_s + a_psi * half_dt2
        x_dot += a_x * dt_s
        y_dot += a_y * dt_s
        psi_dot += a_psi * dt_s
        t_state_s = t_s
    return NavState(t_s=t_state_s, eta=np.array([x_n_m, y_e_m, wrap_angle(psi_rad)]),
                    nu=body_velocity(psi_rad, x_dot, y_dot, psi_dot), accel_bias_ned=np.array([b_x, b_y, b_psi]))


def is_float_vector(values) -> bool:
    """A 1-d float64 array: its tolist() is already the floats a per-element float() would give."""
    return isinstance(values, np.ndarray) and values.ndim == 1 and values.dtype == np.float64


def input_variance(accel_std_ned):
    """(var_x, var_y, var_psi) of a 1-sigma input error, None for none (or all zero), False if
    it is not three finite numbers >= 0."""
    if accel_std_ned is None:
        return None
    s = accel_std_ned.tolist() if is_float_vector(accel_std_ned) else [float(v) for v in accel_std_ned]
    if len(s) != 3 or not (0.0 <= s[0] < math.inf and 0.0 <= s[1] < math.inf and 0.0 <= s[2] < math.inf):
        return False
    return None if s == [0.0, 0.0, 0.0] else (s[0] * s[0], s[1] * s[1], s[2] * s[2])




class FilterClock:
    """The time bookkeeping every Kalman estimator shares (filterpy-backed or not): `_t_s` is
    the time the state is at, `_dt_model_s` the step the cached model matrices were built for."""

    rejected_samples: int
    _t_s: float | None
    _dt_model_s: float

    def _step_s(self, t_s: float) -> float | None:
        """The step to propagate to t_s, or None: a non-finite time is rejected and counted,
        the first time only starts the clock, and a non-positive step (stale or repeated
        time) is a no-op."""
        if not math.isfinite(t_s):
            self.rejected_samples += 1
            return None
        if self._t_s is None:
            self._t_s = t_s
            return None
        dt_s = t_s - self._t_s
        return dt_s if dt_s > 0.0 else None

    def _model_changed(self, dt_s: float) -> bool:
        """F/Q (and B) are rebuilt only when dt moves beyond the tolerance (nan at the start)."""
        return not abs(dt_s - self._dt_model_s) <= DT_REL_TOL * dt_s


