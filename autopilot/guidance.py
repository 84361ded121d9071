"""Guidance: turn a manoeuvre into a reference pose eta_d(t) and its rate (pure functions of t)."""
from __future__ import annotations

import math

import numpy as np

from autopilot.messages import Reference


class CircleGuidance:
    """Experiment I, eqs. (71)-(72): a circle of radius a (m) sailed at speed b (m/s).

    The printed heading atan2(x_dot, y_dot) starts at 0 rad, not the stated 1.57 rad; the
    tangent heading atan2(y_dot, x_dot) does, so that is used.
    """

    def __init__(self, radius_m: float, speed_mps: float, center_m=(0.0, 0.0)):
        self.radius_m, self.speed_mps = float(radius_m), float(speed_mps)
        self.center_x_m, self.center_y_m = (float(c) for c in center_m)
        self.rate_radps = self.speed_mps / self.radius_m

    def reference(self, t_s: float) -> Reference:
        phase = self.rate_radps * t_s
        c, s = math.cos(phase), math.sin(phase)
        x_dot, y_dot = -self.speed_mps * s, self.speed_mps * c
        eta_d = np.array([self.center_x_m + self.radius_m * c, self.center_y_m + self.radius_m * s, math.atan2(y_dot, x_dot)])
        return Reference(t_s=t_s, eta_d=eta_d, eta_d_dot=np.array([x_dot, y_dot, self.rate_radps]))


class StationKeepingGuidance:
    """Experiment II: hold a fixed pose [x_n_m, y_e_m, psi_rad]; with heading_free, hold the
    position and let the controller turn the bow into the weather."""

    def __init__(self, pose, heading_free: bool = False):
        self.eta_d = np.array(pose, dtype=float)
        self.heading_free = bool(heading_free)

    def reference(self, t_s: float) -> Reference:
        return Reference(t_s=t_s, eta_d=self.eta_d.copy(), eta_d_dot=np.zeros(3), heading_free=self.heading_free)


class TrackGuidance:
    """Experiment III: follow a timed track (autopilot.tracks.TrackReference) along its schedule."""

    def __init__(self, track_reference):
        self.track_reference = track_reference

    def reference(self, t_s: float) -> Reference:
        eta_d, eta_d_dot = self.track_reference.sample(t_s)
        return Reference(t_s=t_s, eta_d=eta_d, eta_d_dot=eta_d_dot)
