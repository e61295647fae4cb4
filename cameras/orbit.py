"""Circular lunar orbits and off-nadir pointing geometry, for synthetic pushbroom cameras.

A synthetic orbital view is fixed by a target point on the ground, the heading of the ground
track there, the orbit altitude and the tilt of the boresight off nadir (roll across track,
pitch along track). :func:`pointing_orbit` finds the circular orbit and the spacecraft position
at the centre time such that the tilted boresight passes through the target; :class:`CircularOrbit`
then gives position, velocity and the orbital (forward, right, down) frame at any time.

The orbit is Keplerian and circular, ``|r| = a``, angular rate ``n = sqrt(GM / a^3)``, and is
fixed in the body frame: the Moon's rotation (2.66e-6 rad/s, 4.6 m/s at the equator against
~1.6 km/s of orbital speed) is neglected, so ground-track heading and orbit heading coincide.

Frames and angles
    *forward* is the velocity direction, *down* is ``-r / |r|``, *right* is ``down x forward``
    (to the right of the ground track, seen flying). Heading is the azimuth of *forward*,
    degrees clockwise from north. The boresight tilted by ``roll`` (to the right positive) and
    ``pitch`` (forward positive) is ``b = sin(pitch) cos(roll) forward + sin(roll) right +
    cos(roll) cos(pitch) down``; its angle off nadir ``eta`` has ``cos(eta) = cos(roll)
    cos(pitch)``.

Constant
    ``GM_MOON = 4.9028e12 m^3/s^2``: 4902.800066 km^3/s^2 in the JPL DE430 ephemeris (Folkner et
    al. 2014, IPN Progress Report 42-196), in agreement with the GRAIL gravity fields (Konopliv
    et al. 2013, 4902.80007 km^3/s^2).

>>> v = circular_speed(1737400.0 + 100e3)
>>> round(v, 1)
1633.5
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from ._checks import as_points
from .errors import CameraError
from .frames import MOON, Body, LocalFrame

__all__ = [
    "GM_MOON",
    "circular_speed",
    "orbital_period",
    "CircularOrbit",
    "PointingSolution",
    "pointing_orbit",
    "boresight_in_orbital_frame",
    "intersect_sphere",
]

#: Gravitational parameter of the Moon, m^3/s^2 (DE430: 4902.800066 km^3/s^2; see module doc).
GM_MOON = 4.9028e12


def circular_speed(radius: float, gm: float = GM_MOON) -> float:
    """Speed (m/s) on a circular orbit of ``radius`` metres: ``sqrt(GM / r)``."""
    radius = float(radius)
    if not (math.isfinite(radius) and radius > 0.0):
        raise CameraError(f"orbit radius must be a positive number of metres, got {radius!r}")
    return math.sqrt(gm / radius)


def orbital_period(radius: float, gm: float = GM_MOON) -> float:
    """Period (s) of a circular orbit of ``radius`` metres: ``2 pi sqrt(r^3 / GM)``."""
    return 2.0 * math.pi * radius / circular_speed(radius, gm)


@dataclass(frozen=True)
class CircularOrbit:
    """A circular orbit fixed in the body frame.

    ``r(t) = a (cos(n tau) p0 + sin(n tau) f0)`` with ``tau = t - epoch`` and
    ``n = sqrt(GM / a^3)``; ``p0`` (unit position) and ``f0`` (unit velocity direction,
    orthogonal to ``p0``) at ``epoch``.

    Attributes
    ----------
    radius:
        ``a`` in metres.
    p0, f0:
        ``(3,)`` orthonormal body-fixed unit vectors.
    epoch:
        Time (s) at which the spacecraft is at ``a p0``.
    gm:
        Gravitational parameter, m^3/s^2.
    """

    radius: float
    p0: tuple
    f0: tuple
    epoch: float = 0.0
    gm: float = GM_MOON

    def __post_init__(self):
        p0 = np.asarray(self.p0, dtype=np.float64)
        f0 = np.asarray(self.f0, dtype=np.float64)
        if p0.shape != (3,) or f0.shape != (3,):
            raise CameraError(f"p0 and f0 must be 3-vectors, got shapes {p0.shape} and {f0.shape}")
        if not (np.all(np.isfinite(p0)) and np.all(np.isfinite(f0))):
            raise CameraError("p0 and f0 must be finite")
        if abs(np.linalg.norm(p0) - 1.0) > 1e-9 or abs(np.linalg.norm(f0) - 1.0) > 1e-9 or abs(p0 @ f0) > 1e-9:
            raise CameraError("p0 and f0 must be orthonormal unit vectors")
        circular_speed(self.radius, self.gm)

    @property
    def mean_motion(self) -> float:
        """Angular rate ``n`` in rad/s."""
        return circular_speed(self.radius, self.gm) / self.radius

    @property
    def speed(self) -> float:
        """Orbital speed in m/s."""
        return circular_speed(self.radius, self.gm)

    def _phase(self, t):
        t = np.asarray(t, dtype=np.float64)
        ang = self.mean_motion * (t - self.epoch)
        return np.cos(ang)[..., None], np.sin(ang)[..., None]

    def position(self, t) -> np.ndarray:
        """Body-fixed positions ``(..., 3)`` (m) at times ``t (...)``."""
        c, s = self._phase(t)
        return self.radius * (c * np.asarray(self.p0) + s * np.asarray(self.f0))

    def velocity(self, t) -> np.ndarray:
        """Body-fixed velocities ``(..., 3)`` (m/s) at times ``t (...)``."""
        c, s = self._phase(t)
        return self.speed * (-s * np.asarray(self.p0) + c * np.asarray(self.f0))

    def orbital_frame(self, t) -> np.ndarray:
        """Matrices ``(..., 3, 3)`` whose columns are forward, right, down (body-fixed)."""
        c, s = self._phase(t)
        p = c * np.asarray(self.p0) + s * np.asarray(self.f0)
        fwd = -s * np.asarray(self.p0) + c * np.asarray(self.f0)
        down = -p
        right = np.cross(down, fwd)
        return np.stack([fwd, right, down], axis=-1)


def boresight_in_orbital_frame(roll_deg: float, pitch_deg: float) -> np.ndarray:
    """Unit boresight ``(forward, right, down)`` components for a roll / pitch tilt (degrees)."""
    r, p = math.radians(roll_deg), math.radians(pitch_deg)
    return np.array([math.sin(p) * math.cos(r), math.sin(r), math.cos(r) * math.cos(p)])


@dataclass(frozen=True)
class PointingSolution:
    """Result of :func:`pointing_orbit`.

    Attributes
    ----------
    orbit:
        The :class:`CircularOrbit`, with ``epoch`` the centre time.
    slant_range:
        Distance (m) from the spacecraft at ``epoch`` to the target along the boresight.
    off_nadir_deg:
        Boresight angle off nadir at the spacecraft, degrees.
    emission_deg:
        Angle between the target's local vertical and the direction to the spacecraft, degrees.
    """

    orbit: CircularOrbit
    slant_range: float
    off_nadir_deg: float
    emission_deg: float


def pointing_orbit(target_xyz, heading_deg: float, roll_deg: float, pitch_deg: float, radius: float,
                   epoch: float = 0.0, body: Body = MOON) -> PointingSolution:
    """The circular orbit whose roll / pitch-tilted boresight passes through a target at ``epoch``.

    Parameters
    ----------
    target_xyz:
        ``(3,)`` body-fixed target (m), any height.
    heading_deg:
        Azimuth of the ground track (velocity direction) at the target, clockwise from north.
        The velocity at the spacecraft is this direction carried along the great circle from the
        target to the sub-spacecraft point (parallel transport), which is exact at any latitude,
        the poles included.
    roll_deg, pitch_deg:
        Boresight tilt off nadir (see the module docstring), each in ``(-90, 90)``.
    radius:
        Orbit radius ``a`` (m); must exceed the target's radius.
    epoch:
        Time (s) at which the boresight hits the target.

    Geometry: with off-nadir angle ``eta``, the slant range solves ``|S + rho b| = |T|``,
    ``rho = a cos(eta) - sqrt(|T|^2 - a^2 sin^2(eta))``; the central angle between spacecraft and
    target is ``gamma = atan2(rho sin(eta), a - rho cos(eta))`` and the target lies at azimuth
    ``psi = atan2(sin(roll), sin(pitch) cos(roll))`` to the right of the ground track, so
    ``S = a (cos(gamma) T^ - sin(gamma) h_T)`` with ``h_T`` the horizontal unit vector at the
    target at azimuth ``heading + psi``.
    """
    target = as_points(target_xyz, name="target_xyz")
    if target.shape != (3,) or not np.all(np.isfinite(target)):
        raise CameraError(f"target_xyz must be a finite (3,) point, got shape {target.shape}")
    vals = [heading_deg, roll_deg, pitch_deg, radius, epoch]
    if not all(math.isfinite(float(v)) for v in vals):
        raise CameraError(f"heading, roll, pitch, radius and epoch must be finite, got {vals}")
    if not (abs(roll_deg) < 90.0 and abs(pitch_deg) < 90.0):
        raise CameraError(f"roll and pitch must lie in (-90, 90) degrees, got {roll_deg!r}, {pitch_deg!r}")
    r_t = float(np.linalg.norm(target))
    a = float(radius)
    if not a > r_t:
        raise CameraError(f"orbit radius {a:.1f} m must exceed the target's radius {r_t:.1f} m; raise the altitude")
    b_orb = boresight_in_orbital_frame(roll_deg, pitch_deg)
    cos_eta = float(b_orb[2])
    sin_eta = math.hypot(b_orb[0], b_orb[1])  # not sqrt(1 - cos^2): exact for tiny tilts
    disc = r_t * r_t - (a * sin_eta) ** 2
    if disc <= 0.0:
        max_eta = math.degrees(math.asin(r_t / a))
        raise CameraError(
            f"a boresight {math.degrees(math.acos(cos_eta)):.2f} deg off nadir from radius {a:.0f} m misses "
            f"the body (horizon at {max_eta:.2f} deg); reduce roll / pitch or the altitude")
    rho = a * cos_eta - math.sqrt(disc)
    gamma = math.atan2(rho * sin_eta, a - rho * cos_eta)
    psi = math.atan2(b_orb[1], b_orb[0]) if sin_eta > 0.0 else 0.0

    lon, lat = _lonlat_of(target, body)
    frame = LocalFrame(lon, lat, 0.0, body)
    east, north, up = frame.rotation
    t_hat = target / r_t
    # make the local basis exactly tangent at the target (frames.LocalFrame uses the ellipsoid
    # normal, which equals the radial direction on a sphere)
    east = east - (east @ t_hat) * t_hat
    east /= np.linalg.norm(east)
    north = np.cross(t_hat, east)
    az = math.radians(heading_deg) + psi
    h_t = math.sin(az) * east + math.cos(az) * north
    m_hat = np.cross(t_hat, h_t)  # left of h_t, normal to the spacecraft-target great circle
    s_hat = math.cos(gamma) * t_hat - math.sin(gamma) * h_t
    h_s = math.cos(gamma) * h_t + math.sin(gamma) * t_hat
    f_s = math.cos(psi) * h_s + math.sin(psi) * m_hat
    # remove round-off so the orbit's basis is orthonormal to 1e-15
    s_hat /= np.linalg.norm(s_hat)
    f_s -= (f_s @ s_hat) * s_hat
    f_s /= np.linalg.norm(f_s)
    orbit = CircularOrbit(a, tuple(s_hat.tolist()), tuple(f_s.tolist()), float(epoch))
    emission = math.degrees(math.atan2(a * math.sin(gamma), a * math.cos(gamma) - r_t))
    return PointingSolution(orbit, rho, math.degrees(math.atan2(sin_eta, cos_eta)), emission)


def _lonlat_of(xyz: np.ndarray, body: Body):
    from .frames import xyz_to_lonlat

    lon, lat, _ = xyz_to_lonlat(xyz, body)
    return float(lon), float(lat)


def intersect_sphere(origins, dirs, radius: float) -> np.ndarray:
    """First intersection ``(..., 3)`` of rays with the sphere ``|X| = radius`` (body centre).

    ``X = o + s d`` with the smallest ``s >= 0`` solving ``|o + s d|^2 = radius^2``. With
    ``b = o . d`` and ``c = |o|^2 - radius^2`` the near root is taken in the cancellation-free
    form ``s = c / (-b + sqrt(b^2 - |d|^2 c))`` (origin outside the sphere), which keeps full
    precision at lunar radius. NaN where the ray misses the sphere or points away from it.
    ``origins`` and ``dirs`` are ``(..., 3)`` and broadcast; ``dirs`` need not be unit.
    """
    o = as_points(origins, name="origins")
    d = as_points(dirs, name="dirs")
    o, d = np.broadcast_arrays(o, d)
    dd = np.sum(d * d, axis=-1)
    bh = np.sum(o * d, axis=-1)  # half the linear coefficient
    c = np.sum(o * o, axis=-1) - radius * radius
    disc = bh * bh - dd * c
    with np.errstate(invalid="ignore", divide="ignore"):
        root = np.sqrt(disc)
        # outside the sphere (c > 0) and heading in (bh < 0): near root c / (-bh + root)
        # inside the sphere (c < 0): the only forward root (-bh + root) / dd
        s_out = c / (-bh + root)
        s_in = (-bh + root) / dd
        s = np.where(c > 0.0, s_out, s_in)
        ok = (disc >= 0.0) & np.isfinite(s) & (s >= 0.0) & ((c <= 0.0) | (bh < 0.0))
    s = np.where(ok, s, np.nan)
    return o + s[..., None] * d
