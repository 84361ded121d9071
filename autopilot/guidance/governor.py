"""Path-speed governor: beyond capacity, the reference slows along its path instead of leaving
the vessel behind it (docs/robust_controller.md, "Beyond capacity").

A ship is judged by its distance to the track, not by when it reaches each point. Every
reference here is a function of time, so the governor runs the guidance on a *path time*
tau whose rate sigma = dtau/dt is 1 normally and falls towards 0 while the allocation reports
the demand beyond the thrusters' capacity; it comes back to 1 when capacity returns. The
reference is then eta_d(tau) with rate sigma * eta_d'(tau): the same path, sailed slower,
down to a stop if need be. This works for every guidance that is a function of time (circle,
track, mission legs and the executor that chains them).

Exactness: the governor keeps the lag t - tau, not tau. While it has never acted the lag is
0.0, so tau is t and sigma is 1.0 bit for bit: a run that never goes beyond capacity (every
paper run) is identical with the governor on or off.

Pure: the caller passes the time and the controller's capacity flag.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from autopilot.messages import Reference


@dataclass(frozen=True)
class GovernorSettings:
    slow_down_s: float = 20.0   # s: full speed to a stop while the demand stays beyond capacity
    recover_s: float = 20.0     # s: a stop back to full speed once it is within capacity
    min_speed_ratio: float = 0.0  # sigma never falls below this

    def __post_init__(self):
        if not (self.slow_down_s > 0 and self.recover_s > 0 and 0.0 <= self.min_speed_ratio <= 1.0):
            raise ValueError(f"bad governor settings: {self}")


class PathSpeedGovernor:
    """The path-time clock: sigma falls at 1/slow_down_s per second beyond capacity and rises at
    1/recover_s per second within it (rate limits, so the reference's acceleration stays
    bounded and the feed-forward the controller derives from it has no steps)."""

    def __init__(self, settings: GovernorSettings = GovernorSettings()):
        self.settings = settings
        self.reset(None)

    def reset(self, t_s: float | None) -> None:
        self.speed_ratio = 1.0  # sigma = dtau/dt
        self.lag_s = 0.0        # t - tau: how far the path time is behind the clock
        self._t_s = t_s
        self.active_ticks = 0   # ticks with sigma < 1
        self.ticks = 0

    @property
    def active(self) -> bool:
        return self.speed_ratio < 1.0

    def path_time(self, t_s: float) -> float:
        """tau at t_s (>= the last t_s seen), advancing the clock at the current sigma."""
        if self._t_s is None:
            self._t_s = t_s
        elif t_s > self._t_s:
            if self.speed_ratio < 1.0:
                self.lag_s += (1.0 - self.speed_ratio) * (t_s - self._t_s)
            self._t_s = t_s
        return t_s - self.lag_s if self.lag_s != 0.0 else t_s

    def note_capacity(self, beyond_capacity: bool, dt_s: float) -> None:
        """After a control tick: the allocation said whether the demand was beyond capacity."""
        s = self.settings
        if beyond_capacity:
            self.speed_ratio = max(s.min_speed_ratio, self.speed_ratio - dt_s / s.slow_down_s)
        elif self.speed_ratio < 1.0:
            self.speed_ratio = min(1.0, self.speed_ratio + dt_s / s.recover_s)
        self.ticks += 1
        self.active_ticks += self.speed_ratio < 1.0

    def scale(self, ref: Reference, t_s: float) -> Reference:
        """The reference at path time, re-stamped at t_s, its rate scaled by sigma."""
        if self.speed_ratio == 1.0:
            return ref if ref.t_s == t_s else Reference(t_s, ref.eta_d, ref.eta_d_dot, ref.heading_free)
        return Reference(t_s=t_s, eta_d=ref.eta_d, eta_d_dot=self.speed_ratio * np.asarray(ref.eta_d_dot),
                         heading_free=ref.heading_free)


def make_governor(cfg) -> PathSpeedGovernor | None:
    """The governor `cfg.governor` describes, or None when it is off."""
    g = cfg.governor
    if not g.enabled:
        return None
    return PathSpeedGovernor(GovernorSettings(g.slow_down_s, g.recover_s, g.min_speed_ratio))


__all__ = ["GovernorSettings", "PathSpeedGovernor", "make_governor"]
