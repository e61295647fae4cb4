"""Map products from a trained field: heights, albedo, shadow-free ortho, uncertainty.

Every cell ``(i, j)`` of a :class:`dem.MapGrid` is rendered along the local vertical through its
centre: a ray from ``h_max`` plus a clearance straight down the surface normal at ``(lon, lat)``
(:meth:`lunar_satnerf.rays.SceneNormalization.vertical_rays`), so it crosses the altitude slab
along one vertical line. From the rendering weights ``w_k`` at ray parameters ``t_k``:

* the height, from the expected depth ``d = sum w_k t_k`` (``method="expected"``) or the depth
  where the accumulated weight reaches 0.5 (``method="median"``, the "depth at opacity 0.5",
  robust to floaters above the ground): the point ``o + d v`` goes back to local metres and to
  height above the reference sphere in float64
  (:meth:`~lunar_satnerf.rays.SceneNormalization.heights`; no float32 near the body radius);
* ``opacity`` = ``1 - T`` of the field itself; cells below ``min_opacity`` (the field did not
  explain that ray: outside what the views saw) become NaN in every layer;
* ``uncertainty``: the model's own height uncertainty where it declares one
  (:meth:`~lunar_satnerf.models.base.FieldModel.uncertainty_layer`: the surface model's Laplace
  approximation), else the depth spread ``sqrt(sum w_k (t_k - d)^2)`` of the weights, metres;
* ``albedo`` (models with an albedo channel) and ``shadowfree``: the radiance seen from straight
  above with sun visibility 1 under the mean training sun (or a given one), both in I/F.

A model with an explicit height field (:attr:`~lunar_satnerf.models.base.FieldModel.has_height_field`)
gives its heights directly: the vertical is intersected with ``z = h(x, y)`` by fixed-point
iteration (the verticals are within a fraction of a degree of the frame's z axis, so three steps
reach float precision). A level-set model (``has_level_set``: NeuS, NeUDF) gives the first
surface point on each vertical (:meth:`~lunar_satnerf.models.base.FieldModel.surface_depth`);
its opacity layer is 1 where the vertical meets the surface and 0 where it does not.

Cells are processed in blocks of whole rows of at most ``batch_rays`` rays, which bounds memory.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
import torch

from .errors import SatNerfError

__all__ = ["GridProducts", "default_grid", "render_grid", "extract_dem", "LAYERS"]

#: the layers of :class:`GridProducts`, with their units
LAYERS = {"height": "m", "albedo": "I/F", "shadowfree": "I/F", "uncertainty": "m", "opacity": "1"}


@dataclass
class GridProducts:
    """Layers on one map grid, ``(rows, cols)`` float64 each, NaN where not valid.

    Attributes
    ----------
    grid:
        The :class:`dem.MapGrid`.
    height:
        Metres above the reference sphere.
    albedo:
        The model's albedo in I/F units (``None`` for models without one).
    shadowfree:
        Radiance from nadir with sun visibility 1 (I/F).
    uncertainty:
        Height standard deviation, metres: the model's own layer where it has one (the surface
        model's calibrated Laplace layer), else the depth spread of the rendering weights.
    opacity:
        The field's opacity along each vertical (not masked).
    sun_direction:
        ``(3,)`` body-fixed sun of the ``shadowfree`` layer.
    tags:
        Metadata written with the rasters.
    uncertainty_calibration:
        How the model's own uncertainty layer was scaled
        (:meth:`lunar_satnerf.surface.calibration.ScaleCalibration.to_dict`), ``None`` for the
        depth spread.
    """

    grid: object
    height: np.ndarray
    albedo: np.ndarray | None
    shadowfree: np.ndarray
    uncertainty: np.ndarray
    opacity: np.ndarray
    sun_direction: np.ndarray
    tags: dict = field(default_factory=dict)
    uncertainty_calibration: dict | None = None

    def dem(self):
        """The heights as a :class:`dem.DEM` (float32, NaN nodata) with the tags."""
        from dem import DEM

        return DEM(self.height, self.grid, tags=self.tags)

    def layer(self, name: str):
        """Layer ``name`` (see :data:`LAYERS`) as a :class:`dem.DEM`-shaped raster object."""
        from dem import DEM

        if name not in LAYERS:
            raise SatNerfError(f"unknown layer {name!r}; use one of {', '.join(LAYERS)}")
        arr = getattr(self, name)
        if arr is None:
            raise SatNerfError(f"this model has no {name!r} layer")
        return DEM(arr, self.grid, tags={**self.tags, "layer": name, "units": LAYERS[name]})


def default_grid(field_):
    """The grid of the field's scene: its site and bounds at ``MapGrid.posting_from_gsd(gsd)``."""
    from dem import MapGrid

    norm = field_.normalization
    gsd = getattr(field_.scene, "gsd_m", None)
    if gsd is None:
        gsd = field_.dataset.gsd_m
    return MapGrid.for_site(norm.lon, norm.lat, (*norm.east, *norm.north), MapGrid.posting_from_gsd(gsd),
                            body=norm.body)


def _progress(enabled: bool, total: int):
    if not enabled:
        return None
    from tqdm.auto import tqdm

    return tqdm(total=total, desc="products", unit="row", leave=False)


def _explicit_heights(model, bundle, norm) -> np.ndarray:
    """Heights (m) where the verticals meet ``z = h(x, y)`` of an explicit height-field model."""
    o = bundle.origins
    d = bundle.dirs
    dev = next(iter(model.parameters())).device
    with torch.no_grad():
        t = np.zeros(len(bundle))
        for _ in range(3):
            p = o + t[:, None] * d
            z = model.height_at(torch.as_tensor(p[:, :2], dtype=torch.float32, device=dev)).double().cpu().numpy()
            t = (z - o[:, 2]) / d[:, 2]
    return norm.heights(o + t[:, None] * d)


def _level_set_heights(model, bundle, norm) -> tuple[np.ndarray, np.ndarray]:
    """Heights (m) of the first surface point of a level-set model on the verticals, and a hit
    mask (the vertical met the surface inside the slab)."""
    dev = next(iter(model.parameters())).device
    tt = bundle.to_torch(device=dev)
    t = np.full(len(bundle), np.nan)
    hit = np.zeros(len(bundle), dtype=bool)
    v = tt["valid"]
    if bool(v.any()):
        with torch.no_grad():
            tv, hv = model.surface_depth(tt["origins"][v], tt["dirs"][v], tt["near"][v], tt["far"][v])
        idx = v.cpu().numpy()
        t[idx] = tv.double().cpu().numpy()
        hit[idx] = hv.cpu().numpy()
    heights = norm.heights(bundle.origins + np.nan_to_num(t)[:, None] * bundle.dirs)
    return np.where(hit, heights, np.nan), hit


def _heights(field_, bundle, out, norm, method: str):
    """``(heights, opacity)`` of the verticals of one block: from the explicit height field,
    the level set, or the rendered depth (``method``), as the model declares."""
    model = field_.model
    if model.has_height_field:
        return _explicit_heights(model, bundle, norm), np.where(bundle.valid, 1.0, np.nan)
    if model.has_level_set:
        heights, hit = _level_set_heights(model, bundle, norm)
        return heights, np.where(bundle.valid, hit.astype(float), np.nan)
    depth = out["median_depth" if method == "median" else "depth"] / norm.scale
    return norm.heights(bundle.origins + depth[:, None] * bundle.dirs), out["opacity"]


def render_grid(field_, grid=None, *, sun_direction=None, method: str | None = None, min_opacity: float = 0.5,
                batch_rays: int = 16384, progress: bool = False, uncertainty: bool = True) -> GridProducts:
    """All layers of :class:`GridProducts` on ``grid`` (default :func:`default_grid`).

    ``uncertainty=False`` skips the model's own uncertainty layer (the surface model's Laplace
    posterior, the costly part of a surface extraction); the layer is then the rendered depth's
    spread.

    Parameters
    ----------
    field_:
        A :class:`~lunar_satnerf.train.TrainedField`.
    grid:
        A :class:`dem.MapGrid`.
    sun_direction:
        Body-fixed sun of the shadow-free layer (default: the mean training sun).
    method:
        ``"expected"`` (expected depth) or ``"median"`` (depth at accumulated weight 0.5) for
        models whose heights come from rendered depth; ``None``: the model's own
        (:attr:`~lunar_satnerf.models.base.FieldModel.dem_method`).
    min_opacity:
        Cells whose field opacity is below this become NaN (0 keeps every cell).
    batch_rays:
        Upper bound of rays rendered at once (whole rows; at least one row).
    progress:
        Show a progress bar over rows.
    """
    method = field_.model.dem_method if method is None else method
    if method not in ("expected", "median"):
        raise SatNerfError(f"method must be 'expected' or 'median', got {method!r}")
    if not 0.0 <= min_opacity < 1.0:
        raise SatNerfError(f"min_opacity must lie in [0, 1), got {min_opacity}")
    grid = default_grid(field_) if grid is None else grid
    norm = field_.normalization
    rows, cols = grid.shape
    block = max(1, int(batch_rays) // max(cols, 1))
    layers = {k: np.full((rows, cols), np.nan) for k in ("height", "albedo", "shadowfree", "uncertainty", "opacity")}
    has_albedo = False
    sun_t = field_._sun_tensor(sun_direction, None)
    sun_body = norm.sun_from_normalized(sun_t.double().numpy()[None, :])[0]
    bar = _progress(progress, rows)
    try:
        for r0 in range(0, rows, block):
            r1 = min(rows, r0 + block)
            lon, lat = grid.lonlat(window=(r0, 0, r1 - r0, cols))
            bundle = norm.vertical_rays(lon, lat)
            out = field_.render_rays(bundle, sun_normalized=sun_t.numpy(), shadow_free=True)
            shape = (r1 - r0, cols)
            heights, opacity = _heights(field_, bundle, out, norm, method)
            layers["height"][r0:r1] = heights.reshape(shape)
            layers["opacity"][r0:r1] = opacity.reshape(shape)
            layers["uncertainty"][r0:r1] = out["depth_std"].reshape(shape)
            layers["shadowfree"][r0:r1] = out["radiance"].reshape(shape)
            if "albedo" in out:
                has_albedo = True
                layers["albedo"][r0:r1] = out["albedo"].reshape(shape)
            if bar is not None:
                bar.update(r1 - r0)
    finally:
        if bar is not None:
            bar.close()
    own = field_.model.uncertainty_layer(field_, grid) if uncertainty else None
    if own is not None:
        layers["uncertainty"] = np.asarray(own.sigma, dtype=np.float64).reshape(rows, cols)
    with np.errstate(invalid="ignore"):
        bad = ~(layers["opacity"] >= min_opacity) if min_opacity > 0 else ~np.isfinite(layers["opacity"])
    for k in ("height", "albedo", "shadowfree", "uncertainty"):
        layers[k][bad] = np.nan
    tags = {"model": field_.config.model, "quality": field_.config.quality, "method": method,
            "min_opacity": str(min_opacity), "training_steps": str(field_.step),
            "training_seconds": f"{field_.seconds:.1f}", "dataset": str(field_.dataset_dir)}
    return GridProducts(grid=grid, height=layers["height"], albedo=layers["albedo"] if has_albedo else None,
                        shadowfree=layers["shadowfree"], uncertainty=layers["uncertainty"],
                        opacity=layers["opacity"], sun_direction=sun_body, tags=tags,
                        uncertainty_calibration=None if own is None else own.calibration)


def extract_dem(field_, grid=None, *, method: str | None = None, min_opacity: float = 0.5,
                batch_rays: int = 16384, progress: bool = False):
    """The field's heights on ``grid`` as a :class:`dem.DEM` (see :func:`render_grid`; the
    uncertainty layer, which a DEM does not carry, is not computed)."""
    return render_grid(field_, grid, method=method, min_opacity=min_opacity, batch_rays=batch_rays,
                       progress=progress, uncertainty=False).dem()
