"""The sensor front end: every wire's samples pass the same checks into the daemon's mailboxes.

A backend (Zenoh JSON, NMEA 0183, u-blox UBX, ...) only turns its bytes into typed samples
(autopilot/messages.py) and hands them to `SampleIntake.offer`; the intake owns the checks, the
counters and the mailboxes, as ArduPilot's AP_GPS frontend does for its backends. A sample is
fused only if its values are finite, its fix good enough, and its stamp neither later than now
(beyond a small tolerance), nor older than the sensor timeout, nor no later than the last sample
accepted on that sensor. A rejected sample is counted by sensor and reason and never reaches a
mailbox; the mailbox keeps the last good one, which then goes stale, so a stream of bad samples
is a sensor fault named after why they were rejected.
"""
from __future__ import annotations

import math
import threading

from autopilot.messages import FIX_3D

NOT_FINITE, FUTURE, TOO_OLD, OUT_OF_ORDER, OVERSIZE, NO_FIX, DISCONNECTED = (
    "not finite", "stamped in the future", "too old", "out of order", "oversize", "no fix",
    "receiver disconnected")
REASONS = (NOT_FINITE, FUTURE, TOO_OLD, OUT_OF_ORDER, OVERSIZE, NO_FIX, DISCONNECTED)


def stamp_rejection(sample, now_s: float, last_t_s: float | None, *, max_age_s: float,
                    max_future_s: float, min_fix_type: int = FIX_3D) -> str | None:
    """Why a decoded sample may not be fused (None: it may). Pure."""
    if not all(math.isfinite(getattr(sample, name)) for name in sample.VALUES):
        return NOT_FINITE
    if getattr(sample, "fix_type", min_fix_type) < min_fix_type:
        return NO_FIX
    if sample.t_s > now_s + max_future_s:
        return FUTURE
    if now_s - sample.t_s > max_age_s:
        return TOO_OLD
    if last_t_s is not None and sample.t_s <= last_t_s:
        return OUT_OF_ORDER
    return None


class SampleIntake:
    """Checks and counts samples from any number of backends (thread-safe) and fills mailboxes.

    `rejected[sensor][reason]` counts what was refused; `latest_rejection[sensor]` is why the
    newest sample of that sensor was refused (None once one is accepted), for the fault's name.
    """

    def __init__(self, mailboxes: dict, clock, *, max_age_s: float | dict = 0.5, max_future_s: float = 0.05,
                 min_fix_type: int = FIX_3D):
        self.mailboxes = mailboxes
        self.clock = clock
        # Per sensor: a sample older than its sensor's timeout is refused.
        self.max_age_s = {s: float(max_age_s[s] if isinstance(max_age_s, dict) else max_age_s) for s in mailboxes}
        self.max_future_s = float(max_future_s)
        self.min_fix_type = int(min_fix_type)
        self.received = dict.fromkeys(mailboxes, 0)
        self.rejected = {sensor: dict.fromkeys(REASONS, 0) for sensor in mailboxes}
        self.latest_rejection: dict[str, str | None] = dict.fromkeys(mailboxes)
        # Every rejection, and the last one's (sensor, reason): read lock-free by the flight log.
        self.rejections_total = 0
        self.last_rejection: tuple[str, str] | None = None
        self._last_t_s: dict[str, float | None] = dict.fromkeys(mailboxes)
        self._lock = threading.Lock()

    def set_max_age(self, max_age_s: float | dict) -> None:
        """New sensor timeouts (a parameter set between ticks)."""
        ages = {s: float(max_age_s[s] if isinstance(max_age_s, dict) else max_age_s) for s in self.mailboxes}
        with self._lock:
            self.max_age_s = ages

    def offer(self, sensor: str, sample) -> str | None:
        """Check a sample and, if it passes, put it in its mailbox; the rejection reason or None."""
        now_s = self.clock.now_s()
        with self._lock:
            reason = stamp_rejection(sample, now_s, self._last_t_s[sensor], max_age_s=self.max_age_s[sensor],
                                     max_future_s=self.max_future_s, min_fix_type=self.min_fix_type)
            if reason is None:  # under the lock: mailbox order is stamp order
                self._last_t_s[sensor] = sample.t_s
                self.latest_rejection[sensor] = None
                self.received[sensor] += 1
                self.mailboxes[sensor].put(sample, now_s)
                return None
            self.rejected[sensor][reason] += 1
            self.latest_rejection[sensor] = reason
            self.last_rejection, self.rejections_total = (sensor, reason), self.rejections_total + 1
            return reason

    def reject(self, sensor: str, reason: str) -> None:
        """A backend refused something before it was a sample (e.g. an oversize payload)."""
        with self._lock:
            self.rejected[sensor][reason] += 1
            self.latest_rejection[sensor] = reason
            self.last_rejection, self.rejections_total = (sensor, reason), self.rejections_total + 1

    @property
    def samples_received(self) -> int:
        with self._lock:
            return sum(self.received.values())

    @property
    def samples_rejected(self) -> int:
        with self._lock:
            return sum(sum(kinds.values()) for kinds in self.rejected.values())

    def rejected_by_kind(self) -> dict:
        """{sensor: {reason: count}} without the zero counts."""
        with self._lock:
            return {sensor: {k: n for k, n in kinds.items() if n} for sensor, kinds in self.rejected.items()
                    if any(kinds.values())}
