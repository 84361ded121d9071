"""Cybership II 3-DOF maneuvering model (paper eqs. 4-12, 14-16).

Pure functions of the body velocity nu = [u, v, r] and heading psi. The controller builds one
with the nominal parameters, the simulator one with the true parameters (scaled masses and
damping). The hot paths (`hydro_force`) are written out in scalars: for 3x3 systems that is
several times faster than building numpy matrices at every call.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class VesselModel:
    """Mass, Coriolis and damping terms of eq. (4) for one parameter set.

    Hydrodynamic coefficients follow the paper's (and Fossen's) sign convention: added-mass and
    damping derivatives are negative for a passive hull.
    """

    mass_kg: float
    x_g_m: float
    i_z_kgm2: float
    x_udot: float
    y_vdot: float
    y_rdot: float
    n_vdot: float
    n_rdot: float
    x_u: float
    y_v: float
    y_r: float
    n_v: float
    n_r: float
    x_uu: float
    x_uuu: float
    y_vv: float
    y_rv: float
    y_vr: float
    y_rr: float
    n_vv: float
    n_rv: float
    n_vr: float
    n_rr: float

    @classmethod
    def from_config(cls, vessel, mass_scale: float = 1.0, damping_scale: float = 1.0) -> "VesselModel":
        """Build from a `[vessel]` config section; the scales turn nominal into true values."""
        values = {name: float(getattr(vessel, name)) for name in cls.__dataclass_fields__}
        for name in _MASS_TERMS:
            values[name] *= mass_scale
        for name in _DAMPING_TERMS:
            values[name] *= damping_scale
        return cls(**values)

    # -- matrices (eqs. 5-10); used by tests, allocation design and the slow paths ----------
    def rigid_body_mass(self) -> np.ndarray:
        m, xg = self.mass_kg, self.x_g_m
        return np.array([[m, 0.0, 0.0], [0.0, m, m * xg], [0.0, m * xg, self.i_z_kgm2]])

    def added_mass(self) -> np.ndarray:
        return -np.array(
            [[self.x_udot, 0.0, 0.0], [0.0, self.y_vdot, self.y_rdot], [0.0, self.n_vdot, self.n_rdot]]
        )

    def mass_matrix(self) -> np.ndarray:
        return self.rigid_body_mass() + self.added_mass()

    def coriolis_rigid_body(self, nu: np.ndarray) -> np.ndarray:
        u, v, r = nu
        m, xg = self.mass_kg, self.x_g_m
        a = m * (xg * r + v)
        return np.array([[0.0, 0.0, -a], [0.0, 0.0, m * u], [a, -m * u, 0.0]])

    def coriolis_added_mass(self, nu: np.ndarray) -> np.ndarray:
        u, v, r = nu
        c13 = self.y_vdot * v + 0.5 * (self.n_vdot + self.y_rdot) * r
        c23 = -self.x_udot * u
        return np.array([[0.0, 0.0, c13], [0.0, 0.0, c23], [-c13, -c23, 0.0]])

    def coriolis(self, nu: np.ndarray) -> np.ndarray:
        return self.coriolis_rigid_body(nu) + self.coriolis_added_mass(nu)

    def damping(self, nu: np.ndarray) -> np.ndarray:
        u, v, r = nu
        au, av, ar = abs(u), abs(v), abs(r)
        d11 = self.x_uu * au + self.x_uuu * u * u
        d22 = self.y_vv * av + self.y_rv * ar
        d23 = self.y_vr * av + self.y_rr * ar
        d32 = self.n_vv * av + self.n_rv * ar
        d33 = self.n_vr * av + self.n_rr * ar
        return -np.array(
            [
                [self.x_u + d11, 0.0, 0.0],
                [0.0, self.y_v + d22, self.y_r + d23],
                [0.0, self.n_v + d32, self.n_r + d33],
            ]
        )

    # -- fast paths ---------------------------------------------------------------------------
    def damping_force(self, u: float, v: float, r: float) -> tuple[float, float, float]:
        """D(nu) nu, written out."""
        au, av, ar = abs(u), abs(v), abs(r)
        fx = -(self.x_u + self.x_uu * au + self.x_uuu * u * u) * u
        fy = -(self.y_v + self.y_vv * av + self.y_rv * ar) * v - (self.y_r + self.y_vr * av + self.y_rr * ar) * r
        fn = -(self.n_v + self.n_vv * av + self.n_rv * ar) * v - (self.n_r + self.n_vr * av + self.n_rr * ar) * r
        return fx, fy, fn

    def coriolis_rigid_body_force(self, u: float, v: float, r: float) -> tuple[float, float, float]:
        """C_RB(nu) nu, written out."""
        m, xg = self.mass_kg, self.x_g_m
        a = m * (xg * r + v)
        return -a * r, m * u * r, a * u - m * u * v

    def coriolis_added_mass_force(self, u: float, v: float, r: float) -> tuple[float, float, float]:
        """C_A(nu) nu, written out."""
        c13 = self.y_vdot * v + 0.5 * (self.n_vdot + self.y_rdot) * r
        c23 = -self.x_udot * u
        return c13 * r, c23 * r, -c13 * u - c23 * v

    def hydro_force(self, nu: np.ndarray) -> np.ndarray:
        """C(nu) nu + D(nu) nu: the known part f(x) the controller cancels in eq. (64)."""
        u, v, r = nu.tolist() if isinstance(nu, np.ndarray) else (float(x) for x in nu)
        return np.array(self.hydro_force_xyn(u, v, r))

    def hydro_force_xyn(self, u: float, v: float, r: float) -> tuple[float, float, float]:
        """`hydro_force` as three floats [X N, Y N, N N m], for callers working in scalars."""
        cx, cy, cn = self.coriolis_rigid_body_force(u, v, r)
        ax, ay, an = self.coriolis_added_mass_force(u, v, r)
        dx, dy, dn = self.damping_force(u, v, r)
        return cx + ax + dx, cy + ay + dy, cn + an + dn

    def kinetic_energy_j(self, nu: np.ndarray) -> float:
        return 0.5 * float(nu @ self.mass_matrix() @ nu)


_MASS_TERMS = ("mass_kg", "i_z_kgm2", "x_udot", "y_vdot", "y_rdot", "n_vdot", "n_rdot")
_DAMPING_TERMS = tuple(
    name for name in VesselModel.__dataclass_fields__ if name not in _MASS_TERMS and name != "x_g_m"
)


def rotation(psi_rad: float) -> np.ndarray:
    """R(psi) of eq. (11): body-fixed to local (north-east) velocities."""
    c, s = math.cos(psi_rad), math.sin(psi_rad)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def wrap_angle(angle_rad: float) -> float:
    """Wrap to (-pi, pi]."""
    wrapped = math.remainder(angle_rad, 2.0 * math.pi)
    return math.pi if wrapped == -math.pi else wrapped


def thrust_configuration(configuration) -> np.ndarray:
    """The 3 x m thrust configuration matrix T of eqs. (14)-(16), (69) from config rows."""
    matrix = np.array(configuration, dtype=float)
    if matrix.ndim != 2 or matrix.shape[0] != 3:
        raise ValueError(f"thrust configuration must have 3 rows (surge, sway, yaw), got shape {matrix.shape}")
    return matrix


def propeller_thrust_n(k_t: np.ndarray, rho_kgpm3: float, diameter_m: np.ndarray, n_rps: np.ndarray) -> np.ndarray:
    """Eq. (1): T = K_T rho D^4 |n| n, elementwise."""
    return k_t * rho_kgpm3 * diameter_m**4 * np.abs(n_rps) * n_rps
