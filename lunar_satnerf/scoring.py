"""Judging a DEM against a simulated truth: error statistics, the best-fit plane, lit vs shadow.

A field is judged by its DEM's error against the truth and against the best-fit plane to the
truth, never by PSNR alone: a DEM that does not beat the plane has learned no terrain. This module
is the one place that computes those numbers, for ``lunar-dem build``'s report and for the
benchmarks.

For a DEM on grid ``G``, the truth is sampled bilinearly at ``G``'s cell centres
(:func:`dem.compare_dems`); the plane ``h = a e + b n + c`` is fitted by least squares to those
truth samples over the local East/North coordinates of the cells, and its residuals are scored with
the same statistics. Errors are also given in units of the images' ground sample distance, and,
where the truth carries a shadow map (``truth/shadow_fraction.tif``: the fraction of views in which
the sun is hidden at a cell, by cast or attached shadow), separately for cells lit in every view and
cells shadowed in every view (the permanently shadowed floor of the ``polar`` preset; a group with
fewer than three cells is reported as ``None``).
"""

from __future__ import annotations

import numpy as np

from .errors import DatasetError

__all__ = ["TruthScorer", "plane_residuals", "l1_plane_residuals", "central_mask", "CENTRAL_SHARE",
           "OCCLUSION_STEPS"]

#: the share of a grid's rows and columns, about its centre, whose cells count as "central"
CENTRAL_SHARE = 0.8
#: samples of the march from a ground point toward a camera that tests for occluding terrain
OCCLUSION_STEPS = 48


def central_mask(shape, share: float = CENTRAL_SHARE) -> np.ndarray:
    """Boolean ``shape`` mask of the central ``share`` of a grid's rows and of its columns.

    >>> central_mask((5, 5), 0.6).sum()
    np.int64(9)
    """
    rows, cols = shape
    m = np.zeros(shape, dtype=bool)
    r0, c0 = int(round(rows * (1 - share) / 2)), int(round(cols * (1 - share) / 2))
    m[r0:rows - r0, c0:cols - c0] = True
    return m


def plane_residuals(east: np.ndarray, north: np.ndarray, heights: np.ndarray) -> np.ndarray:
    """Residuals ``h - (a e + b n + c)`` of the least-squares plane through finite heights.

    Inputs are equal-shape arrays (metres); the output has their shape, NaN where ``heights`` is.
    """
    ok = np.isfinite(heights)
    out = np.full(heights.shape, np.nan)
    if ok.sum() < 3:
        return out
    e0, n0 = float(np.mean(east[ok])), float(np.mean(north[ok]))
    a = np.c_[east[ok] - e0, north[ok] - n0, np.ones(int(ok.sum()))]
    coef, *_ = np.linalg.lstsq(a, heights[ok], rcond=None)
    out[ok] = heights[ok] - a @ coef
    return out


def l1_plane_residuals(east: np.ndarray, north: np.ndarray, heights: np.ndarray, iters: int = 50) -> np.ndarray:
    """Residuals of the least-absolute-deviations plane through finite heights (NaN elsewhere).

    The L1 plane minimises the mean absolute residual, so it is the baseline a DEM's MAE must
    beat: a flat DEM at the median already beats the least-squares plane's MAE on terrain with a
    few deep craters. Solved by iteratively reweighted least squares (weights ``1 / |r|``,
    floored at 1e-6 m), which converges to the L1 solution of this convex problem.
    """
    ok = np.isfinite(heights)
    out = np.full(heights.shape, np.nan)
    if ok.sum() < 3:
        return out
    e0, n0 = float(np.mean(east[ok])), float(np.mean(north[ok]))
    a = np.c_[east[ok] - e0, north[ok] - n0, np.ones(int(ok.sum()))]
    h = heights[ok]
    w = np.ones(h.size)
    for _ in range(iters):
        coef, *_ = np.linalg.lstsq(a * w[:, None], h * w, rcond=None)
        w = 1.0 / np.sqrt(np.maximum(np.abs(h - a @ coef), 1e-6))
    out[ok] = h - a @ coef
    return out


class TruthScorer:
    """Scores DEMs of one simulated dataset against its truth DEM.

    Parameters
    ----------
    dataset:
        A loaded :class:`~lunar_satnerf.dataset.Dataset` whose ``truth`` has a ``dem``.

    Raises :class:`DatasetError` if the dataset has no truth DEM.
    """

    def __init__(self, dataset):
        from dem import read_dem

        if "dem" not in dataset.truth:
            raise DatasetError(f"{dataset.root}: no truth DEM (truth.dem in scene.json); scoring needs a simulated dataset")
        self.dataset = dataset
        self.truth = read_dem(dataset.truth["dem"])
        shadow = dataset.truth.get("shadow_fraction")
        self.shadow = read_dem(shadow) if shadow is not None else None
        self._cache: dict = {}
        self._l1_cache: dict = {}

    def _truth_on(self, grid):
        key = (tuple(grid.transform)[:6], grid.shape, grid.crs.to_wkt())
        if key not in self._cache:
            from cameras import LocalFrame

            lon, lat = grid.lonlat()
            ref = self.truth.sample(lon, lat)
            lon0, lat0, _ = self.dataset.site
            enu = LocalFrame(lon0, lat0, 0.0, self.dataset.body).lonlat_to_local(lon, lat, np.zeros_like(lon))
            plane = plane_residuals(enu[..., 0], enu[..., 1], ref)
            shadow = None if self.shadow is None else self.shadow.sample(lon, lat)
            self._cache[key] = (ref, plane, shadow)
            self._l1_cache[key] = l1_plane_residuals(enu[..., 0], enu[..., 1], ref)
        return self._cache[key]

    def errors(self, dem) -> np.ndarray:
        """``dem`` minus the truth on ``dem``'s grid, float64 ``(rows, cols)``, NaN off either."""
        ref = self._truth_on(dem.grid)[0]
        return np.asarray(dem.heights, dtype=np.float64) - ref

    def truth_on(self, grid) -> np.ndarray:
        """The truth DEM sampled at ``grid``'s cell centres, float64 ``(rows, cols)``."""
        return self._truth_on(grid)[0]

    def l1_plane_on(self, grid) -> np.ndarray:
        """Residuals of the L1 best-fit plane to the truth on ``grid`` (:func:`l1_plane_residuals`)."""
        self._truth_on(grid)
        return self._l1_cache[(tuple(grid.transform)[:6], grid.shape, grid.crs.to_wkt())]

    def views_seeing(self, grid, indices=None) -> np.ndarray:
        """How many views see each cell's truth surface point, ``(rows, cols)`` int.

        A view sees a point when the point projects inside its image
        (:func:`lunar_satnerf.surface.footprint.views_covering`) and no truth terrain rises above
        the line from the point toward the camera (a march of :data:`OCCLUSION_STEPS`
        geometrically spaced samples from a GSD away up to the truth's highest point). ``indices``
        defaults to the training views. NaN truth cells count 0.
        """
        from cameras import LocalFrame, lonlat_to_xyz
        from .surface.footprint import views_covering

        ds = self.dataset
        indices = ds.split_indices("train") if indices is None else list(indices)
        ref = self.truth_on(grid)
        lon, lat = grid.lonlat()
        ok = np.isfinite(ref)
        body = lonlat_to_xyz(lon[ok], lat[ok], ref[ok], ds.body)
        cams = {i: ds.load_camera(i) for i in indices}
        seen = views_covering(ds, indices, body, cams)
        lon0, lat0, _ = ds.site
        frame = LocalFrame(lon0, lat0, 0.0, ds.body)
        top = float(np.nanmax(self.truth.heights))
        gsd = float(ds.gsd_m)
        p = frame.to_local(body)
        for k, i in enumerate(indices):
            sel = np.flatnonzero(seen[k])
            if sel.size == 0:
                continue
            pix = cams[i].project(body[sel])
            _, dirs = cams[i].rays(pix)
            up = -frame.dirs_to_local(dirs)                       # from the ground toward the camera
            rise = np.maximum(up[:, 2], 1e-3)
            dist = np.geomspace(gsd, max((top - ref[ok][sel].min()) / rise.min(), 2 * gsd), OCCLUSION_STEPS)
            q = p[sel, None, :] + dist[None, :, None] * up[:, None, :]
            qlon, qlat, qh = frame.local_to_lonlat(q)
            with np.errstate(invalid="ignore"):
                hidden = np.any(self.truth.sample(qlon, qlat) > qh, axis=1)
            seen[k, sel[hidden]] = False
        out = np.zeros(ref.shape, dtype=int)
        out[ok] = seen.sum(0)
        return out

    def coverage(self, dem, min_views: int = 2, share: float = CENTRAL_SHARE) -> dict:
        """How much of the ground the images show the DEM gives a height for.

        Over the central ``share`` of ``dem``'s grid (:func:`central_mask`): ``seen`` the cells
        seen by at least ``min_views`` training views (:meth:`views_seeing`), ``covered`` those of
        them where the DEM is finite, ``share`` their ratio; ``central`` the central cells and
        ``seen_share`` the share of them that are seen.
        """
        central = central_mask(dem.grid.shape, share)
        seen = central & (self.views_seeing(dem.grid) >= min_views)
        covered = seen & np.isfinite(np.asarray(dem.heights, dtype=np.float64))
        n_seen = int(seen.sum())
        return {"central": int(central.sum()), "seen": n_seen, "covered": int(covered.sum()),
                "share": covered.sum() / n_seen if n_seen else float("nan"),
                "seen_share": n_seen / max(int(central.sum()), 1), "min_views": int(min_views)}

    def calibration(self, dem, sigma: np.ndarray) -> dict:
        """How well an uncertainty layer ``sigma`` (m, on ``dem``'s grid) describes ``dem``'s errors.

        Over cells where both are finite: ``spearman`` the rank correlation of ``sigma`` with
        ``|error|`` (does the layer say where the DEM is worse?), ``within_1sigma`` /
        ``within_2sigma`` the shares of errors inside one / two sigma (68 % / 95 % for a
        calibrated Gaussian layer), ``median_sigma``; where the truth has a shadow map, the
        median sigma and MAE on the cells lit in every view and in shadow in every view.
        """
        from scipy.stats import spearmanr

        err = np.abs(self.errors(dem))
        sig = np.asarray(sigma, dtype=np.float64)
        ok = np.isfinite(err) & np.isfinite(sig)
        if ok.sum() < 3:
            raise DatasetError("the DEM and its uncertainty layer share fewer than 3 valid cells")
        out = {"n": int(ok.sum()), "spearman": float(spearmanr(sig[ok], err[ok])[0]),
               "within_1sigma": float(np.mean(err[ok] <= sig[ok])), "within_2sigma": float(np.mean(err[ok] <= 2 * sig[ok])),
               "median_sigma": float(np.median(sig[ok]))}
        shadow = self._truth_on(dem.grid)[2]
        if shadow is not None:
            for name, mask in (("lit", shadow <= 0.0), ("shadowed", shadow >= 1.0)):
                sel = ok & mask
                out[name] = ({"n": int(sel.sum()), "median_sigma": float(np.median(sig[sel])),
                              "mae": float(np.mean(err[sel])), "within_1sigma": float(np.mean(err[sel] <= sig[sel]))}
                             if sel.sum() >= 3 else None)
        return out

    def score(self, dem) -> dict:
        """Statistics of ``dem`` minus truth, with the plane baseline and lit/shadow splits.

        Returns a dict with the :func:`dem.compare_dems` keys (``n, mean, median, std, rmse, mae,
        nmad, le90, max`` in metres), ``gsd_m``, ``mae_gsd`` and ``nmad_gsd``, ``plane`` (the
        least-squares plane's statistics on the same cells), ``plane_l1`` (the
        least-absolute-deviations plane's: the MAE baseline, :func:`l1_plane_residuals`),
        ``beats_plane`` / ``beats_l1_plane`` (MAE below that plane's),
        and where a shadow map exists ``lit`` and ``shadowed`` (the same statistics on cells lit in
        every view / in shadow in every view, or ``None``).
        """
        from dem import error_stats

        ref, plane, shadow = self._truth_on(dem.grid)
        plane_l1 = self.l1_plane_on(dem.grid)
        err = self.errors(dem)
        both = np.isfinite(err)
        if not both.any():
            raise DatasetError("the DEM and the truth DEM share no valid cell; was the DEM built for this dataset?")
        gsd = float(self.dataset.gsd_m)
        out = dict(error_stats(err[both]))
        out["n_excluded"] = int(np.isfinite(ref).sum() - both.sum())
        out["gsd_m"] = gsd
        out["mae_gsd"] = out["mae"] / gsd
        out["nmad_gsd"] = out["nmad"] / gsd
        out["plane"] = dict(error_stats(plane[both]))
        out["plane_l1"] = dict(error_stats(plane_l1[both]))
        out["beats_plane"] = bool(out["mae"] < out["plane"]["mae"])
        out["beats_l1_plane"] = bool(out["mae"] < out["plane_l1"]["mae"])
        if shadow is not None:
            for name, mask in (("lit", shadow <= 0.0), ("shadowed", shadow >= 1.0)):
                sel = both & mask
                out[name] = dict(error_stats(err[sel])) if sel.sum() >= 3 else None
        return out
