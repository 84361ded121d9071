"""Failsafe decisions, pure: given what the mailboxes hold and how old it is, what is wrong.

A sensor fault stops the thrusters (the daemon commands zero) until fresh, finite data returns.
The mailboxes hold only samples that passed the link's checks (drivers/sensor_link.py), so a
stream of rejected samples shows here as a stale sensor, named after why its newest sample was
rejected ("position: not finite", "heading: stamped in the future"). A silent ESC is a warning:
it is reported, the other thrusters keep working (a boat that loses a bow thruster can still be
steered home).
"""
from __future__ import annotations

import math
from dataclasses import dataclass


@dataclass(frozen=True)
class Health:
    faults: tuple[str, ...] = ()
    warnings: tuple[str, ...] = ()

    @property
    def ok(self) -> bool:
        return not self.faults


def assess(now_s: float, sensors: dict, esc_status_times, *, sensor_timeout_s: float | dict,
           esc_timeout_s: float, thruster_names, rejections: dict | None = None) -> Health:
    """What is wrong right now.

    sensors: name -> (latest sample or None, receive time or None); esc_status_times: per
    thruster, the receive time of its last esc.Status, None if it never reported;
    sensor_timeout_s: one for all, or per sensor (a 1 Hz receiver needs more than 0.5 s); rejections:
    name -> why the newest sample on that topic was rejected (None if it was accepted).
    """
    faults = []
    rejections = rejections or {}
    for name, (sample, received_s) in sensors.items():
        why = rejections.get(name)
        timeout_s = sensor_timeout_s[name] if isinstance(sensor_timeout_s, dict) else sensor_timeout_s
        if sample is None:
            faults.append(f"{name}: {why or 'no data'}")
        elif now_s - received_s > timeout_s:
            faults.append(f"{name}: {why or 'stale'}")
        elif not _finite(sample):
            faults.append(f"{name}: not finite")
    warnings = [f"esc {i} ({name}): silent" for i, (name, t) in enumerate(zip(thruster_names, esc_status_times))
                if t is None or now_s - t > esc_timeout_s]
    return Health(tuple(faults), tuple(warnings))


def _finite(sample) -> bool:
    return all(math.isfinite(getattr(sample, name)) for name in sample.VALUES)
