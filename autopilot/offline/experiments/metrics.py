"""Tracking metrics, accumulated tick by tick so memory does not grow with run length."""
from __future__ import annotations

import math

import numpy as np

SETTLED_ERROR_M = 0.25
STEADY_START_S = 100.0


def steady_start_s(duration_s: float) -> float:
    """Steady state is t >= 100 s, or the last 75% of a run shorter than 400 s."""
    return min(STEADY_START_S, 0.25 * duration_s)


class TrackingMetrics:
    def __init__(self, duration_s: float):
        self.steady_from_s = steady_start_s(duration_s)
        self.samples = 0
        self.steady_samples = 0
        self.steady_error_sum_m = 0.0
        self.steady_error_max_m = 0.0
        self.error_max_m = 0.0
        self.last_unsettled_s: float | None = None
        self.shaft_speed_abs_max_rps = 0.0
        self._previous_n: list[float] | None = None
        self._steady_accel_sum = 0.0
        self._steady_accel_samples = 0
        self.final_error_m = math.nan

    def add(self, t_s: float, error_m: float, n_rps, dt_s: float) -> None:
        """One tick: position error (m) and actual shaft speeds (rps, a sequence or an array).

        Float scalars throughout: at 4 thrusters numpy's per-call cost is most of the work,
        and the sums below are the ones np.max/np.mean form for so few values.
        """
        n = n_rps.tolist() if isinstance(n_rps, np.ndarray) else [float(x) for x in n_rps]
        self.samples += 1
        self.final_error_m = error_m
        self.error_max_m = max(self.error_max_m, error_m)
        if error_m > SETTLED_ERROR_M:
            self.last_unsettled_s = t_s
        self.shaft_speed_abs_max_rps = max(self.shaft_speed_abs_max_rps, max(map(abs, n)))
        steady = t_s >= self.steady_from_s - 1e-9
        if steady:
            self.steady_samples += 1
            self.steady_error_sum_m += error_m
            self.steady_error_max_m = max(self.steady_error_max_m, error_m)
            if self._previous_n is not None:
                change_sum = 0.0
                for a, b in zip(n, self._previous_n):
                    change_sum += abs(a - b)
                self._steady_accel_sum += change_sum / len(n) / dt_s
                self._steady_accel_samples += 1
        self._previous_n = n

    def summary(self) -> dict:
        steady_mean = self.steady_error_sum_m / self.steady_samples if self.steady_samples else math.nan
        if self.final_error_m > SETTLED_ERROR_M or not math.isfinite(self.final_error_m):
            settling = None
        else:
            settling = 0.0 if self.last_unsettled_s is None else self.last_unsettled_s
        accel = self._steady_accel_sum / self._steady_accel_samples if self._steady_accel_samples else math.nan
        return {
            "rse_steady_mean_m": steady_mean,
            "rse_steady_max_m": self.steady_error_max_m if self.steady_samples else math.nan,
            "rse_max_m": self.error_max_m,
            "settling_time_s": settling,
            "shaft_speed_abs_max_rps": self.shaft_speed_abs_max_rps,
            "shaft_accel_mean_rps2": accel,
            "steady_start_s": self.steady_from_s,
        }
