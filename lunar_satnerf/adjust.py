"""Bundle adjustment of a whole dataset: tie points, LOLA anchors, corrected cameras, a report.

:func:`adjust_dataset` is what ``lunar-dem bundle-adjust`` and ``lunar-dem build --bundle-adjust``
run. For a dataset (``scene.json``, :mod:`lunar_satnerf.dataset`) it

1. reads every image as I/F and its camera, and checks their sizes agree;
2. matches tie points between the overlapping images (:func:`cameras.tiepoints.match_images`:
   SIFT plus camera-guided correlation, the camera-consistency check, multi-view tracks) over
   the dataset's altitude range widened by ``0.1 (h_max - h_min) + 5 GSD`` for the cameras'
   height error;
3. where the dataset has LOLA shots, anchors the heights of the triangulated tie points on them
   (:func:`height_anchors`: the least-squares plane of the shots within ``anchor_radius_m``, its
   height and slope at the tie point, ``sigma = hypot(1 m, plane misfit)``), which fixes the
   block's datum and, on sloping ground, its position in plan;
4. runs :func:`cameras.bundle_adjust` (robust Levenberg-Marquardt with the points eliminated by
   the Schur complement, outlier rounds, per-kind correction models);
5. writes the corrected cameras (same kind as the input, loadable by ``cameras.load_camera``),
   ``bundle_report.json`` (reprojection errors before and after, overall and per image,
   convergence, counts, the corrections, tie-point statistics and, for simulated datasets with
   ``true_camera`` entries, each camera's pixel error against the truth) and one
   ``residuals_<image>.png`` per image; optionally ``scene.json``, a manifest of the same dataset
   that points at the corrected cameras.

Every output is first written under a temporary name and renamed into place once all of them
exist; existing outputs are replaced only with ``overwrite``; the input cameras are never touched.

Example (``data/small`` a dataset written by ``lunar-dem simulate``)::

    from lunar_satnerf.adjust import AdjustOptions, adjust_dataset
    from lunar_satnerf.dataset import load_dataset

    r = adjust_dataset("data/small", "ba", AdjustOptions(drift=True),
                       cameras_dir="ba/cameras", write_manifest=True)
    print(r.report["rms_before_px"], "->", r.report["rms_after_px"], "px")
    ds = load_dataset(r.dataset_dir)        # the same dataset, with the corrected cameras
"""

from __future__ import annotations

import json
import logging
import math
import os
import shutil
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np

from cameras.files import AtomicFile, json_ready
from cameras.losses import LOSSES as BUNDLE_LOSSES
from cameras.options import flag_name, option_field, validate

from .dataset import Dataset, load_dataset
from .errors import AdjustmentError, DatasetError, OutputError

__all__ = ["AdjustOptions", "AdjustResult", "adjust_dataset", "adjusted_path", "bundle_options", "height_anchors",
           "camera_truth_error", "camera_truth_errors", "LOSSES", "LOLA_SIGMA_M"]

log = logging.getLogger("lunar_satnerf.adjust")

#: LOLA shot height uncertainty used for anchoring (m): < 1 m vertical accuracy (Smith et al. 2010)
LOLA_SIGMA_M = 1.0

#: the robust losses :func:`cameras.bundle_adjust` offers (the names of :data:`cameras.losses.LOSSES`)
LOSSES = tuple(BUNDLE_LOSSES)

_TIE, _ADJ = "tie points", "adjustment"


def _file_suffix(s) -> str | None:
    """None for a usable corrected-camera suffix, else what it must be."""
    if not s or "/" in s or os.sep in s:
        return "a non-empty file-name suffix without a path separator"
    return None


@dataclass(frozen=True)
class AdjustOptions:
    """How :func:`adjust_dataset` matches and adjusts; each field is one ``lunar-dem bundle-adjust`` flag.

    The flag is the field name with dashes (``max_features`` -> ``--max-features``), except
    ``guided`` (``--no-correlation`` sets it False) and ``use_altimetry`` (``--no-altimetry``);
    the command line is generated from these fields (:mod:`cameras.options`), so their defaults
    and documentation are the CLI's. Construction checks the values and raises
    :class:`~lunar_satnerf.errors.AdjustmentError` naming the flag. In short:

    * tie points: ``max_features`` (per image), ``ratio`` (Lowe), ``tolerance_px``
      (camera consistency), ``max_offset_px`` (largest pointing offset), ``search_px``
      (correlation radius), ``guided`` (correlation matches besides SIFT);
    * adjustment: ``loss`` (:data:`LOSSES`) and ``loss_scale_px``; priors ``prior_sigma_px``
      (pixels of image motion), ``pointing_sigma_urad`` (microradians), ``position_sigma_m``
      (metres; None: 10 GSD); extra terms ``drift`` (pushbroom), ``focal`` (pinhole),
      ``affine`` (RPC); ``fix`` (image names held as they are);
    * anchors: ``use_altimetry`` (LOLA heights), ``anchor_radius_m`` (metres; None: 5 GSD);
    * outputs: ``suffix`` of the corrected camera file names.

    >>> AdjustOptions(drift=True, fix=["v0"]).fix
    ('v0',)
    >>> AdjustOptions(ratio=0)
    Traceback (most recent call last):
    ...
    lunar_satnerf.errors.AdjustmentError: --ratio must be in (0, 1], got 0
    """

    # ---- tie points ----
    max_features: int = option_field(
        4000, "SIFT keypoints per image, and corners per image for the guided correlation matches",
        gt=0, group=_TIE)
    ratio: float = option_field(
        0.8, "Lowe's ratio test on SIFT descriptor distances (best / second best)", gt=0, le=1, group=_TIE)
    tolerance_px: float = option_field(
        3.0, "camera-consistency tolerance across the epipolar segment of each match, pixels", gt=0, group=_TIE)
    max_offset_px: float = option_field(
        500.0, "largest pointing offset between two images that is accepted, pixels", gt=0, group=_TIE)
    search_px: float = option_field(
        40.0, "correlation search radius around the camera-predicted position, pixels: the relative pointing "
              "error the guided matches tolerate", gt=0, group=_TIE)
    guided: bool = option_field(
        True, "add camera-guided correlation matches to the SIFT matches (SIFT alone finds few on smooth, "
              "shading-dominated lunar terrain)",
        flag="--no-correlation", group=_TIE)

    # ---- adjustment ----
    loss: str = option_field("cauchy", "robust loss of the wide-scale stages", LOSSES, group=_ADJ)
    loss_scale_px: float = option_field(
        1.0, "pixel noise scale of the robust loss (residuals well below it count fully), pixels", gt=0, group=_ADJ)
    prior_sigma_px: float = option_field(
        20.0, "default prior on every correction parameter, pixels of image motion", gt=0, group=_ADJ)
    pointing_sigma_urad: float | None = option_field(
        None, "prior on attitude / rotation corrections, microradians (default: --prior-sigma-px)",
        type=float, gt=0, group=_ADJ)
    position_sigma_m: float | None = option_field(
        None, "prior on position corrections, metres (default 10 ground sample distances: orbit positions are "
              "known better than pointing, and a free block would otherwise drift)", type=float, gt=0, group=_ADJ)
    drift: bool = option_field(False, "pushbroom: also adjust linear drifts of position and attitude over time",
                               group=_ADJ)
    focal: bool = option_field(False, "pinhole: also adjust the focal length", group=_ADJ)
    affine: bool = option_field(False, "RPC: a full image-space affine correction instead of a translation",
                                group=_ADJ)
    fix: tuple[str, ...] = option_field(
        (), "hold this image's camera as it is (an image name; repeatable)", metavar="IMAGE", group=_ADJ)
    use_altimetry: bool = option_field(
        True, "anchor tie-point heights on the dataset's LOLA shots where it has any",
        flag="--no-altimetry", group=_ADJ)
    anchor_radius_m: float | None = option_field(
        None, "LOLA shots within this distance of a tie point set its height and slope, metres (default 5 ground "
              "sample distances)", type=float, gt=0, group=_ADJ)

    # ---- outputs ----
    suffix: str = option_field("_ba", "added to each corrected camera's file name (cam.json -> cam_ba.json)",
                               check=_file_suffix)

    def __post_init__(self):
        fix = (self.fix,) if isinstance(self.fix, str) else tuple(str(f) for f in self.fix)
        object.__setattr__(self, "fix", fix)
        validate(self, AdjustmentError, label=flag_name)


def bundle_options(options: AdjustOptions, fixed=(), gsd_m: float = 1.0):
    """The :class:`cameras.bundle.BundleOptions` of a dataset's adjustment.

    ``fixed`` are the camera indices held as they are (``options.fix`` resolved against the
    image names); the priors left ``None`` take their dataset defaults: pointing from
    ``prior_sigma_px``, position 10 ground sample distances ``gsd_m``.

    >>> bundle_options(AdjustOptions(pointing_sigma_urad=50.0, drift=True), [0], gsd_m=0.5).position_sigma_m
    5.0
    """
    from cameras.bundle import BundleOptions

    return BundleOptions(
        fixed=tuple(fixed), loss=options.loss, loss_scale_px=options.loss_scale_px,
        prior_sigma_px=options.prior_sigma_px,
        pointing_sigma_rad=None if options.pointing_sigma_urad is None else 1e-6 * options.pointing_sigma_urad,
        position_sigma_m=options.position_sigma_m if options.position_sigma_m is not None else 10.0 * gsd_m,
        adjust_focal=options.focal, adjust_drift=options.drift, rpc_affine=options.affine)


@dataclass
class AdjustResult:
    """What :func:`adjust_dataset` did."""

    #: the content of ``bundle_report.json``: ``rms_before_px``, ``rms_after_px`` (pixels, over
    #: inliers), ``median_*``, ``max_*``, ``converged``, ``message``, ``n_observations``,
    #: ``n_inliers``, ``n_points``, ``n_height_anchors``, ``iterations``, timings, ``options``,
    #: ``images`` (one entry per image, with its ``status``, errors and ``adjusted_camera``),
    #: ``tiepoints``, ``history``; NaN written as null
    report: dict
    #: one camera per image: the corrected camera, or the input one where it was not adjusted
    cameras: list
    #: where each corrected camera was written (None for an image not adjusted)
    camera_paths: list
    #: the report folder (``bundle_report.json``, ``residuals_*.png``, optionally ``scene.json``)
    out_dir: Path
    #: a dataset directory whose ``scene.json`` points at the corrected cameras
    #: (``out_dir`` with ``write_manifest``, else None)
    dataset_dir: Path | None = None
    #: the bundle adjustment itself (:class:`cameras.BundleResult`), and the tie points
    bundle: object = field(default=None, repr=False)
    tiepoints: object = field(default=None, repr=False)


# ---------------------------------------------------------------------------------------------
# file names


def adjusted_path(path: Path, suffix: str) -> Path:
    """``cam.json`` -> ``cam<suffix>.json``; ``img_rpc.txt`` -> ``img<suffix>_rpc.txt``.

    >>> adjusted_path(Path("a/img_rpc.txt"), "_ba").as_posix()
    'a/img_ba_rpc.txt'
    """
    path = Path(path)
    name = path.name
    low = name.lower()
    for tail in ("_rpc.txt", "_rpc.json", ".json", ".txt", ".tif", ".tiff", ".xml"):
        if low.endswith(tail):
            return path.with_name(name[: len(name) - len(tail)] + suffix + name[len(name) - len(tail):])
    return path.with_name(name + suffix)


def _save_path(original: Path, camera, suffix: str) -> Path:
    """Where the corrected camera goes: RPC text for RPC cameras, our JSON for the others."""
    target = adjusted_path(original, suffix)
    if camera.kind == "rpc":
        if target.suffix.lower() not in (".txt", ".tif", ".tiff", ".json"):
            target = target.with_suffix(".txt")
        if target.suffix.lower() == ".tiff":
            target = target.with_suffix(".tif")
    elif target.suffix.lower() != ".json":
        target = target.with_suffix(".json")
    return target


def _inside(path: Path, folder: Path) -> bool:
    try:
        path.relative_to(folder)
    except ValueError:
        return False
    return True


# ---------------------------------------------------------------------------------------------
# anchors and truth


def height_anchors(dataset: Dataset, points: np.ndarray, radius_m: float):
    """Heights of tie points from the dataset's LOLA shots within ``radius_m`` (in plan).

    Where four or more shots are near and not collinear, their least-squares plane
    ``h = a + b e + c n`` (local East/North about the tie point) gives the height ``a`` and the
    slope ``(b, c)`` at the tie point, so the anchor also holds the block in plan on sloping
    ground, and its misfit adds to the LOLA uncertainty: ``sigma = hypot(LOLA_SIGMA_M, rms misfit)``.
    Otherwise the shots' mean height, with no slope.

    Parameters
    ----------
    dataset : Dataset
        Its ``altimetry`` files are read (:func:`dem.altimetry.read_altimetry`).
    points : (M, 3) float
        Body-fixed tie points, metres (NaN rows are skipped).
    radius_m : float
        Search radius, metres.

    Returns
    -------
    (HeightPrior or None, int)
        The anchors (:class:`cameras.bundle.HeightPrior`) and how many points they hold.
    """
    from scipy.spatial import cKDTree

    from cameras.bundle import HeightPrior
    from dem.altimetry import read_altimetry

    lon_all, lat_all, h_all = [], [], []
    for path in dataset.altimetry:
        shots = read_altimetry(path, body=dataset.body)
        lon_all.append(np.asarray(shots.lon, dtype=np.float64))
        lat_all.append(np.asarray(shots.lat, dtype=np.float64))
        h_all.append(np.asarray(shots.height_m, dtype=np.float64))
    if not lon_all:
        return None, 0
    frame = dataset.frame
    lon, lat, h = (np.concatenate(v) for v in (lon_all, lat_all, h_all))
    ok = np.isfinite(lon) & np.isfinite(lat) & np.isfinite(h)
    h = h[ok]
    if h.size == 0:
        return None, 0
    enu = frame.lonlat_to_local(lon[ok], lat[ok], h)
    tree = cKDTree(enu[:, :2])
    valid = np.all(np.isfinite(points), axis=1)
    p_enu = np.full((points.shape[0], 3), np.nan)
    p_enu[valid] = frame.to_local(points[valid])
    idx, heights, sigmas, slopes = [], [], [], []
    for i in np.nonzero(valid)[0]:
        near = tree.query_ball_point(p_enu[i, :2], radius_m)
        if not near:
            continue
        xy = enu[near, :2] - p_enu[i, :2]
        hv = h[near]
        design = np.column_stack([np.ones(len(near)), xy])
        if len(near) >= 4 and np.linalg.matrix_rank(design) == 3:
            # the local tangent plane of the shots: its height and slope at the tie point
            coef, *_ = np.linalg.lstsq(design, hv, rcond=None)
            pred, slope = coef[0], coef[1:]
            spread = float(np.sqrt(np.sum((hv - design @ coef) ** 2) / (len(near) - 3)))
        else:
            pred, slope = float(np.mean(hv)), np.zeros(2)
            spread = float(np.std(hv)) if len(near) > 1 else 0.0
        idx.append(i)
        heights.append(pred)
        sigmas.append(math.hypot(LOLA_SIGMA_M, spread))
        slopes.append(slope)
    if not idx:
        return None, 0
    idx = np.array(idx)
    return HeightPrior(idx, np.array(heights), np.array(sigmas), slope=np.array(slopes),
                       reference_xyz=points[idx]), len(idx)


def camera_truth_errors(camera, true_camera, height_m: float, n: int = 21) -> np.ndarray:
    """Pixel distances between two cameras' projections of a ground grid, pixels ``(m,)``.

    The ``n x n`` pixel-centre grid of ``true_camera`` is cast onto the sphere of height
    ``height_m`` and projected by both cameras: ``|P(g) - P_true(g)|`` at the points both
    project (NaN-free; empty if none).
    """
    from cameras.triangulation import intersect_surface

    u = (np.arange(n) + 0.5) / n
    cc, rr = np.meshgrid(u * true_camera.width, u * true_camera.height)
    o, d = true_camera.rays(np.stack([cc.ravel(), rr.ravel()], axis=-1))
    g = intersect_surface(o, d, true_camera.body, height_m)
    e = np.linalg.norm(camera.project(g) - true_camera.project(g), axis=1)
    return e[np.isfinite(e)]


def camera_truth_error(camera, true_camera, height_m: float, n: int = 21) -> float:
    """RMS of :func:`camera_truth_errors`, pixels (NaN if no point projects):
    ``sqrt(mean |P(g) - P_true(g)|^2)``."""
    e = camera_truth_errors(camera, true_camera, height_m, n)
    return float(np.sqrt(np.mean(e * e))) if e.size else float("nan")


def _plot_residuals(path: Path, name: str, camera, pix, before, after, inliers) -> None:
    from dem.plots import agg_figure

    fig = agg_figure(11, 5.2, layout=None)
    axes = fig.subplots(1, 2, sharex=True, sharey=True)
    for ax, res, title in ((axes[0], before, "before"), (axes[1], after, "after")):
        use = inliers & np.all(np.isfinite(res), axis=1)
        e = np.linalg.norm(res[use], axis=1)
        rms = float(np.sqrt(np.mean(e * e))) if e.size else float("nan")
        scale = max(float(np.percentile(e, 90)) if e.size else 1.0, 1e-9)
        # arrows drawn 5% of the image width long at the 90th percentile of the error
        k = 0.05 * max(camera.width, camera.height) / scale
        ax.quiver(pix[use, 0], pix[use, 1], res[use, 0] * k, res[use, 1] * k, e, angles="xy",
                  scale_units="xy", scale=1.0, cmap="viridis", width=0.003)
        bad = ~inliers
        if bad.any():
            ax.plot(pix[bad, 0], pix[bad, 1], "x", color="crimson", ms=3, label=f"outliers ({int(bad.sum())})")
            ax.legend(loc="lower right", fontsize=8)
        ax.set_title(f"{title}: RMS {rms:.3f} px (arrow x{k:.3g})")
        ax.set_xlim(0, camera.width)
        ax.set_ylim(camera.height, 0)
        ax.set_aspect("equal")
        ax.set_xlabel("column (px)")
    axes[0].set_ylabel("row (px)")
    fig.suptitle(f"{name}: reprojection residuals of {int(inliers.sum())} inlier tie points")
    fig.tight_layout()
    fig.savefig(path, dpi=110)


# ---------------------------------------------------------------------------------------------
# the manifest of the adjusted dataset


def _adjusted_manifest(ds: Dataset, camera_paths: list) -> dict:
    """``ds``'s manifest with each adjusted image's camera replaced, every path made absolute
    (:func:`lunar_satnerf.dataset.absolute_manifest`)."""
    from .dataset import absolute_manifest

    return absolute_manifest(ds, camera_paths)


# ---------------------------------------------------------------------------------------------
# the function


class _Progress:
    """A tqdm bar over the stages (and the adjustment's iterations in its postfix), or nothing."""

    STAGES = ("images", "tie points", "adjustment", "outputs")

    def __init__(self, enabled: bool):
        self.bar = None
        if enabled:
            from tqdm.auto import tqdm

            self.bar = tqdm(total=len(self.STAGES), desc="bundle-adjust", unit="stage", leave=False)

    def stage(self, name: str) -> None:
        if self.bar is not None:
            self.bar.set_description(f"bundle-adjust: {name}")

    def done(self) -> None:
        if self.bar is not None:
            self.bar.update(1)

    def callback(self):
        if self.bar is None:
            return None

        def on_iteration(entry, cameras, points):
            self.bar.set_postfix(it=entry["iteration"], rms_px=f"{entry['rms_px']:.3f}", stage=entry["stage"])

        return on_iteration

    def close(self) -> None:
        if self.bar is not None:
            self.bar.close()


def adjust_dataset(dataset, out_dir=None, options: AdjustOptions = AdjustOptions(), *, overwrite: bool = False,
                   cameras_dir=None, write_manifest: bool = False, progress: bool = False) -> AdjustResult:
    """Bundle-adjust the cameras of a dataset from tie points between its images (module docstring).

    Parameters
    ----------
    dataset : Dataset or path
        A loaded dataset, or its directory (with ``scene.json``).
    out_dir : path, optional
        The report folder (default ``DATASET/bundle_adjust``); refused if it exists, unless
        ``overwrite``.
    options : AdjustOptions
        Matching and adjustment settings.
    overwrite : bool
        Replace an existing report folder and existing corrected camera files.
    cameras_dir : path, optional
        Write the corrected cameras into this folder (created if needed) instead of beside the
        originals, so the dataset folder is left as it is; each keeps the original's file name
        with ``options.suffix`` (prefixed by the image name where two images' names would clash).
    write_manifest : bool
        Also write ``out_dir/scene.json``: the input manifest with every adjusted image's
        ``camera`` replaced by its corrected camera and every other path made absolute;
        :attr:`AdjustResult.dataset_dir` is then ``out_dir``, a dataset that
        :func:`~lunar_satnerf.dataset.load_dataset` reads with the corrected cameras.
    progress : bool
        Show a progress bar over the stages, with the adjustment's RMS as it goes.

    Returns
    -------
    AdjustResult

    Raises
    ------
    DatasetError
        A missing or malformed dataset, fewer than two images, an image whose size disagrees
        with its camera, an unreadable camera file.
    OutputError
        An existing report folder or corrected camera without ``overwrite``.
    AdjustmentError
        A ``fix`` name that is no image, no tie points, corrected cameras that would replace
        the originals or each other.
    """
    from cameras import bundle_adjust

    from .outputs import check_out, check_writable

    t0 = time.perf_counter()
    if not isinstance(options, AdjustOptions):
        raise AdjustmentError(f"options must be an AdjustOptions, got {type(options).__name__}")
    ds = dataset if isinstance(dataset, Dataset) else load_dataset(dataset)
    out = Path(out_dir) if out_dir is not None else ds.root / "bundle_adjust"
    # refusals and the swap follow lunar_satnerf.outputs (only a folder this tool wrote is replaced)
    out = check_out(out, subcommand="bundle-adjust", overwrite=overwrite,
                    inputs=[ds.root, *(r.image for r in ds.images), *(r.camera for r in ds.images)]).path
    check_writable(out)
    fixed = _fixed_images(ds, options.fix)
    cameras = [ds.load_camera(i) for i in range(len(ds.images))]
    targets = _targets(ds, cameras, options.suffix, None if cameras_dir is None else Path(cameras_dir).resolve())
    for tgt in targets:
        if any(tgt == r.camera.resolve() for r in ds.images):
            raise AdjustmentError(f"{tgt}: the corrected camera would replace the original; choose another --suffix")
        if tgt.exists() and not overwrite and not _inside(tgt, out):
            raise OutputError(f"{tgt} exists (a corrected camera of an earlier run); pass --overwrite to replace it")

    bar = _Progress(progress)
    try:
        tp, height_range = _tie_points(ds, cameras, options, bar)
        bar.stage("adjustment")
        heights, n_anchor, pts0 = _anchors(ds, cameras, tp, options)
        res = bundle_adjust(cameras, tp.cam_idx, tp.pt_idx, tp.pix, pts0, bundle_options(options, fixed, ds.gsd_m),
                            heights=heights, callback=bar.callback())
        bar.done()

        bar.stage("outputs")
        result = _write_outputs(ds, out, targets, cameras, tp, res, options, n_anchor, height_range, t0,
                                write_manifest)
        bar.done()
    finally:
        bar.close()
    log.info("reprojection RMS %.3f px -> %.3f px; report in %s", res.rms_before, res.rms_after, out)
    return result


def _fixed_images(ds: Dataset, fix) -> list:
    """Indices of the images named in ``fix``; the dataset must have two images at least."""
    names = [rec.name for rec in ds.images]
    fixed = []
    for f in fix:
        if f not in names:
            raise AdjustmentError(f"--fix {f!r}: no such image; the dataset's images are {', '.join(names)}")
        fixed.append(names.index(f))
    if len(ds.images) < 2:
        raise DatasetError(f"{ds.root}: bundle adjustment needs at least two images, the dataset has {len(ds.images)}")
    return fixed


def _tie_points(ds: Dataset, cameras: list, options: AdjustOptions, bar):
    """The images' tie points and the height range they were matched over (widened for the
    cameras' height error)."""
    from cameras.tiepoints import match_images

    bar.stage("images")
    images = [ds.load_image(i, check_camera=cameras[i]) for i in range(len(ds.images))]
    h0, h1 = ds.altitude_range
    margin = 0.1 * (h1 - h0) + 5.0 * ds.gsd_m
    height_range = (h0 - margin, h1 + margin)
    bar.done()

    bar.stage("tie points")
    log.info("matching tie points between %d images", len(images))
    tp = match_images(images, cameras, height_range, max_features=options.max_features, ratio=options.ratio,
                      tolerance_px=options.tolerance_px, max_offset_px=options.max_offset_px,
                      search_px=options.search_px, guided=options.guided)
    if tp.n_points == 0:
        raise AdjustmentError(
            f"{ds.root}: no tie points found between the images (pairs tried: {len(tp.pairs)}); "
            "check that the images overlap and that their cameras are roughly right")
    log.info("%d tie points, %d observations", tp.n_points, tp.n_observations)
    bar.done()
    return tp, height_range


def _anchors(ds: Dataset, cameras: list, tp, options: AdjustOptions):
    """``(HeightPrior or None, anchored count, triangulated points or None)`` from the LOLA shots."""
    from cameras.triangulation import triangulate

    if not (ds.altimetry and options.use_altimetry):
        return None, 0, None
    pts0 = triangulate(cameras, tp.cam_idx, tp.pt_idx, tp.pix)
    radius = options.anchor_radius_m if options.anchor_radius_m is not None else 5.0 * ds.gsd_m
    heights, n_anchor = height_anchors(ds, pts0, radius)
    log.info("%d tie points anchored on LOLA shots within %.1f m", n_anchor, radius)
    return heights, n_anchor, pts0


def _targets(ds: Dataset, cameras: list, suffix: str, cameras_dir: Path | None) -> list:
    """The corrected camera path of each image (absolute); clashes raise or are disambiguated."""
    targets = [_save_path(rec.camera, cam, suffix).resolve() for rec, cam in zip(ds.images, cameras)]
    if cameras_dir is not None:
        targets = [cameras_dir / t.name for t in targets]
        counts = {}
        for t in targets:
            counts[t] = counts.get(t, 0) + 1
        targets = [t.with_name(f"{rec.name}_{t.name}") if counts[t] > 1 else t
                   for rec, t in zip(ds.images, targets)]
    seen = {}
    for rec, t in zip(ds.images, targets):
        if t in seen:
            raise AdjustmentError(
                f"images {seen[t]!r} and {rec.name!r} would both write their corrected camera to {t}; "
                "give each image its own camera file, or pass a cameras folder (cameras_dir)")
        seen[t] = rec.name
    return targets


def _write_outputs(ds, out, targets, cameras, tp, res, options, n_anchor, height_range, t0,
                   write_manifest) -> AdjustResult:
    """Stage every output under a temporary name, then rename them into place (cameras first)."""
    from .outputs import publish

    tmp = out.with_name(f".{out.name}.tmp{os.getpid()}")
    if tmp.exists():
        shutil.rmtree(tmp)
    staged = []  # AtomicFile of each corrected camera outside ``out``
    made_dirs = []
    try:
        tmp.mkdir(parents=True)
        camera_paths = _stage_cameras(ds, out, tmp, targets, res, staged, made_dirs)
        per_image = [_image_report(ds, i, cameras[i], res, camera_paths[i]) for i in range(len(ds.images))]
        for i, rec in enumerate(ds.images):
            sel = tp.cam_idx == i
            if sel.any():
                _plot_residuals(tmp / f"residuals_{rec.name}.png", rec.name, cameras[i], tp.pix[sel],
                                res.residuals_before[sel], res.residuals_after[sel], res.inliers[sel])
        manifest_path = None
        if write_manifest:
            from .dataset import write_manifest as write_scene

            write_scene(tmp, _adjusted_manifest(ds, camera_paths))
            manifest_path = out / "scene.json"
        report = _report(ds, res, tp, options, n_anchor, height_range, t0, manifest_path, per_image)
        (tmp / "bundle_report.json").write_text(json.dumps(report, indent=1, allow_nan=False) + "\n")
        # publish: the cameras beside their final names, then the report folder in one rename
        for target in staged:
            target.commit()
        staged = []
        publish(tmp, out, "bundle-adjust")
    finally:
        for target in staged:
            target.discard()
        if tmp.exists():
            shutil.rmtree(tmp, ignore_errors=True)
        for d in reversed(made_dirs):
            if d.is_dir() and not any(d.iterdir()) and not _inside(d, out):
                d.rmdir()
    return AdjustResult(report=report, cameras=list(res.cameras), camera_paths=camera_paths, out_dir=out,
                        dataset_dir=out if write_manifest else None, bundle=res, tiepoints=tp)


def _stage_cameras(ds, out: Path, tmp: Path, targets: list, res, staged: list, made_dirs: list) -> list:
    """Write each adjusted camera under a temporary name (inside the staged report folder, or
    an :class:`~cameras.files.AtomicFile` beside its target, appended to ``staged``) and check
    that it reads back. Returns the final path of each image's camera (None: not adjusted)."""
    from cameras import load_camera, save_camera

    camera_paths = []
    for i in range(len(ds.images)):
        final = None
        if res.per_camera[i]["adjusted"]:
            final = targets[i]
            inside = _inside(final, out)
            stage = tmp / final.relative_to(out) if inside else final
            if not stage.parent.is_dir():
                made_dirs.extend(p for p in reversed(stage.parents) if not p.exists())
                stage.parent.mkdir(parents=True)
            if not inside:
                staged.append(AtomicFile(final, error_type=OutputError))
                stage = staged[-1].tmp
            save_camera(res.cameras[i], stage)
            load_camera(stage, body=ds.body)  # the corrected camera must read back
        camera_paths.append(final)
    return camera_paths


def _image_report(ds, i: int, camera, res, adjusted_camera) -> dict:
    """The report entry of image ``i``: its status, errors and correction (and its truth errors)."""
    rec, pc = ds.images[i], res.per_camera[i]
    entry = {
        "name": rec.name, "camera": str(rec.camera),
        "adjusted_camera": None if adjusted_camera is None else str(adjusted_camera),
        "status": pc["status"], "n_observations": pc["n_observations"], "n_inliers": pc["n_inliers"],
        "rms_before_px": pc["rms_before"], "median_before_px": pc["median_before"],
        "max_before_px": pc["max_before"], "rms_after_px": pc["rms_after"],
        "median_after_px": pc["median_after"], "max_after_px": pc["max_after"],
        "correction": pc["correction"],
    }
    if rec.true_camera is not None:
        true_cam = ds.load_camera(i, true=True)
        mid_height = 0.5 * sum(ds.altitude_range)
        entry["truth_error_before_px"] = camera_truth_error(camera, true_cam, mid_height)
        entry["truth_error_after_px"] = camera_truth_error(res.cameras[i], true_cam, mid_height)
    return entry


def _report(ds, res, tp, options, n_anchor, height_range, t0, manifest_path, per_image) -> dict:
    """``bundle_report.json``'s content, as plain JSON values (NaN written as null)."""
    opts = asdict(options)
    opts["fix"] = list(options.fix)
    return json_ready({
        "dataset": str(ds.root),
        "rms_before_px": res.rms_before, "rms_after_px": res.rms_after,
        "median_before_px": res.median_before, "median_after_px": res.median_after,
        "max_before_px": res.max_before, "max_after_px": res.max_after,
        "converged": bool(res.converged), "message": res.message,
        "n_observations": res.n_observations, "n_inliers": res.n_inliers,
        "n_points": int(tp.n_points), "n_points_valid": int(res.point_valid.sum()),
        "n_height_anchors": int(n_anchor), "iterations": res.iterations, "outlier_rounds": res.outlier_rounds,
        "seconds_adjustment": res.seconds, "seconds_total": time.perf_counter() - t0,
        "options": opts,
        "height_range_m": list(height_range),
        "manifest": None if manifest_path is None else str(manifest_path),
        "images": per_image,
        "tiepoints": tp.to_dict(),
        "history": res.to_dict()["history"],
    })
