"""Sensor-side support shared by the tests: receivers' reported accuracies, a sample intake on
real time, and a bounded wait for another thread's counters."""
from __future__ import annotations

import math
import time

from autopilot.common.mailbox import Mailbox
from autopilot.runtime.clock import MonotonicClock
from drivers.sensor_intake import SampleIntake


def reported_std(rng, typical: float) -> float:
    """A sample's reported accuracy as receivers give it: mostly none (NaN: the configured
    noise), often a value, now and then one that means nothing (0, inf, negative)."""
    roll = rng.random()
    if roll < 0.6:
        return math.nan
    if roll < 0.95:
        return float(typical * rng.uniform(0.3, 5.0))
    return float(rng.choice([0.0, math.inf, -1.0]))


def sample_intake():
    """Position and heading mailboxes and the intake that fills them, on real time."""
    mailboxes = {"position": Mailbox(), "heading": Mailbox()}
    return mailboxes, SampleIntake(mailboxes, MonotonicClock(), max_age_s=0.5)


def wait_until(predicate, timeout_s: float = 10.0) -> bool:
    """Whether predicate() became true within timeout_s (polled: a counter another thread moves)."""
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if predicate():
            return True
        time.sleep(0.01)  # polling a counter another thread moves
    return False
