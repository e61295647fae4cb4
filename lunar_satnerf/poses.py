"""Camera poses from the images alone: COLMAP through pycolmap, registered to the dataset's frame.

The seed paper trains its fields on poses estimated with COLMAP as well as on the renderer's true
poses. :func:`estimate_poses` does the same for any dataset of pinhole (frame) images:

1. **Images.** Each image (I/F) is stretched between its 0.5 and 99.5 percentiles to 8 bits, the
   form COLMAP's SIFT reads.
2. **Features and matches** (``pycolmap.extract_features``, ``pycolmap.match_exhaustive``):
   SIFT on every image with a low peak threshold (lunar images are low in contrast), every pair
   matched and verified geometrically. The intrinsics are the dataset cameras' ``K`` (and Brown
   distortion), COLMAP ``PINHOLE`` / ``OPENCV`` cameras whose principal point needs no shift: COLMAP
   also puts the centre of the top-left pixel at (0.5, 0.5). With ``intrinsics="refine"`` the
   bundle adjustment refines focal length and principal point too.
3. **Mapping**, in COLMAP's own frame, up to a similarity: its incremental mapper
   (``pycolmap.incremental_mapping``), or, for near-orthographic views (``mapper="affine"``, and
   ``auto`` below :data:`AFFINE_FOV_DEG`), an affine factorisation of the tracks every view sees
   whose cameras COLMAP's point triangulator and bundle adjuster then refine
   (:mod:`lunar_satnerf.affine_sfm`: one pair of near-affine views does not fix its relative
   pose, all of them together do). Either way COLMAP's guard on focal length / image size is
   widened to the known cameras' own (:func:`focal_length_ratio_bound`).
4. **Registration.** The similarity ``x = s Q y + T`` that best maps the estimated camera centres
   ``y_i`` onto the centres ``x_i`` of the dataset's cameras (in the site's East-North-Up frame,
   metres), in the least-squares sense of Umeyama (1991) -- as nerfstudio aligns a COLMAP scene:

   .. math::

       \\Sigma = \\frac{1}{n} \\sum_i (x_i - \\bar x)(y_i - \\bar y)^T = U D V^T, \\quad
       Q = U S V^T, \\quad s = \\frac{\\operatorname{tr}(D S)}{\\sigma_y^2}, \\quad
       T = \\bar x - s Q \\bar y

   with ``S = diag(1, 1, det(U V^T))``. A camera of COLMAP's frame, ``x_c = R_c y + t_c``, becomes
   ``R = R_c Q^T`` (local frame) with centre ``s Q C_c + T``, then body-fixed through the frame.
5. **Report** per image: registered or not, rotation error (degrees, the angle of
   ``R_est R_ref^T``), centre error (metres and ground sample distances) against the camera it
   replaces, its mean reprojection error (pixels) and number of points; images COLMAP could not
   register are reported and left out of the new dataset, never guessed.

The new dataset is the old one (images, altimetry, truth copied) with the estimated cameras; for a
simulated dataset each image's ``true_camera`` is the camera the renderer used, so pose errors
and the true-pose build stay at hand. Failure modes raise :class:`PoseError` (a
:class:`~lunar_satnerf.errors.SatNerfError`): too few images, no matched pairs (sun directions too
different or texture too low), a reconstruction split into pieces, centres too close to a line
to fix the similarity.

pycolmap is an optional dependency (``pip install lunar-satnerf[poses]``); import it through
:func:`load_pycolmap`, never before OpenImageIO (its wheel's zlib symbols then break image
writing: see there).
"""

from __future__ import annotations

import json
import logging
import math
import shutil
import tempfile
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np

from .errors import SatNerfError
from .staging import staged_folder

__all__ = ["PoseOptions", "PoseResult", "PoseError", "estimate_poses", "umeyama", "rotation_angle_deg",
           "pose_errors", "load_pycolmap", "focal_length_ratio_bound", "field_of_view_deg", "resolve_mapper",
           "AFFINE_FOV_DEG"]

log = logging.getLogger("lunar_satnerf.poses")

#: the smallest number of images a reconstruction is attempted from
MIN_IMAGES = 3

#: widest field of view (degrees) at which ``mapper="auto"`` starts from an affine factorisation:
#: below it perspective shifts the image by under a hundredth of its own size, and one pair of
#: views no longer fixes its relative pose (the seed's orbital ring, 0.033 deg: COLMAP's mapper
#: converged to a ring 1-5 deg and ~20 km off at 1 px of reprojection error)
AFFINE_FOV_DEG = 0.5


class PoseError(SatNerfError):
    """Poses cannot be estimated from the images: too few, unmatched, or a split reconstruction."""


@dataclass(frozen=True)
class PoseOptions:
    """How :func:`estimate_poses` runs COLMAP; each field is a ``lunar-dem poses`` option."""

    #: pose estimator (only ``colmap``)
    method: str = "colmap"
    #: how COLMAP's reconstruction starts: ``incremental`` (its mapper, from one pair of views),
    #: ``affine`` (an affine factorisation of the tracks seen in every view, then COLMAP's point
    #: triangulator and bundle adjuster: :mod:`lunar_satnerf.affine_sfm`), or ``auto``: affine
    #: where the cameras' field of view is below ``AFFINE_FOV_DEG`` (orbital frame cameras)
    mapper: str = "auto"
    #: ``known``: the dataset cameras' intrinsics, held fixed; ``refine``: refined by the bundle adjustment
    intrinsics: str = "known"
    #: SIFT peak threshold (COLMAP's default 0.0067 finds ~100 features in a 256 px lunar image, 0.002 ~550)
    peak_threshold: float = 0.002
    #: most SIFT features per image
    max_features: int = 8192
    #: fewest verified matches for an image pair to count
    min_matches: int = 15
    #: seed of COLMAP's random choices (RANSAC, initial pair)
    seed: int = 0
    #: CPU threads (-1: all)
    threads: int = -1
    #: replace an existing output directory
    overwrite: bool = False

    def check(self) -> None:
        if self.method != "colmap":
            raise PoseError(f"unknown pose method {self.method!r}; use colmap")
        if self.mapper not in ("auto", "incremental", "affine"):
            raise PoseError(f"mapper must be 'auto', 'incremental' or 'affine', got {self.mapper!r}")
        if self.intrinsics not in ("known", "refine"):
            raise PoseError(f"intrinsics must be 'known' or 'refine', got {self.intrinsics!r}")
        if not (0.0 < self.peak_threshold < 1.0 and self.max_features >= 100 and self.min_matches >= 5):
            raise PoseError(f"peak_threshold must lie in (0, 1), max_features >= 100, min_matches >= 5; got "
                            f"{self.peak_threshold}, {self.max_features}, {self.min_matches}")


@dataclass
class PoseResult:
    """What :func:`estimate_poses` wrote: the new dataset and the report (also ``poses_report.json``)."""

    dataset_dir: Path
    report: dict
    cameras: dict = field(default_factory=dict)


# ---- geometry ----------------------------------------------------------------------------------


def umeyama(src, dst, with_scale: bool = True) -> tuple[float, np.ndarray, np.ndarray]:
    """``(s, Q, T)`` minimising ``sum |dst_i - (s Q src_i + T)|^2`` (Umeyama 1991; module docstring).

    ``src``, ``dst``: ``(n, 3)`` float64, ``n >= 3`` points not on one line. Raises
    :class:`PoseError` for fewer points or a degenerate (collinear) set.

    >>> q = np.array([[0.0, -1, 0], [1, 0, 0], [0, 0, 1]])
    >>> y = np.array([[0.0, 0, 0], [1, 0, 0], [0, 2, 0], [0, 0, 3]])
    >>> s, Q, T = umeyama(y, 2.0 * y @ q.T + [5.0, 6.0, 7.0])
    >>> round(s, 12), bool(np.allclose(Q, q)), T.round(12).tolist()
    (2.0, True, [5.0, 6.0, 7.0])
    """
    src = np.asarray(src, dtype=np.float64)
    dst = np.asarray(dst, dtype=np.float64)
    if src.shape != dst.shape or src.ndim != 2 or src.shape[1] != 3 or src.shape[0] < 3:
        raise PoseError(f"a similarity needs >= 3 pairs of 3-D points, got shapes {src.shape} and {dst.shape}")
    ms, md = src.mean(axis=0), dst.mean(axis=0)
    a, b = src - ms, dst - md
    var = float(np.mean(np.sum(a * a, axis=1)))
    u, d, vt = np.linalg.svd(b.T @ a / len(src))
    if var == 0.0 or d[1] <= 1e-9 * d[0]:
        raise PoseError("the camera centres lie (nearly) on one line: the similarity to the dataset's frame is "
                        "undetermined; use views from more directions")
    sign = np.ones(3)
    sign[2] = np.sign(np.linalg.det(u @ vt)) or 1.0
    q = (u * sign) @ vt
    s = float(np.sum(d * sign) / var) if with_scale else 1.0
    return s, q, md - s * q @ ms


def rotation_angle_deg(r_a, r_b) -> float:
    """The angle of the rotation ``R_a R_b^T`` in degrees (0 for equal rotations), stable near 0."""
    d = np.asarray(r_a) @ np.asarray(r_b).T
    # atan2 of |axis| against the trace: accurate for tiny angles where arccos is not
    sin = 0.5 * np.linalg.norm([d[2, 1] - d[1, 2], d[0, 2] - d[2, 0], d[1, 0] - d[0, 1]])
    cos = 0.5 * (np.trace(d) - 1.0)
    return math.degrees(math.atan2(sin, cos))


def pose_errors(estimated, reference, gsd_m: float) -> dict:
    """Rotation (degrees) and centre (metres, GSD) errors of one pinhole camera against another."""
    centre = float(np.linalg.norm(estimated.center - reference.center))
    return {"rotation_error_deg": rotation_angle_deg(estimated.R, reference.R), "centre_error_m": centre,
            "centre_error_gsd": centre / gsd_m}


# ---- COLMAP ------------------------------------------------------------------------------------


def load_pycolmap():
    """Import pycolmap safely beside OpenImageIO; :class:`PoseError` naming the install if missing.

    pycolmap 4.2's wheel links zlib-ng into its extension *and* exports its ``deflate*``
    symbols; when it loads the system ``libz.so.1`` first, that library's internal calls bind to
    the zlib-ng copies and the next compressed image OpenImageIO writes aborts the process
    (``free(): invalid pointer`` in ``deflateEnd``). Loading zlib and OpenImageIO before pycolmap
    lets ``libz.so.1`` bind to itself. Import pycolmap through this function.
    """
    import zlib  # noqa: F401  (binds libz.so.1 to itself before pycolmap can claim its symbols)

    import OpenImageIO  # noqa: F401

    try:
        import pycolmap
    except ImportError:
        raise PoseError("pose estimation needs pycolmap: pip install 'lunar-satnerf[poses]' "
                        "(or pip install pycolmap)") from None
    return pycolmap


def _eight_bit(img: np.ndarray) -> np.ndarray:
    ok = np.isfinite(img)
    if not ok.any():
        return np.zeros(img.shape, dtype=np.uint8)
    lo, hi = np.percentile(img[ok], [0.5, 99.5])
    scaled = (np.where(ok, img, lo) - lo) / max(hi - lo, 1e-12) * 255.0 + 0.5
    return np.clip(scaled, 0.0, 255.0).astype(np.uint8)


def _colmap_camera(cam) -> tuple[str, str]:
    """COLMAP camera model and parameter string of our pinhole camera (no principal-point shift)."""
    k = cam.K
    params = [k[0, 0], k[1, 1], k[0, 2], k[1, 2]]
    if cam.distortion is None:
        return "PINHOLE", ",".join(repr(float(v)) for v in params)
    return "OPENCV", ",".join(repr(float(v)) for v in params + cam.distortion.to_list())


def _features_and_matches(pc, ds, cams, work: Path, opts: PoseOptions) -> None:
    from .imageio import write_image

    images = work / "images"
    images.mkdir()
    groups: dict[tuple[str, str], list[str]] = {}
    for i, rec in enumerate(ds.images):
        name = f"{i:04d}.png"
        write_image(images / name, _eight_bit(ds.load_image(i, check_camera=cams[i])))
        groups.setdefault(_colmap_camera(cams[i]), []).append(name)
    extraction = pc.FeatureExtractionOptions()
    extraction.num_threads = opts.threads
    extraction.sift.peak_threshold = opts.peak_threshold
    extraction.sift.max_num_features = opts.max_features
    for (model, params), names in groups.items():
        reader = pc.ImageReaderOptions()
        reader.camera_model, reader.camera_params = model, params
        pc.extract_features(work / "db.db", images, image_names=names, camera_mode=pc.CameraMode.SINGLE,
                            reader_options=reader, extraction_options=extraction, device=pc.Device.cpu)
    matching = pc.FeatureMatchingOptions()
    matching.num_threads = opts.threads
    verification = pc.TwoViewGeometryOptions()
    verification.min_num_inliers = opts.min_matches
    verification.ransac.random_seed = opts.seed
    pc.match_exhaustive(work / "db.db", matching_options=matching, verification_options=verification,
                        device=pc.Device.cpu)


def _match_statistics(pc, work: Path, min_matches: int) -> dict:
    """Keypoints per image and the image pairs whose verified geometry keeps ``min_matches`` inliers
    (the database holds a geometry row, possibly empty, for every pair tried)."""
    with pc.Database.open(work / "db.db") as db:
        n = db.num_images()
        _, geometries = db.read_two_view_geometries()
        inliers = [len(g.inlier_matches) for g in geometries]
        return {"keypoints": [int(db.num_keypoints_for_image(i)) for i in range(1, n + 1)],
                "verified_pairs": sum(k >= min_matches for k in inliers), "inlier_matches": int(sum(inliers))}


def _sun_spread(ds) -> str:
    suns = np.stack([r.sun_direction for r in ds.images])
    spread = float(np.degrees(np.arccos(np.clip(suns @ suns.T, -1.0, 1.0).min())))
    return f"up to {spread:.0f} deg apart" if spread >= 0.5 else "here every view has the same sun"


def focal_length_ratio_bound(cams) -> float:
    """The bound COLMAP's mapper needs on focal length / image size for these cameras.

    COLMAP treats a camera whose ``f / max(w, h)`` lies outside ``[0.1, 10]`` as "bogus" (a guard
    against runaway self-calibration) and neither starts nor continues a reconstruction with it;
    an orbital frame camera is far outside (the seed paper's ring: 2 055 674 px over 1200 px =
    1713), so every initial pair "triangulated no point". The intrinsics here are known, so the
    bound is widened to twice the cameras' own ratio (never below COLMAP's 10)."""
    ratios = [max(float(c.K[0, 0]), float(c.K[1, 1])) / max(int(c.width), int(c.height)) for c in cams]
    return max(10.0, 2.0 * max(ratios))


def _reconstruct(pc, ds, cams, work: Path, opts: PoseOptions):
    stats = _match_statistics(pc, work, opts.min_matches)
    if stats["verified_pairs"] == 0:
        raise PoseError(
            f"no image pair of {ds.root.name} matched: the sun directions are too different ({_sun_spread(ds)}) "
            f"or the texture too low for SIFT (keypoints per image: {stats['keypoints']}); use overlapping images "
            "under similar suns (simulate --sun AZ,EL), larger images, or a lower --peak-threshold")
    mapping = _mapping_options(pc, cams, opts)
    (work / "sparse").mkdir()
    if resolve_mapper(opts.mapper, cams) == "affine":
        return _affine_reconstruction(pc, ds, cams, work, opts, mapping), stats
    models = pc.incremental_mapping(work / "db.db", work / "images", work / "sparse", mapping)
    sizes = sorted((int(m.num_reg_images()) for m in models.values()), reverse=True)
    if not sizes:
        raise PoseError(f"COLMAP matched {stats['verified_pairs']} image pairs but could not start a "
                        "reconstruction from them: too few matches per pair (texture too low, or sun directions "
                        f"too different: {_sun_spread(ds)}); use more, larger, overlapping views under similar suns")
    if len(sizes) > 1:
        raise PoseError(f"the reconstruction split into {len(sizes)} pieces of {sizes} images that share no "
                        "points, so they cannot be placed in one frame; add views that overlap both groups")
    return next(iter(models.values())), stats


def field_of_view_deg(cam) -> float:
    """A pinhole camera's widest field of view, degrees."""
    return math.degrees(2.0 * max(math.atan(0.5 * int(cam.width) / float(cam.K[0, 0])),
                                  math.atan(0.5 * int(cam.height) / float(cam.K[1, 1]))))


def resolve_mapper(mapper: str, cams) -> str:
    """``incremental`` or ``affine`` for these cameras (``auto``: :data:`AFFINE_FOV_DEG`)."""
    if mapper != "auto":
        return mapper
    return "affine" if max(field_of_view_deg(c) for c in cams) < AFFINE_FOV_DEG else "incremental"


def _mapping_options(pc, cams, opts: PoseOptions):
    mapping = pc.IncrementalPipelineOptions()
    mapping.num_threads = opts.threads
    mapping.random_seed = opts.seed
    mapping.min_model_size = MIN_IMAGES
    mapping.min_num_matches = opts.min_matches
    mapping.max_focal_length_ratio = focal_length_ratio_bound(cams)
    refine = opts.intrinsics == "refine"
    mapping.ba_refine_focal_length = refine
    mapping.ba_refine_principal_point = refine
    mapping.ba_refine_extra_params = refine
    return mapping


def _looks_at_site(views, ds, cams) -> float:
    """Mean cosine between each camera's optical axis and its direction to the site once its
    centres are registered to the dataset's (the wrong mirror image looks away: -1)."""
    centres = np.stack([-r.T @ t for r, t in views])
    ref = np.stack([ds.frame.to_local(c.center) for c in cams])
    s, q, t = umeyama(centres, ref)
    cos = []
    for (r, _), c in zip(views, centres):
        axis = (r @ q.T)[2]
        placed = s * q @ c + t
        cos.append(float(axis @ (-placed) / np.linalg.norm(placed)))
    return float(np.mean(cos))


def _affine_reconstruction(pc, ds, cams, work: Path, opts: PoseOptions, mapping):
    """COLMAP's points and bundle adjustment from the affine factorisation's cameras."""
    from .affine_sfm import AffineError, affine_cameras, complete_tracks, database_tracks, factorise

    ids, keypoints, tracks = database_tracks(pc, work / "db.db")
    db = pc.Database.open(str(work / "db.db"))
    try:
        images = {int(im.image_id): im for im in db.read_all_images()}
        db_cams = db.read_all_cameras()
    finally:
        db.close()
    index = [int(Path(images[i].name).stem) for i in ids]
    try:
        motion, _, centroids = factorise(complete_tracks(keypoints, tracks))
    except AffineError as exc:
        raise PoseError(f"COLMAP's matches give no affine reconstruction: {exc}") from None
    K = np.stack([cams[i].K for i in index])
    ordered = [cams[i] for i in index]
    views = max(affine_cameras(motion, centroids, K), key=lambda v: _looks_at_site(v, ds, ordered))
    rec = pc.Reconstruction()
    for cam in db_cams:
        rec.add_camera_with_trivial_rig(cam)
    for i, kp, (rot, t) in zip(ids, keypoints, views):
        im = images[i]
        rec.add_image_with_trivial_frame(pc.Image(name=im.name, keypoints=kp, camera_id=im.camera_id, image_id=i),
                                         pc.Rigid3d(pc.Rotation3d(rot), t))
    rec = pc.triangulate_points(rec, work / "db.db", work / "images", work / "sparse", options=mapping)
    ba = pc.BundleAdjustmentOptions()
    ba.refine_focal_length = ba.refine_principal_point = ba.refine_extra_params = opts.intrinsics == "refine"
    for _ in range(2):
        pc.bundle_adjustment(rec, ba)
    if rec.num_points3D() == 0:
        raise PoseError("COLMAP triangulated no point from the affine factorisation's cameras: the matches do not "
                        "fit one rigid scene")
    return rec


def _image_reprojection(image, rec) -> tuple[float | None, int]:
    errs = []
    for p2 in image.points2D:
        if p2.has_point3D():
            proj = image.project_point(rec.point3D(p2.point3D_id).xyz)
            if proj is not None:
                errs.append(float(np.linalg.norm(np.asarray(proj) - np.asarray(p2.xy))))
    return (float(np.mean(errs)) if errs else None), len(errs)


def _registered_cameras(pc, rec, ds, cams):
    """``{index: (PinholeCamera, reprojection_px, n_points)}`` in the dataset's frame, and the similarity."""
    from cameras import PinholeCamera

    frame = ds.frame
    found = {int(Path(im.name).stem): im for im in rec.images.values() if im.has_pose}
    idx = sorted(found)
    if len(idx) < MIN_IMAGES:
        raise PoseError(f"COLMAP registered only {len(idx)} images; at least {MIN_IMAGES} are needed to place "
                        "the reconstruction in the dataset's frame")
    est = np.stack([found[i].projection_center() for i in idx])
    ref = np.stack([frame.to_local(cams[i].center) for i in idx])
    s, q, t = umeyama(est, ref)
    out = {}
    for i in idx:
        im = found[i]
        pose = im.cam_from_world()
        r_local = np.asarray(pose.rotation.matrix()) @ q.T
        rot = r_local @ frame.rotation
        centre = frame.to_body(s * q @ np.asarray(im.projection_center()) + t)
        colmap_cam = rec.camera(im.camera_id)
        K = np.asarray(colmap_cam.calibration_matrix(), dtype=np.float64)
        dist = None
        if colmap_cam.model_name == "OPENCV":
            dist = [float(v) for v in colmap_cam.params[4:8]]
        cam = PinholeCamera(K, rot, -rot @ centre, cams[i].width, cams[i].height, distortion=dist, body=ds.body)
        out[i] = (cam, *_image_reprojection(im, rec))
    residual = np.linalg.norm(ref - (s * est @ q.T + t), axis=1)
    return out, {"scale": s, "rotation": q.tolist(), "translation_m": t.tolist(),
                 "centre_residual_rms_m": float(np.sqrt(np.mean(residual ** 2)))}


# ---- the dataset -------------------------------------------------------------------------------


def _reference_cameras(ds) -> list:
    from cameras import PinholeCamera

    cams = []
    for i, rec in enumerate(ds.images):
        cam = ds.load_camera(i)
        if not isinstance(cam, PinholeCamera):
            raise PoseError(f"image {rec.name!r} has a {cam.kind} camera; COLMAP estimates frame (pinhole) cameras "
                            "only: simulate with --sensor pinhole or give pinhole camera files")
        cams.append(cam)
    if len(cams) < MIN_IMAGES:
        raise PoseError(f"{ds.root} has {len(cams)} images; pose estimation needs at least {MIN_IMAGES} "
                        "overlapping views")
    return cams


def _report(ds, cams, registered, similarity, stats, opts: PoseOptions) -> dict:
    rows = []
    true_cams = [ds.load_camera(i, true=True) for i in range(len(ds.images))]
    for i, rec in enumerate(ds.images):
        row = {"name": rec.name, "registered": i in registered}
        if i in registered:
            cam, reproj, n_pts = registered[i]
            row.update(pose_errors(cam, cams[i], ds.gsd_m), reprojection_px=reproj, points=n_pts)
            if rec.true_camera is not None:
                row["vs_true"] = pose_errors(cam, true_cams[i], ds.gsd_m)
        rows.append(row)
    reg = [r for r in rows if r["registered"]]

    def worst(key):
        return max(r[key] for r in reg)

    return {"method": opts.method, "mapper": resolve_mapper(opts.mapper, cams), "options": asdict(opts), "dataset": str(ds.root), "gsd_m": ds.gsd_m,
            "images": rows, "registered": len(reg), "total": len(rows),
            "max_rotation_error_deg": worst("rotation_error_deg"), "max_centre_error_m": worst("centre_error_m"),
            "max_centre_error_gsd": worst("centre_error_gsd"),
            "mean_reprojection_px": float(np.mean([r["reprojection_px"] for r in reg if r["reprojection_px"]])),
            "similarity": similarity, "matching": stats}


def _write_dataset(ds, registered: dict, report: dict, tmp: Path) -> None:
    from cameras import save_camera

    from .dataset import write_manifest

    manifest = json.loads(json.dumps(ds.manifest))
    for sub in ("images", "altimetry", "truth"):
        if (ds.root / sub).is_dir():
            shutil.copytree(ds.root / sub, tmp / sub)
    (tmp / "cameras").mkdir()
    entries = []
    for i, entry in enumerate(manifest["images"]):
        if i not in registered:
            continue
        name = ds.images[i].name
        rel = f"cameras/{name}_colmap.json"
        save_camera(registered[i][0], tmp / rel)
        true_src = ds.images[i].true_camera or (ds.images[i].camera if ds.truth else None)
        entry = dict(entry, camera=rel)
        entry.pop("true_camera", None)
        if true_src is not None:
            entry["true_camera"] = f"cameras/{name}_true.json"
            shutil.copy2(true_src, tmp / entry["true_camera"])
        entries.append(entry)
    manifest["images"] = entries
    manifest["generator"] = {"software": "lunar-satnerf", "command": "poses", "method": report["method"],
                             "source": str(ds.root), "source_generator": manifest.get("generator")}
    (tmp / "poses_report.json").write_text(json.dumps(report, indent=2) + "\n")
    write_manifest(tmp, manifest)


def estimate_poses(dataset_dir, out_dir, options: PoseOptions | None = None, **changes) -> PoseResult:
    """Estimate every image's pinhole pose with COLMAP and write a dataset with those cameras.

    Parameters
    ----------
    dataset_dir:
        A dataset directory of pinhole images (``docs/formats.md``); its cameras give the
        intrinsics and, through their centres, the frame the estimate is registered to.
    out_dir:
        The new dataset directory (refused if it exists, unless ``overwrite``).
    options:
        :class:`PoseOptions`; keyword ``changes`` replace its fields.

    Returns
    -------
    :class:`PoseResult`; its ``report`` (``poses_report.json`` in the new dataset) lists per image
    ``registered``, ``rotation_error_deg``, ``centre_error_m``, ``centre_error_gsd``,
    ``reprojection_px`` and ``points`` (and ``vs_true``: the same against the renderer's camera
    where the dataset has one), the worst errors, the similarity and the matching statistics.

    Raises
    ------
    PoseError
        Too few images, non-pinhole cameras, no matches, a split reconstruction, no pycolmap.
    OutputError
        ``out_dir`` exists.
    """
    from dataclasses import replace

    from .dataset import load_dataset

    opts = replace(options or PoseOptions(), **changes)
    opts.check()
    out = Path(out_dir)
    ds = load_dataset(dataset_dir)
    cams = _reference_cameras(ds)
    pc = load_pycolmap()
    pc.set_random_seed(opts.seed)
    with staged_folder(out, opts.overwrite, subcommand="poses", inputs=[ds.root]) as tmp:
        work = Path(tempfile.mkdtemp(prefix="colmap-", dir=tmp))
        _features_and_matches(pc, ds, cams, work, opts)
        rec, stats = _reconstruct(pc, ds, cams, work, opts)
        stats.update(points=int(rec.num_points3D()), mean_reprojection_px=float(rec.compute_mean_reprojection_error()))
        registered, similarity = _registered_cameras(pc, rec, ds, cams)
        report = _report(ds, cams, registered, similarity, stats, opts)
        shutil.rmtree(work)
        _write_dataset(ds, registered, report, tmp)
    log.info("registered %d of %d images; worst rotation error %.4f deg, centre error %.3g m (%.2f GSD)",
             report["registered"], report["total"], report["max_rotation_error_deg"], report["max_centre_error_m"],
             report["max_centre_error_gsd"])
    return PoseResult(out, report, {i: c[0] for i, c in registered.items()})
