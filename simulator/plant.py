"""The Cybership II plant: 3-DOF rigid body in water, integrated with fixed-step RK4.

    eta_dot = R(psi) nu
    M nu_dot = tau_thrusters + R(psi)^T tau_c - C_RB(nu) nu - C_A(nu_r) nu_r - D(nu_r) nu_r + M_A nu_c_dot

nu is the velocity over ground, nu_r = nu - R^T V_c the velocity through the water. For a constant
irrotational current the body-frame current changes only because the hull turns,
nu_c_dot = [r v_c, -r u_c, 0]; the M_A term keeps the added mass accelerating with the water, not
with the ground (Fossen 2011, ch. 10). The true parameters come from the nominal ones and the
`[plant]` scales, so the controller's model is wrong exactly where the config says.

Speed: the in-process experiments spend about half their time here (two RK4 steps of four
derivatives per 100 Hz tick), so the derivative is one closure over float constants with the
model's force formulas (autopilot/model.py) written out in the same order of operations, and the
thrust force is computed once per step when it does not depend on the flow (K_T constant).
The results are bit for bit those of composing the model's methods (tests/test_model.py).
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
        self._derivative = _make_derivative(self.model, self.thrusters, (self.current_n_mps, self.current_e_mps),
                                            (self.force_x_n, self.force_y_n, self.moment_nm))
        self._thrust_n_rps: list[float] | None = None  # shaft speeds _thrust was computed for
        self._thrust = (0.0, 0.0, 0.0)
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

    def _rk4(self, h: float) -> None:
        """One classical RK4 step of length h. The derivative depends on psi, u, v, r only, so
        the stages carry those four; the shaft speeds are held over the step."""
        x, y, psi, u, v, r = self.state
        thrust = None if self.thrusters.inflow_dependent else self._held_thrust()
        deriv = self._derivative
        half_h = 0.5 * h
        a1, b1, c1, d1, e1, f1 = deriv(psi, u, v, r, thrust)
        a2, b2, c2, d2, e2, f2 = deriv(psi + half_h * c1, u + half_h * d1, v + half_h * e1, r + half_h * f1, thrust)
        a3, b3, c3, d3, e3, f3 = deriv(psi + half_h * c2, u + half_h * d2, v + half_h * e2, r + half_h * f2, thrust)
        a4, b4, c4, d4, e4, f4 = deriv(psi + h * c3, u + h * d3, v + h * e3, r + h * f3, thrust)
        w = h / 6.0
        self.state = [x + w * (a1 + 2.0 * a2 + 2.0 * a3 + a4), y + w * (b1 + 2.0 * b2 + 2.0 * b3 + b4),
                      psi + w * (c1 + 2.0 * c2 + 2.0 * c3 + c4), u + w * (d1 + 2.0 * d2 + 2.0 * d3 + d4),
                      v + w * (e1 + 2.0 * e2 + 2.0 * e3 + e4), r + w * (f1 + 2.0 * f2 + 2.0 * f3 + f4)]


    def _held_thrust(self) -> tuple[float, float, float]:
        """T f at the current shaft speeds, when it does not depend on the flow; recomputed
        only when a shaft speed has changed (the substeps of one command share it)."""
        n_rps = self.thrusters.n_rps
        if n_rps != self._thrust_n_rps:
            self._thrust = self.thrusters.force_xyn(0.0, 0.0, 0.0)
            self._thrust_n_rps = list(n_rps)
        return self._thrust


def _make_derivative(model: VesselModel, thrusters: ThrusterBank, current_ne_mps, force_ne_n):
    """The state derivative as a function of (psi, u, v, r, thrust), thrust = T f as (X, Y, N)
    or None to evaluate the thrusters at this stage's flow. Each force is VesselModel's
    `coriolis_rigid_body_force`, `coriolis_added_mass_force` and `damping_force` written out
    with the same operations in the same order."""
    m, xg = model.mass_kg, model.x_g_m
    y_vdot, neg_x_udot = model.y_vdot, -model.x_udot
    half_nvdot_yrdot = 0.5 * (model.n_vdot + model.y_rdot)
    x_u, x_uu, x_uuu = model.x_u, model.x_uu, model.x_uuu
    y_v, y_vv, y_rv, y_r, y_vr, y_rr = model.y_v, model.y_vv, model.y_rv, model.y_r, model.y_vr, model.y_rr
    n_v, n_vv, n_rv, n_r, n_vr, n_rr = model.n_v, model.n_vv, model.n_rv, model.n_r, model.n_vr, model.n_rr
    (mi00, mi01, mi02), (mi10, mi11, mi12), (mi20, mi21, mi22) = np.linalg.inv(model.mass_matrix()).tolist()
    added = model.added_mass()
    ma11, ma22, ma32 = float(added[0, 0]), float(added[1, 1]), float(added[2, 1])
    current_n, current_e = current_ne_mps
    force_x, force_y, moment = force_ne_n
    thrust_at = thrusters.force_xyn
    cos, sin = math.cos, math.sin

    def derivative(psi, u, v, r, thrust):
        c, s = cos(psi), sin(psi)
        u_c = c * current_n + s * current_e
        v_c = -s * current_n + c * current_e
        u_r, v_r = u - u_c, v - v_c
        # C_RB(nu) nu (over ground)
        a = m * (xg * r + v)
        rb_x, rb_y, rb_n = -a * r, m * u * r, a * u - m * u * v
        # C_A(nu_r) nu_r and D(nu_r) nu_r (through the water)
        c13 = y_vdot * v_r + half_nvdot_yrdot * r
        c23 = neg_x_udot * u_r
        ca_x, ca_y, ca_n = c13 * r, c23 * r, -c13 * u_r - c23 * v_r
        au, av, ar = abs(u_r), abs(v_r), abs(r)
        dm_x = -(x_u + x_uu * au + x_uuu * u_r * u_r) * u_r
        dm_y = -(y_v + y_vv * av + y_rv * ar) * v_r - (y_r + y_vr * av + y_rr * ar) * r
        dm_n = -(n_v + n_vv * av + n_rv * ar) * v_r - (n_r + n_vr * av + n_rr * ar) * r
        tx, ty, tn = thrust if thrust is not None else thrust_at(u_r, v_r, r)
        # M_A nu_c_dot with nu_c_dot = [r v_c, -r u_c, 0]; M_A has no surge-sway coupling.
        ma_x = ma11 * r * v_c
        ma_y = ma22 * (-r * u_c)
        ma_n = ma32 * (-r * u_c)
        fx = tx + c * force_x + s * force_y - rb_x - ca_x - dm_x + ma_x
        fy = ty - s * force_x + c * force_y - rb_y - ca_y - dm_y + ma_y
        fn = tn + moment - rb_n - ca_n - dm_n + ma_n
        return (c * u - s * v, s * u + c * v, r,
                mi00 * fx + mi01 * fy + mi02 * fn,
                mi10 * fx + mi11 * fy + mi12 * fn,
                mi20 * fx + mi21 * fy + mi22 * fn)

    return derivative
