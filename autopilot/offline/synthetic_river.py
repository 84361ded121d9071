"""Deterministic SYNTHETIC inland-river voyage standing in for the (non-public) Oude Maas AIS
track of Experiment III.

    python -m autopilot.offline.synthetic_river --out configs/river_synthetic_c70.csv

Built at full scale, then Froude-scaled: a meandering path made of straight reaches and
smooth bends (curvature rises and falls as sin^2, so the yaw rate is continuous), travelled
with a staged speed profile whose changes are raised-cosine ramps (continuous acceleration,
peak ACCEL_PEAK_MPS2).  Froude scaling leaves accelerations unchanged, so the same bound holds
for the model.  No randomness: the bend pattern is fixed tables cycled with coprime lengths.
"""
from __future__ import annotations

import argparse
import math
import sys
from pathlib import Path
from typing import Sequence

import numpy as np

from autopilot.guidance.track import Track, froude_scale, save_track_csv

SCALE = 70.0
DURATION_MODEL_S = 6400.0
DT_MODEL_S = 1.0
ACCEL_PEAK_MPS2 = 0.006           # full scale == model scale under Froude scaling
# (cruise speed m/s full scale, share of the cruising time): the ramps between stages take
# what they need and the rest of DURATION_MODEL_S is shared out, so changing the duration
# keeps the character of the voyage.
SPEED_STAGES = ((2.5, 0.18), (4.0, 0.28), (1.5, 0.14), (3.0, 0.30), (2.0, 0.10))
HEADING_MEAN_RAD = math.radians(-100.0)   # general course west-south-west, like the Oude Maas
FIRST_STRAIGHT_M = 2000.0                 # start (and accelerate) on a straight reach
BEND_OFFSET_DEG = (35, 55, 25, 65, 45, 30, 60, 40)   # heading of reach k off the mean course
BEND_RADIUS_M = (2500, 3000, 2500, 4000, 2800, 3500, 5000)  # minimum radius inside bend k (m, full scale)
STRAIGHT_M = (900, 1400, 600, 2000, 1100)             # reach after bend k
DS_M = 0.5                                            # path integration step


def _ramp_s(dv_mps: float) -> float:
    # raised cosine dv*(1-cos(pi*tau/T))/2 peaks at pi*dv/(2T)
    return math.pi * abs(dv_mps) / (2.0 * ACCEL_PEAK_MPS2)


def speed_profile(t_s: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(speed, distance) at full-scale times: rest -> stages -> rest, no stop in between."""
    total_s = DURATION_MODEL_S * math.sqrt(SCALE)
    speeds = [0.0] + [v for v, _ in SPEED_STAGES] + [0.0]
    ramps = [_ramp_s(b - a) for a, b in zip(speeds[:-1], speeds[1:])]
    cruise_s = total_s - sum(ramps)
    if cruise_s <= 0.0:
        raise ValueError("speed ramps do not fit in DURATION_MODEL_S")
    share_sum = sum(w for _, w in SPEED_STAGES)
    # phases: (duration, v_start, v_end), ramps use the raised cosine, cruises are constant
    phases = []
    for i, (v, share) in enumerate(SPEED_STAGES):
        phases += [(ramps[i], speeds[i], v), (cruise_s * share / share_sum, v, v)]
    phases.append((ramps[-1], speeds[-2], 0.0))
    v_out = np.zeros_like(t_s)
    s_out = np.zeros_like(t_s)
    t0 = s0 = 0.0
    for dur, va, vb in phases:
        tau = np.clip(t_s - t0, 0.0, dur)
        inside = (t_s >= t0) & (t_s <= t0 + dur)
        dv = vb - va
        w = math.pi / dur
        v_out = np.where(inside, va + 0.5 * dv * (1.0 - np.cos(w * tau)), v_out)
        s_out = np.where(t_s >= t0, s0 + va * tau + 0.5 * dv * (tau - np.sin(w * tau) / w), s_out)
        s0 += va * dur + 0.5 * dv * dur
        t0 += dur
    return v_out, s_out


def river_path(length_m: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(s, x_n, y_e) on a DS_M grid: straights and sin^2-curvature bends, at least length_m."""
    pieces = [(FIRST_STRAIGHT_M, 0.0, 0.0)]       # (length, heading change, peak curvature)
    heading, total, k = HEADING_MEAN_RAD, FIRST_STRAIGHT_M, 0
    while total < length_m + 1000.0:
        sign = 1.0 if k % 2 == 0 else -1.0
        target = HEADING_MEAN_RAD + sign * math.radians(BEND_OFFSET_DEG[k % len(BEND_OFFSET_DEG)])
        dpsi = target - heading
        radius = BEND_RADIUS_M[k % len(BEND_RADIUS_M)]
        # heading change of a sin^2 curvature bump with peak 1/R over L is L/(2R)
        bend_len = 2.0 * abs(dpsi) * radius
        pieces += [(bend_len, dpsi, math.copysign(1.0 / radius, dpsi)),
                   (STRAIGHT_M[k % len(STRAIGHT_M)], 0.0, 0.0)]
        total += bend_len + STRAIGHT_M[k % len(STRAIGHT_M)]
        heading, k = target, k + 1
    s = np.arange(0.0, total + DS_M, DS_M)
    psi = np.full_like(s, HEADING_MEAN_RAD)
    s0, psi0 = 0.0, HEADING_MEAN_RAD
    for length, dpsi, kappa in pieces:
        u = np.clip(s - s0, 0.0, length)
        if kappa:
            psi_piece = psi0 + kappa * (0.5 * u - length / (4.0 * math.pi)
                                        * np.sin(2.0 * math.pi * u / length))
        else:
            psi_piece = np.full_like(s, psi0)
        psi = np.where(s >= s0, psi_piece, psi)
        s0, psi0 = s0 + length, psi0 + dpsi
    step = 0.5 * DS_M
    x = np.concatenate([[0.0], np.cumsum(step * (np.cos(psi[1:]) + np.cos(psi[:-1])))])
    y = np.concatenate([[0.0], np.cumsum(step * (np.sin(psi[1:]) + np.sin(psi[:-1])))])
    return s, x, y


def synthetic_river_track(scale: float = SCALE) -> Track:
    """The voyage at model scale (scale=1 gives full scale)."""
    n = int(round(DURATION_MODEL_S / DT_MODEL_S))
    t_full = np.arange(n + 1) * DT_MODEL_S * math.sqrt(SCALE)
    _, dist = speed_profile(t_full)
    s, x, y = river_path(float(dist[-1]))
    full = Track(t_full, np.interp(dist, s, x), np.interp(dist, s, y),
                 "SYNTHETIC river voyage (Oude Maas-like, not real AIS)")
    return froude_scale(full, scale)


def header_comments(track: Track) -> list[str]:
    v = np.hypot(np.diff(track.x_n_m), np.diff(track.y_e_m)) / np.diff(track.t_s)
    return [
        "SYNTHETIC track: not real AIS data",
        "generated by: python -m autopilot.offline.synthetic_river --out configs/river_synthetic_c70.csv",
        "method: deterministic meandering path (straight reaches + bends with sin^2 curvature, "
        f"min radius {min(BEND_RADIUS_M)} m full scale) travelled with staged speeds "
        + " -> ".join(f"{v_:g}" for v_, _ in SPEED_STAGES)
        + f" m/s full scale, from rest to rest, raised-cosine ramps (peak {ACCEL_PEAK_MPS2} m/s^2)",
        f"Froude scale C = {SCALE:g}: lengths / C, times and speeds / sqrt(C)",
        f"model scale: {track.duration_s:.0f} s, {track.length_m:.0f} m, "
        f"max speed {v.max():.3f} m/s, min bend radius {min(BEND_RADIUS_M) / SCALE:.2f} m",
        "Experiment III stream force: tau_c = [0.1, -0.1, 0] N in the global (north, east, yaw) frame",
        "columns: t_s model time (s), x_n_m north (m), y_e_m east (m)",
    ]


def main(argv: Sequence[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", type=Path, required=True)
    args = ap.parse_args(argv)
    track = synthetic_river_track()
    save_track_csv(track, args.out, header_comments(track))
    print(f"{args.out}: {len(track)} samples, {track.duration_s:.0f} s, {track.length_m:.0f} m")
    return 0


if __name__ == "__main__":
    sys.exit(main())
