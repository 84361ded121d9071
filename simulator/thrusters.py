"""What the vessel's thrusters really do: the truth the controller never sees.

Thrust T = K_T(J) rho D^4 |n| n (paper eq. 1) with
- K_T falling linearly with advance ratio J = (1 - w) V_a / (|n| D) and reaching zero at
  `kt_zero_advance_ratio` (a straight-line fit of an open-water diagram, paper Fig. 1); V_a is the
  water speed along the thruster's axis, the thrust configuration column dotted with the
  velocity relative to the water, signed so that inflow in the thrust direction unloads the blade;
- reverse thrust a fraction `reverse_ratio` of forward thrust (asymmetric blade sections);
- a shaft-speed limit and a first-order shaft-speed lag (motor plus drive);
- `thrust_scale` times the nominal coefficient: the uncertainty the network has to learn.
"""
from __future__ import annotations

import math

import numpy as np


class ThrusterBank:
    def __init__(self, thrusters, plant, rho_kgpm3: float):
        self.configuration = np.array(thrusters.configuration, dtype=float)
        self.count = self.configuration.shape[1]
        diameter = np.array(thrusters.diameter_m, dtype=float)
        self._diameter_m = [float(d) for d in diameter]
        nominal_gain = np.array(thrusters.k_t, dtype=float) * rho_kgpm3 * diameter**4
        self._gain = [float(g) * plant.thrust_scale for g in nominal_gain]
        self._reverse_ratio = float(plant.reverse_ratio)
        self._time_constant_s = float(plant.motor_time_constant_s)
        self._max_rps = float(plant.max_shaft_speed_rps)
        self._inv_j0 = 0.0 if math.isinf(plant.kt_zero_advance_ratio) else 1.0 / plant.kt_zero_advance_ratio
        self._inflow_factor = 1.0 - float(plant.wake_fraction)
        self.columns = [tuple(float(x) for x in self.configuration[:, i]) for i in range(self.count)]
        self.n_rps = [0.0] * self.count
        self.target_rps = [0.0] * self.count

    def command(self, n_rps) -> None:
        """New shaft-speed targets; the drive clips them to what the motor can do."""
        if len(n_rps) != self.count:
            raise ValueError(f"expected {self.count} shaft-speed commands, got {len(n_rps)}")
        limit = self._max_rps
        values = n_rps.tolist() if isinstance(n_rps, np.ndarray) else n_rps  # floats, fast
        self.target_rps = [min(max(float(n), -limit), limit) for n in values]

    def advance(self, dt_s: float) -> None:
        """Move actual shaft speeds towards their targets (exact first-order lag over dt)."""
        if self._time_constant_s <= 0.0:
            self.n_rps = list(self.target_rps)
            return
        alpha = 1.0 - math.exp(-dt_s / self._time_constant_s)
        self.n_rps = [n + alpha * (target - n) for n, target in zip(self.n_rps, self.target_rps)]

    def thrust_n(self, u_r: float, v_r: float, r: float) -> list[float]:
        """Thrust of each thruster (N) at the current shaft speeds and relative velocity."""
        thrust = []
        for n, gain, diameter, (tx, ty, tn) in zip(self.n_rps, self._gain, self._diameter_m, self.columns):
            if n == 0.0:
                thrust.append(0.0)
                continue
            k_t_ratio = 1.0
            if self._inv_j0:
                axial_mps = (tx * u_r + ty * v_r + tn * r) * (1.0 if n > 0.0 else -1.0)
                advance = self._inflow_factor * axial_mps / (abs(n) * diameter)
                k_t_ratio = min(max(1.0 - advance * self._inv_j0, 0.0), 1.0)
            force = gain * k_t_ratio * abs(n) * n
            thrust.append(force if n > 0.0 else force * self._reverse_ratio)
        return thrust

    @property
    def inflow_dependent(self) -> bool:
        """Whether thrust depends on the velocity through the water (K_T falls with J)."""
        return bool(self._inv_j0)

    def force_xyn(self, u_r: float, v_r: float, r: float) -> tuple[float, float, float]:
        """The thrusters' generalised force T f = [X N, Y N, N N m] at the current shaft speeds.

        thrust_n's arithmetic in its order, summed as it goes, with no list and no min/max calls
        (bit for bit the same: tests/test_model.py). The plant calls this at every RK4 stage when
        thrust depends on the flow: the realistic 400 s circle went from 18.1 to 15.4 s of CPU."""
        tx = ty = tn = 0.0
        inv_j0, inflow, reverse = self._inv_j0, self._inflow_factor, self._reverse_ratio
        for n, gain, diameter, (cx, cy, cn) in zip(self.n_rps, self._gain, self._diameter_m, self.columns):
            if n == 0.0:
                f = 0.0
            else:
                abs_n = abs(n)
                k_t_ratio = 1.0
                if inv_j0:
                    axial_mps = cx * u_r + cy * v_r + cn * r
                    advance = inflow * (axial_mps if n > 0.0 else -axial_mps) / (abs_n * diameter)
                    k_t_ratio = 1.0 - advance * inv_j0  # clipped to [0, 1] as thrust_n's min(max()), NaN kept
                    if k_t_ratio < 0.0:
                        k_t_ratio = 0.0
                    elif k_t_ratio > 1.0:
                        k_t_ratio = 1.0
                f = gain * k_t_ratio * abs_n * n
                if n < 0.0:
                    f *= reverse
            tx += cx * f
            ty += cy * f
            tn += cn * f
        return tx, ty, tn

    def shaft_speeds(self) -> np.ndarray:
        return np.array(self.n_rps)
