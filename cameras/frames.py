"""Bodies, geographic <-> body-fixed coordinates, local East-North-Up frames and lunar CRSs.

Conventions (see DESIGN.md):

* a body is a value (:data:`MOON`, :data:`EARTH`); the Moon is the IAU 2015 sphere of radius
  1 737 400 m, the LOLA reference;
* geographic coordinates are longitude east-positive in degrees, wrapped to [-180, 180),
  latitude in degrees and height in metres above the reference surface. On the Moon's sphere
  planetocentric and planetodetic latitude coincide; on an ellipsoid (:data:`EARTH`, WGS84, used
  only so real Earth RPC files can be tested) latitude and height are geodetic, as RPC files and
  GDAL define them;
* body-fixed Cartesian coordinates are metres in float64, always: at lunar radius single precision has a
  spacing of 0.125 m.

>>> import numpy as np
>>> xyz = lonlat_to_xyz(0.0, 0.0, 0.0)
>>> xyz.tolist()
[1737400.0, 0.0, 0.0]
>>> lon, lat, h = xyz_to_lonlat(np.array([0.0, 0.0, -1737500.0]))
>>> float(lat), float(h)
(-90.0, 100.0)
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from functools import cached_property

import numpy as np

from ._checks import as_points
from .errors import CameraError

__all__ = [
    "Body",
    "MOON",
    "EARTH",
    "body_from_name",
    "lonlat_to_xyz",
    "xyz_to_lonlat",
    "wrap_longitude",
    "LocalFrame",
    "lunar_crs",
    "geographic_crs",
    "geocentric_crs",
    "geodesic",
    "geodesic_inverse",
]


@dataclass(frozen=True)
class Body:
    """A reference body: an ellipsoid of revolution (a sphere when ``flattening == 0``).

    Attributes
    ----------
    name:
        Lower-case name used in files (``"moon"``, ``"earth"``).
    radius:
        Equatorial radius (semi-major axis) in metres; for a sphere, its radius.
    flattening:
        ``(a - b) / a``; 0 for a sphere.
    iau_code:
        Base code of the body's CRSs in PROJ's ``IAU_2015`` authority (30100 for the Moon), or
        ``None`` where an EPSG code is used instead.
    """

    name: str
    radius: float
    flattening: float = 0.0
    iau_code: int | None = None

    @property
    def semi_minor(self) -> float:
        """Polar radius in metres."""
        return self.radius * (1.0 - self.flattening)

    @property
    def e2(self) -> float:
        """First eccentricity squared, ``f (2 - f)``."""
        return self.flattening * (2.0 - self.flattening)

    @property
    def is_sphere(self) -> bool:
        return self.flattening == 0.0

    def to_dict(self) -> dict:
        return {"name": self.name, "radius": self.radius, "flattening": self.flattening}


#: The Moon: IAU 2015 mean sphere, R = 1 737 400 m (the LOLA reference radius).
MOON = Body("moon", 1737400.0, 0.0, 30100)
#: The Earth's WGS84 ellipsoid, for real Earth RPC files in tests.
EARTH = Body("earth", 6378137.0, 1.0 / 298.257223563, None)

_BODIES = {"moon": MOON, "earth": EARTH}


def body_from_name(name) -> Body:
    """Return :data:`MOON` or :data:`EARTH` from their name (case-insensitive) or a dict."""
    if isinstance(name, Body):
        return name
    if isinstance(name, dict):
        name = name.get("name")
    key = str(name).strip().lower()
    if key not in _BODIES:
        raise CameraError(f"unknown body {name!r}; use one of {sorted(_BODIES)}")
    return _BODIES[key]


def wrap_longitude(lon):
    """Wrap longitudes in degrees to [-180, 180)."""
    lon = np.asarray(lon, dtype=np.float64)
    return np.mod(lon + 180.0, 360.0) - 180.0


def lonlat_to_xyz(lon, lat, h=0.0, body: Body = MOON) -> np.ndarray:
    """Geographic to body-fixed Cartesian coordinates.

    Parameters
    ----------
    lon, lat:
        Degrees, east-positive longitude; any broadcastable shapes.
    h:
        Metres above the reference surface (sphere or ellipsoid).
    body:
        :data:`MOON` by default.

    Returns
    -------
    ``(..., 3)`` float64 array of metres, the broadcast shape of the inputs plus a last axis.

    For an ellipsoid, ``x = (N + h) cos(lat) cos(lon)``, ``y = (N + h) cos(lat) sin(lon)``,
    ``z = (N (1 - e^2) + h) sin(lat)`` with ``N = a / sqrt(1 - e^2 sin^2 lat)``.
    """
    lon = np.asarray(lon, dtype=np.float64)
    lat = np.asarray(lat, dtype=np.float64)
    h = np.asarray(h, dtype=np.float64)
    lam = np.radians(lon)
    phi = np.radians(lat)
    sphi, cphi = np.sin(phi), np.cos(phi)
    if body.is_sphere:
        n = body.radius
        nz = body.radius
    else:
        n = body.radius / np.sqrt(1.0 - body.e2 * sphi * sphi)
        nz = n * (1.0 - body.e2)
    x = (n + h) * cphi * np.cos(lam)
    y = (n + h) * cphi * np.sin(lam)
    z = (nz + h) * sphi
    x, y, z = np.broadcast_arrays(x, y, z)
    return np.stack([x, y, z], axis=-1)


def xyz_to_lonlat(xyz, body: Body = MOON):
    """Body-fixed Cartesian to geographic coordinates.

    Parameters
    ----------
    xyz:
        ``(..., 3)`` metres, body-fixed.

    Returns
    -------
    ``(lon, lat, h)``: degrees in [-180, 180), degrees, metres above the reference surface;
    each of shape ``xyz.shape[:-1]``.

    On the sphere the inversion is closed-form. On an ellipsoid, latitude is found by three
    fixed-point iterations on the parametric latitude (Bowring 1976), converging to well below a
    micrometre for heights up to ten body radii; height is taken as
    ``p cos(lat) + z sin(lat) - a sqrt(1 - e^2 sin^2 lat)``, stable at the poles.
    """
    xyz = as_points(xyz)
    x, y, z = xyz[..., 0], xyz[..., 1], xyz[..., 2]
    p = np.hypot(x, y)
    lon = wrap_longitude(np.degrees(np.arctan2(y, x)))
    if body.is_sphere:
        lat = np.degrees(np.arctan2(z, p))
        h = np.sqrt(p * p + z * z) - body.radius
        return lon, lat, h
    a, b, e2 = body.radius, body.semi_minor, body.e2
    ep2 = e2 / (1.0 - e2)
    beta = np.arctan2(a * z, b * p)
    for _ in range(3):
        sb, cb = np.sin(beta), np.cos(beta)
        phi = np.arctan2(z + ep2 * b * sb**3, p - e2 * a * cb**3)
        beta = np.arctan2((1.0 - body.flattening) * np.sin(phi), np.cos(phi))
    sphi, cphi = np.sin(phi), np.cos(phi)
    h = p * cphi + z * sphi - a * np.sqrt(1.0 - e2 * sphi * sphi)
    return lon, np.degrees(phi), h


def _enu_rotation(lon: float, lat: float) -> np.ndarray:
    """Rows are the East, North, Up unit vectors in body-fixed coordinates."""
    lam, phi = math.radians(lon), math.radians(lat)
    sl, cl, sp, cp = math.sin(lam), math.cos(lam), math.sin(phi), math.cos(phi)
    return np.array(
        [
            [-sl, cl, 0.0],
            [-sp * cl, -sp * sl, cp],
            [cp * cl, cp * sl, sp],
        ]
    )


class LocalFrame:
    """An East-North-Up tangent frame at a site on a body.

    ``to_local(xyz) = R (xyz - origin)`` and ``to_body(enu) = R^T enu + origin``, where the rows of
    ``R`` are the East, North and Up unit vectors at (lon, lat) and ``origin`` is the site at
    height ``h``. Up is the ellipsoid normal (the radial direction on the Moon). Both maps are
    float64; a round trip at lunar radius is exact to ~1e-9 m.

    Parameters
    ----------
    lon, lat:
        Site in degrees (east-positive longitude).
    h:
        Height of the frame origin above the reference surface, metres.
    body:
        :data:`MOON` by default.

    >>> f = LocalFrame(10.0, -89.5)
    >>> enu = f.to_local(f.to_body([[100.0, -20.0, 3.0]]))
    >>> np.allclose(enu, [[100.0, -20.0, 3.0]], atol=1e-6)
    True
    """

    def __init__(self, lon: float, lat: float, h: float = 0.0, body: Body = MOON):
        vals = np.array([lon, lat, h], dtype=np.float64)
        if not np.all(np.isfinite(vals)):
            raise CameraError(f"LocalFrame needs finite lon, lat, h; got {lon!r}, {lat!r}, {h!r}")
        if not -90.0 <= lat <= 90.0:
            raise CameraError(f"latitude must lie in [-90, 90] degrees, got {lat!r}")
        self.lon = float(wrap_longitude(lon))
        self.lat = float(lat)
        self.h = float(h)
        self.body = body
        self.rotation = _enu_rotation(self.lon, self.lat)
        self.origin = lonlat_to_xyz(self.lon, self.lat, self.h, body)

    def __repr__(self) -> str:
        return f"LocalFrame(lon={self.lon!r}, lat={self.lat!r}, h={self.h!r}, body={self.body.name})"

    def to_local(self, xyz) -> np.ndarray:
        """Body-fixed points ``(..., 3)`` (m) to local East, North, Up ``(..., 3)`` (m)."""
        xyz = as_points(xyz)
        return (xyz - self.origin) @ self.rotation.T

    def to_body(self, enu) -> np.ndarray:
        """Local East, North, Up ``(..., 3)`` (m) to body-fixed points ``(..., 3)`` (m)."""
        enu = as_points(enu, name="enu")
        return enu @ self.rotation + self.origin

    def dirs_to_local(self, dirs) -> np.ndarray:
        """Rotate body-fixed direction vectors ``(..., 3)`` into the local frame (no offset)."""
        return as_points(dirs, name="dirs") @ self.rotation.T

    def dirs_to_body(self, dirs) -> np.ndarray:
        """Rotate local direction vectors ``(..., 3)`` into the body-fixed frame (no offset)."""
        return as_points(dirs, name="dirs") @ self.rotation

    def direction(self, azimuth_deg, elevation_deg) -> np.ndarray:
        """Body-fixed unit vector toward a local azimuth (clockwise from north) and elevation."""
        az = np.radians(np.asarray(azimuth_deg, dtype=np.float64))
        el = np.radians(np.asarray(elevation_deg, dtype=np.float64))
        enu = np.stack([np.sin(az) * np.cos(el), np.cos(az) * np.cos(el), np.sin(el)], axis=-1)
        return self.dirs_to_body(enu)

    def azimuth_elevation(self, dirs):
        """Local azimuth (degrees clockwise from north, [0, 360)) and elevation of directions."""
        enu = self.dirs_to_local(dirs)
        enu = enu / np.linalg.norm(enu, axis=-1, keepdims=True)
        az = np.mod(np.degrees(np.arctan2(enu[..., 0], enu[..., 1])), 360.0)
        el = np.degrees(np.arcsin(np.clip(enu[..., 2], -1.0, 1.0)))
        return az, el

    def lonlat_to_local(self, lon, lat, h=0.0) -> np.ndarray:
        """Geographic coordinates on this frame's body to local ENU ``(..., 3)``."""
        return self.to_local(lonlat_to_xyz(lon, lat, h, self.body))

    def local_to_lonlat(self, enu):
        """Local ENU ``(..., 3)`` to ``(lon, lat, h)`` on this frame's body."""
        return xyz_to_lonlat(self.to_body(enu), self.body)

    def to_dict(self) -> dict:
        return {"lon": self.lon, "lat": self.lat, "h": self.h, "body": self.body.name}

    @classmethod
    def from_dict(cls, d: dict) -> "LocalFrame":
        return cls(float(d["lon"]), float(d["lat"]), float(d.get("h", 0.0)), body_from_name(d.get("body", "moon")))


# ---------------------------------------------------------------------------------------------
# CRSs (pyproj) and geodesics (GeographicLib)


def lunar_crs(code: int):
    """A lunar CRS from PROJ's ``IAU_2015`` authority.

    30100 geographic (ocentric), 30110 / 30115 equirectangular (central meridian 0 / 180),
    30130 / 30135 north / south polar stereographic; see DESIGN.md.
    """
    from pyproj import CRS
    from pyproj.exceptions import CRSError

    try:
        return CRS.from_authority("IAU_2015", int(code))
    except (CRSError, ValueError, TypeError) as exc:
        raise CameraError(f"PROJ has no IAU_2015:{code!r} CRS ({exc}); use 30100-30135 for the Moon") from None


def geographic_crs(body: Body = MOON):
    """The body's geographic (lon, lat) CRS: IAU_2015:30100 for the Moon, EPSG:4326 for Earth."""
    from pyproj import CRS

    if body.iau_code is not None:
        return lunar_crs(body.iau_code)
    return CRS.from_epsg(4326)


def geocentric_crs(body: Body = MOON):
    """The body-fixed Cartesian CRS, built from the geographic CRS's datum.

    PROJ has no code for a lunar geocentric CRS, so one is built from the datum of
    IAU_2015:30100. For the Earth, EPSG:4978.
    """
    from pyproj import CRS
    from pyproj.crs import GeocentricCRS

    if body.iau_code is None:
        return CRS.from_epsg(4978)
    datum = geographic_crs(body).datum
    return GeocentricCRS(name=f"{datum.name} / Ocentric geocentric", datum=datum)


def geodesic(body: Body = MOON):
    """GeographicLib :class:`~geographiclib.geodesic.Geodesic` on the body."""
    from geographiclib.geodesic import Geodesic

    return Geodesic(body.radius, body.flattening)


def geodesic_inverse(lon1, lat1, lon2, lat2, body: Body = MOON):
    """Geodesic distance (m) and forward azimuth (deg, clockwise from north) between points.

    Inputs broadcast; returns two float64 arrays of the broadcast shape.
    """
    g = geodesic(body)
    lon1, lat1, lon2, lat2 = np.broadcast_arrays(
        *(np.asarray(v, dtype=np.float64) for v in (lon1, lat1, lon2, lat2))
    )
    dist = np.empty(lon1.shape)
    azi = np.empty(lon1.shape)
    mask = g.DISTANCE | g.AZIMUTH
    for idx in np.ndindex(lon1.shape):
        r = g.Inverse(lat1[idx], lon1[idx], lat2[idx], lon2[idx], mask)
        dist[idx] = r["s12"]
        azi[idx] = r["azi1"]
    return dist, azi
