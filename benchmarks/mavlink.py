"""MAVLink ground-station figures: a slot, not a measurement, until the link exists.

`mission_upload_500_s` is to be the wall time for a ground station (MAVSDK or pymavlink) to
upload a 500-item mission to the daemon over MAVLink/UDP on loopback. The MAVLink link is
another issue, being built now; until it lands this group reports null with its reason rather
than a number for something that does not exist. To fill the slot: measure in `run` and
return the Figure with its value (and drop NOT_BUILT).
"""
from __future__ import annotations

from benchmarks.common import Context, Figure

NOT_BUILT = "MAVLink link not built yet"


def run(ctx: Context) -> list[Figure]:
    return [Figure("mission_upload_500_s", None, "s",
                   "ground station uploads a 500-item mission to the daemon over MAVLink (loopback UDP)", NOT_BUILT)]
