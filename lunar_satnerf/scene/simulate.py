"""Simulate a scene spec into a dataset directory (DESIGN.md, docs/formats.md).

``simulate(spec_or_preset, out_dir, **overrides) -> Path`` writes::

    OUT/scene.json               manifest (lunar_satnerf.dataset.write_manifest)
    OUT/images/view_000.tif      uint16 DN (sensor_noise) or float32 I/F
    OUT/cameras/view_000.json    delivered camera (RPC views: view_000_rpc.txt)
    OUT/cameras/view_000_true.json   the rendering camera, where it differs (bias, jitter, RPC)
    OUT/altimetry/lola.csv       LOLA-like shots, PDS ODE RDR CSV columns (Pt_Radius in km)
    OUT/truth/dem.tif            heights above the sphere on dem.MapGrid.for_site (lunar CRS)
    OUT/truth/albedo.tif         albedo on the same grid
    OUT/truth/points.ply         surface points and normals, body-fixed metres
    OUT/truth/shadow_view_000.tif    per-view shadow mask (uint8: 1 in shadow)
    OUT/truth/shadow_fraction.tif    cast_shadows only: fraction of the views whose Sun is hidden
                                 at each truth DEM cell (float32, same grid)
    OUT/quicklook.png            the views and the truth hillshade

Steps, in order: views' geometry (seeded), a footprint-derived terrain margin, the terrain
(:mod:`.terrain`), its normalisation on the truth DEM grid (exact relief and mean height), the
albedo, the cameras, the declared effects' precomputations, each view's rendering and detector
(block by block of rows, written as they are made: :mod:`.blocks`; a view of any size is held
one block at a time), then the truth products. Every random draw comes from its own stream
``default_rng([seed, stream, view])``, so the same seed gives the same pixels, cameras and shots,
and changing the number of views does not change the terrain.

The output is assembled in a temporary folder beside ``out_dir`` and renamed at the end: a failed
run leaves nothing behind. Files carry no time of the run: each image and shadow mask is stamped
(TIFF ``DateTime``) with its view's acquisition time, and the truth rasters' ``CREATED`` tag is
the acquisition epoch (:data:`.sensors.ACQUISITION_EPOCH`), so the same spec and seed give
byte-identical files; ``effect_seconds`` (wall time per simulated effect) is the one part of
``scene.json`` that differs between identical runs.

The shadow-fraction truth layer applies the per-view masks' rule (:func:`.shadows.in_shadow`:
less than half the solar disc visible, or the Sun below the tangent plane) at the surface point
of every truth DEM cell under every view's Sun (:func:`.shadows.shadow_fraction`); its time is
counted in ``effect_seconds["cast_shadows"]``.
"""

from __future__ import annotations

import logging
import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from ..errors import SceneSpecError
from . import sensors as _sensors
from . import shadows as _shadows
from .presets import PRESETS, preset
from .spec import EFFECTS, SceneSpec, spec_to_dict, with_overrides
from .specfile import load_spec, spec_from_dict

__all__ = ["simulate", "resolve_spec", "build_scene", "make_cameras", "BuiltScene", "dem_heights", "normalise_terrain"]

log = logging.getLogger("lunar_satnerf.scene")

# random streams
_TERRAIN, _CRATERS, _ALBEDO, _VIEWS, _JITTER, _BIAS, _NOISE, _LOLA = range(1, 9)


def _rng(seed: int, *key: int) -> np.random.Generator:
    return np.random.default_rng([seed, *key])


def resolve_spec(spec_or_preset) -> SceneSpec:
    """A :class:`SceneSpec` from a spec, a preset name, a dict or a ``.toml`` / ``.json`` path."""
    if isinstance(spec_or_preset, SceneSpec):
        return spec_or_preset
    if isinstance(spec_or_preset, dict):
        return spec_from_dict(spec_or_preset)
    if isinstance(spec_or_preset, str) and spec_or_preset in PRESETS:
        return preset(spec_or_preset)
    if isinstance(spec_or_preset, (str, Path)) and Path(spec_or_preset).suffix.lower() in (".toml", ".json"):
        return load_spec(spec_or_preset)
    raise SceneSpecError(f"cannot make a scene spec from {spec_or_preset!r}; give a preset "
                         f"({', '.join(PRESETS)}), a SceneSpec, a dict or a .toml / .json file")


# ---- terrain on the truth grid ----------------------------------------------------------------

def dem_heights(hf, frame, grid, iterations: int = 3) -> np.ndarray:
    """Terrain heights at the cell centres of a :class:`dem.MapGrid`.

    A cell at ``(lon, lat)`` holds ``h(e, n)`` of the surface point there; ``(e, n)`` of that
    point depends (weakly, through the sphere's curvature) on ``h``, so ``h`` and ``(e, n)`` are
    iterated from ``h = 0`` (two iterations converge to ~1e-9 m; three are done).
    """
    lon, lat = grid.lonlat()
    h = np.zeros(lon.shape)
    for _ in range(iterations):
        enu = frame.lonlat_to_local(lon, lat, h)
        h = hf.height(enu[..., 0], enu[..., 1])
    return h


def normalise_terrain(hf, frame, grid, relief_m, mean_height_m: float, iterations: int = 6):
    """Scale and shift ``hf`` so its truth-DEM heights have relief ``relief_m`` (max - min;
    ``None`` keeps it) and mean ``mean_height_m``. Iterated because moving heights moves the
    surface points of the cells; converges to ~1e-12 m."""
    for _ in range(iterations):
        h = dem_heights(hf, frame, grid)
        scale = 1.0 if relief_m is None else relief_m / float(h.max() - h.min())
        offset = mean_height_m - scale * float(h.mean())
        if abs(scale - 1.0) < 1e-13 and abs(offset) < 1e-10:
            break
        hf = hf.scaled(scale, offset)
    return hf


def _normalise_and_relax(hf, frame, grid, spec: SceneSpec, rounds: int = 6):
    """Normalise the relief, and where that steepened slopes past the angle of repose, relax
    them again and renormalise (each round steepens less); the last step is a normalisation,
    so the relief and mean are exact."""
    from .terrain import TerrainHeights, relax_slopes

    t = spec.terrain
    limit = math.tan(math.radians(t.max_slope_deg)) * hf.spacing * 1.02
    for _ in range(rounds):
        hf = normalise_terrain(hf, frame, grid, t.relief_m, t.mean_height_m)
        h = hf.heights
        if max(float(np.abs(np.diff(h, axis=0)).max()), float(np.abs(np.diff(h, axis=1)).max())) <= limit:
            break
        hf = TerrainHeights(relax_slopes(h, hf.spacing, t.max_slope_deg), hf.east0, hf.north0, hf.spacing, hf.body)
    else:
        hf = normalise_terrain(hf, frame, grid, t.relief_m, t.mean_height_m)
    return hf


def _relief_estimate(spec: SceneSpec) -> float:
    t = spec.terrain
    if t.relief_m is not None:
        return t.relief_m
    sizes = [f.diameter_m * f.depth_ratio for f in t.features]
    if t.craters.count:
        sizes.append(t.craters.d_max_m * t.craters.depth_ratio)
    return max(sizes + [0.0]) * 1.3 + 6.0 * t.roughness.rms_m


def _auto_margin(spec: SceneSpec, frame, views, bounds) -> float:
    """Terrain margin (m) so every view's footprint lies on simulated terrain."""
    t = spec.terrain
    if t.margin_m is not None:
        return t.margin_m
    relief = _relief_estimate(spec)
    heights = (t.mean_height_m - relief, t.mean_height_m + relief)
    e0, e1, n0, n1 = bounds
    need = 0.1 * max(spec.extent_m)
    for v in views:
        cam = _sensors.build_camera(spec, frame, v, t.mean_height_m)
        _sensors.check_sees_scene(cam, frame, bounds, t.mean_height_m, v)
        fp = _sensors.footprint_local(cam, frame, heights)
        if fp.size:
            beyond = max(float(np.max(e0 - fp[:, 0])), float(np.max(fp[:, 0] - e1)),
                         float(np.max(n0 - fp[:, 1])), float(np.max(fp[:, 1] - n1)))
            need = max(need, beyond)
    cap = 3.0 * max(spec.extent_m)
    if need > cap:
        log.warning("views see up to %.0f m beyond the scene; terrain simulated only %.0f m beyond "
                    "(pixels past it render black)", need, cap)
    return min(need, cap) + 8.0 * spec.resolution


#: most terrain nodes a scene may have: the height field, its spline coefficients, the shadow
#: lookups (four times the nodes) and the normalisation's copies take ~100 bytes per node
MAX_TERRAIN_NODES = 40_000_000


def _check_terrain_size(spec: SceneSpec, margin: float) -> None:
    """Refuse a terrain too large to hold (e.g. views of many pixels over a small scene, whose
    default node spacing follows the pixels), before anything is allocated."""
    from .terrain import terrain_grid

    _, _, rows, cols = terrain_grid(spec.extent_m, margin, spec.resolution)
    if rows * cols > MAX_TERRAIN_NODES:
        need = MAX_TERRAIN_NODES ** 0.5
        coarser = spec.resolution * math.sqrt(rows * cols) / need
        raise SceneSpecError(
            f"terrain.resolution_m: the terrain would have {rows} x {cols} nodes every {spec.resolution:.3g} m "
            f"(~{rows * cols * 100 / 2 ** 30:.0f} GB; at most {MAX_TERRAIN_NODES:,}); set terrain.resolution_m to "
            f"{coarser:.2g} m or more, or make the scene's extent_m match the views (their GSD is "
            f"{spec.nominal_gsd_m:.3g} m)")


@dataclass
class BuiltScene:
    """The simulated world before any view is rendered (see :func:`build_scene`)."""

    spec: SceneSpec
    frame: object
    bounds: tuple
    margin: float
    hf: object
    craters: list
    albedo: object
    grid: object
    posting: float
    alt_range: list
    views: list
    scene: object


def build_scene(spec: SceneSpec) -> BuiltScene:
    """Terrain (normalised on the truth grid), albedo and view geometry of a spec.

    The declared effects' precomputations are not made here (see
    :func:`.render.build_effects`); cameras are made by :func:`simulate`.
    """
    from cameras import LocalFrame, MOON
    from dem import MapGrid

    from .albedo import build_albedo
    from .render import SceneModel
    from .terrain import build_terrain

    seed = spec.seed
    frame = LocalFrame(spec.site.lon, spec.site.lat, 0.0, MOON)
    ew, nw = spec.extent_m
    bounds = (-0.5 * ew, 0.5 * ew, -0.5 * nw, 0.5 * nw)
    views = _sensors.view_geometry(spec, _rng(seed, _VIEWS))
    margin = _auto_margin(spec, frame, views, bounds)
    _check_terrain_size(spec, margin)
    hf, craters = build_terrain(spec.terrain, spec.extent_m, margin, _rng(seed, _CRATERS), _rng(seed, _TERRAIN), MOON,
                                spec.resolution)
    posting = spec.output.dem_posting_m or spec.resolution
    grid = MapGrid.for_site(frame.lon, frame.lat, bounds, posting, body=MOON)
    hf = _normalise_and_relax(hf, frame, grid, spec)
    mean_albedo = spec.albedo.mean if spec.albedo.mean is not None else (1.0 if spec.reflectance.model == "hapke" else 0.12)
    albedo = build_albedo(spec.albedo, mean_albedo, hf.shape, hf.east0, hf.north0, hf.spacing, craters,
                          max(spec.extent_m), _rng(seed, _ALBEDO))
    relief = hf.h_max - hf.h_min
    pad = max(0.05 * relief, 2.0 * spec.resolution)
    alt_range = [hf.h_min - pad, hf.h_max + pad]
    scene = SceneModel(hf, albedo, frame, spec.reflectance.model, spec.reflectance.params(),
                       spec.shadows.solar_disc_deg)
    return BuiltScene(spec, frame, bounds, margin, hf, craters, albedo, grid, posting, alt_range, views, scene)


# ---- main ---------------------------------------------------------------------------------------

def simulate(spec_or_preset, out_dir, *, overwrite: bool = False, **overrides) -> Path:
    """Simulate a scene and write its dataset directory; returns the directory.

    Parameters
    ----------
    spec_or_preset:
        A :class:`~.spec.SceneSpec`, a preset name (``"small"``, ``"large"``, ``"polar"``), a
        spec dict or a ``.toml`` / ``.json`` spec file.
    out_dir:
        The dataset directory to create. An existing non-empty one is refused unless
        ``overwrite`` and it holds an earlier ``simulate`` output (:mod:`lunar_satnerf.outputs`).
    overrides:
        ``views``, ``size``, ``seed``, ``effects`` and any ``a__b`` field path (see
        :func:`~.spec.with_overrides`), e.g. ``simulate("large", out, views=3, size=48)``.

    Raises
    ------
    SceneSpecError
        An invalid spec or override (the message names the key), or a view that does not see
        the scene.
    OutputError
        ``out_dir`` may not be written (exists without ``overwrite``, not ours, read-only).
    """
    from ..outputs import new_output

    spec = resolve_spec(spec_or_preset)
    if overrides:
        spec = with_overrides(spec, **overrides)
    # written into a staging sibling and swapped in whole (lunar_satnerf.outputs)
    with new_output(out_dir, subcommand="simulate", overwrite=overwrite, what="output directory",
                    empty_ok=True) as o:
        _simulate_into(spec, o.stage)
    return o.path


def _simulate_into(spec: SceneSpec, root: Path) -> None:
    """Write the dataset of ``spec`` into the (empty) folder ``root``: cameras, renders, truth,
    altimetry, quicklook, and the manifest last."""
    from ..dataset import write_manifest
    from .render import build_effects

    for sub in ("images", "cameras", "altimetry", "truth"):
        (root / sub).mkdir()
    built = build_scene(spec)
    build_effects(built.scene, spec, built.bounds)
    make_cameras(built)
    entries, previews = [], []
    for v in built.views:
        entry, preview = _render_view(built, v, root)
        entries.append(entry)
        previews.append(preview)
    truth, dem, relief = _write_truth(built, root, [e["shadow_mask"] for e in entries])
    altimetry = _write_altimetry(built, root)
    if spec.output.quicklook:
        from dem import hillshade

        from .quicklook import write_quicklook

        write_quicklook(root / "quicklook.png", previews, np.nan_to_num(hillshade(dem), nan=0.0))
    write_manifest(root, _manifest(built, entries, truth, altimetry, relief))


def make_cameras(built: BuiltScene) -> None:
    """Each view's Sun, its rendering camera (``v.camera``) and delivered camera (``v.delivered``)."""
    spec, frame, hf, scene = built.spec, built.frame, built.hf, built.scene
    seed = spec.seed
    for v in built.views:
        v.sun_body = frame.direction(v.sun_azimuth_deg, v.sun_elevation_deg)
        target_h = float(hf.height(v.target_east_m, v.target_north_m))
        nominal = _sensors.build_camera(spec, frame, v, target_h)
        _sensors.check_sees_scene(nominal, frame, built.bounds, spec.terrain.mean_height_m, v)
        camera = nominal
        if spec.has("attitude_jitter"):
            def jittered():
                v.jitter = _sensors.jitter_terms(spec, v, _rng(seed, _JITTER, v.index))
                return _sensors.build_camera(spec, frame, v, target_h, jitter=v.jitter)

            camera = scene.timed("attitude_jitter", jittered)
        delivered = nominal
        if spec.has("pointing_bias"):
            delivered = scene.timed("pointing_bias", _sensors.bias_camera, spec, nominal, v,
                                       _rng(seed, _BIAS, v.index))
        if spec.views.sensor == "rpc":
            delivered = _sensors.fit_rpc_camera(spec, delivered, frame, built.bounds, tuple(built.alt_range), v)
        v.camera, v.delivered = camera, delivered


def _render_view(built: BuiltScene, v, root: Path) -> tuple[dict, np.ndarray]:
    """Render view ``v`` block by block (:mod:`.blocks`), write its image, cameras and shadow
    mask; its manifest entry and an I/F preview for the quicklook."""
    from cameras import save_camera

    from .blocks import write_view

    spec = built.spec
    entry = {"name": v.name, "image": f"images/{v.name}.tif", "sun_direction": v.sun_body,
             "sun_elevation_deg": v.sun_elevation_deg, "sun_azimuth_deg": v.sun_azimuth_deg,
             "time": v.time_iso, "split": v.split, "sensor": spec.views.sensor}
    mask = f"truth/shadow_{v.name}.tif"

    def noise_rng(block):
        key = (_NOISE, v.index) if block is None else (_NOISE, v.index, block)
        return _rng(spec.seed, *key)

    out = write_view(spec, built.scene, v, root / entry["image"], root / mask, noise_rng)
    entry["units"] = out.units
    if out.units == "DN":
        entry.update(radiometric_scale=out.radiometric_scale, radiometric_offset=out.radiometric_offset,
                     exposure_s=out.exposure_s)
    entry["camera"] = f"cameras/{v.name}_rpc.txt" if spec.views.sensor == "rpc" else f"cameras/{v.name}.json"
    save_camera(v.delivered, root / entry["camera"])
    if v.delivered is not v.camera:
        entry["true_camera"] = f"cameras/{v.name}_true.json"
        save_camera(v.camera, root / entry["true_camera"])
    entry["shadow_mask"] = mask
    log.info("rendered %s (%s, %d x %d px in %d blocks, emission %.1f deg, sun %.1f deg)", v.name, spec.views.sensor,
             v.camera.width, v.camera.height, out.blocks, v.emission_deg, v.sun_elevation_deg)
    return entry, out.preview


def _truth_tags(spec: SceneSpec) -> dict:
    from .. import __version__

    # a fixed creation time (not the run's): the same spec and seed give byte-identical files
    created = _sensors.ACQUISITION_EPOCH.strftime("%Y-%m-%dT%H:%M:%SZ")
    return {"SCENE": spec.name, "SEED": str(spec.seed), "GENERATOR": f"lunar-satnerf {__version__} simulate",
            "CREATED": created}


def _write_truth(built: BuiltScene, root: Path, masks: list) -> tuple[dict, object, float]:
    """``truth/``: the DEM, the albedo, the shadow fraction (cast_shadows) and the point cloud;
    the manifest's ``truth`` entry, the truth DEM and its relief (m)."""
    from dem import DEM, write_dem, write_raster
    from dem.pointcloud import write_ply

    spec, frame, hf, grid = built.spec, built.frame, built.hf, built.grid
    tags = _truth_tags(spec)
    h_dem = dem_heights(hf, frame, grid)
    dem = DEM(h_dem, grid, tags={k: v for k, v in tags.items() if k != "CREATED"})
    write_dem(dem, root / "truth" / "dem.tif", tags={"CREATED": tags["CREATED"]})
    lon, lat = grid.lonlat()
    enu = frame.lonlat_to_local(lon, lat, h_dem)
    write_raster(root / "truth" / "albedo.tif", built.albedo(enu[..., 0], enu[..., 1]).astype(np.float32), grid,
                 kind="albedo", units="1", tags=tags)
    truth = {"dem": "truth/dem.tif", "albedo": "truth/albedo.tif", "points": "truth/points.ply",
             "shadow_masks": masks}
    if spec.has("cast_shadows"):
        built.scene.timed("cast_shadows", _write_shadow_fraction, built, root, enu, tags)
        truth["shadow_fraction"] = "truth/shadow_fraction.tif"
    truth["spec"] = spec_to_dict(spec)
    ew, nw = spec.extent_m
    bounds = built.bounds
    spacing = spec.output.points_spacing_m or 2.0 * built.posting
    ne, nn = max(2, int(round(ew / spacing)) + 1), max(2, int(round(nw / spacing)) + 1)
    pe, pn = np.meshgrid(np.linspace(bounds[0], bounds[1], ne), np.linspace(bounds[2], bounds[3], nn))
    pts = hf.surface_points(pe.ravel(), pn.ravel())
    write_ply(root / "truth" / "points.ply", frame.to_body(pts), frame.dirs_to_body(hf.normals(pts)),
              comment=f"lunar-satnerf truth surface of scene {spec.name}, seed {spec.seed}, body-fixed metres")
    return truth, dem, float(h_dem.max() - h_dem.min())


def _write_shadow_fraction(built: BuiltScene, root: Path, enu: np.ndarray, tags: dict) -> None:
    from dem import write_raster

    frame, scene = built.frame, built.scene
    suns = np.stack([frame.dirs_to_local(np.asarray(v.sun_body, dtype=np.float64)) for v in built.views])
    frac = _shadows.shadow_fraction(scene.caster, enu, built.hf.normals(enu), suns, scene.solar_disc_deg)
    write_raster(root / "truth" / "shadow_fraction.tif", frac.astype(np.float32), built.grid,
                 kind="shadow_fraction", units="1",
                 tags={**tags, "VIEWS": [v.name for v in built.views],
                       "DEFINITION": "fraction of the views whose Sun is hidden at the cell's surface point "
                                     "(less than half the solar disc visible, or below the tangent plane)"})


def _write_altimetry(built: BuiltScene, root: Path) -> list:
    from dem.altimetry import write_lola_csv

    from .lola import simulate_altimetry

    spec = built.spec
    if not spec.altimetry.enabled:
        return []
    shots = simulate_altimetry(spec.altimetry, built.hf, built.frame, built.bounds, _rng(spec.seed, _LOLA))
    if not len(shots):
        return []
    write_lola_csv(root / "altimetry" / "lola.csv", shots)
    return ["altimetry/lola.csv"]


def _altimetry_precision(spec, altimetry: list) -> dict:
    """The simulated shots' precision for the manifest (``altimetry_precision``): their range
    noise and the RMS of the horizontal error of their recorded positions (each spot measures the
    exact point beneath it, so the track's geolocation error is the whole of it); ``{}`` when
    no altimetry was written."""
    if not altimetry:
        return {}
    return {"altimetry_precision": {"range_sigma_m": float(spec.noise_m), "horizontal_sigma_m": float(spec.geolocation_m)}}


def _manifest(built: BuiltScene, entries: list, truth: dict, altimetry: list, relief: float) -> dict:
    from .. import __version__

    spec, bounds, views, scene = built.spec, built.bounds, built.views, built.scene
    effects = [e for e in EFFECTS if spec.has(e)]
    return {
        "body": "moon",
        "site": {"lon": spec.site.lon if -180.0 <= spec.site.lon < 180.0 else built.frame.lon, "lat": spec.site.lat},
        "bounds": {"east": [bounds[0], bounds[1]], "north": [bounds[2], bounds[3]]},
        "altitude_range": built.alt_range,
        "gsd_m": float(np.mean([v.gsd_m for v in views])),
        "effects": effects,
        "effect_seconds": {e: round(scene.timings.get(e, 0.0), 6) for e in effects},
        "reflectance": spec.reflectance.model,
        "images": entries,
        "altimetry": altimetry,
        **_altimetry_precision(spec.altimetry, altimetry),
        "truth": truth,
        "generator": {"software": "lunar-satnerf", "version": __version__, "command": "simulate",
                      "scene": spec.name, "seed": spec.seed, "terrain_margin_m": built.margin,
                      "relief_m": relief, "rig": spec.views.rig,
                      "rpc_fit": {v.name: v.rpc_report for v in views if v.rpc_report is not None} or None},
    }
