"""Latitude and longitude to the controller's local north-east frame and back (pymap3d).

The local frame's origin is a configured geodetic point (mavlink.origin_*); the simulator and the
estimator work in metres around it. Altitude plays no part on a boat.
"""
from __future__ import annotations

import logging
import math

import pymap3d

from autopilot.mission.items import FRAME_LOCAL_NED, GLOBAL_FRAMES, MissionItem


log = logging.getLogger("autopilot")


class LocalFrame:
    """first_fix: the origin is the configured one only until `first_fix` moves it to the first
    good fix of a global receiver (as ArduPilot sets its EKF origin), once; a mission on any lake
    then works without a config edit. Items are stored as lat/lon and turned local when sailed,
    so a mission uploaded before that first fix still goes where it says."""

    def __init__(self, origin_lat_deg: float, origin_lon_deg: float, first_fix: bool = False):
        self.lat0_deg, self.lon0_deg = float(origin_lat_deg), float(origin_lon_deg)
        self.awaiting_first_fix = bool(first_fix)

    def first_fix(self, lat_deg: float, lon_deg: float) -> bool:
        """A receiver's first good fix; True if it became the origin."""
        if not self.awaiting_first_fix:
            return False
        self.lat0_deg, self.lon0_deg = float(lat_deg), float(lon_deg)
        self.awaiting_first_fix = False
        log.info("local origin set at the first fix: %.7f, %.7f", self.lat0_deg, self.lon0_deg)
        return True

    def to_local(self, lat_deg: float, lon_deg: float) -> tuple[float, float]:
        n, e, _ = pymap3d.geodetic2ned(lat_deg, lon_deg, 0.0, self.lat0_deg, self.lon0_deg, 0.0)
        return float(n), float(e)

    def to_global(self, x_n_m: float, y_e_m: float) -> tuple[float, float]:
        lat, lon, _ = pymap3d.ned2geodetic(x_n_m, y_e_m, 0.0, self.lat0_deg, self.lon0_deg, 0.0)
        return float(lat), float(lon)

    def item_position(self, item: MissionItem) -> tuple[float, float]:
        """An item's position in the local frame (m); NaN for items without one."""
        if item.frame in GLOBAL_FRAMES:
            return self.to_local(item.x / 1e7, item.y / 1e7)
        if item.frame == FRAME_LOCAL_NED:
            return item.x / 1e4, item.y / 1e4
        return math.nan, math.nan

    def distance_m(self, item: MissionItem) -> float:
        x, y = self.item_position(item)
        return math.hypot(x, y)
