"""lunar-dem build: train the field on a dataset and write its DEM products."""

from __future__ import annotations

import argparse

from lunar_satnerf.config import QUALITIES
from lunar_satnerf.models.registry import DEFAULT_MODEL, model_names
from lunar_satnerf.anchors import LOLA_HOLDOUT_EVERY

from .common import add_common, emit, progress_enabled

EXAMPLES = """examples:
  lunar-dem build data/large --out data/large_build
  lunar-dem build data/polar --out polar_build --quality fine --max-seconds 600
  lunar-dem build data/large --out data/large_build --resume          # after Ctrl-C
  lunar-dem build data/large --out nerf_build --model snerf --bundle-adjust --json
  lunar-dem build data/polar --out polar_build --refine-poses       (cameras refined through the field first)

writes OUT/dem.tif, albedo.tif, shadowfree.tif, uncertainty.tif, hillshade.tif (and error.tif
for simulated data), quicklook.png and report.json (timings per stage, training curve, which
terms constrained the DEM, warnings and, where truth or altimetry exist, the comparison
statistics of `lunar-dem compare --json`).

--overwrite replaces only an earlier build (a folder with lunar-dem's .lunar-dem marker), and
only once the new build is complete: a failed or interrupted run leaves it as it was. The
training checkpoint is written at least every --checkpoint-interval seconds (default 60), so a
killed build loses at most that much training; Ctrl-C or SIGTERM keep it (exit 130 / 143).
"""


#: the library's (torch-free modules, so parsing does not import torch)
MODEL_NAMES = model_names()


def add_parser(subparsers, name: str) -> argparse.ArgumentParser:
    p = subparsers.add_parser(name, help="train the field on a dataset and write DEM products",
                              description=__doc__, epilog=EXAMPLES,
                              formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("dataset", help="dataset directory (with scene.json)")
    p.add_argument("--out", required=True, help="output directory (refused if it exists, unless --overwrite)")
    p.add_argument("--model", default=None, choices=MODEL_NAMES,
                   help=f"field model (default {DEFAULT_MODEL}; with --resume the checkpoint's)")
    p.add_argument("--quality", default=None, choices=QUALITIES,
                   help="time/accuracy trade-off (default standard; with --resume the checkpoint's)")
    p.add_argument("--max-seconds", type=float, default=None, help="wall-clock budget of training, seconds")
    p.add_argument("--iters", type=int, default=None, help="training iterations (default: the quality preset's)")
    p.add_argument("--bundle-adjust", action="store_true", help="refine the cameras from tie points first")
    p.add_argument("--refine-poses", action="store_true",
                   help="refine the cameras through the field first (render and compare; after --bundle-adjust when "
                        "both are given), writing the refined dataset to OUT/refined/")
    p.add_argument("--refine-passes", type=int, default=1, metavar="N",
                   help="with --refine-poses: refinements in a row, each a fresh field on the cameras the one before "
                        "refined (refine-poses --passes; default 1)")
    p.add_argument("--refine-datum", default="auto", metavar="DATUM",
                   help="with --refine-poses: what holds the scene while the corrections move (refine-poses "
                        "--datum: auto, lola, mean, median, first, none, image:NAME; default auto)")
    p.add_argument("--resume", action="store_true", help="continue from OUT/checkpoints/field.pt")
    p.add_argument("--overwrite", action="store_true",
                   help="replace an earlier build in --out (only a folder lunar-dem wrote), once the new one is complete")
    p.add_argument("--checkpoint-interval", type=float, default=60.0, metavar="SECONDS",
                   help="longest wall time between training checkpoints (default 60)")
    p.add_argument("--allow-outside-paths", action="store_true",
                   help="accept scene.json paths that leave the dataset folder (../, absolute, symlinks)")
    p.add_argument("--seed", type=int, default=0, help="random seed (default 0)")
    p.add_argument("--anchors", default=None,
                   help="absolute anchors, comma-separated from tiepoints,lola,control (control: the dataset's "
                        "control heights): the surface model's height anchors, the other models' depth "
                        "supervision ('' for none; default all)")
    p.add_argument("--lola-holdout", type=int, default=LOLA_HOLDOUT_EVERY, metavar="K",
                   help=f"hold out every K-th LOLA track (seeded by --seed) from anchoring: the report's "
                        f"independent check (default {LOLA_HOLDOUT_EVERY}; 0 for none)")
    p.add_argument("--threads", type=int, default=None, metavar="N",
                   help="torch / BLAS threads (default: the cores this process may use, shared with the other "
                        "builds running on them and capped by the cores other work leaves free; or "
                        "LUNAR_DEM_THREADS, or OMP_NUM_THREADS where set)")
    p.add_argument("--tr", type=float, default=None, metavar="METRES", help="DEM posting (default 3 x GSD)")
    p.add_argument("--t-srs", default=None, metavar="CRS", help="products' CRS, e.g. IAU_2015:30135")
    p.add_argument("--memory-gb", type=float, default=None, metavar="GIB",
                   help="memory budget of the training rays (default a quarter of the machine's, at most 1 GiB); beyond it "
                        "rays are cast per batch from pixel indices")
    t = p.add_argument_group("tiles on Dask (a site built as overlapping tiles, mosaicked)")
    t.add_argument("--tile-size", type=float, default=None, metavar="METRES",
                   help="build the site as square tiles of this side; each trains on the rays that see it "
                        "and writes OUT/tiles/ROW_COL/; the budgets apply per tile")
    t.add_argument("--tile-overlap", type=float, default=0.0, metavar="METRES",
                   help="width of the strip two neighbouring tiles share, feathered in the mosaic (default 0)")
    t.add_argument("--tile-seams", default="anchored", choices=("anchored", "independent"),
                   help="anchored (default): tiles train in four waves, each anchored on its finished "
                        "neighbours' heights in their overlap; independent: all at once")
    t.add_argument("--workers", type=int, default=None,
                   help="local Dask worker processes (default one per core, at most one per tile)")
    t.add_argument("--threads-per-worker", type=int, default=1, help="threads (and torch threads) per worker (default 1)")
    t.add_argument("--scheduler", default=None, metavar="tcp://HOST:PORT",
                   help="run the tiles on this running Dask scheduler instead of local workers")
    add_common(p)
    p.set_defaults(func=run)
    return p


def run(args) -> int:
    from lunar_satnerf.tiledbuild import build

    anchors = None if args.anchors is None else tuple(a for a in args.anchors.split(",") if a.strip())
    tiles = _tile_options(args)
    report = build(args.dataset, args.out, model=args.model, quality=args.quality, max_seconds=args.max_seconds,
                   iters=args.iters, bundle_adjust=args.bundle_adjust, refine_poses=args.refine_poses,
                   refine_passes=args.refine_passes, refine_datum=args.refine_datum, resume=args.resume,
                   overwrite=args.overwrite, seed=args.seed, anchors=anchors, lola_holdout=args.lola_holdout,
                   threads=args.threads, posting_m=args.tr,
                   t_srs=args.t_srs, progress=progress_enabled(args), checkpoint_seconds=args.checkpoint_interval,
                   allow_outside_paths=args.allow_outside_paths, memory_gb=args.memory_gb, tiles=tiles)
    emit(args, report, summary(report) if tiles is None else tiled_summary(report))
    return 1 if report.get("tiles_failed") else 0


def _tile_options(args):
    from lunar_satnerf.errors import ConfigError
    from lunar_satnerf.tiles import TileOptions

    if args.tile_size is None:
        given = [f for f, v in (("--workers", args.workers), ("--scheduler", args.scheduler)) if v is not None]
        if args.tile_seams != "anchored":
            given.append("--tile-seams")
        if given or args.tile_overlap:
            raise ConfigError(f"{(given or ['--tile-overlap'])[0]} applies to tiled builds only; give --tile-size METRES")
        return None
    tiles = TileOptions(size_m=args.tile_size, overlap_m=args.tile_overlap, workers=args.workers,
                        threads_per_worker=args.threads_per_worker, scheduler=args.scheduler, seams=args.tile_seams)
    tiles.check()
    return tiles


def tiled_summary(report: dict) -> str:
    """A short table of a tiled build's report: tiles, seams, failures, accuracy."""
    items = report["tiles"]["items"]
    counts = {}
    for it in items:
        counts[it.get("status", "?")] = counts.get(it.get("status", "?"), 0) + 1
    lines = [f"built {', '.join(report['products'].values())} from {len(items)} tiles ("
             + ", ".join(f"{v} {k}" for k, v in sorted(counts.items())) + f"; seams {report['tiles'].get('seams', '?')})"]
    for f in report.get("tiles_failed", []):
        lines.append(f"tile {f['name']} FAILED: {f['error']}  (rerun with --resume to build only what is missing)")
    for s in report.get("seams", []):
        lines.append(f"seam {s['tiles'][0]} / {s['tiles'][1]}: RMS {s['rms']:.3f} m ({s['rms_gsd']:.2f} GSD), "
                     f"mean {s['mean']:+.3f} m over {s['n']} cells")
    t = report.get("truth")
    if t and t.get("n"):
        lines.append(f"mosaic vs truth: MAE {t['mae']:.3f} m ({t['mae_gsd']:.2f} GSD)  RMSE {t['rmse']:.3f} m")
    lines.append("seconds:       " + "  ".join(f"{k} {v:.1f}" for k, v in report["timings"].items()))
    return "\n".join(lines)


def summary(report: dict) -> str:
    """A short human-readable table of a build report."""
    lines = [f"built {', '.join(report['products'].values())}"]
    t = report.get("truth")
    if t and not t.get("n"):
        lines.append(f"DEM vs truth:  no valid cell ({t.get('error')})")
    elif t:
        lines.append(f"DEM vs truth:  MAE {t['mae']:.3f} m ({t['mae_gsd']:.2f} GSD)  RMSE {t['rmse']:.3f} m  "
                     f"NMAD {t['nmad']:.3f} m  bias {t['mean']:+.3f} m   (best-fit plane MAE {t['plane']['mae']:.3f} m)")
    for key in ("altimetry", "altimetry_anchor_shots"):
        a = report.get(key)
        what = "DEM vs LOLA (" + (a or {}).get("shots", "all") + (", anchored on" if (a or {}).get("anchored") else "") + "):"
        if a and not a.get("n"):
            lines.append(f"{what} no shot on valid cells ({a.get('error')})")
        elif a:
            lines.append(f"{what} n {a['n']}  bias {a['mean']:+.3f} m  RMSE {a['rmse']:.3f} m  "
                         f"(after vertical shift: RMSE {a['aligned']['rmse']:.3f} m)")
    nv = report.get("novel_view")
    if nv and nv.get("psnr") is not None:
        lines.append(f"novel views:   PSNR {nv['psnr']:.2f} dB  SSIM {nv['ssim']:.3f}")
    lines.append("seconds:       " + "  ".join(f"{k} {v:.1f}" for k, v in report["timings"].items()))
    return "\n".join(lines)
