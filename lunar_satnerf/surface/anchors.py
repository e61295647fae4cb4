"""Absolute anchoring of the height field: LOLA shots and triangulated tie points.

Shape from photometry and weak parallax pin the relief but hardly its absolute height (a probe
here sat 13-26 m low). Points of known height fix it: each anchor ``k`` is a point
``(x_k, y_k, z_k)`` of the scene's local ENU frame (normalised) with a standard deviation
``sigma_k``, and the loss is a robust function of the standardised residual

.. math::

    r_k = \\frac{h(x_k, y_k) - z_k}{\\sqrt{\\sigma_k^2 + (|\\nabla h(x_k, y_k)|\\, \\sigma_{xy,k})^2}},
    \\qquad \\rho(r) = 2\\left(\\sqrt{1 + r^2} - 1\\right),

the pseudo-Huber function: quadratic near 0, linear (bounded influence) beyond, so a few bad
shots cannot drag the surface and an anchor far from the initial surface still pulls with a
constant force (a redescending loss such as Cauchy's would let go of it). The slope term turns
a horizontal position error ``sigma_xy`` into the height error it causes on a slope (the slope
is taken detached).

* **LOLA** (:func:`lola_anchors`): shots in the scene's bounds; ``sigma`` is LOLA's ~0.1 m range
  precision floored at a fraction of the GSD (the height field cannot follow a 5 m footprint's
  sub-GSD detail), ``sigma_xy`` the footprint radius. Outlying shots are flagged and dropped
  first (:func:`flag_outliers`): after a first fit (each shot's height predicted by a robust
  plane through its nearest neighbours), a shot whose residual exceeds
  ``k * max(NMAD, floor)`` (``k`` = :data:`OUTLIER_K`) is flagged; ``info["flagged_outliers"]``
  counts them (one shot 10 km off otherwise multiplied the training loss by 70). A LOLA track's
  errors are common to its shots -- a radial orbit error and a horizontal geolocation error of
  10-20 m -- so the surface model learns, per track, a height offset and (where the dataset
  declares its shots' horizontal error, ``altimetry_precision``) a horizontal shift
  (:meth:`HeightAnchors.loss`, ``track_offsets`` / ``track_shifts``) under Gaussian priors of
  those sizes, instead of bending the surface to each track (each shot then keeps only its
  footprint radius as ``sigma_xy``). Measured on ``large`` (5 tracks, 10 m geolocation error),
  LOLA anchors alone, 120 s: DEM MAE 0.48 -> 0.45 m with the shifts, 0.46 -> 0.43 m after the
  median is removed (0.32 m without anchors: the tracks' ~1 m radial errors, which parallel
  tracks without crossovers cannot separate from a broad undulation, still print faintly).
* **Tie points** (:func:`tiepoint_anchors`): points triangulated by the bundle-adjustment layer
  (:func:`cameras.triangulation.triangulate`), weighted by their reprojection error as Sat-NeRF
  and DS-NeRF weight their sparse depth: ``sigma = max(err_px, floor) * GSD / sin(angle)``, the
  height uncertainty of two rays meeting at the triangulation ``angle``. By default
  (``mode="plane"``) they anchor only the low-order part of the surface, its datum and tilt:
  the weighted least-squares plane ``beta`` through the residuals ``h(x_k, y_k) - z_k``
  (design ``A = [1, x - x_mean, y - y_mean]``, weights ``w_k = 1 / sigma_k^2`` times the
  pseudo-Huber weight ``1 / sqrt(1 + r_k^2)`` of the detached residual) is penalised by its
  Mahalanobis norm ``beta^T (C + s^2 I)^{-1} beta / 3`` with ``C = (A^T W A)^{-1}`` and a
  systematic floor ``s`` (default 0.5 GSD). That is what photometry cannot fix; the individual
  heights carry the localisation error of features matched under different suns (shading
  features move with the illumination), about a GSD, which per-point anchoring
  (``mode="points"``) imprints on the DEM, and the shift is partly common to all points, which
  averaging does not remove (hence ``s``). Measured on the ``large`` preset at 120 s: LOLA alone
  0.10 m MAE; with per-point tie points 0.53 m; with the plane but no floor 0.39 m.

Heights compared are local ENU ``z`` (the height field's own coordinate), obtained from each
point's body-fixed position, so the Moon's curvature is accounted for exactly.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np
import torch

from ..anchors import LOLA_FOOTPRINT_RADIUS_M, LOLA_RANGE_SIGMA_M
from ..errors import ConfigError

__all__ = ["HeightAnchors", "pseudo_huber", "lola_anchors", "tiepoint_anchors", "control_anchors", "flag_outliers",
           "LOLA_RANGE_SIGMA_M", "LOLA_FOOTPRINT_RADIUS_M", "OUTLIER_K"]

#: a shot whose first-fit residual exceeds this many NMADs (or floors) is an outlier
OUTLIER_K = 5.0
#: neighbours of each shot in the first fit
_OUTLIER_NEIGHBOURS = 10


def pseudo_huber(r: torch.Tensor) -> torch.Tensor:
    """``2 (sqrt(1 + r^2) - 1)``: ``~ r^2`` for small ``r``, ``~ 2 |r|`` for large."""
    return 2.0 * (torch.sqrt(1.0 + r * r) - 1.0)


@dataclass
class HeightAnchors:
    """Points of known height for the height field, in the normalised frame.

    Attributes
    ----------
    kind:
        ``"lola"`` or ``"tiepoints"``.
    xy:
        ``(N, 2)`` float32 normalised (east, north).
    z:
        ``(N,)`` float32 normalised local-ENU height of each point.
    sigma:
        ``(N,)`` float32 height standard deviation, normalised units.
    sigma_xy:
        ``(N,)`` float32 horizontal standard deviation, normalised units.
    info:
        Counts of points given and kept, and why points were dropped.
    mode:
        ``"points"``: every point's standardised residual is penalised; ``"plane"``: only the
        plane (datum and tilt) through the residuals is (see the module docstring).
    systematic:
        ``"plane"`` mode: a systematic standard deviation (normalised units) added to each plane
        coefficient's, for errors common to all points that averaging does not remove.
    track:
        ``(N,)`` int64 track of each point (LOLA: 0, 1, ... over the dataset's tracks), or
        ``None``; with it a per-track height offset may be learned (:meth:`loss`).
    shift_sigma:
        Prior standard deviation (normalised units, per axis) of a horizontal shift common to a
        track's points (its geolocation error), learned where positive (:meth:`loss`); the
        points' ``sigma_xy`` is then their own error beyond it.
    """

    kind: str
    xy: torch.Tensor
    z: torch.Tensor
    sigma: torch.Tensor
    sigma_xy: torch.Tensor
    info: dict = field(default_factory=dict)
    mode: str = "points"
    systematic: float = 0.0
    track: torch.Tensor | None = None
    shift_sigma: float = 0.0

    def __len__(self) -> int:
        return int(self.z.shape[0])

    @property
    def n_tracks(self) -> int:
        """``1 + max(track)`` (0 without tracks or points)."""
        return int(self.track.max()) + 1 if self.track is not None and len(self) else 0

    def positions(self, track_shifts: torch.Tensor | None = None) -> torch.Tensor:
        """``(N, 2)`` the points' lateral positions, each moved by its track's shift where
        ``track_shifts`` ``(n_tracks, 2)`` is given."""
        return self.xy if track_shifts is None or self.track is None else self.xy + track_shifts[self.track]

    def standardized_residuals(self, field_, track_offsets: torch.Tensor | None = None,
                               track_shifts: torch.Tensor | None = None) -> torch.Tensor:
        """``r_k`` (see the module docstring), ``(N,)``, differentiable in the height field; the
        point heights raised by ``track_offsets[track]`` and the points moved by
        ``track_shifts[track]`` ``(n_tracks, 2)`` (normalised units) where given."""
        s = field_(self.positions(track_shifts), order=1)
        slope2 = (s.hx * s.hx + s.hy * s.hy).detach()
        sig = torch.sqrt(self.sigma * self.sigma + slope2 * self.sigma_xy * self.sigma_xy)
        self._sigma_eff = sig
        z = self.z if track_offsets is None or self.track is None else self.z + track_offsets[self.track]
        return (s.h - z) / sig

    def loss(self, field_, track_offsets: torch.Tensor | None = None, track_sigma: float = 0.0,
             track_shifts: torch.Tensor | None = None, shift_sigma: float = 0.0) -> torch.Tensor:
        """The anchor loss (0 for no anchors): the mean pseudo-Huber loss of the standardised
        residuals (``mode="points"``), or the Mahalanobis norm of their plane (``"plane"``).

        ``track_offsets`` ``(n_tracks,)``: a height offset per track (a LOLA track's radial
        orbit error is common to its shots), learned under the Gaussian prior of standard
        deviation ``track_sigma`` (normalised units): ``sum_t (offset_t / track_sigma)^2`` is
        added over the point count, the anchors' negative log posterior up to a factor 2.
        ``track_shifts`` ``(n_tracks, 2)``: a horizontal shift per track (its geolocation error,
        also common to its shots), under the prior ``shift_sigma`` per axis, added the same way.
        """
        if len(self) == 0:
            return torch.zeros((), dtype=self.z.dtype)
        r = self.standardized_residuals(field_, track_offsets, track_shifts)
        if self.mode == "points" or len(self) < 3:
            out = pseudo_huber(r).mean()
        else:
            out = self.plane_loss(r)
        if track_offsets is not None and self.track is not None and track_sigma > 0:
            out = out + ((track_offsets / track_sigma) ** 2).sum() / len(self)
        if track_shifts is not None and self.track is not None and shift_sigma > 0:
            out = out + ((track_shifts / shift_sigma) ** 2).sum() / len(self)
        return out

    def plane_loss(self, r: torch.Tensor) -> torch.Tensor:
        """``beta^T (A^T W A) beta / 3`` of the weighted plane through standardised residuals ``r``."""
        w = 1.0 / torch.sqrt(1.0 + r.detach() ** 2)  # pseudo-Huber IRLS weights of the residuals
        xy = self.xy - (w[:, None] * self.xy).sum(0) / w.sum()
        scale = xy.abs().max().clamp_min(1e-6)
        a = torch.cat([torch.ones_like(r)[:, None], xy / scale], dim=1)  # (N, 3)
        # in units of sigma: r_k = (h - z)_k / sigma_k is fitted by (A_k / sigma_k) . beta
        ad = a / self._sigma_eff.detach()[:, None]
        normal = (ad * w[:, None]).T @ ad + 1e-9 * torch.eye(3, dtype=r.dtype)
        beta = torch.linalg.solve(normal, (ad * w[:, None]).T @ r)
        if self.systematic > 0:
            # the plane's covariance plus the systematic floor on each coefficient
            cov = torch.linalg.inv(normal) + (self.systematic ** 2) * torch.eye(3, dtype=r.dtype)
            return (beta @ torch.linalg.solve(cov, beta)) / 3.0
        return (beta @ normal @ beta) / 3.0

    @torch.no_grad()
    def residual_stats(self, field_, metres_per_unit: float, track_shifts: torch.Tensor | None = None) -> dict:
        """Median, NMAD and max |residual| of ``h - z`` in metres (at the points moved by
        ``track_shifts`` where given), and the point count."""
        if len(self) == 0:
            return {"n": 0}
        r = (field_(self.positions(track_shifts)).h - self.z).double().numpy() * metres_per_unit
        med = float(np.median(r))
        return {"n": int(r.size), "median_m": med, "nmad_m": float(1.4826 * np.median(np.abs(r - med))),
                "max_abs_m": float(np.max(np.abs(r)))}

    def median_height(self) -> float:
        """Median normalised ``z`` of the anchors (a datum to start the height field from)."""
        return float(torch.median(self.z))

    def subset(self, mask) -> "HeightAnchors":
        m = torch.as_tensor(mask, dtype=torch.bool)
        return HeightAnchors(self.kind, self.xy[m], self.z[m], self.sigma[m], self.sigma_xy[m], dict(self.info),
                             self.mode, self.systematic, None if self.track is None else self.track[m],
                             self.shift_sigma)


def _from_local(kind: str, enu: np.ndarray, sigma_m: np.ndarray, sigma_xy_m: np.ndarray, norm,
                bounds_local, info: dict, track=None) -> HeightAnchors:
    enu = np.asarray(enu, dtype=np.float64).reshape(-1, 3)
    ok = np.all(np.isfinite(enu), axis=1) & np.isfinite(sigma_m) & (sigma_m > 0)
    info = dict(info)
    info["dropped_invalid"] = int((~ok).sum())
    if bounds_local is not None:
        e0, e1, n0, n1 = bounds_local
        with np.errstate(invalid="ignore"):
            inside = (enu[:, 0] >= e0) & (enu[:, 0] <= e1) & (enu[:, 1] >= n0) & (enu[:, 1] <= n1)
        info["dropped_outside"] = int((ok & ~inside).sum())
        ok &= inside
    info["kept"] = int(ok.sum())
    p = norm.to_normalized(enu[ok])
    s = float(norm.scale)
    f32 = torch.float32
    return HeightAnchors(kind=kind, xy=torch.as_tensor(p[:, :2], dtype=f32), z=torch.as_tensor(p[:, 2], dtype=f32),
                         sigma=torch.as_tensor(np.asarray(sigma_m)[ok] / s, dtype=f32),
                         sigma_xy=torch.as_tensor(np.asarray(sigma_xy_m)[ok] / s, dtype=f32), info=info,
                         track=_renumbered(track, ok))


def _renumbered(track, keep) -> torch.Tensor | None:
    """The kept points' tracks renumbered 0, 1, ... (in track order), or ``None``."""
    if track is None:
        return None
    _, inv = np.unique(np.asarray(track, dtype=np.int64)[keep], return_inverse=True)
    return torch.as_tensor(inv.reshape(-1), dtype=torch.int64)


def _local_plane_residuals(enu: np.ndarray, k: int, scale_m: float) -> np.ndarray:
    """Height minus the robust (IRLS, Huber scale ``scale_m``) least-squares plane through each
    point's ``k`` nearest neighbours, the point itself left out."""
    from scipy.spatial import cKDTree

    n = enu.shape[0]
    k = min(k, n - 1)
    _, nb = cKDTree(enu[:, :2]).query(enu[:, :2], k=k + 1)
    nb = nb[:, 1:]                                         # (n, k), without the point itself
    d = enu[nb, :2] - enu[:, None, :2]                     # neighbours relative to the point
    spread = max(float(np.median(np.abs(d))), 1e-6)
    a = np.concatenate([np.ones((n, k, 1)), d / spread], axis=2)
    z = enu[nb, 2]
    # start from the neighbours' median (a single wild neighbour gets a small weight at once)
    r_nb = z - np.median(z, axis=1, keepdims=True)
    ridge = 1e-6 * np.diag([0.0, 1.0, 1.0])
    for _ in range(5):
        w = 1.0 / np.maximum(np.abs(r_nb) / scale_m, 1.0)
        aw = a * w[..., None]
        coef = np.linalg.solve(np.einsum("nki,nkj->nij", aw, a) + ridge, np.einsum("nki,nk->ni", aw, z)[..., None])[..., 0]
        r_nb = z - np.einsum("nkj,nj->nk", a, coef)
    return enu[:, 2] - coef[:, 0]


def flag_outliers(enu, *, floor_m: float, k: float = OUTLIER_K, neighbours: int = _OUTLIER_NEIGHBOURS) -> np.ndarray:
    """Boolean mask of outlying heights among local ENU points ``(N, 3)`` (metres).

    The first fit predicts each point's height by the robust plane through its ``neighbours``
    nearest points (:func:`_local_plane_residuals`); a point is flagged when its residual is
    more than ``k * max(NMAD, floor)`` from the median residual, where the floor is ``floor_m``
    or a tenth of the heights' 5-95 % range, whichever is larger (a local plane cannot follow
    a crater rim: terrain, not error). Fewer than 5 points: none.

    >>> rng = np.random.default_rng(0)
    >>> pts = np.c_[rng.uniform(0, 500, (200, 2)), np.zeros(200)]
    >>> pts[7, 2] = 10e3                                    # one shot 10 km off
    >>> np.flatnonzero(flag_outliers(pts, floor_m=1.0)).tolist()
    [7]
    """
    enu = np.asarray(enu, dtype=np.float64).reshape(-1, 3)
    if enu.shape[0] < 5:
        return np.zeros(enu.shape[0], dtype=bool)
    p5, p95 = np.percentile(enu[:, 2], [5.0, 95.0])
    floor = max(float(floor_m), 0.1 * float(p95 - p5), 1e-6)
    r = _local_plane_residuals(enu, neighbours, floor)
    med = float(np.median(r))
    nmad = 1.4826 * float(np.median(np.abs(r - med)))
    return np.abs(r - med) > k * max(nmad, floor)


def lola_anchors(lon, lat, height_m, norm, *, bounds_local=None, gsd_m: float | None = None,
                 sigma_range_m: float = LOLA_RANGE_SIGMA_M, gsd_floor: float = 0.25,
                 footprint_radius_m: float = LOLA_FOOTPRINT_RADIUS_M, outlier_floor_m: float = 1.0,
                 track=None, track_shift_sigma_m: float = 0.0) -> HeightAnchors:
    """LOLA shots ``(lon, lat, height above the reference sphere)`` as height anchors.

    Parameters
    ----------
    lon, lat, height_m:
        ``(N,)`` degrees (east-positive), degrees, metres (e.g. ``dem.altimetry`` shots).
    norm:
        The scene's :class:`lunar_satnerf.rays.SceneNormalization`.
    bounds_local:
        ``(e0, e1, n0, n1)`` local metres; shots outside are dropped (default: the normalisation's
        lateral bounds).
    gsd_m:
        Ground sample distance; ``sigma = max(sigma_range_m, gsd_floor * gsd_m)``.
    outlier_floor_m:
        The smallest spread :func:`flag_outliers` assumes (with ``2 sigma``): shots more than
        ``OUTLIER_K`` times ``max(NMAD, floor)`` from their neighbours' plane are dropped and
        counted in ``info["flagged_outliers"]``.
    track:
        ``(N,)`` track of each shot (:func:`lunar_satnerf.anchors.altimetry_shot_tracks`), kept
        for the per-track offsets of :meth:`HeightAnchors.loss`; ``None``: none.
    track_shift_sigma_m:
        Prior sigma (m, per axis) of a horizontal shift per track (needs ``track``; 0: none);
        ``footprint_radius_m`` is then each shot's own horizontal error beyond its track's.
    """
    lon = np.asarray(lon, dtype=np.float64).ravel()
    lat = np.asarray(lat, dtype=np.float64).ravel()
    hgt = np.asarray(height_m, dtype=np.float64).ravel()
    if not (lon.shape == lat.shape == hgt.shape):
        raise ConfigError(f"LOLA lon, lat, height must have the same shape (N,), got {lon.shape}, {lat.shape}, "
                          f"{hgt.shape}")
    if bounds_local is None:
        bounds_local = (*norm.east, *norm.north)
    enu = norm.frame.lonlat_to_local(lon, lat, hgt) if lon.size else np.zeros((0, 3))
    sig = max(float(sigma_range_m), gsd_floor * float(gsd_m) if gsd_m else 0.0)
    sigma = np.full(lon.size, sig)
    e0, e1, n0, n1 = bounds_local
    with np.errstate(invalid="ignore"):
        use = np.all(np.isfinite(enu), axis=1) & (enu[:, 0] >= e0) & (enu[:, 0] <= e1) & (enu[:, 1] >= n0) & (
            enu[:, 1] <= n1)
    flagged = np.zeros(lon.size, dtype=bool)
    flagged[use] = flag_outliers(enu[use], floor_m=max(outlier_floor_m, 2.0 * sig))
    sigma[flagged] = np.nan                                # dropped by _from_local as invalid
    if track is not None and np.asarray(track).shape != lon.shape:
        raise ConfigError(f"LOLA track ids must have the shots' shape {lon.shape}, got {np.asarray(track).shape}")
    anc = _from_local("lola", enu, sigma, np.full(lon.size, float(footprint_radius_m)), norm, bounds_local,
                      {"given": int(lon.size), "flagged_outliers": int(flagged.sum())}, track)
    anc.info["dropped_invalid"] -= int(flagged.sum())
    if track is not None and track_shift_sigma_m > 0:
        anc.shift_sigma = float(track_shift_sigma_m) / float(norm.scale)
    return anc


def dataset_altimetry_shots(dataset) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """``(lon, lat, height_m)`` of the dataset's usable altimetry shots
    (:func:`lunar_satnerf.anchors.altimetry_shots`)."""
    from ..anchors import altimetry_shots

    return altimetry_shots(dataset)


def dataset_altimetry_datum(dataset, norm) -> float | None:
    """Median normalised height of the dataset's usable altimetry shots inside the scene, or
    ``None`` when it has none (a datum for fields that start from a flat ground)."""
    if dataset is None or not getattr(dataset, "altimetry", None):
        return None
    anc = lola_anchors(*dataset_altimetry_shots(dataset), norm)
    return anc.median_height() if len(anc) else None


def control_anchors(points, norm, *, bounds_local=None) -> HeightAnchors:
    """Control heights (:class:`lunar_satnerf.control.ControlHeights`) as height anchors of kind
    ``"control"``: every point's height with the sigma it carries (no floor, no outlier flags:
    the file says how good each point is), ``sigma_xy = 0``; points outside ``bounds_local``
    (default: the normalisation's lateral bounds) are dropped and counted."""
    if bounds_local is None:
        bounds_local = (*norm.east, *norm.north)
    n = len(points)
    enu = norm.frame.lonlat_to_local(points.lon, points.lat, points.height_m) if n else np.zeros((0, 3))
    return _from_local("control", enu, points.sigma_m, np.zeros(n), norm, bounds_local, {"given": n})


def tiepoint_anchors(points_body, reprojection_px, angle_deg, norm, *, gsd_m: float,
                     bounds_local=None, px_floor: float = 0.3, max_reprojection_px: float = 2.0,
                     min_angle_deg: float = 3.0, mode: str = "plane", systematic_gsd: float = 0.5) -> HeightAnchors:
    """Triangulated tie points (body-fixed metres) as height anchors.

    ``sigma = max(err_px, px_floor) * gsd_m / sin(angle)`` (the height uncertainty of rays
    meeting at ``angle``), ``sigma_xy = max(err_px, px_floor) * gsd_m``. Points with a
    reprojection error above ``max_reprojection_px`` or a triangulation angle below
    ``min_angle_deg`` are dropped (their height is not worth anchoring to). ``mode`` is the
    anchor's loss (module docstring): ``"plane"`` (datum and tilt) or ``"points"``;
    ``systematic_gsd`` the plane's systematic floor, in GSD.

    Parameters
    ----------
    points_body:
        ``(M, 3)`` body-fixed points, metres (NaN where triangulation failed).
    reprojection_px:
        ``(M,)`` RMS reprojection error of each point, pixels.
    angle_deg:
        ``(M,)`` largest angle between the point's rays, degrees.
    """
    pts = np.asarray(points_body, dtype=np.float64).reshape(-1, 3)
    err = np.asarray(reprojection_px, dtype=np.float64).ravel()
    ang = np.asarray(angle_deg, dtype=np.float64).ravel()
    if not (pts.shape[0] == err.size == ang.size):
        raise ConfigError(f"tie points: points {pts.shape}, reprojection errors {err.shape} and angles "
                          f"{ang.shape} must describe the same M points")
    with np.errstate(invalid="ignore"):
        good = (err <= max_reprojection_px) & (ang >= min_angle_deg)
    info = {"given": int(pts.shape[0]), "dropped_quality": int((~good).sum())}
    pts = np.where(good[:, None], pts, np.nan)
    e = np.maximum(np.nan_to_num(err, nan=np.inf), px_floor) * float(gsd_m)
    sigma = e / np.maximum(np.sin(np.radians(np.nan_to_num(ang, nan=0.0))), math.sin(math.radians(min_angle_deg)))
    if mode not in ("plane", "points"):
        raise ConfigError(f"tie-point anchor mode must be 'plane' or 'points', got {mode!r}")
    enu = norm.frame.to_local(pts) if pts.size else np.zeros((0, 3))
    if bounds_local is None:
        bounds_local = (*norm.east, *norm.north)
    anc = _from_local("tiepoints", enu, sigma, e, norm, bounds_local, info)
    anc.mode = mode
    anc.systematic = float(systematic_gsd) * float(gsd_m) / float(norm.scale)
    return anc
