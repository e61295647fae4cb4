"""Altimetry tracks: splitting shots into ground tracks and profiles along them.

LOLA fires at 28 Hz, so shots of one pass are ~0.036 s apart (a few seconds across dropouts),
while passes over one site are at least an orbit (~2 h) apart. A gap in time larger than
``gap_s`` (30 s by default) therefore starts a new track. Without times, a jump of more than
``gap_m`` (2 km) between consecutive shots in file order does.

Distances along a track are measured on the body with GeographicLib geodesics
(:func:`cameras.frames.geodesic_inverse`): from the track's first shot ``A`` to each shot ``P``
(distance ``s``, azimuth ``azi_AP``) and to the last shot ``B`` (azimuth ``azi_AB``). With
``d = s / R`` and ``dt = azi_AP - azi_AB``, the along- and cross-track distances on the sphere are

    along = R atan2(sin d cos dt, cos d),      cross = R asin(sin d sin dt),

the legs of the right spherical triangle whose hypotenuse is ``AP`` (Napier's rules). The five
LOLA spots form a cross ~50 m wide, so successive shots may step back by up to ~25 m along the
track; plots sort by ``along``.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from cameras.frames import geodesic_inverse

from .altimetry import AltimetryShots
from .errors import DEMError
from .stats import error_stats

__all__ = ["assign_tracks", "TrackProfile", "track_profiles", "DEFAULT_GAP_S", "DEFAULT_GAP_M"]

#: time gap (s) that separates two tracks
DEFAULT_GAP_S = 30.0
#: distance jump (m) that separates two tracks when there are no times
DEFAULT_GAP_M = 2000.0


def assign_tracks(shots: AltimetryShots, gap_s: float = DEFAULT_GAP_S, gap_m: float = DEFAULT_GAP_M) -> np.ndarray:
    """Track id (0, 1, ... in time order) of every shot, ``int64 (n,)``.

    Uses ``shots.track`` when present (renumbered 0.. in order of first appearance), else time
    gaps larger than ``gap_s`` seconds (shots sorted by time; equal times stay together), else
    jumps larger than ``gap_m`` metres between consecutive shots in file order.
    """
    if not isinstance(shots, AltimetryShots):
        raise DEMError(f"assign_tracks needs AltimetryShots, got {type(shots).__name__}")
    n = len(shots)
    if n == 0:
        return np.zeros(0, dtype=np.int64)
    if shots.track is not None:
        _, first, inv = np.unique(shots.track, return_index=True, return_inverse=True)
        order = np.argsort(np.argsort(first))
        return order[inv].astype(np.int64)
    if shots.utc is not None and np.any(np.char.str_len(np.char.strip(shots.utc)) > 0):
        t = shots.times()
        if np.any(np.isnat(t)):
            raise DEMError("some shots have no time; give every shot a utc or a track column")
        order = np.argsort(t, kind="stable")
        dt = np.diff(t[order]).astype("timedelta64[ns]").astype(np.float64) * 1e-9
        new = np.concatenate([[0], np.cumsum(dt > float(gap_s))])
        out = np.empty(n, dtype=np.int64)
        out[order] = new
        return out
    d, _ = geodesic_inverse(shots.lon[:-1], shots.lat[:-1], shots.lon[1:], shots.lat[1:], shots.body)
    return np.concatenate([[0], np.cumsum(d > float(gap_m))]).astype(np.int64)


@dataclass
class TrackProfile:
    """One ground track: shots in time order with along-track distances and (optionally) errors.

    Attributes
    ----------
    track:
        Track id (:func:`assign_tracks`).
    index:
        ``(m,)`` indices of the track's shots in the original :class:`AltimetryShots`.
    along_m, cross_m:
        ``(m,)`` along- and cross-track distance (m) from the first shot, on the body.
    height_m:
        ``(m,)`` shot heights (m above the sphere).
    dem_m, error_m:
        ``(m,)`` DEM heights at the shots and DEM minus shot (NaN where excluded), or ``None``.
    utc_start:
        Time of the first shot (ISO string) or ``None``.
    """

    track: int
    index: np.ndarray
    along_m: np.ndarray
    cross_m: np.ndarray
    height_m: np.ndarray
    dem_m: np.ndarray | None = None
    error_m: np.ndarray | None = None
    utc_start: str | None = None

    @property
    def length_m(self) -> float:
        return float(np.nanmax(self.along_m) - np.nanmin(self.along_m)) if self.along_m.size else 0.0

    def summary(self) -> dict:
        """JSON-ready: track, n, length, start time and the error statistics (where any)."""
        out = {"track": int(self.track), "n": int(self.index.size), "length_m": self.length_m,
               "utc_start": self.utc_start}
        if self.error_m is not None and np.isfinite(self.error_m).any():
            out["stats"] = error_stats(self.error_m)
        return out


def _along_cross(lon, lat, body):
    if lon.size == 1:
        return np.zeros(1), np.zeros(1)
    s, azi = geodesic_inverse(lon[0], lat[0], lon, lat, body)
    _, azi_ab = geodesic_inverse(lon[0], lat[0], lon[-1], lat[-1], body)
    d = s / body.radius
    dt = np.radians(azi - float(azi_ab))
    along = body.radius * np.arctan2(np.sin(d) * np.cos(dt), np.cos(d))
    cross = body.radius * np.arcsin(np.clip(np.sin(d) * np.sin(dt), -1.0, 1.0))
    along[0] = 0.0
    cross[0] = 0.0
    return along, cross


def track_profiles(shots: AltimetryShots, dem_heights=None, *, tracks=None, gap_s: float = DEFAULT_GAP_S,
                   min_shots: int = 2) -> list[TrackProfile]:
    """Profiles of every track with at least ``min_shots`` shots, longest first.

    Parameters
    ----------
    shots:
        The :class:`AltimetryShots`.
    dem_heights:
        Optional ``(n,)`` DEM heights sampled at the shots (NaN where excluded); the profiles
        then carry ``dem_m`` and ``error_m = dem - shot``.
    tracks:
        Track ids ``(n,)``; :func:`assign_tracks` with ``gap_s`` by default.
    """
    if tracks is None:
        tracks = assign_tracks(shots, gap_s=gap_s)
    tracks = np.asarray(tracks)
    if tracks.shape != (len(shots),):
        raise DEMError(f"tracks must have one id per shot ({len(shots)},), got {tracks.shape}")
    if dem_heights is not None:
        dem_heights = np.asarray(dem_heights, dtype=np.float64)
        if dem_heights.shape != (len(shots),):
            raise DEMError(f"dem_heights must have one value per shot ({len(shots)},), got {dem_heights.shape}")
    times = shots.times() if shots.utc is not None and shots.track is None else None
    out = []
    for tid in np.unique(tracks):
        idx = np.flatnonzero(tracks == tid)
        if times is not None:
            idx = idx[np.argsort(times[idx], kind="stable")]
        if idx.size < int(min_shots):
            continue
        along, cross = _along_cross(shots.lon[idx], shots.lat[idx], shots.body)
        dem_m = err = None
        if dem_heights is not None:
            dem_m = dem_heights[idx]
            err = dem_m - shots.height_m[idx]
        out.append(TrackProfile(
            track=int(tid), index=idx, along_m=along, cross_m=cross, height_m=shots.height_m[idx],
            dem_m=dem_m, error_m=err, utc_start=(str(shots.utc[idx[0]]) if shots.utc is not None else None)))
    out.sort(key=lambda p: (-p.length_m, p.track))
    return out
