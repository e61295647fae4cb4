"""``lunar-dem bundle-adjust DATASET``: refine a dataset's cameras from tie points.

Reads the dataset (``scene.json``), matches SIFT tie points between overlapping images
(:func:`cameras.tiepoints.match_images`), anchors the tie points' heights on the dataset's LOLA
shots where there are any, runs :func:`cameras.bundle_adjust`, and writes

* a corrected camera file beside each original (``cam.json`` -> ``cam_ba.json``,
  ``img_rpc.txt`` -> ``img_ba_rpc.txt``), of the same kind, loadable by ``load_camera``;
* ``OUT/bundle_report.json``: reprojection errors before and after (overall and per image),
  convergence, observation and inlier counts, the corrections, the tie-point statistics and,
  for a simulated dataset with ``true_camera`` entries, the pixel error of each camera
  against the truth before and after;
* ``OUT/residuals_<image>.png``: the residual vectors of each image, before and after.

Existing outputs are never replaced without ``--overwrite``; the originals are never touched.
"""

from __future__ import annotations

import argparse
import json
import logging
import math
import os
import shutil
import time
from pathlib import Path

import numpy as np

from .common import UsageError, add_common, emit

log = logging.getLogger("lunar-dem.bundle-adjust")

EXAMPLES = """examples:
  lunar-dem bundle-adjust data/small
  lunar-dem bundle-adjust data/small --out data/small_ba --overwrite --json
  lunar-dem bundle-adjust data/nac --drift --position-sigma-m 20 --pointing-sigma-urad 50
"""

#: LOLA shot height uncertainty used for anchoring (m): < 1 m vertical accuracy (Smith et al. 2010)
LOLA_SIGMA_M = 1.0


def add_parser(subparsers, name: str) -> argparse.ArgumentParser:
    p = subparsers.add_parser(
        name,
        help="refine the cameras of a dataset from tie points; report before / after",
        description=(
            "Match tie points between the overlapping images of DATASET, adjust the cameras "
            "(pinhole: rotation and centre; pushbroom: position and attitude offsets; RPC: an "
            "image-space translation) by robust bundle adjustment, and write corrected camera "
            "files beside the originals plus a report and residual plots."
        ),
        epilog=EXAMPLES,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    p.add_argument("dataset", metavar="DATASET", help="dataset directory (with scene.json)")
    p.add_argument("--out", metavar="DIR", help="report folder (default DATASET/bundle_adjust)")
    p.add_argument("--overwrite", action="store_true",
                   help="replace an existing report folder and existing corrected camera files")
    p.add_argument("--suffix", default="_ba", help="added to each corrected camera's file name (default _ba)")
    g = p.add_argument_group("tie points")
    g.add_argument("--max-features", type=int, default=4000, help="SIFT keypoints per image (default 4000)")
    g.add_argument("--ratio", type=float, default=0.8, help="Lowe's ratio test (default 0.8)")
    g.add_argument("--tolerance-px", type=float, default=3.0,
                   help="camera-consistency tolerance across epipolar lines (default 3 px)")
    g.add_argument("--max-offset-px", type=float, default=500.0,
                   help="largest pointing offset between two images accepted (default 500 px)")
    g.add_argument("--search-px", type=float, default=40.0,
                   help="correlation search radius around the predicted position: the relative pointing "
                        "error it tolerates (default 40 px)")
    g.add_argument("--no-correlation", action="store_true",
                   help="SIFT descriptor matches only, no camera-guided correlation matches")
    g = p.add_argument_group("adjustment")
    g.add_argument("--loss", choices=("cauchy", "huber", "soft_l1", "linear"), default="cauchy",
                   help="robust loss (default cauchy)")
    g.add_argument("--loss-scale-px", type=float, default=1.0, help="pixel noise scale of the loss (default 1)")
    g.add_argument("--prior-sigma-px", type=float, default=20.0,
                   help="default prior on every correction parameter, pixels of image motion (default 20)")
    g.add_argument("--pointing-sigma-urad", type=float, default=None,
                   help="prior on attitude / rotation corrections, microradians")
    g.add_argument("--position-sigma-m", type=float, default=None,
                   help="prior on position corrections, metres (default 10 ground sample distances: orbit "
                        "positions are known better than pointing, and a free block would otherwise drift)")
    g.add_argument("--drift", action="store_true", help="pushbroom: also adjust linear drifts of position and attitude")
    g.add_argument("--focal", action="store_true", help="pinhole: also adjust the focal length")
    g.add_argument("--affine", action="store_true", help="RPC: full image-space affine instead of a translation")
    g.add_argument("--fix", action="append", default=[], metavar="IMAGE",
                   help="hold this image's camera as it is (repeatable; an image name)")
    g.add_argument("--no-altimetry", action="store_true", help="do not anchor tie-point heights on LOLA shots")
    g.add_argument("--anchor-radius-m", type=float, default=None,
                   help="LOLA shots within this distance of a tie point set its height and slope (default 5 GSD)")
    add_common(p)
    p.set_defaults(func=run)
    return p


# ---- helpers --------------------------------------------------------------------------------


def adjusted_path(path: Path, suffix: str) -> Path:
    """``cam.json`` -> ``cam<suffix>.json``; ``img_rpc.txt`` -> ``img<suffix>_rpc.txt``."""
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


def _height_anchors(dataset, points, body, radius_m):
    """Heights of tie points from the dataset's LOLA shots within ``radius_m``.

    Where four or more shots are near, their least-squares plane gives the height and the slope
    at the tie point (so the anchor also holds the block in plan on sloping ground) and its
    misfit adds to the LOLA uncertainty; otherwise their mean height, with no slope.
    """
    from scipy.spatial import cKDTree

    from cameras.bundle import HeightPrior
    from dem.altimetry import read_altimetry

    lon_all, lat_all, h_all = [], [], []
    for path in dataset.altimetry:
        shots = read_altimetry(path, body=body)
        lon_all.append(np.asarray(shots.lon, dtype=np.float64))
        lat_all.append(np.asarray(shots.lat, dtype=np.float64))
        h_all.append(np.asarray(shots.height_m, dtype=np.float64))
    if not lon_all:
        return None, 0
    frame = dataset.frame
    lon, lat, h = (np.concatenate(v) for v in (lon_all, lat_all, h_all))
    ok = np.isfinite(lon) & np.isfinite(lat) & np.isfinite(h)
    enu = frame.lonlat_to_local(lon[ok], lat[ok], h[ok])
    h = h[ok]
    if h.size == 0:
        return None, 0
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


def _camera_truth_error(cam, true_cam, dataset, n: int = 21) -> float:
    """RMS pixel distance between two cameras' projections of a ground grid over the image."""
    from cameras.triangulation import intersect_surface

    u = (np.arange(n) + 0.5) / n
    cc, rr = np.meshgrid(u * true_cam.width, u * true_cam.height)
    o, d = true_cam.rays(np.stack([cc.ravel(), rr.ravel()], axis=-1))
    h = 0.5 * sum(dataset.altitude_range)
    g = intersect_surface(o, d, true_cam.body, h)
    q0 = true_cam.project(g)
    q1 = cam.project(g)
    e = np.linalg.norm(q1 - q0, axis=1)
    e = e[np.isfinite(e)]
    return float(np.sqrt(np.mean(e * e))) if e.size else float("nan")


def _plot_residuals(path: Path, name: str, camera, pix, before, after, inliers):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, 2, figsize=(11, 5.2), sharex=True, sharey=True)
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
    plt.close(fig)


# ---- the command ----------------------------------------------------------------------------


def run(args) -> int:
    from cameras import bundle_adjust, load_camera, save_camera
    from cameras.tiepoints import match_images
    from cameras.triangulation import triangulate
    from lunar_satnerf.dataset import load_dataset

    t0 = time.perf_counter()
    for opt in ("max_features",):
        if getattr(args, opt) <= 0:
            raise UsageError(f"--{opt.replace('_', '-')} must be positive, got {getattr(args, opt)}")
    for opt in ("ratio", "tolerance_px", "loss_scale_px", "prior_sigma_px", "max_offset_px", "search_px"):
        v = getattr(args, opt)
        if not (math.isfinite(v) and v > 0):
            raise UsageError(f"--{opt.replace('_', '-')} must be a positive number, got {v}")
    for opt in ("anchor_radius_m", "pointing_sigma_urad", "position_sigma_m"):
        v = getattr(args, opt)
        if v is not None and not (math.isfinite(v) and v > 0):
            raise UsageError(f"--{opt.replace('_', '-')} must be a positive number, got {v}")
    if not args.suffix or "/" in args.suffix or os.sep in args.suffix:
        raise UsageError(f"--suffix {args.suffix!r}: give a non-empty file-name suffix without a path separator")
    ds = load_dataset(args.dataset)
    out = Path(args.out) if args.out else ds.root / "bundle_adjust"
    if out.exists() and not args.overwrite:
        raise UsageError(f"output folder {out} exists; pass --overwrite to replace it or choose another --out")
    names = [rec.name for rec in ds.images]
    fixed = []
    for f in args.fix:
        if f not in names:
            raise UsageError(f"--fix {f!r}: no such image; the dataset's images are {', '.join(names)}")
        fixed.append(names.index(f))
    if len(ds.images) < 2:
        raise UsageError(f"{ds.root}: bundle adjustment needs at least two images, the dataset has {len(ds.images)}")

    cameras = [ds.load_camera(i) for i in range(len(ds.images))]
    targets = [_save_path(rec.camera, cam, args.suffix) for rec, cam in zip(ds.images, cameras)]
    for rec, tgt in zip(ds.images, targets):
        if tgt.resolve() == rec.camera.resolve():
            raise UsageError(f"{tgt}: the corrected camera would replace the original; choose another --suffix")
        if tgt.exists() and not args.overwrite:
            raise UsageError(f"{tgt} exists (a corrected camera of an earlier run); pass --overwrite to replace it")
    images = [ds.load_image(i, check_camera=cameras[i]) for i in range(len(ds.images))]
    h0, h1 = ds.altitude_range
    margin = 0.1 * (h1 - h0) + 5.0 * ds.gsd_m
    height_range = (h0 - margin, h1 + margin)

    log.info("matching tie points between %d images", len(images))
    tp = match_images(images, cameras, height_range, max_features=args.max_features, ratio=args.ratio,
                      tolerance_px=args.tolerance_px, max_offset_px=args.max_offset_px, search_px=args.search_px,
                      guided=not args.no_correlation)
    if tp.n_points == 0:
        raise UsageError(f"{ds.root}: no tie points found between the images (pairs tried: {len(tp.pairs)}); "
                         "check that the images overlap and that their cameras are roughly right")
    log.info("%d tie points, %d observations", tp.n_points, tp.n_observations)

    heights, n_anchor = None, 0
    if ds.altimetry and not args.no_altimetry:
        pts0 = triangulate(cameras, tp.cam_idx, tp.pt_idx, tp.pix)
        radius = args.anchor_radius_m if args.anchor_radius_m is not None else 5.0 * ds.gsd_m
        heights, n_anchor = _height_anchors(ds, pts0, ds.body, radius)
        log.info("%d tie points anchored on LOLA shots within %.1f m", n_anchor, radius)
    else:
        pts0 = None
    res = bundle_adjust(
        cameras, tp.cam_idx, tp.pt_idx, tp.pix, pts0, fixed=fixed, loss=args.loss,
        loss_scale_px=args.loss_scale_px, prior_sigma_px=args.prior_sigma_px,
        pointing_sigma_rad=None if args.pointing_sigma_urad is None else 1e-6 * args.pointing_sigma_urad,
        position_sigma_m=args.position_sigma_m if args.position_sigma_m is not None else 10.0 * ds.gsd_m,
        adjust_focal=args.focal, adjust_drift=args.drift,
        rpc_affine=args.affine, heights=heights)

    # write into a temporary folder, then rename: a failure leaves nothing half-written
    tmp = out.with_name(f".{out.name}.tmp{os.getpid()}")
    if tmp.exists():
        shutil.rmtree(tmp)
    tmp.mkdir(parents=True)
    try:
        per_image = []
        for i, rec in enumerate(ds.images):
            cam = res.cameras[i]
            pc = res.per_camera[i]
            written = None
            if pc["adjusted"]:
                written = save_camera(cam, targets[i])
                load_camera(written, body=ds.body)  # the corrected camera must read back
            sel = tp.cam_idx == i
            entry = {
                "name": rec.name, "camera": str(rec.camera), "adjusted_camera": None if written is None else str(written),
                "status": pc["status"], "n_observations": pc["n_observations"], "n_inliers": pc["n_inliers"],
                "rms_before_px": pc["rms_before"], "median_before_px": pc["median_before"],
                "max_before_px": pc["max_before"], "rms_after_px": pc["rms_after"],
                "median_after_px": pc["median_after"], "max_after_px": pc["max_after"],
                "correction": pc["correction"],
            }
            if rec.true_camera is not None:
                true_cam = ds.load_camera(i, true=True)
                entry["truth_error_before_px"] = _camera_truth_error(cameras[i], true_cam, ds)
                entry["truth_error_after_px"] = _camera_truth_error(cam, true_cam, ds)
            per_image.append(entry)
            if sel.any():
                _plot_residuals(tmp / f"residuals_{rec.name}.png", rec.name, cameras[i], tp.pix[sel],
                                res.residuals_before[sel], res.residuals_after[sel], res.inliers[sel])
        summary = res.to_dict()
        report = {
            "dataset": str(ds.root),
            "rms_before_px": res.rms_before, "rms_after_px": res.rms_after,
            "median_before_px": res.median_before, "median_after_px": res.median_after,
            "max_before_px": res.max_before, "max_after_px": res.max_after,
            "converged": bool(res.converged), "message": res.message,
            "n_observations": res.n_observations, "n_inliers": res.n_inliers,
            "n_points": int(tp.n_points), "n_points_valid": int(res.point_valid.sum()),
            "n_height_anchors": int(n_anchor), "iterations": res.iterations, "outlier_rounds": res.outlier_rounds,
            "seconds_adjustment": res.seconds, "seconds_total": time.perf_counter() - t0,
            "options": {k: getattr(args, k) for k in (
                "max_features", "ratio", "tolerance_px", "max_offset_px", "search_px", "no_correlation", "loss", "loss_scale_px", "prior_sigma_px",
                "pointing_sigma_urad", "position_sigma_m", "drift", "focal", "affine", "fix", "no_altimetry", "suffix")},
            "height_range_m": list(height_range),
            "images": per_image,
            "tiepoints": tp.to_dict(),
            "history": summary["history"],
        }
        report = _finite_or_null(report)
        (tmp / "bundle_report.json").write_text(json.dumps(report, indent=1, allow_nan=False) + "\n")
        if out.exists():
            shutil.rmtree(out) if out.is_dir() else out.unlink()
        os.replace(tmp, out)
    finally:
        if tmp.exists():
            shutil.rmtree(tmp, ignore_errors=True)
    report["report"] = str(out / "bundle_report.json")
    text = (f"{res.n_inliers}/{res.n_observations} observations kept; reprojection RMS "
            f"{res.rms_before:.3f} px -> {res.rms_after:.3f} px ({'converged' if res.converged else res.message}); "
            f"report in {out}")
    emit(args, report, text)
    return 0


def _finite_or_null(obj):
    """The report as plain JSON values: arrays to lists, NaN and infinities to null."""
    if isinstance(obj, dict):
        return {str(k): _finite_or_null(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [_finite_or_null(v) for v in obj]
    if isinstance(obj, np.ndarray):
        return _finite_or_null(obj.tolist())
    if isinstance(obj, (bool, np.bool_)):
        return bool(obj)
    if isinstance(obj, (int, np.integer)):
        return int(obj)
    if isinstance(obj, (float, np.floating)):
        return float(obj) if math.isfinite(obj) else None
    if obj is None or isinstance(obj, str):
        return obj
    return str(obj)
