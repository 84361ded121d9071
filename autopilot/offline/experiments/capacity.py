"""Station-keeping capacity: the force a current asks of the thrusters against what they have.

Analysis with the simulator's truth (the controller never sees it): at rest in a constant current
the hull feels the added-mass Coriolis and damping forces of the relative flow nu_r = -R^T V_c,
so the thrusters must give tau = C_A(nu_r) nu_r + D(nu_r) nu_r. What each thruster has is its true
thrust at +-max_shaft_speed_rps in that inflow (K_T(J), reverse ratio, thrust scale:
simulator/thrusters.py). The capacity margin is the largest s for which s * tau is within the
thrusters' limits, through the null space of T (ConstrainedAllocator) or through the clipped
pseudo-inverse; s >= 1 means the demand can be held exactly.

    python -m autopilot.offline.experiments.capacity [CONFIG] [current_n current_e]
"""
from __future__ import annotations

import math
import sys
from dataclasses import dataclass

import numpy as np

from autopilot.allocation import ConstrainedAllocator, PseudoInverseAllocator
from autopilot.config import load_config
from autopilot.model import VesselModel
from autopilot.offline.experiments.scenarios import REPO_CONFIGS
from simulator.thrusters import ThrusterBank


@dataclass(frozen=True)
class Capacity:
    psi_rad: float
    tau_n: np.ndarray            # [X N, Y N, N N m] the thrusters must give at rest
    lower_n: np.ndarray          # true thrust at -max rps, per thruster
    upper_n: np.ndarray          # true thrust at +max rps
    pinv_thrust_n: np.ndarray    # T^+ tau
    margin_null_space: float     # largest s with s tau within the limits (constrained allocation)
    margin_pinv: float           # the same through the pseudo-inverse


def relative_flow(current_ned_mps, psi_rad: float) -> np.ndarray:
    """nu_r of a vessel at rest heading psi in the current [north, east]: minus the body current."""
    c, s = math.cos(psi_rad), math.sin(psi_rad)
    vn, ve = (float(v) for v in current_ned_mps)
    return np.array([-(c * vn + s * ve), -(-s * vn + c * ve), 0.0])


def hull_force(model: VesselModel, nu_r: np.ndarray) -> np.ndarray:
    """What the thrusters must give to hold a vessel at rest in the relative flow nu_r."""
    ca = model.coriolis_added_mass_force(*nu_r)
    d = model.damping_force(*nu_r)
    return np.array([ca[0] + d[0], ca[1] + d[1], ca[2] + d[2]])


def thrust_limits_in_flow(cfg, nu_r: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """True thrust of each thruster at -max and +max shaft speed, in the inflow of nu_r."""
    limit = cfg.plant.max_shaft_speed_rps
    if not math.isfinite(limit):
        raise ValueError("capacity needs a finite plant.max_shaft_speed_rps")
    bank = ThrusterBank(cfg.thrusters, cfg.plant, cfg.vessel.rho_kgpm3)
    out = []
    for sign in (-1.0, 1.0):
        bank.n_rps = [sign * limit] * bank.count
        out.append(np.array(bank.thrust_n(*nu_r)))
    return out[0], out[1]


def _largest_scale(feasible, s_max: float = 1.0e3, tol: float = 1e-6) -> float:
    if feasible(s_max):
        return math.inf
    lo, hi = 0.0, s_max
    while hi - lo > tol * max(1.0, lo):
        mid = 0.5 * (lo + hi)
        lo, hi = (mid, hi) if feasible(mid) else (lo, mid)
    return lo


def capacity(cfg, current_ned_mps, psi_rad: float) -> Capacity:
    T = np.array(cfg.thrusters.configuration, dtype=float)
    model = VesselModel.from_config(cfg.vessel, cfg.plant.mass_scale, cfg.plant.damping_scale)
    nu_r = relative_flow(current_ned_mps, psi_rad)
    tau = hull_force(model, nu_r)
    lower, upper = thrust_limits_in_flow(cfg, nu_r)
    allocator = ConstrainedAllocator(T)
    pinv = PseudoInverseAllocator(T).pinv
    f0 = pinv @ tau

    def null_space_ok(s):
        return allocator.allocate(s * tau, lower, upper).feasible

    def pinv_ok(s):
        return bool(np.all(s * f0 >= lower) and np.all(s * f0 <= upper))

    return Capacity(psi_rad, tau, lower, upper, f0, _largest_scale(null_space_ok), _largest_scale(pinv_ok))


def largest_current_scale(cfg, current_ned_mps, psi_rad: float) -> float:
    """How many times this current (same direction) the thrusters can hold at psi, null space used."""
    current = np.asarray(current_ned_mps, dtype=float)
    return _largest_scale(lambda q: capacity(cfg, q * current, psi_rad).margin_null_space >= 1.0, s_max=100.0)


def markdown_table(cfg, current_ned_mps, headings_rad) -> str:
    rows = ["| heading (rad) | force needed X, Y, N (N, N, N m) | T+ thrust port, stbd, stern, bow (N) "
            "| margin, null space | margin, T+ |", "|---|---|---|---|---|"]
    for psi in headings_rad:
        c = capacity(cfg, current_ned_mps, psi)
        rows.append(f"| {psi:.2f} | {c.tau_n[0]:.3f}, {c.tau_n[1]:.3f}, {c.tau_n[2]:.3f} | "
                    + ", ".join(f"{f:.2f}" for f in c.pinv_thrust_n)
                    + f" | {c.margin_null_space:.2f} | {c.margin_pinv:.2f} |")
    return "\n".join(rows)


def main(argv: list[str]) -> int:
    config = argv[0] if argv else "configs/realistic.toml"
    if not argv:
        config_path = REPO_CONFIGS / "realistic.toml"
    else:
        config_path = config
    current = [float(v) for v in argv[1:3]] if len(argv) >= 3 else [0.1, 0.1]
    cfg = load_config(config_path)
    c = capacity(cfg, current, 1.57)
    print(f"config {config}, current {current} m/s, at rest, limits at +-{cfg.plant.max_shaft_speed_rps:g} rps")
    print("thrust limits at 1.57 rad (N): lower " + ", ".join(f"{x:.3f}" for x in c.lower_n)
          + "; upper " + ", ".join(f"{x:.3f}" for x in c.upper_n))
    print(f"largest current of this direction held at 1.57 rad: x{largest_current_scale(cfg, current, 1.57):.3f}")
    print()
    print(markdown_table(cfg, current, [round(k * math.pi / 12, 2) for k in range(-12, 12)] + [1.57]))
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
