"""``lunar-dem build`` as a library function: dataset in, DEM products and a report out.

Stages, each timed in the report's ``timings``:

``load``
    read and validate ``scene.json``; check every image's size against its camera, that every
    camera sees the scene, and that altimetry (if any) falls inside the scene;
``bundle_adjust`` (optional)
    tie points and bundle adjustment (:mod:`lunar_satnerf.adjust`); the field then trains on an
    adjusted copy of the manifest that points at the corrected cameras;
``train``
    :func:`lunar_satnerf.train_field`, checkpointing to ``OUT/checkpoints/field.pt``; Ctrl-C stops
    training cleanly, keeps the checkpoint and writes no products (:class:`BuildInterrupted`);
    ``resume=True`` continues from that checkpoint up to the same budget;
``extract``
    heights, albedo, shadow-free ortho and uncertainty on the map grid
    (:meth:`TrainedField.ortho_products`), and a hillshade;
``compare``
    where the dataset has them: the DEM against the truth DEM (with the best-fit plane beside it,
    :class:`~lunar_satnerf.scoring.TruthScorer`) and against the altimetry shots
    (:func:`dem.compare_altimetry`, with a robust vertical alignment), and novel-view PSNR/SSIM on
    the held-out views.

Outputs are first written into a hidden staging folder inside ``OUT`` and moved into place only
when every product exists, ``report.json`` last; a failed or interrupted run leaves no product
half-written (the checkpoint survives, so ``--resume`` can continue).
"""

from __future__ import annotations

import errno
import json
import logging
import math
import os
import shutil
import time
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path

import numpy as np

from .dataset import Dataset, load_dataset
from .errors import BuildInterrupted, DatasetError, OutputError, SatNerfError

__all__ = ["BuildOptions", "build", "check_dataset", "DEFAULT_MODEL", "PRODUCTS"]

log = logging.getLogger("lunar_satnerf.pipeline")

#: the model ``build`` trains unless told otherwise (the benchmark's winner)
DEFAULT_MODEL = "surface"

#: product name -> (file name, units)
PRODUCTS = {
    "dem": ("dem.tif", "m"),
    "albedo": ("albedo.tif", "I/F"),
    "shadowfree": ("shadowfree.tif", "I/F"),
    "uncertainty": ("uncertainty.tif", "m"),
    "hillshade": ("hillshade.tif", "1"),
    "error": ("error.tif", "m"),
}


@dataclass(frozen=True)
class BuildOptions:
    """What ``build`` does; each field is a ``lunar-dem build`` option."""

    #: field model: ``surface`` (the learned height field) or a density model (``nerf``, ``rff``,
    #: ``gaussnerf``, ``snerf``, ``satnerf``); None: :data:`DEFAULT_MODEL`, or on ``resume`` the
    #: checkpoint's model
    model: str | None = None
    #: ``draft``, ``standard`` or ``fine``: trades time for accuracy (docs/benchmarks/accuracy-vs-time.md)
    quality: str = "standard"
    #: wall-clock budget of the training stage, seconds (None: the quality preset's iterations)
    max_seconds: float | None = None
    #: training iterations (None: the quality preset's)
    iters: int | None = None
    #: refine the cameras from tie points before training
    bundle_adjust: bool = False
    #: continue from ``OUT/checkpoints/field.pt``
    resume: bool = False
    #: replace an existing output directory
    overwrite: bool = False
    #: seeds the field's initialisation and ray sampling
    seed: int = 0
    #: absolute anchors of the surface model (None: its default, tie points and LOLA)
    anchors: tuple | None = None
    #: DEM posting in metres (None: 3 x the images' GSD)
    posting_m: float | None = None
    #: target CRS of the products (e.g. ``IAU_2015:30135``; None: chosen for the site)
    t_srs: str | None = None
    #: show progress bars
    progress: bool = True
    #: extra field configuration, e.g. ``{"batch_rays": 2048}`` (``lunar_satnerf.config``)
    overrides: dict = field(default_factory=dict)


# ---------------------------------------------------------------------------------------------
# input checks


def _scene_points(ds: Dataset, n: int = 5) -> np.ndarray:
    """Body-fixed points on an ``n x n`` grid over the scene at mid-altitude."""
    from cameras import lonlat_to_xyz

    e0, e1, n0, n1 = ds.local_bounds()
    ee, nn = np.meshgrid(np.linspace(e0, e1, n), np.linspace(n0, n1, n))
    h = 0.5 * (ds.altitude_range[0] + ds.altitude_range[1])
    frame = ds.frame
    lon, lat, _ = frame.local_to_lonlat(np.stack([ee.ravel(), nn.ravel(), np.zeros(ee.size)], axis=-1))
    return lonlat_to_xyz(lon, lat, h, ds.body)


def check_dataset(ds: Dataset) -> list:
    """Check a dataset before spending time on it; return its cameras.

    Raises :class:`DatasetError` naming the image for an image whose size disagrees with its
    camera or a camera that sees none of the scene, and for altimetry entirely outside the scene.
    """
    from .imageio import image_size

    pts = _scene_points(ds)
    cams = []
    for i, rec in enumerate(ds.images):
        cam = ds.load_camera(i)
        w, h = image_size(rec.image)
        if (w, h) != (cam.width, cam.height):
            raise DatasetError(
                f"image {rec.name!r}: {rec.image.name} is {w} x {h} px but its camera {rec.camera.name} is "
                f"{cam.width} x {cam.height}; fix the camera file or the image")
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


# ---------------------------------------------------------------------------------------------
# output directory


def _os_error(out: Path, exc: OSError) -> OutputError:
    reason = "the disk is full" if exc.errno == errno.ENOSPC else (exc.strerror or str(exc))
    return OutputError(f"cannot write to {out}: {reason}; choose a writable --out with free space")


def _prepare_out(out: Path, opts: BuildOptions) -> Path:
    ckpt = out / "checkpoints" / "field.pt"
    if opts.resume:
        if not ckpt.is_file():
            raise OutputError(f"--resume: {ckpt} does not exist; run build without --resume first")
        return out
    if out.exists():
        if not opts.overwrite:
            raise OutputError(f"output directory {out} exists; pass --overwrite to replace it, or --resume "
                              "to continue its training")
        try:
            if out.is_dir():
                shutil.rmtree(out)
            else:
                out.unlink()
        except OSError as exc:
            raise _os_error(out, exc) from None
    try:
        (out / "checkpoints").mkdir(parents=True)
        probe = out / f".write-test-{os.getpid()}"
        probe.write_bytes(b"0")
        probe.unlink()
    except OSError as exc:
        raise _os_error(out, exc) from None
    return out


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


def _grid(trained, ds: Dataset, opts: BuildOptions):
    from dem import MapGrid

    if opts.posting_m is None and opts.t_srs is None:
        return trained.default_grid()
    posting = opts.posting_m if opts.posting_m is not None else MapGrid.posting_from_gsd(ds.gsd_m)
    if not (isinstance(posting, (int, float)) and math.isfinite(posting) and posting > 0):
        raise SatNerfError(f"--tr must be a positive posting in metres, got {opts.posting_m!r}")
    lon, lat, _ = ds.site
    return MapGrid.for_site(lon, lat, ds.local_bounds(), float(posting), body=ds.body, crs=opts.t_srs)


def _write_products(stage: Path, products, ds: Dataset, tags: dict) -> dict:
    from dem import DEM, hillshade, write_dem, write_raster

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
    return written


def _no_overlap(exc) -> dict:
    """A comparison that found no common valid cell: keys present, statistics null."""
    from dem import STAT_KEYS

    return {**{k: None for k in STAT_KEYS}, "n": 0, "error": str(exc)}


def _compare(stage: Path, dem_, ds: Dataset, trained) -> dict:
    from dem import DEMError, compare_altimetry, compare_dems, error_map_png, read_altimetry
    from dem.altimetry import AltimetryShots

    from .scoring import TruthScorer

    out = {}
    if "dem" in ds.truth:
        scorer = TruthScorer(ds)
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
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from dem import hillshade

    dem_ = products.dem()
    fig, axes = plt.subplots(1, 3, figsize=(12, 4.2))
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
    plt.close(fig)


def _publish(stage: Path, out: Path) -> None:
    """Move every staged file into ``out`` (``report.json`` last) and remove the staging folder."""
    names = sorted(p.name for p in stage.iterdir())
    names = [n for n in names if n != "report.json"] + (["report.json"] if "report.json" in names else [])
    for n in names:
        os.replace(stage / n, out / n)
    stage.rmdir()


def _json_safe(obj):
    if isinstance(obj, dict):
        return {str(k): _json_safe(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [_json_safe(v) for v in obj]
    if isinstance(obj, (np.floating, float)):
        v = float(obj)
        return v if math.isfinite(v) else None
    if isinstance(obj, (np.integer,)):
        return int(obj)
    if isinstance(obj, np.bool_):
        return bool(obj)
    if isinstance(obj, np.ndarray):
        return _json_safe(obj.tolist())
    if isinstance(obj, Path):
        return str(obj)
    return obj


def _checkpoint_model(ckpt: Path) -> str:
    import torch

    try:
        return str(torch.load(ckpt, map_location="cpu", weights_only=True)["config"]["model"])
    except (OSError, RuntimeError, KeyError, TypeError) as exc:
        raise OutputError(f"--resume: cannot read the checkpoint {ckpt} ({exc}); rebuild without --resume") from None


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


def build(dataset_dir, out_dir, options: BuildOptions | None = None, **changes) -> dict:
    """Train a field on a dataset and write its DEM products and ``report.json``.

    Parameters
    ----------
    dataset_dir:
        A dataset directory (``docs/formats.md``).
    out_dir:
        Output directory; refused if it exists unless ``overwrite`` (or ``resume``).
    options:
        :class:`BuildOptions`; keyword ``changes`` replace its fields.

    Returns
    -------
    The report (also written to ``OUT/report.json``): ``timings`` {stage: seconds}, ``products``
    {name: file}, ``training`` (iterations, seconds, history), ``config``, ``grid``, and where the
    references exist ``truth``, ``altimetry`` (the keys of ``lunar-dem compare --json``) and
    ``novel_view``.

    Raises
    ------
    DatasetError, OutputError, ConfigError
        Bad input, with a message that says what to do.
    BuildInterrupted
        On Ctrl-C during training (the checkpoint is kept; nothing else is written).
    """
    from . import __version__
    from .train import train_field

    opts = replace(options or BuildOptions(), **changes)
    out = Path(out_dir)
    timings: dict[str, float] = {}
    t_all = time.perf_counter()

    t = time.perf_counter()
    ds = load_dataset(Path(dataset_dir).resolve())
    check_dataset(ds)
    out = _prepare_out(out, opts)
    timings["load"] = time.perf_counter() - t

    train_dir = ds.root
    ba_report = None
    if opts.bundle_adjust:
        t = time.perf_counter()
        train_dir, ba_report = _adjusted_dataset(ds, out, opts.progress)
        timings["bundle_adjust"] = time.perf_counter() - t

    ckpt = out / "checkpoints" / "field.pt"
    model = opts.model or (_checkpoint_model(ckpt) if opts.resume else DEFAULT_MODEL)
    t = time.perf_counter()
    log.info("training %s (%s) on %d images; Ctrl-C stops and keeps the checkpoint %s",
             model, opts.quality, len(ds.images), ckpt)
    try:
        trained = train_field(
            train_dir, model, max_seconds=opts.max_seconds, iters=opts.iters, seed=opts.seed,
            quality=opts.quality, anchors=opts.anchors, progress=opts.progress, checkpoint=ckpt,
            resume=ckpt if opts.resume else None, callback=None if opts.progress else _TrainingLog(),
            **({} if opts.resume else dict(opts.overrides)))
    except OSError as exc:
        raise _os_error(out, exc) from None
    timings["train"] = time.perf_counter() - t
    if trained.interrupted:
        raise BuildInterrupted(ckpt)

    stage = out / f".staging-{os.getpid()}"
    try:
        stage.mkdir()
        t = time.perf_counter()
        grid = _grid(trained, ds, opts)
        products = trained.ortho_products(grid, progress=opts.progress)
        tags = {"MODEL": trained.config.model, "QUALITY": opts.quality,
                "INPUTS": [str(ds.root / "scene.json"), *(str(r.image) for r in ds.images), str(ckpt)]}
        written = _write_products(stage, products, ds, tags)
        _quicklook(stage, products)
        timings["extract"] = time.perf_counter() - t

        t = time.perf_counter()
        comparisons = _compare(stage, products.dem(), ds, trained)
        if (stage / PRODUCTS["error"][0]).exists():
            written["error"] = PRODUCTS["error"][0]
        timings["compare"] = time.perf_counter() - t
        timings["total"] = time.perf_counter() - t_all

        report = {
            "software": {"name": "lunar-satnerf", "version": __version__},
            "dataset": str(Path(dataset_dir).resolve()),
            "inputs": {
                "images": [str(r.image) for r in ds.images],
                "cameras": [str(r.camera) for r in ds.images],
                "altimetry": [str(p) for p in ds.altimetry],
                "trained_on": str(train_dir),
            },
            "options": {k: v for k, v in asdict(opts).items() if k != "progress"},
            "config": trained.config.to_dict(),
            "timings": timings,
            "training": {"iters": trained.step, "seconds": trained.seconds, "history": trained.history,
                         "checkpoint": str(ckpt)},
            "grid": grid.to_dict(),
            "products": written,
            **comparisons,
        }
        if ba_report is not None:
            report["bundle_adjust"] = ba_report
        report = _json_safe(report)
        (stage / "report.json").write_text(json.dumps(report, indent=2) + "\n")
        _publish(stage, out)
    except OSError as exc:
        raise _os_error(out, exc) from None
    finally:
        if stage.exists():
            shutil.rmtree(stage, ignore_errors=True)
    return report
