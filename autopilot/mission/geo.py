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

TO_GLOBAL_TOL_M = 1e-6  # a thousandth of the finest wire's resolution (Fix2: 1e-8 degrees, ~1 mm)
_TO_GLOBAL_STEPS = 12  # far beyond need: 2-4 within 20 km of the origin
_WGS84_A_M, _WGS84_E2 = 6378137.0, 6.69437999014e-3


def _radii_m(lat_deg: float) -> tuple[float, float]:
    """Metres per radian of latitude (the meridian's radius) and of longitude at lat_deg (WGS84)."""
    s = math.sin(math.radians(lat_deg))
    w = math.sqrt(1.0 - _WGS84_E2 * s * s)
    return _WGS84_A_M * (1.0 - _WGS84_E2) / w**3, _WGS84_A_M / w * math.cos(math.radians(lat_deg))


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
        """The surface point whose to_local is (x_n_m, y_e_m), to TO_GLOBAL_TOL_M.

        Not pymap3d's ned2geodetic: with down = 0 that is a point of the tangent plane, above the
        water away from the origin (31 m up at 20 km), and to_local of its latitude and longitude
        misses by 0.19 m there; it also costs 0.5 ms a call here, and the simulator calls this for
        every fix it sends. Newton steps on to_local (0.04 ms) from the tangent plane gain about
        a thousandfold a step within 20 km."""
        if not (math.isfinite(x_n_m) and math.isfinite(y_e_m)):
            return math.nan, math.nan
        m_per_rad_lat, m_per_rad_lon = _radii_m(self.lat0_deg)
        lat, lon = self.lat0_deg, self.lon0_deg
        dn, de = x_n_m, y_e_m
        for _ in range(_TO_GLOBAL_STEPS):
            lat += math.degrees(dn / m_per_rad_lat)
            lon += math.degrees(de / m_per_rad_lon)
            n, e = self.to_local(lat, lon)
            dn, de = x_n_m - n, y_e_m - e
            if abs(dn) < TO_GLOBAL_TOL_M and abs(de) < TO_GLOBAL_TOL_M:
                break
        return lat, lon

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
