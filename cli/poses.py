"""``lunar-dem poses DATASET --out DATASET2``: camera poses from the images alone (COLMAP).

A thin layer over :func:`lunar_satnerf.poses.estimate_poses`; each flag is a field of
:class:`lunar_satnerf.poses.PoseOptions`, whose defaults it shows. Prints, per image, whether
COLMAP registered it and its rotation and centre errors against the camera it replaces; the
same report is ``DATASET2/poses_report.json``.
"""

from __future__ import annotations

import argparse
import dataclasses

from .common import add_common, emit

EXAMPLES = """examples:
  lunar-dem simulate --preset small --out data/hemi --rig hemisphere --views 12 --size 512 --sun 135,40
  lunar-dem poses data/hemi --out data/hemi_colmap
  lunar-dem build data/hemi_colmap --out data/hemi_colmap_build

COLMAP matches features between images: views under similar suns (simulate --sun AZ,EL) and
overlapping footprints. The new dataset keeps the images, altimetry and truth; images COLMAP
cannot register are reported and left out. Needs pycolmap (pip install 'lunar-satnerf[poses]').
"""


def add_parser(subparsers, name: str) -> argparse.ArgumentParser:
    from lunar_satnerf.poses import AFFINE_FOV_DEG, PoseOptions

    defaults = {f.name: f.default for f in dataclasses.fields(PoseOptions)}
    p = subparsers.add_parser(
        name,
        help="estimate pinhole camera poses from the images (COLMAP), registered to the dataset's frame",
        description=("Estimate every image's pinhole pose from the images alone with COLMAP (SIFT features, "
                     "exhaustive matching, incremental mapping or, for orbital frame cameras, an affine "
                     "start), register the reconstruction to the dataset's "
                     "frame by the similarity that best maps its camera centres onto the dataset cameras' "
                     "(Umeyama), and write DATASET2 with the estimated cameras and a per-image report."),
        epilog=EXAMPLES, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("dataset", metavar="DATASET", help="dataset directory of pinhole images (with scene.json)")
    p.add_argument("--out", metavar="DATASET2", required=True, help="the new dataset directory")
    p.add_argument("--overwrite", action="store_true", help="replace an existing --out directory")
    g = p.add_argument_group("COLMAP")
    g.add_argument("--method", choices=("colmap",), default=defaults["method"], help="pose estimator (default %(default)s)")
    g.add_argument("--mapper", choices=("auto", "incremental", "affine"), default=defaults["mapper"],
                   help="how the reconstruction starts: COLMAP's incremental mapper, or an affine factorisation "
                        "of the tracks refined by COLMAP's triangulator and bundle adjuster (orbital frame "
                        "cameras); auto: affine below a %s-deg field of view (default %%(default)s)"
                        % AFFINE_FOV_DEG)
    g.add_argument("--intrinsics", choices=("known", "refine"), default=defaults["intrinsics"],
                   help="known: the dataset cameras' focal length and principal point, held fixed; refine: "
                        "refined by the bundle adjustment (default %(default)s)")
    g.add_argument("--peak-threshold", type=float, default=defaults["peak_threshold"],
                   help="SIFT peak threshold; lower finds more features in low-contrast images (default %(default)s)")
    g.add_argument("--max-features", type=int, default=defaults["max_features"],
                   help="most SIFT features per image (default %(default)s)")
    g.add_argument("--min-matches", type=int, default=defaults["min_matches"],
                   help="fewest verified matches for an image pair to count (default %(default)s)")
    g.add_argument("--seed", type=int, default=defaults["seed"], help="seed of COLMAP's random choices")
    g.add_argument("--threads", type=int, default=defaults["threads"], help="CPU threads, -1 for all (default %(default)s)")
    add_common(p)
    p.set_defaults(func=run)
    return p


def run(args) -> int:
    from lunar_satnerf.poses import PoseOptions, estimate_poses

    opts = PoseOptions(method=args.method, mapper=args.mapper, intrinsics=args.intrinsics, peak_threshold=args.peak_threshold,
                       max_features=args.max_features, min_matches=args.min_matches, seed=args.seed,
                       threads=args.threads, overwrite=args.overwrite)
    if args.quiet or not args.verbose:
        _quiet_colmap()
    result = estimate_poses(args.dataset, args.out, opts)
    r = result.report
    lines = [f"{'image':<24} registered  rotation err (deg)  centre err (m)  (GSD)  reprojection (px)"]
    for row in r["images"]:
        if row["registered"]:
            lines.append(f"{row['name']:<24} yes         {row['rotation_error_deg']:>18.4f}  {row['centre_error_m']:>14.4g}  "
                         f"{row['centre_error_gsd']:>5.2f}  {row['reprojection_px']:>17.3f}")
        else:
            lines.append(f"{row['name']:<24} no (left out)")
    lines.append(f"registered {r['registered']} of {r['total']} images; worst rotation error "
                 f"{r['max_rotation_error_deg']:.4f} deg, centre error {r['max_centre_error_gsd']:.2f} GSD; "
                 f"wrote {result.dataset_dir}")
    emit(args, dict(r, out=str(result.dataset_dir)), "\n".join(lines))
    return 0


def _quiet_colmap() -> None:
    """COLMAP logs every step to stderr (glog); keep its warnings and errors only."""
    from lunar_satnerf.poses import PoseError, load_pycolmap

    try:
        load_pycolmap().logging.minloglevel = 1
    except PoseError:
        return                     # estimate_poses says what to install
