"""Why the vessel may not arm, said before anyone tries: "PreArm: ..." STATUSTEXTs, as ArduPilot
sends them. Pure: the ground link asks `due` each pass with the latest snapshot.

While disarmed and failing its pre-arm checks, each failing check goes out as its own
"PreArm: <reason>" (so none is cut at STATUSTEXT's 50 characters), the first time as soon as a
ground station has been heard, then every `period_s` (ArduPilot's 30 s).
"""
from __future__ import annotations

from autopilot.runtime.commander import prearm_failures
from autopilot.vehicle import VehicleSnapshot

PREARM_TEXT_PERIOD_S = 30.0


class PrearmTexts:
    def __init__(self, period_s: float = PREARM_TEXT_PERIOD_S):
        self.period_s = period_s
        self._next_s: float | None = None  # None: the next failing pass speaks at once

    def due(self, now_s: float, snapshot: VehicleSnapshot, gcs_heard: bool) -> list[str]:
        """The texts to send now (usually none)."""
        if not gcs_heard or snapshot.armed:
            return []
        failures = prearm_failures(snapshot.health, snapshot.mode)
        if not failures or (self._next_s is not None and now_s < self._next_s):
            return []
        self._next_s = now_s + self.period_s
        return [f"PreArm: {reason}" for reason in failures]
