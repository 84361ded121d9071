"""Distance to the path itself, and how far behind its schedule the vessel sails it.

The time-based error (rse_*) compares the vessel with where the reference is *now*; a governed
reference that slows down beyond capacity is judged by the path instead. The path is the
un-governed guidance sampled in path time (every `step_s`) as a polyline; the vessel's nearest
point on it is found by walking from the last one (the vessel moves continuously, so a path
that crosses itself is not mistaken for its other pass), and its path time, interpolated along
the segment, gives the along-track lag t - tau.
"""
from __future__ import annotations

import math

from autopilot.offline.experiments.metrics import steady_start_s


class PathProjector:
    """Nearest point of a sampled path: (distance m, path time s)."""

    def __init__(self, guidance, t_start_s: float, t_end_s: float, step_s: float = 0.25):
        n = max(2, int(math.ceil((t_end_s - t_start_s) / step_s)) + 1)
        self._t, self._x, self._y = [], [], []
        for i in range(n):
            t = min(t_start_s + i * step_s, t_end_s)
            x, y, _ = guidance.reference(t).eta_d.tolist()
            self._t.append(t)
            self._x.append(x)
            self._y.append(y)
        self._k = 0  # the segment [k, k + 1] nearest last time

    def _segment(self, k: int, px: float, py: float) -> tuple[float, float]:
        x0, y0 = self._x[k], self._y[k]
        dx, dy = self._x[k + 1] - x0, self._y[k + 1] - y0
        length2 = dx * dx + dy * dy
        u = 0.0 if length2 == 0.0 else min(1.0, max(0.0, ((px - x0) * dx + (py - y0) * dy) / length2))
        ex, ey = px - (x0 + u * dx), py - (y0 + u * dy)
        return math.hypot(ex, ey), self._t[k] + u * (self._t[k + 1] - self._t[k])

    def nearest(self, x_m: float, y_m: float, reference_t_s: float = math.inf) -> tuple[float, float]:
        """Hill-climb from the last segment to a nearer neighbour while there is one. Where the
        schedule stands still (zero-length segments, equally near) it steps forward, but not
        past the reference's own path time reference_t_s."""
        last = len(self._t) - 2
        k = self._k
        best = self._segment(k, x_m, y_m)
        while True:
            if k < last:
                ahead = self._segment(k + 1, x_m, y_m)
                if ahead[0] < best[0] or (ahead[0] == best[0] and self._t[k + 2] <= reference_t_s):
                    best, k = ahead, k + 1
                    continue
            if k > 0:
                behind = self._segment(k - 1, x_m, y_m)
                if behind[0] < best[0]:
                    best, k = behind, k - 1
                    continue
            break
        self._k = k
        return best


class PathMetrics:
    """path_error_mean_m / path_error_max_m over the steady window (as rse_steady_*),
    along_track_lag_s (at the end of the run) and its largest value."""

    EMPTY = {"path_error_mean_m": None, "path_error_max_m": None, "along_track_lag_s": None,
             "along_track_lag_max_s": None}  # no path known before the run

    def __init__(self, projector: PathProjector, duration_s: float):
        self.projector = projector
        self.steady_from_s = steady_start_s(duration_s)
        self.steady_samples = 0
        self.error_sum_m = 0.0
        self.error_max_m = 0.0
        self.lag_s = 0.0
        self.lag_max_s = 0.0

    def add(self, t_s: float, x_m: float, y_m: float, reference_t_s: float) -> float:
        """One tick: the true position and the governed reference's path time."""
        distance_m, path_t_s = self.projector.nearest(x_m, y_m, reference_t_s)
        self.lag_s = t_s - path_t_s
        self.lag_max_s = max(self.lag_max_s, self.lag_s)
        if t_s >= self.steady_from_s - 1e-9:
            self.steady_samples += 1
            self.error_sum_m += distance_m
            self.error_max_m = max(self.error_max_m, distance_m)
        return distance_m

    def summary(self) -> dict:
        n = self.steady_samples
        return {"path_error_mean_m": self.error_sum_m / n if n else math.nan,
                "path_error_max_m": self.error_max_m if n else math.nan,
                "along_track_lag_s": self.lag_s, "along_track_lag_max_s": self.lag_max_s}
