"""The estimator's measurement front end: no sample is believed until it agrees with the estimate.

`CheckedEstimator` wraps any estimator of the registry (registry.py) (same methods, so the pipeline,
the experiments and the daemon drive it unchanged) and does what PX4 EKF2's innovation gates and
ArduPilot's GPS glitch handling do:

- Each position and heading sample is gated on its normalised innovation. The test ratio is
  innovation^2 / max(gate_sigma^2 (P + R), floor^2) on the worse axis, P the predicted variance
  and R the measurement's; above 1 the sample is rejected, counted and never fused. The floor
  (gate_floor_m, gate_floor_rad) is there because the filters' covariances are only as honest
  as their tuning: a filter tuned with little process noise (configs/realistic.toml) is
  overconfident while its model is wrong (thrust x0.7 before the gains are learned), and a bare
  5-sigma gate then rejected good fixes, dead-reckoned on the wrong model, rejected more and
  reset 30 times in 400 s (1.2 m instead of 0.035 m).
- A run of rejections is a glitch episode, with an event when it starts and when it ends.
- When a channel's samples have disagreed for `glitch_reset_s` with none accepted, they are
  believed: the estimate is reset to them, with an event (a real jump, such as an RTK fix that
  changes). Never followed silently, never ignored for ever.
- The state is never non-finite or wildly inconsistent (faster than `max_speed_mps` or
  `max_yaw_rate_radps`, a variance that is not finite or negative): such a state is reset to the
  last accepted samples, with an event, and the estimate counts as unhealthy until a fresh
  position is accepted.

`health(now_s, timeout_s)` is what the daemon's estimate failsafe reads. Pure: no clock, time
arrives as arguments.
"""
from __future__ import annotations

import math
from collections import deque
from dataclasses import dataclass

from autopilot.estimation.common import measurement_variance
from autopilot.estimation.protocol import InputEstimator
from autopilot.messages import NavState
from autopilot.model import wrap_angle


@dataclass(frozen=True)
class GateSettings:
    position_std_m: float  # measurement noise the gate assumes (the filter's own R)
    heading_std_rad: float
    gate_sigma: float = 5.0  # EKF2's default position gate
    gate_floor_m: float = 0.5  # never a glitch closer than this to the prediction
    gate_floor_rad: float = 0.35
    glitch_reset_s: float = 5.0
    max_speed_mps: float = 5.0
    max_yaw_rate_radps: float = 3.0


def gate_settings(estimator_cfg) -> GateSettings:
    c = estimator_cfg
    return GateSettings(position_std_m=c.position_std_m, heading_std_rad=c.heading_std_rad,
                        gate_sigma=c.gate_sigma, gate_floor_m=c.gate_floor_m, gate_floor_rad=c.gate_floor_rad,
                        glitch_reset_s=c.glitch_reset_s,
                        max_speed_mps=c.max_speed_mps, max_yaw_rate_radps=c.max_yaw_rate_radps)


@dataclass(frozen=True)
class EstimatorEvent:
    t_s: float
    kind: str  # "glitch", "glitch_over", "reset", "inconsistent"
    channel: str  # "position", "heading" or "state"
    text: str
    severity: int  # MAV_SEVERITY: 2 critical, 4 warning, 5 notice


@dataclass(frozen=True)
class EstimateHealth:
    ok: bool
    reason: str  # why not ok ("" when ok); stable text, so a fault episode is one episode
    position_age_s: float  # since the last accepted position (sample time to now)
    heading_age_s: float
    position_glitch: bool  # position samples are being rejected right now
    heading_glitch: bool


GLITCH_CLEAR_S = 1.0  # an episode ends after this long without a rejection (interleaved junk would flap)


class _Channel:
    """One measurement kind's gate bookkeeping.

    Two clocks: `rejecting_since_t_s` is the first rejection since the last accepted sample
    (what a reset waits on: none accepted for glitch_reset_s); the episode is what is reported,
    from the first rejection until GLITCH_CLEAR_S without one.
    """

    def __init__(self, name: str, unit: str):
        self.name, self.unit = name, unit
        self.accepted = 0
        self.rejected = 0
        self.not_finite = 0
        self.episodes = 0
        self.resets = 0
        self.last_t_s: float | None = None  # sample time of the last accepted sample
        self.last_value: tuple[float, ...] | None = None
        self.innovation: tuple[float, ...] = (math.nan,)
        self.test_ratio = math.nan
        self.rejecting_since_t_s: float | None = None
        self.rejecting_count = 0
        self.episode_since_t_s: float | None = None
        self.episode_last_reject_t_s = 0.0
        self.episode_rejected = 0

    @property
    def glitch(self) -> bool:
        return self.episode_since_t_s is not None

    def accept(self, t_s: float, value: tuple[float, ...]) -> EstimatorEvent | None:
        self.accepted += 1
        self.last_t_s, self.last_value = t_s, value
        self.rejecting_since_t_s, self.rejecting_count = None, 0
        if self.episode_since_t_s is None or t_s - self.episode_last_reject_t_s < GLITCH_CLEAR_S:
            return None
        event = EstimatorEvent(t_s, "glitch_over", self.name,
                               f"EKF: {self.name} glitch over after "
                               f"{self.episode_last_reject_t_s - self.episode_since_t_s:.1f} s "
                               f"({self.episode_rejected} rejected)", 5)
        self.episode_since_t_s = None
        return event

    def reject(self, t_s: float, ratio: float) -> EstimatorEvent | None:
        self.rejected += 1
        if self.rejecting_since_t_s is None:
            self.rejecting_since_t_s = t_s
        self.rejecting_count += 1
        self.episode_last_reject_t_s = t_s
        if self.episode_since_t_s is not None:
            self.episode_rejected += 1
            return None
        self.episodes += 1
        self.episode_since_t_s, self.episode_rejected = t_s, 1
        return EstimatorEvent(t_s, "glitch", self.name,
                              f"EKF: {self.name} glitch: sample rejected (test ratio {ratio:.3g})", 4)

    def persistent(self, t_s: float, reset_after_s: float) -> bool:
        return (self.rejecting_since_t_s is not None and self.rejecting_count >= 2
                and t_s - self.rejecting_since_t_s >= reset_after_s)

    def restart(self, t_s: float, value: tuple[float, ...]) -> None:
        self.last_t_s, self.last_value = t_s, value
        self.rejecting_since_t_s, self.rejecting_count = None, 0
        self.episode_since_t_s = None

    def summary(self, now_s: float) -> dict:
        return {"accepted": self.accepted, "rejected": self.rejected, "not_finite": self.not_finite,
                "glitch_episodes": self.episodes, "resets": self.resets, "glitch": self.glitch,
                "age_s": None if self.last_t_s is None else now_s - self.last_t_s,
                "test_ratio": None if math.isnan(self.test_ratio) else self.test_ratio,
                f"innovation_{self.unit}": [None if math.isnan(v) else v for v in self.innovation]}


class CheckedEstimator:
    """An estimator behind innovation gates, glitch episodes, resets and a state check."""

    def __init__(self, inner, settings: GateSettings):
        self.inner = inner
        self._use(settings)
        self._takes_input = isinstance(inner, InputEstimator)
        self.position = _Channel("position", "m")
        self.heading = _Channel("heading", "rad")
        self.inconsistent_resets = 0
        self._awaiting_fix = False  # after an inconsistent state, until a position is accepted
        # Bounded: a caller that never drains them (an experiment) must not grow without end.
        self._events: deque[EstimatorEvent] = deque(maxlen=256)

    # -- the estimator interface -----------------------------------------------------------
    def reset(self, t_s: float, eta) -> None:
        self.inner.reset(t_s, eta)
        x_n_m, y_e_m, psi_rad = (float(v) for v in eta)
        self.position.restart(t_s, (x_n_m, y_e_m))
        self.heading.restart(t_s, (psi_rad,))
        self._awaiting_fix = False

    def predict(self, t_s: float) -> None:
        self.inner.predict(t_s)

    def set_input(self, accel_ned, accel_std_ned=None) -> None:
        if self._takes_input:
            if accel_std_ned is None:
                self.inner.set_input(accel_ned)
            else:
                self.inner.set_input(accel_ned, accel_std_ned)

    def update_position(self, t_s: float, x_n_m: float, y_e_m: float, std_m: float = math.nan) -> bool:
        """Gate and fuse a fix; True if it was fused (accepted, or a reset to it). std_m: its
        reported accuracy, the measurement noise of both the gate and the filter (NaN: the
        configured one)."""
        ch = self.position
        if not (math.isfinite(t_s) and math.isfinite(x_n_m) and math.isfinite(y_e_m)):
            ch.not_finite += 1
            return False
        self.inner.predict(t_s)  # to the sample's time, as the update itself would
        px, py, _ = self.inner.pose()
        vx, vy, _ = self.inner.pose_variances()
        ix, iy = x_n_m - px, y_e_m - py
        r = measurement_variance(std_m, self._r_pos_m2)
        g2, floor2 = self._gate2, self._floor_m2
        ratio = max(ix * ix / max(g2 * (vx + r), floor2), iy * iy / max(g2 * (vy + r), floor2))
        ch.innovation, ch.test_ratio = (ix, iy), ratio
        if ratio <= 1.0:  # NaN (a broken covariance) fails this too
            self.inner.update_position(t_s, x_n_m, y_e_m, std_m)
            self._note(ch.accept(t_s, (x_n_m, y_e_m)))
            self._awaiting_fix = False
            return True
        self._note(ch.reject(t_s, ratio))
        if ch.persistent(t_s, self.settings.glitch_reset_s):
            self._reset_channel(ch, t_s, (x_n_m, y_e_m, self.inner.pose()[2]), math.hypot(ix, iy), "m")
            self._awaiting_fix = False
            return True
        return False

    def update_heading(self, t_s: float, psi_rad: float, std_rad: float = math.nan) -> bool:
        """Gate and fuse a heading (any wrapping); True if it was fused."""
        ch = self.heading
        if not (math.isfinite(t_s) and math.isfinite(psi_rad)):
            ch.not_finite += 1
            return False
        self.inner.predict(t_s)
        x, y, psi_state = self.inner.pose()
        innovation = wrap_angle(psi_rad - psi_state)
        r = measurement_variance(std_rad, self._r_psi_rad2)
        ratio = innovation * innovation / max(self._gate2 * (self.inner.pose_variances()[2] + r), self._floor_rad2)
        ch.innovation, ch.test_ratio = (innovation,), ratio
        if ratio <= 1.0:
            self.inner.update_heading(t_s, psi_rad, std_rad)
            self._note(ch.accept(t_s, (psi_rad,)))
            return True
        self._note(ch.reject(t_s, ratio))
        if ch.persistent(t_s, self.settings.glitch_reset_s):
            self._reset_channel(ch, t_s, (x, y, psi_rad), abs(innovation), "rad")
            return True
        return False

    def pose(self) -> tuple[float, float, float]:
        return self.inner.pose()

    def pose_variances(self) -> tuple[float, float, float]:
        return self.inner.pose_variances()

    def state(self, t_s: float) -> NavState:
        """The inner estimate at t_s, never non-finite: an inconsistent one is reset first."""
        try:
            nav = self.inner.state(t_s)
            if self._consistent(nav):
                return nav
        except (ValueError, OverflowError):  # e.g. cos(inf) while extrapolating an infinite rate
            pass
        (x_n_m, y_e_m), (psi_rad,) = self.position.last_value, self.heading.last_value
        t_reset_s = max(self.position.last_t_s, self.heading.last_t_s)
        self.inner.reset(t_reset_s, (x_n_m, y_e_m, psi_rad))
        self.inconsistent_resets += 1
        self._awaiting_fix = True
        self._note(EstimatorEvent(t_s, "inconsistent", "state",
                                  "EKF: inconsistent state (not finite or beyond the vessel's speed): "
                                  "reset to the last accepted position and heading", 2))
        return self.inner.state(t_s)

    def update_params(self, cfg) -> None:
        """A parameter change between ticks (PX4's updateParams()): the gate takes its settings
        anew; the filter keeps its state (its noise parameters are not live)."""
        self._use(gate_settings(cfg.estimator))

    def _use(self, settings: GateSettings) -> None:
        """The settings and the squares the gate compares with, kept together."""
        self.settings = settings
        self._gate2 = settings.gate_sigma ** 2
        self._floor_m2, self._floor_rad2 = settings.gate_floor_m ** 2, settings.gate_floor_rad ** 2
        self._r_pos_m2, self._r_psi_rad2 = settings.position_std_m ** 2, settings.heading_std_rad ** 2

    def params_in_use(self) -> dict:
        s = self.settings
        return {"estimator.gate_sigma": s.gate_sigma, "estimator.gate_floor_m": s.gate_floor_m,
                "estimator.gate_floor_rad": s.gate_floor_rad, "estimator.glitch_reset_s": s.glitch_reset_s,
                "estimator.max_speed_mps": s.max_speed_mps, "estimator.max_yaw_rate_radps": s.max_yaw_rate_radps}

    # -- what the daemon reads ---------------------------------------------------------------
    def health(self, now_s: float, timeout_s: float) -> EstimateHealth:
        pos_age_s = now_s - self.position.last_t_s if self.position.last_t_s is not None else math.inf
        psi_age_s = now_s - self.heading.last_t_s if self.heading.last_t_s is not None else math.inf
        reason = ""
        if self._awaiting_fix:
            reason = "inconsistent state, reset; waiting for an accepted position"
        elif not pos_age_s <= timeout_s:
            reason = f"no position accepted for {timeout_s:g} s"
        elif not psi_age_s <= timeout_s:
            reason = f"no heading accepted for {timeout_s:g} s"
        return EstimateHealth(ok=not reason, reason=reason, position_age_s=pos_age_s, heading_age_s=psi_age_s,
                              position_glitch=self.position.glitch, heading_glitch=self.heading.glitch)

    def events(self) -> list[EstimatorEvent]:
        """Events since the last call (glitch episodes, resets), oldest first."""
        events = list(self._events)
        self._events.clear()
        return events

    def summary(self, now_s: float) -> dict:
        """Counters, innovations and test ratios, for telemetry and the report."""
        return {"position": self.position.summary(now_s), "heading": self.heading.summary(now_s),
                "inconsistent_resets": self.inconsistent_resets}

    @property
    def rejected_samples(self) -> int:
        """Every sample not fused: gated out, not finite, or refused by the inner estimator."""
        return (self.inner.rejected_samples + self.position.rejected + self.position.not_finite
                + self.heading.rejected + self.heading.not_finite)

    # -- internals ---------------------------------------------------------------------------
    def _reset_channel(self, ch: _Channel, t_s: float, eta, jump: float, unit: str) -> None:
        self.inner.reset(t_s, eta)
        value = (eta[0], eta[1]) if ch is self.position else (eta[2],)
        seconds = t_s - ch.rejecting_since_t_s
        ch.resets += 1
        ch.accepted += 1
        ch.restart(t_s, value)
        self._note(EstimatorEvent(t_s, "reset", ch.name,
                                  f"EKF: {ch.name} reset to the samples after {seconds:.1f} s of disagreement "
                                  f"(jump {jump:.3g} {unit})", 4))

    def _consistent(self, nav: NavState) -> bool:
        x, y, psi = nav.eta.tolist()
        u, v, r = nav.nu.tolist()
        var = self.inner.pose_variances()
        s = self.settings
        v_x, v_y, v_psi = var
        return (math.isfinite(x + y + psi) and math.hypot(u, v) <= s.max_speed_mps
                and abs(r) <= s.max_yaw_rate_radps
                and 0.0 <= v_x < math.inf and 0.0 <= v_y < math.inf and 0.0 <= v_psi < math.inf)

    def _note(self, event: EstimatorEvent | None) -> None:
        if event is not None:
            self._events.append(event)
