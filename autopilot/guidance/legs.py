"""Legs: the reference generators a mission is sailed with (pure functions of time).

Each leg starts at t0_s (absolute, given at construction) and answers `reference(t_s)` and
`done(t_s)` for absolute times; `end_pose` is where its reference comes to rest, so the next
leg can start there and the reference stays continuous. Before t0_s a leg holds its start;
after its end it holds `end_pose` with zero rate (a late `done` check never overshoots).
Poses are [x_n_m, y_e_m, psi_rad] in the local frame.
"""
from __future__ import annotations

import math

import numpy as np

from autopilot.messages import Reference
from autopilot.model import wrap_angle


def _pose(pose) -> np.ndarray:
    p = np.array(pose, dtype=float)
    if p.shape != (3,) or not np.all(np.isfinite(p)):
        raise ValueError(f"a pose is three finite numbers [x_n_m, y_e_m, psi_rad], got {pose!r}")
    return p


def _positive(name: str, value: float, allow_inf: bool = False) -> float:
    value = float(value)
    if not (value > 0 and (allow_inf or math.isfinite(value))):
        raise ValueError(f"{name} must be > 0{'' if allow_inf else ' and finite'}, got {value}")
    return value


class Turn:
    """Hold the position and turn the heading at rate_radps, the short way round."""

    def __init__(self, pose, target_psi_rad: float, rate_radps: float, t0_s: float = 0.0):
        self.start_pose = _pose(pose)
        self.t0_s = float(t0_s)
        self.rate_radps = _positive("rate_radps", rate_radps)
        self.delta_rad = wrap_angle(float(target_psi_rad) - self.start_pose[2])
        self.duration_s = abs(self.delta_rad) / self.rate_radps
        self.end_pose = self.start_pose.copy()
        self.end_pose[2] = wrap_angle(float(target_psi_rad))

    def reference(self, t_s: float) -> Reference:
        tau_s = t_s - self.t0_s
        if tau_s >= self.duration_s:
            return Reference(t_s=t_s, eta_d=self.end_pose.copy(), eta_d_dot=np.zeros(3))
        if tau_s < 0.0:
            return Reference(t_s=t_s, eta_d=self.start_pose.copy(), eta_d_dot=np.zeros(3))
        rate = math.copysign(self.rate_radps, self.delta_rad)
        eta_d = self.start_pose.copy()
        eta_d[2] = wrap_angle(self.start_pose[2] + rate * tau_s)
        return Reference(t_s=t_s, eta_d=eta_d, eta_d_dot=np.array([0.0, 0.0, rate]))

    def done(self, t_s: float) -> bool:
        return t_s - self.t0_s >= self.duration_s


class Line:
    """Along the segment start_xy -> end_xy at constant heading psi_rad, with a trapezoidal speed
    profile (accel_mps2 up to speed_mps, cruise, accel_mps2 down to rest), triangular when the
    segment is too short to reach speed_mps. accel_mps2 = inf gives an instant start and stop."""

    def __init__(self, start_xy, end_xy, speed_mps: float, accel_mps2: float, psi_rad: float, t0_s: float = 0.0):
        self.start_xy_m = np.array(start_xy, dtype=float)
        self.end_xy_m = np.array(end_xy, dtype=float)
        if not (np.all(np.isfinite(self.start_xy_m)) and np.all(np.isfinite(self.end_xy_m))):
            raise ValueError(f"Line needs finite end points, got {start_xy!r} -> {end_xy!r}")
        self.speed_mps = _positive("speed_mps", speed_mps)
        self.accel_mps2 = _positive("accel_mps2", accel_mps2, allow_inf=True)
        self.psi_rad = float(psi_rad)
        self.t0_s = float(t0_s)
        delta = self.end_xy_m - self.start_xy_m
        self.length_m = float(math.hypot(*delta))
        self.unit = delta / self.length_m if self.length_m > 0 else np.zeros(2)
        # Peak speed: the cruise speed, or sqrt(a L) when accelerating to it would take more than
        # half the segment.
        self.peak_speed_mps = min(self.speed_mps, math.sqrt(self.accel_mps2 * self.length_m))
        self.ramp_s = self.peak_speed_mps / self.accel_mps2 if self.length_m > 0 else 0.0
        ramp_m = 0.5 * self.peak_speed_mps * self.ramp_s
        self.cruise_s = (self.length_m - 2.0 * ramp_m) / self.peak_speed_mps if self.length_m > 0 else 0.0
        self.duration_s = 2.0 * self.ramp_s + self.cruise_s
        self.end_pose = np.array([self.end_xy_m[0], self.end_xy_m[1], self.psi_rad])

    def profile(self, tau_s: float) -> tuple[float, float]:
        """Distance along the segment (m) and speed (m/s) tau_s after the start."""
        a, v, ramp_s = self.accel_mps2, self.peak_speed_mps, self.ramp_s
        if tau_s <= 0.0:
            return 0.0, 0.0
        if tau_s >= self.duration_s:
            return self.length_m, 0.0
        if tau_s < ramp_s:
            return 0.5 * a * tau_s * tau_s, a * tau_s
        if tau_s <= ramp_s + self.cruise_s:
            return 0.5 * v * ramp_s + v * (tau_s - ramp_s), v
        left_s = self.duration_s - tau_s  # mirror of the start ramp
        return self.length_m - 0.5 * a * left_s * left_s, a * left_s

    def reference(self, t_s: float) -> Reference:
        if self.done(t_s):  # exactly the end point, not start + L * unit
            return Reference(t_s=t_s, eta_d=self.end_pose.copy(), eta_d_dot=np.zeros(3))
        s_m, s_dot_mps = self.profile(t_s - self.t0_s)
        xy = self.start_xy_m + s_m * self.unit
        xy_dot = s_dot_mps * self.unit
        return Reference(t_s=t_s, eta_d=np.array([xy[0], xy[1], self.psi_rad]),
                         eta_d_dot=np.array([xy_dot[0], xy_dot[1], 0.0]))

    def done(self, t_s: float) -> bool:
        return t_s - self.t0_s >= self.duration_s


class Hold:
    """Station keeping at pose for duration_s (for ever by default: experiment II); heading_free
    holds the position and lets the controller turn the bow into the weather."""

    def __init__(self, pose, duration_s: float = math.inf, heading_free: bool = False, t0_s: float = 0.0):
        self.end_pose = _pose(pose)
        self.duration_s = float(duration_s)
        if not self.duration_s >= 0:
            raise ValueError(f"duration_s must be >= 0, got {duration_s}")
        self.heading_free = bool(heading_free)
        self.t0_s = float(t0_s)

    def reference(self, t_s: float) -> Reference:
        return Reference(t_s=t_s, eta_d=self.end_pose.copy(), eta_d_dot=np.zeros(3), heading_free=self.heading_free)

    def done(self, t_s: float) -> bool:
        return t_s - self.t0_s >= self.duration_s


class Arc:
    """A circle at speed_mps: phase from north towards east,
    x = cx + R cos(phase), y = cy + R sin(phase); clockwise (as seen on a north-up chart) is
    increasing phase. The heading is the tangent atan2(y_dot, x_dot). Done after `turns` turns
    (fractional allowed, inf for ever)."""

    def __init__(self, center_xy, radius_m: float, speed_mps: float, start_phase_rad: float, turns: float,
                 clockwise: bool = True, t0_s: float = 0.0):
        self.center_x_m, self.center_y_m = (float(c) for c in center_xy)
        self.radius_m = _positive("radius_m", radius_m)
        self.speed_mps = _positive("speed_mps", speed_mps)
        self.start_phase_rad = float(start_phase_rad)
        self.turns = float(turns)
        if not self.turns >= 0:
            raise ValueError(f"turns must be >= 0, got {turns}")
        self.direction = 1.0 if clockwise else -1.0
        self.t0_s = float(t0_s)
        self.rate_radps = self.speed_mps / self.radius_m
        self.duration_s = self.turns * 2.0 * math.pi / self.rate_radps
        self.end_pose = self._moving(self.duration_s).eta_d if math.isfinite(self.duration_s) else None

    @classmethod
    def circle(cls, radius_m: float, speed_mps: float, center_m=(0.0, 0.0)) -> Arc:
        """Experiment I, eqs. (71)-(72): a circle of radius a (m) sailed at speed b (m/s) for ever,
        from phase 0 at t = 0. The printed heading atan2(x_dot, y_dot) starts at 0 rad, not the
        stated 1.57 rad; the tangent heading atan2(y_dot, x_dot) does, so that is used."""
        return cls(center_m, radius_m, speed_mps, start_phase_rad=0.0, turns=math.inf)

    def _moving(self, tau_s: float, t_s: float = 0.0) -> Reference:
        phase = self.start_phase_rad + self.direction * (self.rate_radps * tau_s)
        c, s = math.cos(phase), math.sin(phase)
        x_dot, y_dot = -self.direction * self.speed_mps * s, self.direction * self.speed_mps * c
        eta_d = np.array([self.center_x_m + self.radius_m * c, self.center_y_m + self.radius_m * s, math.atan2(y_dot, x_dot)])
        return Reference(t_s=t_s, eta_d=eta_d, eta_d_dot=np.array([x_dot, y_dot, self.direction * self.rate_radps]))

    def reference(self, t_s: float) -> Reference:
        tau_s = t_s - self.t0_s
        if tau_s >= self.duration_s:
            return Reference(t_s=t_s, eta_d=self.end_pose.copy(), eta_d_dot=np.zeros(3))
        if tau_s < 0.0:
            return Reference(t_s=t_s, eta_d=self._moving(0.0).eta_d, eta_d_dot=np.zeros(3))
        return self._moving(tau_s, t_s)

    def done(self, t_s: float) -> bool:
        return t_s - self.t0_s >= self.duration_s
