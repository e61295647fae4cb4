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
``refine_poses`` (optional)
    the cameras refined through the field itself (:mod:`lunar_satnerf.refine`: a first training
    with learnable camera corrections, the held-out views registered to it, the DEM's 3-D offset
    against LOLA applied), written as the dataset ``OUT/refined/`` (``scene.json`` pointing at the
    refined cameras); after ``bundle_adjust`` when both are asked (tie points first, photometric
    refinement after); the field then trains on ``OUT/refined/``;
``train``
    every ``lola_holdout``-th LOLA track is held out from anchoring first (written into the
    manifest the field trains on, ``altimetry_holdout``: :func:`_holdout_dataset`), the thread
    count set from the cores the process may use, shared with the builds beside it
    (:class:`lunar_satnerf.threads.ThreadShare`, logged and reported); then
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
    :class:`~lunar_satnerf.scoring.TruthScorer`), against the held-out altimetry shots as the
    headline and, labelled as such, the shots it anchored on (:func:`compare_altimetry_shots`:
    :func:`dem.compare_altimetry` with a robust vertical alignment, without the noise returns),
    and novel-view PSNR/SSIM on the held-out views.

The output folder follows :mod:`lunar_satnerf.outputs`: a new build writes into ``OUT`` (marked
as ours, locked against a second build); ``overwrite`` over an earlier build writes into a
sibling staging folder and swaps it in only when complete, so a failed or interrupted run leaves
the earlier build as it was. Products are first written into a hidden staging folder and moved
into place only when every product exists, ``report.json`` last; a failed or interrupted run
leaves no product half-written (the checkpoint survives, so ``--resume`` can continue).
``report.json`` says which terms constrained the DEM (``constraints``: the images, LOLA, tie
points), the photometry the field rendered with (``photometry``), the LOLA tracks held out
(``altimetry_holdout``), the threads used (``threads``) and lists every warning.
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

from .anchors import LOLA_HOLDOUT_EVERY
from .dataset import Dataset, load_dataset
from .errors import BuildInterrupted, ConfigError, DatasetError, Interrupted, OutputError, SatNerfError
from .models.registry import DEFAULT_MODEL
from .threads import ThreadShare
from .train import CHECKPOINT_SECONDS

__all__ = ["BuildOptions", "build", "check_dataset", "survey_images", "relocate_build", "compare_altimetry_shots",
           "DEFAULT_MODEL",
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
    #: refine the cameras through the field (render and compare) before training, into ``OUT/refined/``
    refine_poses: bool = False
    #: with ``refine_poses``: refinements in a row (``refine-poses --passes``)
    refine_passes: int = 1
    #: with ``refine_poses``: what holds the scene while the corrections move (``refine-poses --datum``)
    refine_datum: str = "auto"
    #: continue from ``OUT/checkpoints/field.pt``
    resume: bool = False
    #: replace an earlier build in ``OUT`` (only a folder lunar-dem wrote; once the new one is complete)
    overwrite: bool = False
    #: seeds the field's initialisation and ray sampling (0 ... 2^63 - 1)
    seed: int = 0
    #: absolute anchors (``lola``, ``tiepoints``) of the model: the surface model's height anchors,
    #: the density and distance models' depth supervision (None: the model's default, both)
    anchors: tuple | None = None
    #: hold out every k-th LOLA track (from a start drawn with ``seed``) from anchoring: the
    #: report's independent check (0 or 1: none; the report then compares with the anchored shots)
    lola_holdout: int = LOLA_HOLDOUT_EVERY
    #: DEM posting in metres (None: 3 x the images' GSD)
    posting_m: float | None = None
    #: target CRS of the products (e.g. ``IAU_2015:30135``; None: chosen for the site)
    t_srs: str | None = None
    #: torch / BLAS threads (None: from the cores this process may use, shared with the other
    #: builds on them; :mod:`lunar_satnerf.threads`)
    threads: int | None = None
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
    from .imagestats import scan_image

    rec = ds.images[i]
    info = image_info(rec.image)
    if info["dtype"] not in ("uint16", "float32"):
        warnings.append(f"image {rec.name!r}: {rec.image.name} is {info['dtype']}, not uint16 DN or float32 I/F "
                        f"(docs/formats.md); its values are used as {rec.units}")
    scan = scan_image(rec)  # strip by strip: an image of any size in bounded memory
    if scan.finite_fraction == 0.0:
        raise DatasetError(f"image {rec.name!r}: every pixel of {rec.image.name} is NaN; fix the file or remove "
                           "it from scene.json")
    lo, hi, mean = scan.min_if, scan.max_if, scan.mean_if
    elev = _sun_elevation_deg(ds, rec.sun_direction)
    stat = {"name": rec.name, "split": rec.split, "dtype": info["dtype"], "mean_if": mean, "min_if": lo,
            "max_if": hi, "nan_fraction": float(1.0 - scan.finite_fraction), "sun_elevation_deg": elev,
            "signal": hi > lo}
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
    ThreadShare(opts.threads)              # refuses a bad --threads or LUNAR_DEM_THREADS now
    k = opts.lola_holdout
    if isinstance(k, bool) or not isinstance(k, (int, np.integer)) or k < 0:
        raise ConfigError(f"--lola-holdout must be an integer >= 0 (every k-th track held out; 0 for none), got {k!r}")
    if opts.memory_gb is not None and (isinstance(opts.memory_gb, bool) or not isinstance(opts.memory_gb, (int, float))
                                       or not (math.isfinite(opts.memory_gb) and opts.memory_gb > 0)):
        raise ConfigError(f"--memory-gb must be a positive number of GiB, got {opts.memory_gb!r}")
    if not (isinstance(opts.checkpoint_seconds, (int, float)) and opts.checkpoint_seconds > 0):
        raise ConfigError(f"--checkpoint-interval must be a positive number of seconds, got {opts.checkpoint_seconds!r}")
    _refine_options(opts)                  # refuses a bad --refine-passes or --refine-datum now


def _refine_options(opts: BuildOptions) -> tuple:
    """``(RefineOptions, PoseOptions)`` of ``--refine-poses``: the refinement's defaults with the
    build's ``refine_passes`` and ``refine_datum``; :class:`ConfigError` naming the flag."""
    from .pointing import PoseOptions
    from .refine import RefineOptions

    passes = opts.refine_passes
    if isinstance(passes, bool) or not isinstance(passes, (int, np.integer)) or passes < 1:
        raise ConfigError(f"--refine-passes must be an integer >= 1 (refinements in a row), got {passes!r}")
    try:
        poses = PoseOptions(datum=opts.refine_datum)
    except ValueError as exc:
        raise ConfigError(f"--refine-datum: {exc}") from None
    return RefineOptions(passes=int(passes)), poses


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
_BUILD_JSON = ("report.json", "bundle_adjust/scene.json", "bundle_adjust/bundle_report.json", "refined/scene.json",
               "refined/refine_report.json", "checkpoints/training_dataset/scene.json")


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

        names = set(products) | {"checkpoints"} | {d for d in ("bundle_adjust", "refined") if (self.work / d).exists()}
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


def _refined_dataset(train_dir: Path, out: Path, opts: BuildOptions, progress: bool) -> tuple[Path, dict]:
    """Refine the cameras of the dataset ``train_dir`` into ``OUT/refined`` (its report's summary).

    With the build's model, quality, seed, budget and overrides. As for ``bundle_adjust``, a
    complete ``OUT/refined`` exists only on ``--resume``: its cameras are reused.
    """
    from .refine import REPORT_NAME, refine_poses

    ref = out / "refined"
    if (ref / "scene.json").is_file() and (ref / REPORT_NAME).is_file():
        load_dataset(ref)
        report = json.loads((ref / REPORT_NAME).read_text())
    else:
        model = opts.model or DEFAULT_MODEL
        options, poses = _refine_options(opts)
        report = refine_poses(train_dir, ref, options, poses, model=model, quality=opts.quality, seed=int(opts.seed),
                              iters=opts.iters, max_seconds=opts.max_seconds, progress=progress,
                              overrides=dict(opts.overrides)).report
    summary = {k: report.get(k) for k in ("summary", "lola", "datum", "training", "common_translation_m", "passes")}
    summary["images"] = [{k: e.get(k) for k in ("name", "status", "correction_px", "truth_error_before_px",
                                                 "truth_error_after_px")} for e in report["images"]]
    return ref, {"dataset": str(ref), "report": str(ref / REPORT_NAME), **summary}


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


def _compare(stage: Path, dem_, ds: Dataset, trained, scorer, train_dir: Path) -> dict:
    from dem import DEMError, compare_dems, error_map_png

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
        lola_used = bool((trained.model.anchor_report.get("lola") or {}).get("used", False))
        out.update(_altimetry_checks(dem_, load_dataset(train_dir), lola_used))
    if ds.split_indices("test"):
        ev = trained.evaluate("test")
        out["novel_view"] = {"psnr": ev["psnr"], "ssim": ev["ssim"], "views": ev["views"]}
    return out


#: the note on residuals against the shots a build anchored on
ANCHORED_NOTE = ("the shots the build anchored on: how well it fits its anchors, not an independent check "
                 "of the DEM")


def compare_altimetry_shots(dem_, shots, label: str, anchored: bool) -> dict:
    """DEM minus ``shots`` (:func:`dem.compare_altimetry`, vertical alignment) after dropping the
    gross outliers among them (:func:`lunar_satnerf.surface.anchors.flag_outliers`: shots that
    disagree with their neighbours by kilometres), labelled."""
    from dem import DEMError, compare_altimetry

    from .surface.anchors import flag_outliers

    ok = shots.usable()
    bad = np.zeros(len(shots), dtype=bool)
    if ok.any():
        from cameras import LocalFrame

        lon0, lat0 = float(np.median(shots.lon[ok])), float(np.median(shots.lat[ok]))
        enu = LocalFrame(lon0, lat0, 0.0, shots.body).lonlat_to_local(shots.lon[ok], shots.lat[ok], shots.height_m[ok])
        bad[np.flatnonzero(ok)] = flag_outliers(enu, floor_m=1.0)
    try:
        rep = compare_altimetry(dem_, shots.subset(~bad), align="vertical")
    except DEMError as exc:
        log.warning("DEM vs altimetry (%s shots): %s", label, exc)
        rep = _no_overlap(exc)
    rep.update({"shots": label, "anchored": bool(anchored), "n_outliers_excluded": int(bad.sum())})
    if anchored:
        rep["note"] = ANCHORED_NOTE
    return rep


def _altimetry_checks(dem_, train_ds: Dataset, lola_used: bool) -> dict:
    """The report's LOLA comparisons: the held-out shots as the headline ``altimetry`` and the
    anchored ones as ``altimetry_anchor_shots``; without a holdout, every shot, labelled."""
    from dem.altimetry import AltimetryShots

    from .anchors import altimetry_split

    parts = altimetry_split(train_ds)
    held = AltimetryShots.concatenate([s.subset(m) for _, s, m in parts])
    rest = AltimetryShots.concatenate([s.subset(~m) for _, s, m in parts])
    if not len(held):
        return {"altimetry": compare_altimetry_shots(dem_, rest, "all", lola_used)}
    return {"altimetry": compare_altimetry_shots(dem_, held, "held-out", False),
            "altimetry_anchor_shots": compare_altimetry_shots(dem_, rest, "anchor", lola_used)}


def _kept_holdout(train_dir: Path, work: Path) -> tuple[Path, dict] | None:
    """The training manifest with a holdout that an earlier run of this build wrote, if any."""
    for folder in (work / "checkpoints" / "training_dataset", Path(train_dir)):
        if not (folder / "scene.json").is_file() or work.resolve() not in folder.resolve().parents:
            continue
        ds = load_dataset(folder)
        hold = ds.manifest.get("altimetry_holdout")
        if hold:
            return folder, {"every_kth_track": hold.get("every"), "seed": hold.get("seed"),
                            "held_out_tracks": {str(p): sorted(t) for p, t in ds.altimetry_holdout.items()},
                            "kept_from": str(folder / "scene.json")}
    return None


def _holdout_dataset(train_dir: Path, work: Path, opts: BuildOptions) -> tuple[Path, dict]:
    """The dataset the field trains on, with every ``lola_holdout``-th LOLA track held out.

    Writes the training dataset's manifest (paths absolute) with
    ``altimetry_holdout`` (docs/formats.md), which :func:`lunar_satnerf.anchors.altimetry_shots`
    honours for every model, into ``OUT/checkpoints/training_dataset/scene.json`` (kept with the
    checkpoint for ``--resume``), or in place where the field trains on a copy this build wrote
    (``OUT/bundle_adjust``); returns the folder and the report's ``altimetry_holdout`` entry. Where no
    track can be held out (no altimetry, one track, ``lola_holdout`` below 2) ``train_dir`` is
    returned as it is, with the reason. On ``--resume`` the holdout of the first run is kept.
    """
    from .anchors import holdout_manifest
    from .dataset import write_manifest

    kept = _kept_holdout(train_dir, work) if opts.resume else None
    if kept is not None:          # --resume continues with the tracks the checkpoint was anchored without
        return kept
    ds = load_dataset(train_dir)
    info = {"every_kth_track": int(opts.lola_holdout), "seed": int(opts.seed)}
    if not ds.altimetry:
        return train_dir, {**info, "held_out_tracks": {}, "reason": "the dataset has no altimetry"}
    m, tracks = holdout_manifest(ds, opts.lola_holdout, opts.seed)
    info["held_out_tracks"] = tracks
    if m is None:
        why = ("--lola-holdout is off" if opts.lola_holdout < 2 else
               "the altimetry has fewer than two tracks with usable shots")
        return train_dir, {**info, "reason": f"{why}: the LOLA comparison uses the shots the build anchored on"}
    ours = work.resolve() in Path(train_dir).resolve().parents      # a copy this build wrote
    folder = Path(train_dir) if ours else work / "checkpoints" / "training_dataset"
    folder.mkdir(parents=True, exist_ok=True)
    write_manifest(folder, m)
    return folder, info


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


def _photometry(trained, ds: Dataset) -> dict:
    """The reflectance model the field renders with and its parameters (learned or fixed), the
    one the dataset declares, if any, and the per-image exposure (gain, offset) where learned."""
    rep = dict(trained.model.photometry_report or {})
    if not rep:
        rep = {"model": "learned radiance (no reflectance model)"}
    rep["dataset_declares"] = ds.reflectance
    exposure = getattr(trained.model, "exposure_report", None)
    if exposure is not None:
        rep["exposure"] = exposure
    return json_ready(rep)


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


class _Callbacks:
    """Training callbacks called in turn (the thread share, the log lines)."""

    def __init__(self, *callbacks):
        self.callbacks = [c for c in callbacks if c is not None]

    def __call__(self, rec: dict, field_):
        stop = False
        for c in self.callbacks:
            stop = (c(rec, field_) is True) or stop
        return stop


def _train(work_dir: Path, dirs: _BuildDirs, opts: BuildOptions, fingerprint: str, progress: bool, share=None):
    from .train import train_field

    ckpt = dirs.ckpt
    log.info("training %s (%s) on %s; Ctrl-C stops and keeps the checkpoint %s", opts.model or "the model",
             opts.quality or "its quality", work_dir, dirs.final_ckpt)
    model = opts.model or (None if opts.resume else DEFAULT_MODEL)
    return train_field(
        work_dir, model, max_seconds=opts.max_seconds, iters=opts.iters, seed=int(opts.seed),
        quality=opts.quality, anchors=opts.anchors, progress=progress, checkpoint=ckpt,
        resume=ckpt if opts.resume else None, callback=_Callbacks(share, None if progress else _TrainingLog()),
        checkpoint_seconds=opts.checkpoint_seconds, fingerprint=fingerprint, memory_gb=opts.memory_gb,
        **({} if opts.resume else dict(opts.overrides)))


def _check_resume(dirs: _BuildDirs, opts: BuildOptions, fingerprint: str) -> None:
    from .train import check_resumable, read_checkpoint

    try:
        state = read_checkpoint(dirs.ckpt)
    except SatNerfError as exc:
        raise OutputError(f"--resume: {exc}") from None
    check_resumable(state, dirs.ckpt, fingerprint=fingerprint, model=opts.model, quality=opts.quality)


def _stereo_parallax(ds: Dataset) -> dict:
    """How much the training views' stereo says about heights (:mod:`lunar_satnerf.stereo`): their
    image motion per metre of height at the scene's centre and the best pair's parallax. Near-nadir
    orbital views move together, and a build whose best pair needs tens of metres per pixel takes
    its heights from the shading and the anchors."""
    from .stereo import dataset_parallax

    return dataset_parallax(ds, "train").to_dict()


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
        comparisons = _compare(stage, products.dem(), ds, trained, checks["scorer"], ctx["train_dir"])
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
            "photometry": _photometry(trained, ds),
            "stereo_parallax": _stereo_parallax(ds),
            "uncertainty_calibration": products.uncertainty_calibration,
            "altimetry_holdout": ctx["holdout"],
            "threads": ctx["threads"],
            "images": checks["images"],
            "warnings": list(checks["warnings"]),
            **comparisons,
        }
        if ctx["ba_report"] is not None:
            report["bundle_adjust"] = ctx["ba_report"]
        if ctx["refine_report"] is not None:
            report["refine_poses"] = ctx["refine_report"]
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
    ``constraints`` (images, lola, tiepoints: used or why not), ``photometry``, ``altimetry_holdout``,
    ``threads``, ``images`` (per-image signal), ``warnings``, and where the references exist
    ``truth``, ``altimetry`` (the held-out LOLA shots, with the keys of ``lunar-dem compare --json``,
    ``shots``, ``anchored``, ``n_outliers_excluded``), ``altimetry_anchor_shots`` (the anchored
    ones, labelled) and ``novel_view``.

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
    ctx = {"t0": time.perf_counter(), "timings": {}, "progress": progress, "ba_report": None, "refine_report": None}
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
        if opts.refine_poses:
            t = time.perf_counter()
            ctx["train_dir"], ctx["refine_report"] = _refined_dataset(ctx["train_dir"], dirs.work, opts, progress)
            ctx["timings"]["refine_poses"] = time.perf_counter() - t
        ctx["train_dir"], ctx["holdout"] = _holdout_dataset(ctx["train_dir"], dirs.work, opts)
        t = time.perf_counter()
        with ThreadShare(opts.threads) as share:
            trained = _train(ctx["train_dir"], dirs, opts, fingerprint, progress, share)
        ctx["threads"] = share.report()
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
