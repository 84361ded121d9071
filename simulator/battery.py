"""The simulated ESCs' battery: simulator truth, which the daemon only sees through esc.Status.

A small model, enough for a failsafe to act on: the open-circuit voltage falls linearly with the
charge used, from `full_v` at full to `empty_v` at `capacity_ah` used (and stays there: a real
cell would collapse), and the terminal voltage sags under load by the internal resistance,
V = V_oc(used) - I R. Charge is only ever drawn (no charging, no recovery of a "rested" cell).
"""
from __future__ import annotations

import math


class Battery:
    def __init__(self, capacity_ah: float, full_v: float, empty_v: float, resistance_ohm: float):
        if not (capacity_ah > 0 and full_v > empty_v >= 0 and resistance_ohm >= 0):
            raise ValueError("battery: need capacity_ah > 0, full_v > empty_v >= 0, resistance_ohm >= 0")
        self.capacity_ah, self.full_v, self.empty_v = capacity_ah, full_v, empty_v
        self.resistance_ohm = resistance_ohm
        self.used_ah = 0.0
        self.current_a = 0.0  # the present draw, which sags the terminal voltage

    def draw(self, current_a: float, dt_s: float) -> None:
        """Draw current_a (A, >= 0; the motors do not regenerate here) for dt_s seconds."""
        current_a = max(0.0, float(current_a)) if math.isfinite(current_a) else 0.0
        self.current_a = current_a
        self.used_ah = min(self.capacity_ah, self.used_ah + current_a * max(0.0, dt_s) / 3600.0)

    @property
    def open_circuit_v(self) -> float:
        return self.full_v - (self.full_v - self.empty_v) * self.used_ah / self.capacity_ah

    @property
    def voltage_v(self) -> float:
        """At the terminals, under the present draw (never below 0 V)."""
        return max(0.0, self.open_circuit_v - self.current_a * self.resistance_ohm)

    @property
    def remaining_pct(self) -> float:
        return 100.0 * (1.0 - self.used_ah / self.capacity_ah)
