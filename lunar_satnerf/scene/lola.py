"""LOLA-like laser altimetry of the simulated terrain, with LOLA's error budget.

The Lunar Orbiter Laser Altimeter fires at 28 Hz; each pulse is split into five beams whose
~5 m spots form a cross ~50 m across on the ground, rotated 26 deg against the ground track so
the five spots trace five parallel profiles (Smith et al. 2010). At LRO's ~1.6 km/s ground speed
successive shots are ~57 m apart along track.

Tracks (:func:`track_lines`). By default they are the passes of a near-polar orbit: an orbit of
inclination ``i`` crosses the parallel of the site (latitude ``phi``) once ascending and once
descending, with the heading ``psi`` (east of north) given by ``sin psi = cos i / cos phi``
(``180 - psi`` descending); over ``N`` orbits the Moon turns under the orbit, so each set of
passes is spread along the parallel, ``2 pi R cos phi / N`` apart on average (the crossing
longitudes of months of data interleave: here a regular spacing with a random phase and a
jitter of a quarter spacing). Each pass is a straight line in the scene frame through its
crossing point, along its heading there (exactly, through body-fixed coordinates: near a pole
the tracks converge). ``tracks = N`` lays N tracks evenly across the scene instead.

Shots (:func:`simulate_altimetry`). Shots are fired every ``along_track_m`` along each track
(random phase); each of the five spots measures the exact surface point above its local
``(e, n)``. The error budget (Neumann et al. 2016: ~10 m total position error and 0.5-1 m
radial after crossover analysis; 10 cm range precision):

* each track is shifted horizontally by its geolocation error ``(de, dn) ~ N(0, geolocation_m^2)``
  per axis: its shots are recorded at ``(e + de, n + dn)`` though they measured ``(e, n)``,
  which on a slope is a height error of ``slope x shift``;
* each track's heights carry its radial orbit error ``~ N(0, radial_error_m^2)`` and every shot
  the range noise ``~ N(0, noise_m^2)`` and the constant ``bias_m``;
* a share ``outlier_rate`` of the shots are noise returns the editor missed (flag 0), their
  heights off by ``outlier_m`` (either sign): "the odd shot kilometres off".

Shots recorded outside the scene's bounds are dropped. For a small scene give ``tracks`` and
shorter ``along_track_m`` / ``spot_offset_m`` (denser synthetic shots) and zero errors.
"""

from __future__ import annotations

import datetime as _dt
import logging
import math

import numpy as np

from cameras.frames import lonlat_to_xyz, xyz_to_lonlat

__all__ = ["simulate_altimetry", "track_lines", "pass_heading_deg", "pass_spacing_m", "SPOT_PATTERN"]

log = logging.getLogger("lunar_satnerf.scene")

#: (along, across) offsets of the five spots in units of spot_offset_m, before rotation
SPOT_PATTERN = np.array([[0.0, 0.0], [1.0, 0.0], [0.0, 1.0], [-1.0, 0.0], [0.0, -1.0]])

_EPOCH = _dt.datetime(2010, 1, 1, tzinfo=_dt.timezone.utc)


def pass_heading_deg(lat_deg: float, inclination_deg: float) -> float | None:
    """Heading (degrees east of north) of an ascending pass at latitude ``lat_deg``, or ``None``
    where the orbit does not reach it: ``sin psi = cos i / cos phi``.

    >>> round(pass_heading_deg(26.0, 90.0), 6), round(pass_heading_deg(26.0, 88.0), 3)
    (0.0, 2.225)
    >>> pass_heading_deg(89.5, 88.0) is None
    True
    """
    c = math.cos(math.radians(lat_deg))
    s = math.cos(math.radians(inclination_deg)) / c if c > 0 else math.inf
    if abs(s) > 1.0:
        return None
    return math.degrees(math.asin(s))


def pass_spacing_m(lat_deg: float, orbits: int, radius: float) -> float:
    """Mean distance along the parallel between passes of one direction: ``2 pi R cos phi / N``.

    >>> round(pass_spacing_m(26.0, 30000, 1737400.0), 1)
    327.1
    """
    return 2.0 * math.pi * radius * math.cos(math.radians(lat_deg)) / float(orbits)


def _even_lines(spec, bounds, rng):
    """``tracks`` lines evenly across the scene, headings drawn from ``heading_deg``."""
    e0, e1, n0, n1 = bounds
    ce, cn = 0.5 * (e0 + e1), 0.5 * (n0 + n1)
    out = []
    for k in range(spec.tracks):
        hd = math.radians(rng.uniform(*spec.heading_deg))
        along = np.array([math.sin(hd), math.cos(hd)])
        across = np.array([along[1], -along[0]])
        width = abs(across[0]) * (e1 - e0) + abs(across[1]) * (n1 - n0)
        frac = (k + 0.5) / spec.tracks - 0.5 + rng.uniform(-0.15, 0.15) / spec.tracks
        out.append((np.array([ce, cn]) + 0.8 * width * frac * across, along))
    return out


def _orbit_lines(spec, frame, bounds, rng):
    """The passes of the orbit that cross the scene: ``[(point (2,), unit direction (2,))]``."""
    psi = pass_heading_deg(frame.lat, spec.inclination_deg)
    if psi is None:
        log.warning("altimetry: the site (lat %.2f) lies poleward of the orbit (inclination %.2f): no passes",
                    frame.lat, spec.inclination_deg)
        return []
    e0, e1, n0, n1 = bounds
    radius = frame.body.radius
    spacing = pass_spacing_m(frame.lat, spec.orbits, radius)
    cos_lat = math.cos(math.radians(frame.lat))
    # crossings of the site's parallel that can reach the scene: its east extent widened by the
    # slant of the tracks and the spot pattern
    reach = max(abs(n0), abs(n1)) * (abs(math.tan(math.radians(psi))) + 0.05) + 2.0 * spec.spot_offset_m + 1.0
    lo, hi = e0 - reach, e1 + reach
    lines = []
    for heading in (psi, 180.0 - psi):
        phase = rng.uniform(0.0, spacing)
        k0, k1 = math.floor((lo - phase) / spacing) - 1, math.ceil((hi - phase) / spacing) + 1
        for k in range(k0, k1 + 1):
            x = phase + (k + rng.uniform(-0.25, 0.25)) * spacing
            if not lo <= x <= hi:
                continue
            lon = frame.lon + math.degrees(x / (radius * cos_lat))
            lines.append(_line_in_frame(frame, lon, frame.lat, heading))
    return lines


def _line_in_frame(frame, lon: float, lat: float, heading_deg: float):
    """The track through ``(lon, lat)`` with ``heading_deg`` there, as a local point and direction."""
    from cameras import LocalFrame

    here = LocalFrame(lon, lat, 0.0, frame.body)
    d_body = here.direction(heading_deg, 0.0)
    p = frame.to_local(lonlat_to_xyz(lon, lat, 0.0, frame.body))[:2]
    d = frame.dirs_to_local(d_body)[:2]
    return p, d / np.linalg.norm(d)


def track_lines(spec, frame, bounds, rng: np.random.Generator) -> list:
    """The ground tracks of an :class:`~.spec.AltimetrySpec` over the scene ``bounds``, as
    ``(point, direction)`` pairs of local ``(e, n)`` (see the module docstring)."""
    if spec.tracks is not None:
        return _even_lines(spec, bounds, rng)
    return _orbit_lines(spec, frame, bounds, rng)


def _shot_positions(spec, lines, bounds, rng):
    """Per spot of every shot: local ``(e, n)``, time, spot number, track id (arrays)."""
    e0, e1, n0, n1 = bounds
    ce, cn = 0.5 * (e0 + e1), 0.5 * (n0 + n1)
    half_diag = 0.5 * math.hypot(e1 - e0, n1 - n0)
    speed = spec.along_track_m * spec.rate_hz
    rot = math.radians(spec.pattern_rotation_deg)
    cols = {k: [] for k in ("e", "n", "t", "spot", "track")}
    for k, (p, along) in enumerate(lines):
        across = np.array([along[1], -along[0]])
        # the stretch of the line that passes the scene, from its closest point to the centre
        c = p + along * float(np.dot(np.array([ce, cn]) - p, along))
        s = np.arange(-half_diag - spec.spot_offset_m, half_diag + spec.spot_offset_m, spec.along_track_m)
        s = s + rng.uniform(0.0, spec.along_track_m)
        t0 = 86400.0 * k + 1000.0
        for spot, (pa, pc) in enumerate(SPOT_PATTERN, start=1):
            da = spec.spot_offset_m * (pa * math.cos(rot) - pc * math.sin(rot))
            dc = spec.spot_offset_m * (pa * math.sin(rot) + pc * math.cos(rot))
            cols["e"].append(c[0] + (s + da) * along[0] + dc * across[0])
            cols["n"].append(c[1] + (s + da) * along[1] + dc * across[1])
            cols["t"].append(t0 + (s - s[0]) / speed)
            cols["spot"].append(np.full(s.size, spot))
            cols["track"].append(np.full(s.size, k + 1))
    if not lines:
        return {k: np.zeros(0) for k in cols}
    return {k: np.concatenate(v) for k, v in cols.items()}


def _track_errors(spec, n_tracks: int, rng) -> tuple[np.ndarray, np.ndarray]:
    """Per track: horizontal shift ``(n, 2)`` and radial error ``(n,)``, metres."""
    shift = rng.normal(0.0, spec.geolocation_m, (n_tracks, 2)) if spec.geolocation_m > 0 else np.zeros((n_tracks, 2))
    radial = rng.normal(0.0, spec.radial_error_m, n_tracks) if spec.radial_error_m > 0 else np.zeros(n_tracks)
    return shift, radial


def _outlier_offsets(spec, n: int, rng) -> np.ndarray:
    """Height errors of the noise returns (0 for the other shots)."""
    out = np.zeros(n)
    if spec.outlier_rate <= 0 or n == 0:
        return out
    hit = rng.random(n) < spec.outlier_rate
    lo, hi = spec.outlier_m
    out[hit] = rng.choice([-1.0, 1.0], int(hit.sum())) * rng.uniform(lo, hi, int(hit.sum()))
    return out


def simulate_altimetry(spec, hf, frame, bounds, rng: np.random.Generator):
    """Shots of an :class:`~.spec.AltimetrySpec` over the terrain ``hf``.

    ``bounds`` = ``(e0, e1, n0, n1)`` of the scene in ``frame``. Returns a
    :class:`dem.altimetry.AltimetryShots` (columns of the PDS LOLA RDR: times, spot number 1-5,
    track id, range, spacecraft position, off-nadir and emission angles), in time order, with the
    errors of the module docstring.
    """
    from dem.altimetry import AltimetryShots

    e0, e1, n0, n1 = bounds
    lines = track_lines(spec, frame, bounds, rng)
    sh = _shot_positions(spec, lines, bounds, rng)
    shift, radial = _track_errors(spec, len(lines), rng)
    track = sh["track"].astype(np.int64)
    e_rec = sh["e"] + (shift[track - 1, 0] if track.size else 0.0)
    n_rec = sh["n"] + (shift[track - 1, 1] if track.size else 0.0)
    keep = (e_rec >= e0) & (e_rec <= e1) & (n_rec >= n0) & (n_rec <= n1) & hf.contains(sh["e"], sh["n"])
    order = np.lexsort((sh["spot"][keep], sh["t"][keep]))
    e, n, t = sh["e"][keep][order], sh["n"][keep][order], sh["t"][keep][order]
    spot, track = sh["spot"][keep][order].astype(np.int64), track[keep][order]
    e_rec, n_rec = e_rec[keep][order], n_rec[keep][order]
    pts = hf.surface_points(e, n)
    _, _, h_true = xyz_to_lonlat(frame.to_body(pts), frame.body)
    recorded = pts + np.stack([e_rec - e, n_rec - n, np.zeros(e.size)], axis=-1)
    lon, lat, _ = xyz_to_lonlat(frame.to_body(recorded), frame.body)
    noise = rng.normal(0.0, spec.noise_m, e.size) if spec.noise_m > 0 else np.zeros(e.size)
    height = h_true + spec.bias_m + (radial[track - 1] if track.size else 0.0) + noise
    height = height + _outlier_offsets(spec, e.size, rng)
    r_sc = frame.body.radius + spec.altitude_m
    utc = np.array([(_EPOCH + _dt.timedelta(seconds=float(x))).strftime("%Y-%m-%dT%H:%M:%S.%f") for x in t])
    return AltimetryShots(
        lon=lon, lat=lat, height_m=height, utc=utc, spot=spot, track=track, flag=np.zeros(e.size, dtype=np.int64),
        range_km=(r_sc - frame.body.radius - h_true) / 1000.0, sc_lon=lon, sc_lat=lat,
        sc_radius_km=np.full(e.size, r_sc / 1000.0), offnadir=np.zeros(e.size), emission=np.zeros(e.size),
        body=frame.body,
    )
