"""Latitude and longitude to the controller's local north-east frame and back (pymap3d).

The local frame's origin is a configured geodetic point (mavlink.origin_*); the simulator and the
estimator work in metres around it. Altitude plays no part on a boat.
"""
from __future__ import annotations

import math

import pymap3d

from autopilot.mission.items import FRAME_LOCAL_NED, GLOBAL_FRAMES, MissionItem


class LocalFrame:
    def __init__(self, origin_lat_deg: float, origin_lon_deg: float):
        self.lat0_deg, self.lon0_deg = float(origin_lat_deg), float(origin_lon_deg)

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
