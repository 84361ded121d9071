"""The Cybership II plant: 3-DOF rigid body in water, integrated with fixed-step RK4.

    eta_dot = R(psi) nu
    M nu_dot = tau_thrusters + R(psi)^T tau_c - C_RB(nu) nu - C_A(nu_r) nu_r - D(nu_r) nu_r + M_A nu_c_dot

nu is the velocity over ground, nu_r = nu - R^T V_c the velocity through the water. For a constant
irrotational current the body-frame current changes only because the hull turns,
nu_c_dot = [r v_c, -r u_c, 0]; the M_A term keeps the added mass accelerating with the water, not
with the ground (Fossen 2011, ch. 10). The true parameters come from the nominal ones and the
`[plant]` scales, so the controller's model is wrong exactly where the config says.
"""
from __future__ import annotations

import math

import numpy as np

from autopilot.model import VesselModel
from simulator.thrusters import ThrusterBank


class Plant:
    def __init__(self, cfg, eta0=(0.0, 0.0, 0.0), nu0=(0.0, 0.0, 0.0)):
        p = cfg.plant
        self.model = VesselModel.from_config(cfg.vessel, p.mass_scale, p.damping_scale)
        self.thrusters = ThrusterBank(cfg.thrusters, p, cfg.vessel.rho_kgpm3)
        self.max_step_s = float(p.integration_step_s)
        self.current_n_mps, self.current_e_mps = (float(c) for c in cfg.current.velocity_mps)
        self.force_x_n, self.force_y_n, self.moment_nm = (float(f) for f in cfg.disturbance.force_n)
        m_inv = np.linalg.inv(self.model.mass_matrix())
        self._m_inv = [[float(x) for x in row] for row in m_inv]
        added = self.model.added_mass()
        self._ma11, self._ma22, self._ma32 = float(added[0, 0]), float(added[1, 1]), float(added[2, 1])
        self.t_s = 0.0
        self.state = [float(x) for x in (*eta0, *nu0)]

    @property
    def eta(self) -> np.ndarray:
        return np.array(self.state[:3])

    @property
    def nu(self) -> np.ndarray:
        return np.array(self.state[3:])

    def command(self, n_rps) -> None:
        self.thrusters.command(n_rps)

    def step(self, dt_s: float) -> None:
        """Advance by dt_s with RK4 steps no longer than `integration_step_s`."""
        substeps = max(1, math.ceil(dt_s / self.max_step_s - 1e-9))
        h = dt_s / substeps
        for _ in range(substeps):
            self.thrusters.advance(h)
            self._rk4(h)
            self.t_s += h

    def thrust_n(self) -> np.ndarray:
        """Thrust each thruster gives right now (for logs and plots)."""
        _, _, psi, u, v, r = self.state
        u_c, v_c = self._body_current(psi)
        return np.array(self.thrusters.thrust_n(u - u_c, v - v_c, r))

    def _body_current(self, psi: float) -> tuple[float, float]:
        c, s = math.cos(psi), math.sin(psi)
        return c * self.current_n_mps + s * self.current_e_mps, -s * self.current_n_mps + c * self.current_e_mps

    def _derivative(self, state):
        _, _, psi, u, v, r = state
        c, s = math.cos(psi), math.sin(psi)
        u_c = c * self.current_n_mps + s * self.current_e_mps
        v_c = -s * self.current_n_mps + c * self.current_e_mps
        u_r, v_r = u - u_c, v - v_c
        model = self.model
        rb = model.coriolis_rigid_body_force(u, v, r)
        ca = model.coriolis_added_mass_force(u_r, v_r, r)
        dm = model.damping_force(u_r, v_r, r)
        thrust = self.thrusters.thrust_n(u_r, v_r, r)
        tx = ty = tn = 0.0
        for f, (cx, cy, cn) in zip(thrust, self.thrusters.columns):
            tx += cx * f
            ty += cy * f
            tn += cn * f
        # M_A nu_c_dot with nu_c_dot = [r v_c, -r u_c, 0]; M_A has no surge-sway coupling.
        ma_x = self._ma11 * r * v_c
        ma_y = self._ma22 * (-r * u_c)
        ma_n = self._ma32 * (-r * u_c)
        fx = tx + c * self.force_x_n + s * self.force_y_n - rb[0] - ca[0] - dm[0] + ma_x
        fy = ty - s * self.force_x_n + c * self.force_y_n - rb[1] - ca[1] - dm[1] + ma_y
        fn = tn + self.moment_nm - rb[2] - ca[2] - dm[2] + ma_n
        mi = self._m_inv
        return (
            c * u - s * v,
            s * u + c * v,
            r,
            mi[0][0] * fx + mi[0][1] * fy + mi[0][2] * fn,
            mi[1][0] * fx + mi[1][1] * fy + mi[1][2] * fn,
            mi[2][0] * fx + mi[2][1] * fy + mi[2][2] * fn,
        )

    def _rk4(self, h: float) -> None:
        x = self.state
        k1 = self._derivative(x)
        k2 = self._derivative([a + 0.5 * h * b for a, b in zip(x, k1)])
        k3 = self._derivative([a + 0.5 * h * b for a, b in zip(x, k2)])
        k4 = self._derivative([a + h * b for a, b in zip(x, k3)])
        self.state = [a + h / 6.0 * (b1 + 2.0 * b2 + 2.0 * b3 + b4) for a, b1, b2, b3, b4 in zip(x, k1, k2, k3, k4)]
