"""Datasets nobody here rendered: a real DEM, rendered by Mitsuba 3 (:mod:`.mitsuba_scene`).

``render_foreign_dataset(spec, out_dir) -> Path`` writes a dataset directory (docs/formats.md)
that ``lunar-dem build`` reads with its defaults: images, pinhole cameras, a LOLA-like shot file
and the truth, but neither ``reflectance`` nor ``effects`` in ``scene.json`` (as real data, the
build is told nothing of the photometry). Steps:

1. **Terrain.** The DEM (any lunar GeoTIFF, e.g. the USGS NAC DEM of the Apollo 15 site at 30 m)
   is interpolated onto a local grid of ``mesh_spacing_m`` (its cubic spline, in the DEM's own
   pixel coordinates), each node's height iterated with its position (as the simulator's truth
   DEM is, :func:`.simulate.dem_heights`). The scene's bounds must lie on valid DEM cells; the
   margin around them (the views' footprints, and the terrain toward a low Sun whose shadows
   reach into the scene) takes the nearest valid height where the DEM has none.
2. **Albedo.** A smooth random field (:func:`.albedo.build_albedo`, ``albedo``), per vertex.
3. **Views.** Pinhole cameras from ``views`` (the simulator's rigs and explicit views,
   :mod:`.sensors`); each view's Sun from its elevation and azimuth.
4. **Rendering.** Mitsuba's path tracer, ``max_depth`` path vertices (multiple bounces), ``spp``
   paths per pixel over its area; float32 I/F images (Mitsuba's Monte Carlo noise is their
   only noise).
5. **Truth**, from Mitsuba's own ray queries on the rendered mesh: ``truth/dem.tif`` (each cell's
   height where the radial line through it meets the mesh), ``albedo.tif``, ``points.ply``,
   per-view shadow masks (pixel centre's surface point sees no Sun), ``shadow_fraction.tif`` and
   ``cast_shadow_fraction.tif`` (the share of views whose Sun is above a cell's tangent plane but
   hidden by terrain).
6. **Altimetry**, :func:`.lola.simulate_altimetry` with LOLA's error budget, the shots measuring
   the mesh (vertical ray queries).

The output is assembled in a staging folder and renamed at the end (:mod:`lunar_satnerf.outputs`).
"""

from __future__ import annotations

import logging
import math
import tempfile
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from ..errors import SceneSpecError
from .spec import AlbedoSpec, AltimetrySpec, SiteSpec, ViewsSpec, spec_field, spec_to_dict, validate

__all__ = ["ForeignSceneSpec", "render_foreign_dataset", "terrain_from_dem", "MeshSurface", "REVISION"]

log = logging.getLogger("lunar_satnerf.scene")

_f = spec_field
# random streams (as the simulator's)
_ALBEDO, _VIEWS, _LOLA = 3, 4, 8
#: revision of what this module writes (``generator.revision``): 2 takes the truth's surface points
#: from Mitsuba's own hit points (1 recomputed them from the float32 ray length, and put some a
#: few mm under the surface: wrong shadow masks) and adds ``truth/cast_shadow_fraction.tif``
REVISION = 2
#: height above the highest terrain from which vertical ray queries start, metres
_RAY_START_M = 1000.0


@dataclass(frozen=True)
class ForeignSceneSpec:
    """A real DEM rendered by Mitsuba: where, how finely, which views, how many bounces."""

    dem: str = _f(doc="path of the DEM (a lunar GeoTIFF) whose terrain is rendered")
    site: SiteSpec = _f(doc="centre of the scene")
    extent_m: tuple[float, float] = _f(doc="scene width east and north, metres", bounds="(0, 200000]")
    name: str = _f("foreign", "a file-name-safe name")
    seed: int = _f(0, "seed of the albedo, the views' jitter, the LOLA shots and Mitsuba's sampler",
                   bounds="[0, 2^31)")
    mesh_spacing_m: float = _f(7.5, "node spacing of the rendered mesh, metres (finer than the DEM: its cubic "
                                    "spline is sampled)", bounds="(0, inf)")
    margin_m: float | None = _f(None, "terrain beyond the scene on every side, metres; default: the views' "
                                      "footprints and the reach of the lowest Sun's shadows (at most the extent)",
                                bounds="[0, inf)")
    truth_posting_m: float | None = _f(None, "truth DEM posting, metres; default twice the mesh spacing",
                                       bounds="(0, inf)")
    views: ViewsSpec = _f(doc="the views (pinhole only)", factory=lambda: ViewsSpec(sensor="pinhole"))
    albedo: AlbedoSpec = _f(doc="the albedo map", factory=AlbedoSpec)
    spp: int = _f(64, "Monte Carlo paths per pixel", bounds="[1, 65536]")
    max_depth: int = _f(4, "longest light path (path vertices): 2 direct sunlight only, 3 one bounce of "
                           "scattered light, 4 two, ...", bounds="[2, 64]")
    altimetry: AltimetrySpec = _f(doc="the LOLA-like shots", factory=AltimetrySpec)

    def __post_init__(self):
        validate(self)

    def _relations(self, where):
        if self.views.sensor != "pinhole":
            raise SceneSpecError(f"views.sensor: Mitsuba renders pinhole views only, got {self.views.sensor!r}")
        if len(self.extent_m) != 2:
            raise SceneSpecError(f"extent_m: must be [east, north] metres, got {list(self.extent_m)}")
        if not (self.name and all(ch.isalnum() or ch in "-_." for ch in self.name)):
            raise SceneSpecError(f"name: must be a non-empty file-name-safe string, got {self.name!r}")
        if self.mesh_spacing_m > min(self.extent_m) / 8.0:
            raise SceneSpecError(f"mesh_spacing_m: must be at most an eighth of the smallest extent "
                                 f"({min(self.extent_m) / 8.0} m), got {self.mesh_spacing_m}")

    @property
    def resolution(self) -> float:
        return self.mesh_spacing_m


@dataclass
class _Built:
    """What the steps of :func:`render_foreign_dataset` share."""

    frame: object
    bounds: tuple
    views: list
    hf: object
    albedo: object
    margin: float
    relief: float
    previews: list = field(default_factory=list)
    seconds: dict = field(default_factory=lambda: {"render": 0.0, "truth": 0.0})
    truth_heights: np.ndarray | None = None


def _rng(seed: int, *key: int) -> np.random.Generator:
    return np.random.default_rng([seed, *key])


# ---- terrain from the DEM -----------------------------------------------------------------------

def _filled(dem) -> tuple[np.ndarray, np.ndarray]:
    """The DEM's heights with nodata taken from the nearest valid cell, and the valid mask."""
    from scipy import ndimage

    h = np.asarray(dem.heights, dtype=np.float64)
    valid = np.isfinite(h)
    if not valid.any():
        raise SceneSpecError("dem: the DEM holds no valid height")
    idx = ndimage.distance_transform_edt(~valid, return_distances=False, return_indices=True)
    return h[tuple(idx)], valid


def terrain_from_dem(dem, frame, bounds, spacing: float, margin: float):
    """:class:`~.terrain.TerrainHeights` of ``dem`` on a local grid over ``bounds`` (``(e0, e1,
    n0, n1)``) widened by ``margin``, nodes ``spacing`` apart (see the module docstring).

    Raises :class:`SceneSpecError` when a node inside ``bounds`` has no valid DEM cell under it.
    """
    from scipy import ndimage

    from .terrain import TerrainHeights, up_from_height

    filled, valid = _filled(dem)
    e0, e1, n0, n1 = bounds
    ne = int(math.ceil((e1 - e0 + 2 * margin) / spacing)) + 1
    nn = int(math.ceil((n1 - n0 + 2 * margin) / spacing)) + 1
    east0, north0 = 0.5 * (e0 + e1) - 0.5 * (ne - 1) * spacing, 0.5 * (n0 + n1) - 0.5 * (nn - 1) * spacing
    ee, nn_ = np.meshgrid(east0 + spacing * np.arange(ne), north0 + spacing * np.arange(nn))
    coeffs = ndimage.spline_filter(filled, order=3, mode="nearest")
    h = np.zeros(ee.shape)
    for _ in range(3):      # the node's lon/lat moves (weakly) with its height
        up = up_from_height(ee, nn_, h, frame.body.radius)
        lon, lat, _ = frame.local_to_lonlat(np.stack([ee, nn_, up], axis=-1))
        col, row = dem.grid.lonlat_to_pixel(lon, lat)
        h = ndimage.map_coordinates(coeffs, np.stack([row - 0.5, col - 0.5]), order=3, mode="nearest",
                                    prefilter=False)
    inside = (ee >= e0) & (ee <= e1) & (nn_ >= n0) & (nn_ <= n1)
    r = np.clip(np.floor(row).astype(np.int64), 0, valid.shape[0] - 1)
    c = np.clip(np.floor(col).astype(np.int64), 0, valid.shape[1] - 1)
    on_dem = (row >= 0) & (row < valid.shape[0]) & (col >= 0) & (col < valid.shape[1]) & valid[r, c]
    if not on_dem[inside].all():
        bad = np.argwhere(inside & ~on_dem)[0]
        raise SceneSpecError(f"site / extent_m: the scene reaches beyond the DEM's valid cells (e.g. at "
                             f"{ee[tuple(bad)]:.0f} m east, {nn_[tuple(bad)]:.0f} m north of the site); "
                             "move the site or shrink the extent")
    return TerrainHeights(h, east0, north0, spacing, frame.body)


class MeshSurface:
    """The rendered mesh as the surface a simulator step measures: the point above local ``(e, n)``
    (a vertical ray query), for :func:`.lola.simulate_altimetry`."""

    def __init__(self, terrain, hf):
        self.terrain = terrain
        self.hf = hf
        self.top = float(hf.h_max) + _RAY_START_M

    def contains(self, e, n) -> np.ndarray:
        return self.hf.contains(e, n)

    def surface_points(self, e, n) -> np.ndarray:
        e = np.asarray(e, dtype=np.float64).ravel()
        n = np.asarray(n, dtype=np.float64).ravel()
        o = np.stack([e, n, np.full(e.size, self.top)], axis=-1)
        pts, _, hit = self.terrain.first_hits(o, np.broadcast_to([0.0, 0.0, -1.0], o.shape))
        if not hit.all():
            pts[~hit] = self.hf.surface_points(e[~hit], n[~hit])
        return pts


def _radial_hits(terrain, frame, lon, lat, top: float):
    """Surface points and normals (local) where the radial lines at ``(lon, lat)`` meet the mesh."""
    a = frame.lonlat_to_local(lon, lat, top)
    b = frame.lonlat_to_local(lon, lat, top - 1.0)
    return terrain.first_hits(a, b - a)


# ---- the dataset --------------------------------------------------------------------------------

def _auto_margin(spec, frame, views, bounds, relief: float, mean_h: float) -> float:
    from . import sensors as _sensors

    if spec.margin_m is not None:
        return spec.margin_m
    e0, e1, n0, n1 = bounds
    need = 0.1 * max(spec.extent_m)
    for v in views:
        fp = _sensors.footprint_local(v.camera, frame, (mean_h - relief, mean_h + relief))
        if fp.size:
            need = max(need, float(np.max(e0 - fp[:, 0])), float(np.max(fp[:, 0] - e1)),
                       float(np.max(n0 - fp[:, 1])), float(np.max(fp[:, 1] - n1)))
    low = min(max(v.sun_elevation_deg, 0.5) for v in views)
    need = max(need, min(relief / math.tan(math.radians(low)), max(spec.extent_m)))
    return need + 4.0 * spec.mesh_spacing_m


def _views(spec, frame, dem):
    """The views with their cameras and Suns (aim heights from the DEM)."""
    from . import sensors as _sensors

    views = _sensors.view_geometry(spec, _rng(spec.seed, _VIEWS))
    for v in views:
        lon, lat, _ = frame.local_to_lonlat([v.target_east_m, v.target_north_m, 0.0])
        h = float(dem.sample(lon, lat))
        if not math.isfinite(h):
            raise SceneSpecError(f"{v.where}: the aim point has no DEM height; aim it inside the scene")
        v.camera = v.delivered = _sensors.build_camera(spec, frame, v, h)
        v.sun_body = frame.direction(v.sun_azimuth_deg, v.sun_elevation_deg)
    return views


def _render_views(spec, built, root: Path, terrain) -> list[dict]:
    """Render and write every view's image, camera and shadow mask; the manifest entries."""
    from cameras import save_camera

    from ..imageio import write_image

    frame, entries = built.frame, []
    for v in built.views:
        s = frame.dirs_to_local(v.sun_body)
        t0 = time.perf_counter()
        img = terrain.render(v.camera, frame, s, spp=spec.spp, seed=spec.seed * 1000 + v.index)
        built.seconds["render"] += time.perf_counter() - t0
        entry = {"name": v.name, "image": f"images/{v.name}.tif", "camera": f"cameras/{v.name}.json",
                 "sun_direction": v.sun_body, "sun_elevation_deg": v.sun_elevation_deg,
                 "sun_azimuth_deg": v.sun_azimuth_deg, "time": v.time_iso, "split": v.split, "sensor": "pinhole",
                 "units": "I/F", "shadow_mask": f"truth/shadow_{v.name}.tif"}
        write_image(root / entry["image"], img.astype(np.float32), datetime=v.time_iso)
        save_camera(v.camera, root / entry["camera"])
        t0 = time.perf_counter()
        write_image(root / entry["shadow_mask"], _shadow_mask(v.camera, frame, s, terrain), datetime=v.time_iso)
        built.seconds["truth"] += time.perf_counter() - t0
        built.previews.append(img)
        entries.append(entry)
        log.info("rendered %s with Mitsuba (emission %.1f deg, sun %.1f deg)", v.name, v.emission_deg,
                 v.sun_elevation_deg)
    return entries


def _shadow_mask(camera, frame, sun_local, terrain) -> np.ndarray:
    """uint8 ``(H, W)``: 1 where the pixel centre's surface point does not see the Sun."""
    o, d = camera.rays(camera.pixel_grid().reshape(-1, 2))
    pts, nrm, hit = terrain.first_hits(frame.to_local(o), frame.dirs_to_local(d))
    mask = np.zeros(hit.size, dtype=np.uint8)
    mask[hit] = (~terrain.sun_visible(pts[hit], nrm[hit], sun_local)).astype(np.uint8)
    return mask.reshape(camera.height, camera.width)


def _write_truth(spec, built, root: Path, terrain, masks) -> dict:
    """``truth/``: DEM, albedo, shadow fraction and points, from ray queries on the mesh."""
    from dem import DEM, MapGrid, write_dem, write_raster
    from dem.pointcloud import write_ply

    frame, hf = built.frame, built.hf
    posting = spec.truth_posting_m or 2.0 * spec.mesh_spacing_m
    grid = MapGrid.for_site(frame.lon, frame.lat, built.bounds, posting, body=frame.body)
    lon, lat = grid.lonlat()
    pts, nrm, hit = _radial_hits(terrain, frame, lon.ravel(), lat.ravel(), float(hf.h_max) + _RAY_START_M)
    _, _, h = frame.local_to_lonlat(np.where(hit[:, None], pts, 0.0))
    h = np.where(hit, h, np.nan).reshape(grid.shape)
    tags = {"SCENE": spec.name, "SEED": str(spec.seed), "GENERATOR": "Mitsuba 3 (lunar_satnerf.scene.foreign)"}
    write_dem(DEM(h.astype(np.float32), grid, tags={}), root / "truth" / "dem.tif", tags=tags)
    alb = np.where(hit, built.albedo(pts[:, 0], pts[:, 1]), np.nan).reshape(grid.shape)
    write_raster(root / "truth" / "albedo.tif", alb.astype(np.float32), grid, kind="albedo", units="1", tags=tags)
    shadowed, cast = np.zeros(hit.size), np.zeros(hit.size)
    for v in built.views:
        s = frame.dirs_to_local(v.sun_body)
        dark = ~terrain.sun_visible(pts[hit], nrm[hit], s)
        shadowed[hit] += dark
        cast[hit] += dark & (nrm[hit] @ s > 0.0)
    views = [v.name for v in built.views]
    for name, count, what in (("shadow_fraction", shadowed, "hidden at the cell's surface point, or below its "
                                                            "tangent plane"),
                              ("cast_shadow_fraction", cast, "above the tangent plane of the cell's surface point "
                                                             "but hidden by terrain (cast shadow)")):
        frac = np.where(hit, count / len(views), np.nan).reshape(grid.shape)
        write_raster(root / "truth" / f"{name}.tif", frac.astype(np.float32), grid, kind=name, units="1",
                     tags={**tags, "VIEWS": views, "DEFINITION": f"fraction of the views whose (point) Sun is {what}"})
    write_ply(root / "truth" / "points.ply", frame.to_body(pts[hit]), frame.dirs_to_body(nrm[hit]),
              comment=f"lunar-satnerf Mitsuba truth surface of {spec.name}, body-fixed metres")
    built.truth_heights = h
    return {"dem": "truth/dem.tif", "albedo": "truth/albedo.tif", "points": "truth/points.ply",
            "shadow_masks": masks, "shadow_fraction": "truth/shadow_fraction.tif",
            "cast_shadow_fraction": "truth/cast_shadow_fraction.tif"}


def _write_altimetry(spec, built, root: Path, terrain) -> list:
    from dem.altimetry import write_lola_csv

    from .lola import simulate_altimetry

    if not spec.altimetry.enabled:
        return []
    surface = MeshSurface(terrain, built.hf)
    shots = simulate_altimetry(spec.altimetry, surface, built.frame, built.bounds, _rng(spec.seed, _LOLA))
    if not len(shots):
        return []
    write_lola_csv(root / "altimetry" / "lola.csv", shots)
    return ["altimetry/lola.csv"]


def _build(spec, tmp: Path):
    """Terrain, albedo, views and the Mitsuba mesh of ``spec``."""
    from cameras import LocalFrame, MOON
    from dem import read_dem

    from .albedo import build_albedo
    from .mitsuba_scene import MitsubaTerrain, load_mitsuba, write_terrain_ply

    load_mitsuba()                      # refuse before any work where Mitsuba is missing
    dem = read_dem(spec.dem)
    frame = LocalFrame(spec.site.lon, spec.site.lat, 0.0, MOON)
    ew, nw = spec.extent_m
    bounds = (-0.5 * ew, 0.5 * ew, -0.5 * nw, 0.5 * nw)
    views = _views(spec, frame, dem)
    core = terrain_from_dem(dem, frame, bounds, spec.mesh_spacing_m, 0.0).heights
    relief, mean_h = float(core.max() - core.min()), float(core.mean())
    margin = _auto_margin(spec, frame, views, bounds, relief, mean_h)
    hf = terrain_from_dem(dem, frame, bounds, spec.mesh_spacing_m, margin)
    mean_albedo = spec.albedo.mean if spec.albedo.mean is not None else 0.12
    albedo = build_albedo(spec.albedo, mean_albedo, hf.shape, hf.east0, hf.north0, hf.spacing, [],
                          max(spec.extent_m), _rng(spec.seed, _ALBEDO))
    ply = write_terrain_ply(tmp / "terrain.ply", hf, albedo.values)
    terrain = MitsubaTerrain(ply, max_depth=spec.max_depth)
    return _Built(frame, bounds, views, hf, albedo, margin, relief), terrain


def render_foreign_dataset(spec: ForeignSceneSpec, out_dir, *, overwrite: bool = False) -> Path:
    """Render ``spec`` with Mitsuba into the dataset directory ``out_dir``; returns it.

    Raises :class:`SceneSpecError` for a spec that cannot be rendered (Mitsuba missing, a scene
    off the DEM, a non-pinhole view) and :class:`~lunar_satnerf.errors.OutputError` for an
    ``out_dir`` that may not be written (as :func:`.simulate.simulate`).
    """
    from ..outputs import new_output

    if not isinstance(spec, ForeignSceneSpec):
        raise SceneSpecError(f"render_foreign_dataset needs a ForeignSceneSpec, got {type(spec).__name__}")
    with new_output(out_dir, subcommand="simulate", overwrite=overwrite, what="output directory",
                    empty_ok=True) as o, tempfile.TemporaryDirectory(prefix="lunar-mitsuba-") as tmp:
        _render_into(spec, o.stage, Path(tmp))
    return o.path


def _render_into(spec, root: Path, tmp: Path) -> None:
    from dem import hillshade, read_dem

    from .. import __version__
    from ..dataset import write_manifest
    from .mitsuba_scene import MITSUBA_VARIANT, load_mitsuba
    from .quicklook import write_quicklook

    for sub in ("images", "cameras", "altimetry", "truth"):
        (root / sub).mkdir()
    built, terrain = _build(spec, tmp)
    entries = _render_views(spec, built, root, terrain)
    t0 = time.perf_counter()
    truth = _write_truth(spec, built, root, terrain, [e["shadow_mask"] for e in entries])
    altimetry = _write_altimetry(spec, built, root, terrain)
    built.seconds["truth"] += time.perf_counter() - t0
    h = built.truth_heights
    pad = max(0.05 * built.relief, 2.0 * spec.mesh_spacing_m)
    write_quicklook(root / "quicklook.png", built.previews,
                    np.nan_to_num(hillshade(read_dem(root / "truth" / "dem.tif")), nan=0.0))
    mi = load_mitsuba()
    write_manifest(root, {
        "body": "moon",
        "site": {"lon": built.frame.lon, "lat": spec.site.lat},
        "bounds": {"east": list(built.bounds[:2]), "north": list(built.bounds[2:])},
        "altitude_range": [float(np.nanmin(h)) - pad, float(np.nanmax(h)) + pad],
        "gsd_m": float(np.mean([v.gsd_m for v in built.views])),
        "images": entries,
        "altimetry": altimetry,
        "truth": truth,
        "generator": {"software": "mitsuba", "version": mi.__version__, "variant": MITSUBA_VARIANT,
                      "integrator": {"type": "path", "max_depth": spec.max_depth, "spp": spec.spp},
                      "bsdf": "diffuse (Lambertian), per-vertex albedo", "sun": "directional (point) emitter",
                      "dem": str(Path(spec.dem).resolve()), "mesh_spacing_m": spec.mesh_spacing_m,
                      "terrain_margin_m": built.margin, "seconds": built.seconds,
                      "packaged_by": f"lunar-satnerf {__version__} (lunar_satnerf.scene.foreign)",
                      "revision": REVISION,
                      "spec": spec_to_dict(spec)},
    })
