"""The local north-east frame: to_global is the inverse of to_local on the water's surface."""
from __future__ import annotations

import math

import numpy as np
import pymap3d
import pytest

from autopilot.mission.geo import TO_GLOBAL_TOL_M, LocalFrame

ORIGINS = [(63.43, 10.39), (-33.9, 151.2), (0.0, 0.0), (80.0, -179.99), (45.0, 179.999), (-60.0, -70.0)]


@pytest.mark.parametrize("lat0, lon0", ORIGINS)
def test_to_global_lands_on_the_surface_point_whose_local_coordinates_were_asked(lat0, lon0):
    frame = LocalFrame(lat0, lon0)
    rng = np.random.default_rng(7)
    for x_n_m, y_e_m in [(0.0, 0.0), *rng.uniform(-20_000.0, 20_000.0, (200, 2))]:
        lat, lon = frame.to_global(x_n_m, y_e_m)
        # pymap3d's own NED of that surface point: the asked metres, below the tangent plane by
        # the Earth's curvature (d^2 / 2R).
        n, e, d = pymap3d.geodetic2ned(lat, lon, 0.0, lat0, lon0, 0.0)
        assert abs(n - x_n_m) < TO_GLOBAL_TOL_M and abs(e - y_e_m) < TO_GLOBAL_TOL_M
        assert d == pytest.approx((x_n_m**2 + y_e_m**2) / (2 * 6.37e6), rel=0.01, abs=1e-9)
        assert -90.0 <= lat <= 90.0


def test_near_the_origin_it_is_pymap3ds_ned2geodetic():
    """The tangent plane and the surface part by d^3/R^2 horizontally: 2e-5 m at 1 km."""
    frame = LocalFrame(63.43, 10.39)
    for x_n_m, y_e_m in [(1000.0, 0.0), (0.0, -1000.0), (700.0, 700.0), (3.0, 4.0)]:
        lat, lon = frame.to_global(x_n_m, y_e_m)
        ref_lat, ref_lon, _ = pymap3d.ned2geodetic(x_n_m, y_e_m, 0.0, 63.43, 10.39, 0.0)
        assert abs(lat - ref_lat) * 111e3 < 1e-4 and abs(lon - ref_lon) * 111e3 * math.cos(math.radians(63.43)) < 1e-4


def test_non_finite_metres_give_nan():
    frame = LocalFrame(63.43, 10.39)
    for bad in ((math.nan, 0.0), (0.0, math.inf)):
        assert all(math.isnan(v) for v in frame.to_global(*bad))
