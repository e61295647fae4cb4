"""``lunar-dem build`` as a library function: dataset in, DEM products and a report out.

Stages, each timed in the report's ``timings``:

``load``
    read and validate ``scene.json`` and every option (seed, posting, CRS, the product grid's
    size), check every image's format and size against its camera, that every camera sees the
    scene, that altimetry (if any) falls inside the scene and that the truth DEM (if any) is a
    raster, and survey the images' signal (warnings for images without signal, far darker or
    brighter than the rest, or under a sun below the horizon); all before any training;
``bundle_adjust`` (optional)
    tie points and bundle adjustment (:mod:`lunar_satnerf.adjust`); the field then trains on an
    adjusted copy of the manifest that points at the corrected cameras;
``train``
    :func:`lunar_satnerf.train_field`, checkpointing to ``OUT/checkpoints/field.pt`` at least
    every ``checkpoint_seconds``; Ctrl-C or SIGTERM stops training cleanly, keeps the checkpoint
    and writes no products (:class:`BuildInterrupted`); ``resume=True`` continues from that
    checkpoint up to the same budget, after checking it belongs to this dataset, model and quality;
``extract``
    heights, albedo, shadow-free ortho and uncertainty on the map grid
    (:meth:`TrainedField.ortho_products`), and a hillshade; a DEM with fewer than 4 x 4 valid
    cells is refused;
``compare``
    where the dataset has them: the DEM against the truth DEM (with the best-fit plane beside it,
    :class:`~lunar_satnerf.scoring.TruthScorer`) and against the altimetry shots
    (:func:`dem.compare_altimetry`, with a robust vertical alignment), and novel-view PSNR/SSIM on
    the held-out views.

The output folder follows :mod:`lunar_satnerf.outputs`: a new build writes into ``OUT`` (marked
as ours, locked against a second build); ``overwrite`` over an earlier build writes into a
sibling staging folder and swaps it in only when complete, so a failed or interrupted run leaves
the earlier build as it was. Products are first written into a hidden staging folder and moved
into place only when every product exists, ``report.json`` last; a failed or interrupted run
leaves no product half-written (the checkpoint survives, so ``--resume`` can continue).
``report.json`` says which terms constrained the DEM (``constraints``: the images, LOLA, tie
points) and lists every warning.
"""

from __future__ import annotations

import json
import logging
import math
import os
import shutil
import signal
import sys
import time
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path

import numpy as np

from cameras.files import json_ready

from .dataset import Dataset, load_dataset
from .errors import BuildInterrupted, ConfigError, DatasetError, Interrupted, OutputError, SatNerfError
from .models.registry import DEFAULT_MODEL
from .train import CHECKPOINT_SECONDS

__all__ = ["BuildOptions", "build", "check_dataset", "survey_images", "relocate_build", "DEFAULT_MODEL",
           "PRODUCTS", "MAX_GRID_CELLS", "MIN_GRID_SIDE"]

log = logging.getLogger("lunar_satnerf.pipeline")


#: product name -> (file name, units)
PRODUCTS = {
    "dem": ("dem.tif", "m"),
    "albedo": ("albedo.tif", "I/F"),
    "shadowfree": ("shadowfree.tif", "I/F"),
    "uncertainty": ("uncertainty.tif", "m"),
    "hillshade": ("hillshade.tif", "1"),
    "error": ("error.tif", "m"),
    "mesh": ("mesh.ply", "m"),
}

#: most cells a product grid may have (about 14 000 x 14 000); more is refused before training
MAX_GRID_CELLS = 2e8
#: fewest cells along each side of the product grid, and fewest valid cells are this squared
MIN_GRID_SIDE = 4
#: an image whose mean I/F per unit of sun-elevation sine is this many times above or below the
#: dataset's median is flagged as far brighter or darker than the rest
BRIGHTNESS_FACTOR = 10.0
#: largest seed (numpy and torch both take it)
MAX_SEED = 2 ** 63 - 1


@dataclass(frozen=True)
class BuildOptions:
    """What ``build`` does; each field is a ``lunar-dem build`` option."""

    #: field model: ``surface`` (the learned height field) or a density model (``nerf``, ``rff``,
    #: ``gaussnerf``, ``snerf``, ``satnerf``); None: :data:`DEFAULT_MODEL`, or on ``resume`` the
    #: checkpoint's model (another one is refused)
    model: str | None = None
    #: ``draft``, ``standard`` or ``fine``: trades time for accuracy (docs/benchmarks/accuracy-vs-time.md);
    #: None: ``standard``, or on ``resume`` the checkpoint's (another one is refused)
    quality: str | None = None
    #: wall-clock budget of the training stage, seconds (None: the quality preset's iterations)
    max_seconds: float | None = None
    #: training iterations (None: the quality preset's)
    iters: int | None = None
    #: refine the cameras from tie points before training
    bundle_adjust: bool = False
    #: continue from ``OUT/checkpoints/field.pt``
    resume: bool = False
    #: replace an earlier build in ``OUT`` (only a folder lunar-dem wrote; once the new one is complete)
    overwrite: bool = False
    #: seeds the field's initialisation and ray sampling (0 ... 2^63 - 1)
    seed: int = 0
    #: absolute anchors (``lola``, ``tiepoints``) of the model: the surface model's height anchors,
    #: the density and distance models' depth supervision (None: the model's default, both)
    anchors: tuple | None = None
    #: DEM posting in metres (None: 3 x the images' GSD)
    posting_m: float | None = None
    #: target CRS of the products (e.g. ``IAU_2015:30135``; None: chosen for the site)
    t_srs: str | None = None
    #: show progress bars (None: only when stderr is a terminal)
    progress: bool | None = None
    #: accept manifest paths that leave the dataset folder (``../``, absolute, symlinks out)
    allow_outside_paths: bool = False
    #: longest wall time between two training checkpoints, seconds
    checkpoint_seconds: float = CHECKPOINT_SECONDS
    #: memory budget of the training rays, GiB (``--memory-gb``; None: a quarter of the machine's, at most 1 GiB):
    #: beyond it rays are cast per batch from pixel indices (:mod:`lunar_satnerf.pixelsource`)
    memory_gb: float | None = None
    #: extra field configuration, e.g. ``{"batch_rays": 2048}`` (``lunar_satnerf.config``)
    overrides: dict = field(default_factory=dict)


# ---------------------------------------------------------------------------------------------
# input checks


def _scene_points(ds: Dataset, n: int = 5, bounds=None) -> np.ndarray:
    """Body-fixed points on an ``n x n`` grid over the scene (or the box ``bounds``) at mid-altitude."""
    from cameras import lonlat_to_xyz

    e0, e1, n0, n1 = ds.local_bounds() if bounds is None else bounds
    ee, nn = np.meshgrid(np.linspace(e0, e1, n), np.linspace(n0, n1, n))
    h = 0.5 * (ds.altitude_range[0] + ds.altitude_range[1])
    frame = ds.frame
    lon, lat, _ = frame.local_to_lonlat(np.stack([ee.ravel(), nn.ravel(), np.zeros(ee.size)], axis=-1))
    return lonlat_to_xyz(lon, lat, h, ds.body)


def _check_camera(rec, cam) -> None:
    K = getattr(cam, "K", None)
    focal = getattr(cam, "focal_length_mm", None)
    bad = None
    if K is not None and not (np.asarray(K)[0, 0] > 0 and np.asarray(K)[1, 1] > 0):
        bad = f"focal lengths fx={np.asarray(K)[0, 0]:g}, fy={np.asarray(K)[1, 1]:g} px"
    elif focal is not None and not float(focal) > 0:
        bad = f"focal length {float(focal):g} mm"
    if bad:
        raise DatasetError(f"image {rec.name!r}: its camera {rec.camera.name} has a negative or zero {bad}; "
                           "focal lengths must be positive: fix the camera file")


def check_dataset(ds: Dataset) -> list:
    """Check a dataset before spending time on it; return its cameras.

    Raises :class:`DatasetError` naming the image for an image that is not single-band, whose
    size disagrees with its camera, whose camera has a non-positive focal length or sees none of
    the scene, and for altimetry entirely outside the scene.
    """
    from .imageio import image_info

    pts = _scene_points(ds)
    cams = []
    for rec in ds.images:
        cam = ds.load_camera(len(cams))
        info = image_info(rec.image)
        if info["channels"] != 1:
            raise DatasetError(
                f"image {rec.name!r}: {rec.image.name} has {info['channels']} bands; images must be single-band "
                "uint16 DN or float32 I/F (docs/formats.md): keep one band, e.g. gdal_translate -b 1")
        w, h = info["width"], info["height"]
        if (w, h) != (cam.width, cam.height):
            raise DatasetError(
                f"image {rec.name!r}: {rec.image.name} is {w} x {h} px but its camera {rec.camera.name} is "
                f"{cam.width} x {cam.height}; fix the camera file or the image")
        _check_camera(rec, cam)
        if not np.any(cam.sees(pts)):
            raise DatasetError(
                f"image {rec.name!r}: its camera {rec.camera.name} sees none of the scene (bounds "
                f"{ds.local_bounds()} m around lon {ds.site[0]}, lat {ds.site[1]}); check the camera file "
                "or the manifest's site and bounds")
        cams.append(cam)
    for path in ds.altimetry:
        from dem import read_altimetry

        shots = read_altimetry(path)
        enu = ds.frame.lonlat_to_local(shots.lon, shots.lat, np.zeros_like(shots.lon))
        e0, e1, n0, n1 = ds.local_bounds()
        inside = (enu[..., 0] >= e0) & (enu[..., 0] <= e1) & (enu[..., 1] >= n0) & (enu[..., 1] <= n1)
        if not inside.any():
            raise DatasetError(
                f"altimetry {path.name}: none of its {len(shots.lon)} shots falls inside the scene "
                f"(bounds {ds.local_bounds()} m around lon {ds.site[0]}, lat {ds.site[1]}); "
                "remove it from scene.json or give shots over the scene")
    return cams


def _sun_elevation_deg(ds: Dataset, sun) -> float:
    from cameras import lonlat_to_xyz

    up = lonlat_to_xyz(ds.site[0], ds.site[1], 0.0, ds.body)
    up = up / np.linalg.norm(up)
    return float(np.degrees(np.arcsin(np.clip(np.dot(up, np.asarray(sun, dtype=np.float64)), -1.0, 1.0))))


def _image_stats(ds: Dataset, i: int, warnings: list) -> dict:
    from .imageio import image_info

    rec = ds.images[i]
    info = image_info(rec.image)
    if info["dtype"] not in ("uint16", "float32"):
        warnings.append(f"image {rec.name!r}: {rec.image.name} is {info['dtype']}, not uint16 DN or float32 I/F "
                        f"(docs/formats.md); its values are used as {rec.units}")
    vals = ds.load_image(i)
    finite = np.isfinite(vals)
    if not finite.any():
        raise DatasetError(f"image {rec.name!r}: every pixel of {rec.image.name} is NaN; fix the file or remove "
                           "it from scene.json")
    v = vals[finite]
    lo, hi, mean = float(v.min()), float(v.max()), float(v.mean())
    elev = _sun_elevation_deg(ds, rec.sun_direction)
    stat = {"name": rec.name, "split": rec.split, "dtype": info["dtype"], "mean_if": mean, "min_if": lo,
            "max_if": hi, "nan_fraction": float(1.0 - finite.mean()), "sun_elevation_deg": elev, "signal": hi > lo}
    if hi == lo:
        what = "every pixel is 0" if hi == 0 else f"every pixel is {hi:g} (saturated or blank)"
        warnings.append(f"image {rec.name!r} carries no signal: {what}; it cannot constrain the DEM")
    if elev <= 0:
        warnings.append(f"image {rec.name!r}: the sun is below the local horizon (elevation {elev:.2f} deg); "
                        "check its sun_direction")
    return stat


def survey_images(ds: Dataset) -> tuple[list[dict], list[str]]:
    """Per image: dtype, I/F statistics, sun elevation and whether it carries signal; and the
    warnings (format, no signal, far darker or brighter than the rest, sun below the horizon).

    Raises :class:`DatasetError` for an image without a single finite pixel.
    """
    warnings: list[str] = []
    stats = [_image_stats(ds, i, warnings) for i in range(len(ds.images))]
    lit = [s for s in stats if s["signal"] and s["sun_elevation_deg"] > 0]
    if len(lit) >= 3:
        level = {s["name"]: s["mean_if"] / max(math.sin(math.radians(s["sun_elevation_deg"])), 0.01) for s in lit}
        typical = float(np.median(list(level.values())))
        for s in lit:
            ratio = level[s["name"]] / typical if typical > 0 else 1.0
            if ratio > BRIGHTNESS_FACTOR or ratio < 1.0 / BRIGHTNESS_FACTOR:
                word = "brighter" if ratio > 1 else "darker"
                k = ratio if ratio > 1 else 1.0 / ratio
                warnings.append(f"image {s['name']!r} is {k:.0f} times {word} than the others for its sun; check "
                                "its radiometric_scale, radiometric_offset and exposure")
                s["outlier_brightness"] = ratio
    return stats, warnings


def _check_options(opts: BuildOptions) -> None:
    """Refuse bad option values (before anything is loaded or written)."""
    seed = opts.seed
    if isinstance(seed, bool) or not isinstance(seed, (int, np.integer)) or not 0 <= int(seed) <= MAX_SEED:
        raise ConfigError(f"--seed must be an integer from 0 to 2^63 - 1, got {seed!r}")
    if opts.posting_m is not None:
        p = opts.posting_m
        if isinstance(p, bool) or not isinstance(p, (int, float)) or not (math.isfinite(p) and p > 0):
            raise ConfigError(f"--tr must be a positive posting in metres, got {p!r}")
    if opts.max_seconds is not None and not (isinstance(opts.max_seconds, (int, float))
                                             and math.isfinite(opts.max_seconds) and opts.max_seconds > 0):
        raise ConfigError(f"--max-seconds must be a positive number of seconds, got {opts.max_seconds!r}")
    if opts.iters is not None and (isinstance(opts.iters, bool) or int(opts.iters) != opts.iters or opts.iters < 1):
        raise ConfigError(f"--iters must be a positive integer, got {opts.iters!r}")
    if opts.memory_gb is not None and (isinstance(opts.memory_gb, bool) or not isinstance(opts.memory_gb, (int, float))
                                       or not (math.isfinite(opts.memory_gb) and opts.memory_gb > 0)):
        raise ConfigError(f"--memory-gb must be a positive number of GiB, got {opts.memory_gb!r}")
    if not (isinstance(opts.checkpoint_seconds, (int, float)) and opts.checkpoint_seconds > 0):
        raise ConfigError(f"--checkpoint-interval must be a positive number of seconds, got {opts.checkpoint_seconds!r}")


def _plan_grid(ds: Dataset, opts: BuildOptions):
    """Check the product grid's size (and CRS) before training; the explicit grid, or None for the
    field's default grid."""
    from dem import MapGrid
    from dem.grid import crs_body, resolve_crs

    posting = opts.posting_m if opts.posting_m is not None else MapGrid.posting_from_gsd(ds.gsd_m)
    e0, e1, n0, n1 = ds.local_bounds()
    cols, rows = (e1 - e0) / posting, (n1 - n0) / posting
    where = f"{rows:.3g} x {cols:.3g} cells of {posting:g} m over {e1 - e0:g} x {n1 - n0:g} m"
    if rows * cols > MAX_GRID_CELLS:
        raise DatasetError(f"the product grid would have {where}, more than the {MAX_GRID_CELLS:.0e} cells allowed; "
                           "give a coarser --tr, or check gsd_m and bounds in scene.json")
    if min(rows, cols) < MIN_GRID_SIDE:
        raise DatasetError(f"the product grid would have {where}, fewer than {MIN_GRID_SIDE} x {MIN_GRID_SIDE}; "
                           "give a finer --tr, or check gsd_m and bounds in scene.json")
    if opts.t_srs is not None:
        crs = resolve_crs(opts.t_srs)
        body = crs_body(crs)
        if abs(body.radius - ds.body.radius) > 1.0 or abs(body.flattening - ds.body.flattening) > 1e-9:
            raise ConfigError(f"--t-srs {opts.t_srs}: a CRS of {body.name} (radius {body.radius:.0f} m), not of "
                              f"{ds.body.name}, the dataset's body; use e.g. IAU_2015:30100 for the Moon")
    if opts.posting_m is None and opts.t_srs is None:
        return None
    lon, lat, _ = ds.site
    return MapGrid.for_site(lon, lat, ds.local_bounds(), float(posting), body=ds.body, crs=opts.t_srs)


def _dataset_inputs(ds: Dataset) -> list:
    """Every path a dataset reads (an ``--out`` may be none of them, nor hold one)."""
    paths = [ds.root, *ds.altimetry]
    for r in ds.images:
        paths += [r.image, r.camera, r.true_camera, r.shadow_mask]
    for v in ds.truth.values():
        paths += v if isinstance(v, list) else [v] if isinstance(v, Path) else []
    return [p for p in paths if p is not None]


def _check_inputs(ds: Dataset, opts: BuildOptions) -> dict:
    """Everything about the inputs that can be checked before training: the cameras, the grid,
    the truth DEM, the images' signal, a checkpoint to resume."""
    check_dataset(ds)
    grid = _plan_grid(ds, opts)
    scorer = None
    if "dem" in ds.truth:
        from .scoring import TruthScorer

        scorer = TruthScorer(ds)
    stats, warnings = survey_images(ds)
    return {"grid": grid, "scorer": scorer, "images": stats, "warnings": warnings}


# ---------------------------------------------------------------------------------------------
# the output folder


def _swap_prefix(obj, old: str, new: str):
    """``obj`` (JSON-like) with every string under the folder ``old`` moved under ``new``."""
    if isinstance(obj, dict):
        return {k: _swap_prefix(v, old, new) for k, v in obj.items()}
    if isinstance(obj, list):
        return [_swap_prefix(v, old, new) for v in obj]
    if isinstance(obj, str) and (obj == old or obj.startswith(old + os.sep)):
        return new + obj[len(old):]
    return obj


#: the JSON files of a build folder that may hold absolute paths into it
_BUILD_JSON = ("report.json", "bundle_adjust/scene.json", "bundle_adjust/bundle_report.json")


def relocate_build(folder, old, new) -> None:
    """Rewrite the paths a build folder holds under ``old`` to lie under ``new``: its JSON files
    and its checkpoint's dataset folder. For a build written in a staging folder and then moved
    (``--overwrite``, ``lunar-dem demo``); the GeoTIFFs' ``INPUTS`` tags are left as written."""
    import torch

    from .train import write_checkpoint

    folder, old, new = Path(folder), str(old), str(new)
    for rel in _BUILD_JSON:
        p = folder / rel
        if p.is_file():
            p.write_text(json.dumps(_swap_prefix(json.loads(p.read_text()), old, new), indent=2) + "\n")
    ckpt = folder / "checkpoints" / "field.pt"
    if ckpt.is_file():
        d = torch.load(ckpt, map_location="cpu", weights_only=True)
        moved = _swap_prefix(d.get("dataset_dir"), old, new)
        if moved != d.get("dataset_dir"):
            d["dataset_dir"] = moved
            write_checkpoint(d, ckpt)


class _BuildDirs:
    """Where a build writes: ``OUT`` itself (a new build, ``--resume``) or a sibling staging folder
    (``--overwrite`` of an earlier build, swapped in by :meth:`publish`), and its lock."""

    def __init__(self, plan):
        self.out = plan.path
        self.state = plan.state
        self.work = None
        self.lock = None
        self.created = False

    @property
    def ckpt(self) -> Path:
        return self.work / "checkpoints" / "field.pt"

    @property
    def final_ckpt(self) -> Path:
        return self.out / "checkpoints" / "field.pt"

    def open(self) -> "_BuildDirs":
        from .outputs import OutputLock, clean_stale, make_staging, os_error, write_marker

        out = self.out
        try:
            if self.state in ("new", "empty"):
                out.mkdir(parents=True, exist_ok=self.state == "empty")
                self.created, self.work = self.state == "new", out
                self.lock = OutputLock(out).acquire()
                write_marker(out, "build", ["checkpoints"], complete=False)
            else:
                clean_stale(out)
                self.lock = OutputLock(out).acquire()
                self.work = make_staging(out, "build") if self.state == "replace" else out
            (self.work / "checkpoints").mkdir(exist_ok=True)
            probe = self.work / f".write-test-{os.getpid()}"
            probe.write_bytes(b"0")
            probe.unlink()
        except FileExistsError:
            raise OutputError(f"--out {out} appeared while this build started (another run?); choose another --out")
        except OSError as exc:
            self.close(ok=False)
            raise os_error(out, exc) from None
        return self

    def publish(self, products) -> None:
        from .outputs import publish, read_marker, write_marker

        names = set(products) | {"checkpoints"} | ({"bundle_adjust"} if (self.work / "bundle_adjust").exists() else set())
        if self.work == self.out:
            before = set((read_marker(self.out) or {}).get("products") or ())
            write_marker(self.out, "build", sorted(before | names), complete=True)
        else:
            relocate_build(self.work, self.work, self.out)
            publish(self.work, self.out, "build", sorted(names))

    def close(self, ok: bool) -> None:
        """Release the lock; after a failure remove a staging folder, and a new ``OUT`` that holds
        no checkpoint (nothing worth keeping)."""
        try:
            if not ok and self.work is not None and self.work != self.out and self.work.exists():
                shutil.rmtree(self.work, ignore_errors=True)
            if not ok and self.work == self.out and self.state in ("new", "empty") and not self.ckpt.is_file():
                if self.lock is not None:
                    self.lock.release()
                for p in list(self.out.iterdir()) if self.out.is_dir() else ():
                    shutil.rmtree(p, ignore_errors=True) if p.is_dir() else p.unlink(missing_ok=True)
                if self.created:
                    self.out.rmdir()
        except OSError:
            pass
        finally:
            if self.lock is not None:
                self.lock.release()


# ---------------------------------------------------------------------------------------------
# the stages


def _adjusted_dataset(ds: Dataset, out: Path, progress: bool) -> tuple[Path, dict]:
    """Bundle-adjust ``ds`` into ``OUT/bundle_adjust``: its report, corrected cameras and manifest.

    The input dataset folder is left as it is. A folder that already holds an adjusted manifest
    and report exists only on ``--resume`` (a fresh build starts from an empty ``OUT``): its
    cameras are the ones the checkpoint was trained on, so they are reused, not adjusted again.
    """
    from .adjust import adjust_dataset

    ba = out / "bundle_adjust"
    if (ba / "scene.json").is_file() and (ba / "bundle_report.json").is_file():
        load_dataset(ba)  # still a valid dataset (its cameras and images exist)
        return ba, json.loads((ba / "bundle_report.json").read_text())
    result = adjust_dataset(ds, ba, cameras_dir=ba / "cameras", write_manifest=True, progress=progress)
    return result.dataset_dir, result.report


def _grid(trained, planned):
    return trained.default_grid() if planned is None else planned


def _write_products(stage: Path, products, ds: Dataset, tags: dict, level_set: bool = False) -> dict:
    """The raster products (and, for a level-set model, the surface as a PLY mesh) in ``stage``."""
    from dem import DEM, dem_mesh, hillshade, write_dem, write_ply, write_raster

    written = {}
    dem_ = products.dem()
    write_dem(DEM(dem_.heights, dem_.grid, tags={}), stage / PRODUCTS["dem"][0], tags=tags)
    written["dem"] = PRODUCTS["dem"][0]
    for name in ("albedo", "shadowfree", "uncertainty"):
        arr = getattr(products, name)
        if arr is None:
            continue
        fname, units = PRODUCTS[name]
        write_raster(stage / fname, np.asarray(arr, dtype=np.float32), products.grid, kind=name, units=units,
                     tags=tags)
        written[name] = fname
    shade = hillshade(dem_)
    write_raster(stage / PRODUCTS["hillshade"][0], np.asarray(shade, dtype=np.float32), products.grid,
                 kind="hillshade", units="1", tags=tags)
    written["hillshade"] = PRODUCTS["hillshade"][0]
    if level_set:
        verts, faces = dem_mesh(dem_, ds.body)
        write_ply(stage / PRODUCTS["mesh"][0], verts, faces=faces,
                  comment=f"lunar-satnerf {tags.get('MODEL', '')} level-set surface, body-fixed metres")
        written["mesh"] = PRODUCTS["mesh"][0]
    return written


def _no_overlap(exc) -> dict:
    """A comparison that found no common valid cell: keys present, statistics null."""
    from dem import STAT_KEYS

    return {**{k: None for k in STAT_KEYS}, "n": 0, "error": str(exc)}


def _compare(stage: Path, dem_, ds: Dataset, trained, scorer) -> dict:
    from dem import DEMError, compare_altimetry, compare_dems, error_map_png, read_altimetry
    from dem.altimetry import AltimetryShots

    out = {}
    if scorer is not None:
        try:
            out["truth"] = scorer.score(dem_)
        except (DatasetError, DEMError) as exc:
            log.warning("DEM vs truth: %s", exc)
            out["truth"] = _no_overlap(exc)
        else:
            compare_dems(dem_, scorer.truth, out_diff=stage / PRODUCTS["error"][0])
            error_map_png(stage / "error_map.png", dem_, errors=scorer.errors(dem_), title="DEM minus truth (m)")
    if ds.altimetry:
        shots = AltimetryShots.concatenate([read_altimetry(p) for p in ds.altimetry])
        try:
            out["altimetry"] = compare_altimetry(dem_, shots, align="vertical")
        except DEMError as exc:
            log.warning("DEM vs altimetry: %s", exc)
            out["altimetry"] = _no_overlap(exc)
    if ds.split_indices("test"):
        ev = trained.evaluate("test")
        out["novel_view"] = {"psnr": ev["psnr"], "ssim": ev["ssim"], "views": ev["views"]}
    return out


def _quicklook(stage: Path, products) -> None:
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    from dem import hillshade

    dem_ = products.dem()
    fig = Figure(figsize=(12, 4.2))
    FigureCanvasAgg(fig)
    axes = fig.subplots(1, 3)
    h = np.asarray(dem_.heights, dtype=np.float64)
    im = axes[0].imshow(h, cmap="terrain")
    fig.colorbar(im, ax=axes[0], shrink=0.8, label="height above 1737.4 km sphere (m)")
    axes[0].set_title("DEM")
    axes[1].imshow(hillshade(dem_), cmap="gray", vmin=0, vmax=1)
    axes[1].set_title("hillshade")
    sf = products.shadowfree if products.albedo is None else products.albedo
    axes[2].imshow(np.asarray(sf, dtype=np.float64), cmap="gray")
    axes[2].set_title("albedo" if products.albedo is not None else "shadow-free")
    for a in axes:
        a.set_xticks([])
        a.set_yticks([])
    fig.tight_layout()
    fig.savefig(stage / "quicklook.png", dpi=90)


def _publish_files(stage: Path, out: Path) -> None:
    """Move every staged file into ``out`` (``report.json`` last) and remove the staging folder."""
    from .outputs import MARKER_NAME

    (stage / MARKER_NAME).unlink(missing_ok=True)
    names = sorted(p.name for p in stage.iterdir())
    names = [n for n in names if n != "report.json"] + (["report.json"] if "report.json" in names else [])
    for n in names:
        os.replace(stage / n, out / n)
    stage.rmdir()


class _TrainingLog:
    """Training progress as log lines (when there is no progress bar): the first record, then
    at most one every ``every_s`` seconds of training."""

    def __init__(self, every_s: float = 10.0):
        self.every_s = every_s
        self.last = None

    def __call__(self, rec: dict, field_) -> None:
        if self.last is None or rec["seconds"] - self.last >= self.every_s:
            self.last = rec["seconds"]
            log.info("training: step %d, %.1f s, loss %.4g, PSNR %.2f dB", rec["iter"], rec["seconds"],
                     rec["loss"], rec["psnr"])


def _constraints(trained, checks: dict) -> dict:
    """Which terms constrained the DEM: the training images with signal, LOLA, tie points."""
    train = [s for s in checks["images"] if s["split"] == "train"]
    with_signal = [s["name"] for s in train if s["signal"]]
    out = {"images": {"used": bool(with_signal), "n": len(with_signal),
                      "without_signal": [s["name"] for s in train if not s["signal"]]}}
    report = trained.model.anchor_report
    for kind in ("lola", "tiepoints"):
        entry = report.get(kind)
        if entry is None:
            out[kind] = {"used": False, "reason": "not requested"}
        else:
            out[kind] = json_ready({"used": bool(entry.get("used", entry.get("kept", 0) > 0)), **entry})
    if not with_signal:
        used = [k for k in ("lola", "tiepoints") if out[k]["used"]]
        checks["warnings"].append("the training images carry no signal: the DEM is constrained by "
                                  + (" and ".join(used) + " alone" if used else "nothing but the prior"))
    return out


def _train(work_dir: Path, dirs: _BuildDirs, opts: BuildOptions, fingerprint: str, progress: bool):
    from .train import train_field

    ckpt = dirs.ckpt
    log.info("training %s (%s) on %s; Ctrl-C stops and keeps the checkpoint %s", opts.model or "the model",
             opts.quality or "its quality", work_dir, dirs.final_ckpt)
    model = opts.model or (None if opts.resume else DEFAULT_MODEL)
    return train_field(
        work_dir, model, max_seconds=opts.max_seconds, iters=opts.iters, seed=int(opts.seed),
        quality=opts.quality, anchors=opts.anchors, progress=progress, checkpoint=ckpt,
        resume=ckpt if opts.resume else None, callback=None if progress else _TrainingLog(),
        checkpoint_seconds=opts.checkpoint_seconds, fingerprint=fingerprint, memory_gb=opts.memory_gb,
        **({} if opts.resume else dict(opts.overrides)))


def _check_resume(dirs: _BuildDirs, opts: BuildOptions, fingerprint: str) -> None:
    from .train import check_resumable, read_checkpoint

    try:
        state = read_checkpoint(dirs.ckpt)
    except SatNerfError as exc:
        raise OutputError(f"--resume: {exc}") from None
    check_resumable(state, dirs.ckpt, fingerprint=fingerprint, model=opts.model, quality=opts.quality)


def _extract_and_report(ds: Dataset, trained, dirs: _BuildDirs, opts: BuildOptions, checks: dict, ctx: dict) -> dict:
    """The products, the comparisons and ``report.json``, staged and moved into the work folder."""
    from . import __version__
    from .outputs import make_staging

    timings, progress = ctx["timings"], ctx["progress"]
    stage = make_staging(dirs.work, "build", inside=True)
    try:
        t = time.perf_counter()
        grid = _grid(trained, checks["grid"])
        products = trained.ortho_products(grid, progress=progress)
        n_valid = int(np.isfinite(np.asarray(products.dem().heights)).sum())
        if n_valid < MIN_GRID_SIDE ** 2:
            raise SatNerfError(f"the DEM has {n_valid} valid cells, fewer than {MIN_GRID_SIDE} x {MIN_GRID_SIDE}; "
                               f"no product was written (the checkpoint {dirs.final_ckpt} is kept): train longer "
                               "(--resume with more --iters) or give a coarser --tr")
        tags = {"MODEL": trained.config.model, "QUALITY": trained.config.quality,
                "INPUTS": [str(ds.root / "scene.json"), *(str(r.image) for r in ds.images), str(dirs.final_ckpt)]}
        written = _write_products(stage, products, ds, tags, level_set=trained.model.has_level_set)
        _quicklook(stage, products)
        timings["extract"] = time.perf_counter() - t

        t = time.perf_counter()
        comparisons = _compare(stage, products.dem(), ds, trained, checks["scorer"])
        if (stage / PRODUCTS["error"][0]).exists():
            written["error"] = PRODUCTS["error"][0]
        timings["compare"] = time.perf_counter() - t
        timings["total"] = time.perf_counter() - ctx["t0"]
        constraints = _constraints(trained, checks)
        for w in checks["warnings"][ctx["n_warned"]:]:
            log.warning("%s", w)
        report = {
            "software": {"name": "lunar-satnerf", "version": __version__},
            "dataset": str(ds.root),
            "inputs": {
                "images": [str(r.image) for r in ds.images],
                "cameras": [str(r.camera) for r in ds.images],
                "altimetry": [str(p) for p in ds.altimetry],
                "trained_on": str(ctx["train_dir"]),
            },
            "options": {k: v for k, v in asdict(opts).items() if k != "progress"},
            "config": trained.config.to_dict(),
            "timings": timings,
            "training": {"iters": trained.step, "seconds": trained.seconds, "history": trained.history,
                         "checkpoint": str(dirs.final_ckpt)},
            "grid": grid.to_dict(),
            "products": written,
            "constraints": constraints,
            "images": checks["images"],
            "warnings": list(checks["warnings"]),
            **comparisons,
        }
        if ctx["ba_report"] is not None:
            report["bundle_adjust"] = ctx["ba_report"]
        report = json_ready(_swap_prefix(report, str(dirs.work), str(dirs.out)))
        (stage / "report.json").write_text(json.dumps(report, indent=2) + "\n")
        products_written = sorted(p.name for p in stage.iterdir() if not p.name.startswith("."))
        _publish_files(stage, dirs.work)
    finally:
        if stage.exists():
            shutil.rmtree(stage, ignore_errors=True)
    dirs.publish(products_written)
    return report


def _kept_note(dirs: _BuildDirs) -> str:
    if dirs.work != dirs.out:
        return f"interrupted; {dirs.out} is left as it was (the new build was discarded)"
    if dirs.ckpt.is_file():
        return f"interrupted; the training checkpoint is kept at {dirs.final_ckpt}: rerun with --resume to continue"
    return "interrupted before training; nothing was kept"


def _load(dataset_dir, out_dir, opts: BuildOptions) -> tuple:
    """Load and check everything before anything is written."""
    from .outputs import check_out
    from .train import dataset_fingerprint

    _check_options(opts)
    ds = load_dataset(Path(dataset_dir).resolve(), allow_outside_paths=opts.allow_outside_paths)
    plan = check_out(out_dir, subcommand="build", overwrite=opts.overwrite, resume=opts.resume,
                     inputs=_dataset_inputs(ds))
    if opts.resume and not (plan.path / "checkpoints" / "field.pt").is_file():
        raise OutputError(f"--resume: {plan.path / 'checkpoints' / 'field.pt'} does not exist; run build without "
                          "--resume first")
    checks = _check_inputs(ds, opts)
    for w in checks["warnings"]:
        log.warning("%s", w)
    return ds, plan, checks, dataset_fingerprint(ds)


def build(dataset_dir, out_dir, options: BuildOptions | None = None, **changes) -> dict:
    """Train a field on a dataset and write its DEM products and ``report.json``.

    Parameters
    ----------
    dataset_dir:
        A dataset directory (``docs/formats.md``).
    out_dir:
        Output directory (:mod:`lunar_satnerf.outputs`): refused if it exists unless ``overwrite``
        (an earlier build, replaced once the new one is complete) or ``resume``.
    options:
        :class:`BuildOptions`; keyword ``changes`` replace its fields.

    Returns
    -------
    The report (also written to ``OUT/report.json``): ``timings`` {stage: seconds}, ``products``
    {name: file}, ``training`` (iterations, seconds, history), ``config``, ``grid``,
    ``constraints`` (images, lola, tiepoints: used or why not), ``images`` (per-image signal),
    ``warnings``, and where the references exist ``truth``, ``altimetry`` (the keys of
    ``lunar-dem compare --json``) and ``novel_view``.

    Raises
    ------
    DatasetError, OutputError, ConfigError, SatNerfError
        Bad input, with a message that says what to do (before training wherever it can be known).
    BuildInterrupted
        On Ctrl-C or SIGTERM during training (the checkpoint is kept, or with ``overwrite`` the
        earlier build is; nothing else is written).
    """
    opts = replace(options or BuildOptions(), **changes)
    progress = sys.stderr.isatty() if opts.progress is None else bool(opts.progress)
    ctx = {"t0": time.perf_counter(), "timings": {}, "progress": progress, "ba_report": None}
    try:
        ds, plan, checks, fingerprint = _load(dataset_dir, out_dir, opts)
    except Interrupted:
        raise
    except KeyboardInterrupt:
        raise Interrupted("interrupted while loading the dataset; nothing was written") from None
    ctx["timings"]["load"] = time.perf_counter() - ctx["t0"]
    ctx["n_warned"] = len(checks["warnings"])
    dirs = _BuildDirs(plan).open()
    ok = False
    try:
        if opts.resume:
            _check_resume(dirs, opts, fingerprint)
        ctx["train_dir"] = ds.root
        if opts.bundle_adjust:
            t = time.perf_counter()
            ctx["train_dir"], ctx["ba_report"] = _adjusted_dataset(ds, dirs.work, progress)
            ctx["timings"]["bundle_adjust"] = time.perf_counter() - t
        t = time.perf_counter()
        trained = _train(ctx["train_dir"], dirs, opts, fingerprint, progress)
        ctx["timings"]["train"] = time.perf_counter() - t
        if trained.interrupted and trained.stop_signal is not None:
            kept = dirs.final_ckpt if dirs.work == dirs.out else None
            raise BuildInterrupted(kept, trained.stop_signal, previous=dirs.out)
        report = _extract_and_report(ds, trained, dirs, opts, checks, ctx)
        ok = True
    except BuildInterrupted:
        raise
    except KeyboardInterrupt as exc:  # outside training (bundle adjustment, extraction): say what is kept
        raise Interrupted(_kept_note(dirs), getattr(exc, "signum", signal.SIGINT)) from None
    except OSError as exc:
        from .outputs import os_error

        raise os_error(dirs.out, exc) from None
    finally:
        dirs.close(ok)
    return report
