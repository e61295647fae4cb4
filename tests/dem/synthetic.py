"""Analytic lunar terrain for the dem tests: a smooth surface with craters, on any grid.

Heights are a function of East/North metres in the site's local frame, so the same surface can
be laid on grids in different CRSs (equirectangular, polar stereographic, geographic) and
compared exactly, and shifted copies are known in closed form.
"""

from __future__ import annotations

import numpy as np

from cameras.frames import LocalFrame
from dem import DEM, MapGrid

#: (east, north, radius) of the craters, metres; fresh simple craters have depth ~0.2 D
CRATERS = ((100.0, -200.0, 150.0), (-300.0, 250.0, 90.0), (350.0, 300.0, 60.0), (-150.0, -320.0, 45.0))


def terrain(e, n):
    """Height (m) at local East/North (m): rolling relief, a regional tilt, bowl craters with rims."""
    e = np.asarray(e, dtype=np.float64)
    n = np.asarray(n, dtype=np.float64)
    h = 40.0 * np.sin(e / 170.0) * np.cos(n / 230.0) + 0.02 * e - 0.01 * n
    for ce, cn, r in CRATERS:
        d = np.hypot(e - ce, n - cn) / r
        h = h + np.where(d < 1.0, -0.2 * r * (1.0 - d * d), 0.05 * r * np.exp(-8.0 * (d - 1.0) ** 2))
    return h


def site_dem(lon, lat, half_m=500.0, posting=10.0, crs=None, shift=(0.0, 0.0, 0.0), grid=None):
    """DEM of :func:`terrain` at a site; ``shift`` = (east, north, up) moves the surface by it."""
    frame = LocalFrame(lon, lat)
    if grid is None:
        grid = MapGrid.for_site(lon, lat, (-half_m, half_m, -half_m, half_m), posting, crs=crs)
    glon, glat = grid.lonlat()
    enu = frame.lonlat_to_local(glon, glat, np.zeros_like(glon))
    se, sn, su = shift
    return DEM(terrain(enu[..., 0] - se, enu[..., 1] - sn) + su, grid), frame


def terrain_at(frame, lon, lat):
    """:func:`terrain` at geographic points, through ``frame``."""
    enu = frame.lonlat_to_local(lon, lat, np.zeros_like(np.asarray(lon, dtype=np.float64)))
    return terrain(enu[..., 0], enu[..., 1])
