"""Raw Remark 2 of the paper: the latest measurements for pose, difference quotients for speed.
Kept as a baseline and a fallback."""
from __future__ import annotations

import math

import numpy as np

from autopilot.estimation.common import body_velocity
from autopilot.messages import NavState
from autopilot.model import wrap_angle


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
        self._x_n_m, self._y_e_m, self._psi_rad = x_n_m, y_e_m, wrap_angle(psi_rad)
        self._x_dot_mps = self._y_dot_mps = self._r_radps = 0.0
        self._t_fix_s: float | None = None
        self._t_psi_s: float | None = None

    def predict(self, t_s: float) -> None:
        """Nothing to propagate; only tracks time and rejects non-finite stamps."""
        if not math.isfinite(t_s):
            self.rejected_samples += 1
        elif self._t_s is None or t_s > self._t_s:
            self._t_s = t_s

    def update_position(self, t_s: float, x_n_m: float, y_e_m: float, std_m: float = math.nan) -> None:
        """The latest fix is the position (its accuracy has nowhere to go)."""
        if not (math.isfinite(t_s) and math.isfinite(x_n_m) and math.isfinite(y_e_m)):
            self.rejected_samples += 1
            return
        if self._t_fix_s is not None and t_s > self._t_fix_s:
            dt_s = t_s - self._t_fix_s
            self._x_dot_mps = (x_n_m - self._x_n_m) / dt_s
            self._y_dot_mps = (y_e_m - self._y_e_m) / dt_s
        self._x_n_m, self._y_e_m, self._t_fix_s = x_n_m, y_e_m, t_s
        self.predict(t_s)

    def update_heading(self, t_s: float, psi_rad: float, std_rad: float = math.nan) -> None:
        if not (math.isfinite(t_s) and math.isfinite(psi_rad)):
            self.rejected_samples += 1
            return
        if self._t_psi_s is not None and t_s > self._t_psi_s:
            self._r_radps = wrap_angle(psi_rad - self._psi_rad) / (t_s - self._t_psi_s)
        self._psi_rad, self._t_psi_s = wrap_angle(psi_rad), t_s
        self.predict(t_s)

    def pose(self) -> tuple[float, float, float]:
        return self._x_n_m, self._y_e_m, self._psi_rad

    def pose_variances(self) -> tuple[float, float, float]:
        """No covariance: the latest measurements are taken as exact (a gate then uses the
        measurement noise alone)."""
        return 0.0, 0.0, 0.0

    def state(self, t_s: float) -> NavState:
        return NavState(t_s=t_s, eta=np.array([self._x_n_m, self._y_e_m, self._psi_rad]),
                        nu=body_velocity(self._psi_rad, self._x_dot_mps, self._y_dot_mps,
                                          self._r_radps))


