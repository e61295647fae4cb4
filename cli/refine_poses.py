"""``lunar-dem refine-poses DATASET --out DATASET2``: camera pointing refined through the field.

A thin layer over :func:`lunar_satnerf.refine.refine_poses`: it trains the field briefly with
learnable camera corrections (render and compare: works under different suns and in shadow,
where tie points fail), registers the held-out views to it, moves the cameras by the DEM's 3-D
offset against the dataset's LOLA shots, and writes DATASET2, a dataset directory like any
other: ``scene.json`` pointing at ``cameras/<image>_refined.json`` (standard camera files) and
``refine_report.json`` (each camera's correction and status and, for simulated data, its pixel
error against ``true_camera`` before and after). The flags of the pose model and of the job are
generated from :class:`lunar_satnerf.pointing.PoseOptions` and :class:`lunar_satnerf.refine.RefineOptions`.
"""

from __future__ import annotations

import argparse
import shutil
import tempfile
from pathlib import Path

from lunar_satnerf.config import QUALITIES
from lunar_satnerf.models.registry import DEFAULT_MODEL, model_names

from .common import UsageError, add_common, emit, progress_enabled
from .options import add_options, options_from_args

EXAMPLES = """examples:
  lunar-dem refine-poses data/large --out data/large_refined
  lunar-dem refine-poses data/polar --out data/polar_refined --iters 3000 --json
  lunar-dem refine-poses data/large --out data/large_refined --bundle-adjust      (tie points first)
  lunar-dem build data/large_refined --out large_build                            (a dataset like any other)
"""


def add_parser(subparsers, name: str) -> argparse.ArgumentParser:
    from lunar_satnerf.pointing import PoseOptions
    from lunar_satnerf.refine import RefineOptions

    p = subparsers.add_parser(name, help="refine the camera pointing through the field (render and compare)",
                              description=__doc__, epilog=EXAMPLES, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("dataset", metavar="DATASET", help="dataset directory (with scene.json)")
    p.add_argument("--out", required=True, metavar="DATASET2", help="the refined dataset to write (refused if it "
                                                                     "exists, unless --overwrite)")
    p.add_argument("--overwrite", action="store_true",
                   help="replace an earlier refine-poses output in --out (only a folder lunar-dem wrote)")
    p.add_argument("--model", default=None, choices=model_names(), help=f"field model (default {DEFAULT_MODEL})")
    p.add_argument("--quality", default=None, choices=QUALITIES, help="time/accuracy trade-off (default standard)")
    p.add_argument("--iters", type=int, default=None, help="training steps (default: the quality preset's)")
    p.add_argument("--max-seconds", type=float, default=None, help="training time budget, seconds")
    p.add_argument("--seed", type=int, default=0, help="random seed (default 0)")
    p.add_argument("--bundle-adjust", action="store_true",
                   help="bundle-adjust from tie points first, then refine photometrically")
    p.add_argument("--allow-outside-paths", action="store_true",
                   help="accept scene.json paths that leave the dataset folder (../, absolute, symlinks)")
    add_options(p.add_argument_group("pose model"), PoseOptions)
    add_options(p.add_argument_group("refinement"), RefineOptions)
    add_common(p)
    p.set_defaults(func=run)
    return p


def run(args) -> int:
    from lunar_satnerf.dataset import load_dataset
    from lunar_satnerf.pointing import PoseOptions
    from lunar_satnerf.refine import RefineOptions, refine_poses

    if not str(args.out).strip():
        raise UsageError("--out is empty; name the refined dataset folder to write")
    poses = options_from_args(args, PoseOptions)
    options = options_from_args(args, RefineOptions)
    ds = load_dataset(args.dataset, allow_outside_paths=args.allow_outside_paths)
    ba_report, tmp = None, None
    try:
        if args.bundle_adjust:
            ds, ba_report, tmp = _bundle_adjusted(ds, Path(args.out), progress_enabled(args))
        result = refine_poses(ds, args.out, options, poses, model=args.model, quality=args.quality, seed=args.seed,
                              iters=args.iters, max_seconds=args.max_seconds, overwrite=args.overwrite,
                              progress=progress_enabled(args), extra_report={"bundle_adjust": ba_report})
    finally:
        if tmp is not None:
            shutil.rmtree(tmp, ignore_errors=True)
    r = result.report
    s = r["summary"].get("truth_error_after_px")
    b = r["summary"].get("truth_error_before_px")
    text = f"refined {len(result.cameras)} cameras into {result.dataset_dir}"
    if s is not None:
        text += (f"; error against the true cameras: median {b['median']:.3f} -> {s['median']:.3f} px, "
                 f"max {b['max']:.3f} -> {s['max']:.3f} px")
    if r.get("lola"):
        text += f"; LOLA datum shift {r['lola']['shift_m']:.2f} m ({'applied' if r['lola']['applied'] else 'reported'})"
    emit(args, dict(r, report=str(result.dataset_dir / "refine_report.json")), text)
    return 0


def _bundle_adjusted(ds, out: Path, progress: bool):
    """Tie-point bundle adjustment into a temporary folder beside ``out``: its dataset and report."""
    from lunar_satnerf.adjust import adjust_dataset

    parent = out.resolve().parent
    parent.mkdir(parents=True, exist_ok=True)
    tmp = Path(tempfile.mkdtemp(prefix=f".{out.name}.bundle-adjust-", dir=parent))
    ba = tmp / "bundle_adjust"
    try:
        result = adjust_dataset(ds, ba, cameras_dir=ba / "cameras", write_manifest=True, progress=progress)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    from lunar_satnerf.dataset import load_dataset

    report = dict(result.report, note="the tie-point adjusted cameras were an intermediate step (a temporary "
                                      "folder); the refined cameras start from them")
    return load_dataset(result.dataset_dir), report, tmp
