"""LOLA-like laser altimetry of the simulated terrain.

The Lunar Orbiter Laser Altimeter fires at 28 Hz; each pulse is split into five beams whose
~5 m spots form a cross ~50 m across on the ground, rotated 26 deg against the ground track so
the five spots trace five parallel profiles (Smith et al. 2010). At LRO's ~1.6 km/s ground speed
successive shots are ~57 m apart along track.

:func:`simulate_altimetry` lays ``tracks`` straight ground tracks across the scene (headings
drawn from a range; offsets spread evenly across it), fires shots every ``along_track_m``, and
for each of the five spots takes the exact surface point above its local ``(e, n)``: its
longitude and latitude are those of the true surface point, its height that point's height
plus a constant ``bias_m`` and Gaussian noise of ``noise_m`` (range noise, radial for a nadir
instrument). Shots outside the scene's bounds are dropped. For a small scene give shorter
``along_track_m`` / ``spot_offset_m`` (denser synthetic shots).
"""

from __future__ import annotations

import datetime as _dt
import math

import numpy as np

from cameras.frames import xyz_to_lonlat

__all__ = ["simulate_altimetry", "SPOT_PATTERN"]

#: (along, across) offsets of the five spots in units of spot_offset_m, before rotation
SPOT_PATTERN = np.array([[0.0, 0.0], [1.0, 0.0], [0.0, 1.0], [-1.0, 0.0], [0.0, -1.0]])

_EPOCH = _dt.datetime(2010, 1, 1, tzinfo=_dt.timezone.utc)


def simulate_altimetry(spec, hf, frame, bounds, rng: np.random.Generator):
    """Shots of an :class:`~.spec.AltimetrySpec` over the terrain ``hf``.

    ``bounds`` = ``(e0, e1, n0, n1)`` of the scene in ``frame``. Returns a
    :class:`dem.altimetry.AltimetryShots` (columns of the PDS LOLA RDR: times, spot number 1-5,
    track id, range, spacecraft position, off-nadir and emission angles).
    """
    from dem.altimetry import AltimetryShots

    e0, e1, n0, n1 = bounds
    ce, cn = 0.5 * (e0 + e1), 0.5 * (n0 + n1)
    half_diag = 0.5 * math.hypot(e1 - e0, n1 - n0)
    speed = spec.along_track_m * spec.rate_hz
    rot = math.radians(spec.pattern_rotation_deg)
    cols = {k: [] for k in ("e", "n", "t", "spot", "track")}
    for k in range(spec.tracks):
        hd = math.radians(rng.uniform(*spec.heading_deg))
        along = np.array([math.sin(hd), math.cos(hd)])
        across = np.array([along[1], -along[0]])
        width = abs(across[0]) * (e1 - e0) + abs(across[1]) * (n1 - n0)
        frac = (k + 0.5) / spec.tracks - 0.5 + rng.uniform(-0.15, 0.15) / spec.tracks
        offset = 0.8 * width * frac
        s = np.arange(-half_diag - spec.spot_offset_m, half_diag + spec.spot_offset_m, spec.along_track_m)
        s = s + rng.uniform(0.0, spec.along_track_m)
        t0 = 86400.0 * k + 1000.0
        for spot, (pa, pc) in enumerate(SPOT_PATTERN, start=1):
            da = spec.spot_offset_m * (pa * math.cos(rot) - pc * math.sin(rot))
            dc = spec.spot_offset_m * (pa * math.sin(rot) + pc * math.cos(rot))
            e = ce + offset * across[0] + (s + da) * along[0] + dc * across[0]
            n = cn + offset * across[1] + (s + da) * along[1] + dc * across[1]
            cols["e"].append(e)
            cols["n"].append(n)
            cols["t"].append(t0 + (s - s[0]) / speed)
            cols["spot"].append(np.full(s.size, spot))
            cols["track"].append(np.full(s.size, k + 1))
    e = np.concatenate(cols["e"])
    n = np.concatenate(cols["n"])
    t = np.concatenate(cols["t"])
    spot = np.concatenate(cols["spot"])
    track = np.concatenate(cols["track"])
    keep = (e >= e0) & (e <= e1) & (n >= n0) & (n <= n1)
    e, n, t, spot, track = e[keep], n[keep], t[keep], spot[keep], track[keep]
    order = np.lexsort((spot, t))
    e, n, t, spot, track = e[order], n[order], t[order], spot[order], track[order]
    pts = hf.surface_points(e, n)
    lon, lat, h_true = xyz_to_lonlat(frame.to_body(pts), frame.body)
    noise = rng.normal(0.0, spec.noise_m, e.size) if spec.noise_m > 0 else np.zeros(e.size)
    height = h_true + spec.bias_m + noise
    r_sc = frame.body.radius + spec.altitude_m
    utc = np.array([(_EPOCH + _dt.timedelta(seconds=float(x))).strftime("%Y-%m-%dT%H:%M:%S.%f") for x in t])
    return AltimetryShots(
        lon=lon, lat=lat, height_m=height, utc=utc, spot=spot, track=track, flag=np.zeros(e.size, dtype=np.int64),
        range_km=(r_sc - frame.body.radius - h_true) / 1000.0, sc_lon=lon, sc_lat=lat,
        sc_radius_km=np.full(e.size, r_sc / 1000.0), offnadir=np.zeros(e.size), emission=np.zeros(e.size),
        body=frame.body,
    )
