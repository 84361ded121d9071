"""Simulated position and heading sensors: the truth, sampled at their rates, with white noise."""
from __future__ import annotations

import math

import numpy as np

from autopilot.messages import HeadingSample, PositionFix
from autopilot.model import wrap_angle


class _Schedule:
    """Fires at multiples of 1/rate; tolerant of float drift in the caller's clock."""

    def __init__(self, rate_hz: float):
        self.period_s = 1.0 / rate_hz
        self.next_index = 0

    def due(self, t_s: float) -> bool:
        if t_s + 1e-9 < self.next_index * self.period_s:
            return False
        self.next_index = math.floor(t_s / self.period_s + 1e-9) + 1
        return True


class SensorSuite:
    def __init__(self, sensors):
        self.rng = np.random.default_rng(sensors.seed)
        self.position_noise_m = float(sensors.position_noise_m)
        self.heading_noise_rad = float(sensors.heading_noise_rad)
        self._position = _Schedule(sensors.position_rate_hz)
        self._heading = _Schedule(sensors.heading_rate_hz)
        self.positions_made = self.headings_made = 0  # what left the sensors, whatever the wire

    def sample(self, t_s: float, eta, stamp_s: float | None = None) -> tuple[PositionFix | None, HeadingSample | None]:
        """The samples due at t_s given the true pose eta = [x, y, psi], stamped stamp_s, or t_s
        when None (the in-process vessel stamps them with their arrival on its own clock)."""
        fix = heading = None
        stamp_s = t_s if stamp_s is None else stamp_s
        if self._position.due(t_s):
            dx, dy = self.rng.normal(0.0, self.position_noise_m, 2) if self.position_noise_m else (0.0, 0.0)
            fix = PositionFix(stamp_s, float(eta[0]) + dx, float(eta[1]) + dy)
            self.positions_made += 1
        if self._heading.due(t_s):
            noise = self.rng.normal(0.0, self.heading_noise_rad) if self.heading_noise_rad else 0.0
            heading = HeadingSample(stamp_s, wrap_angle(float(eta[2]) + noise))
            self.headings_made += 1
        return fix, heading
