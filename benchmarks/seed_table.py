"""The seed paper's experiments, reproduced: its 16-row table beside its published numbers.

The seed paper (LunarNRM, NASA Ames) trains NeRF with positional encoding (NeRF-PE), NeRF with
Gaussian random Fourier features (NeRF-RFF), GaussNeRF, NeuS and NeUDF on a small (5 x 5 m,
0.75 m relief) and a large (700 x 700 m, 67.4 m relief) crater scene, each on camera poses
estimated with COLMAP and on the renderer's true poses: 16 experiments (NeuS and NeUDF on the small
scene only). This script runs them on our simulator with the paper's camera rigs, plus S-NeRF,
Sat-NeRF and our surface model on the same data, and writes ``docs/benchmarks/seed-table.md``,
``seed-table.json`` and ``seed-table.png``.

Per scene (``SCENES``; one Sun for every view, so that COLMAP can match features):

* ``small``: the small preset seen by the paper's hemisphere rig (100 pinhole views);
* ``large``: the large preset seen by the paper's orbital rig (20 pinhole views on a ring 30 deg
  off nadir, 617 km from the crater, 1200 x 1200 px, focal 2 055 674.48 px).

The terrain is posted at two ground sample distances: the renderer casts one ray per pixel, and
finer relief aliases into view-dependent speckle that no feature matcher (and no field) can
follow (at 2/3 GSD COLMAP's worst rotation error was 0.052 deg, at 2 GSD 0.029, in bench_poses'
configuration). The dataset's bounds are cut to the ground
every training view sees (the orbital ring's footprint is ~360 m of the 700 m scene). COLMAP
(:func:`lunar_satnerf.poses.estimate_poses`) runs once per scene; its dataset feeds the COLMAP
rows.

Each row is one :func:`lunar_satnerf.pipeline.build` (the ``lunar-dem build`` code path) with a
training budget of ``--seconds``; columns: novel-view PSNR and SSIM on the held-out views, the
mean signed distance from the DEM's surface points to the truth point cloud (the paper's metric,
:func:`dem.signed_distance`; positive above the truth), DEM MAE in metres and GSD, the COLMAP rows'
pose errors, training seconds. A model not registered in
:data:`lunar_satnerf.models.registry.MODELS` gets a row "not available in this build".

Rows are saved one JSON file each (``WORK/rows/``) as they finish; a rerun skips rows already
saved (``--redo`` runs them again), so the table can run in the background, be resumed, and be
split over processes (disjoint ``--models``, separate ``--work``) whose rows ``--collect
WORK_A,WORK_B`` gathers into one report::

    .venv/bin/python benchmarks/seed_table.py --seconds 600            # the full table (hours)
    .venv/bin/python benchmarks/seed_table.py --smoke --docs /tmp/seed  # seconds: tiny scenes
"""

from __future__ import annotations

import argparse
import json
import math
import os
import platform
import shutil
import sys
import time
from datetime import datetime, timezone
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "benchmarks"))

DOCS = ROOT / "docs" / "benchmarks"
NAME = "seed-table"

#: the paper's experiments: (label, model name, scenes); NeuS and NeUDF ran on the small scene only
EXPERIMENTS = (("NeRF-PE", "nerf", ("small", "large")), ("NeRF-RFF", "rff", ("small", "large")),
               ("GaussNeRF", "gaussnerf", ("small", "large")), ("NeuS", "neus", ("small",)),
               ("NeUDF", "neudf", ("small",)))
#: our models on the same data
BASELINES = (("S-NeRF", "snerf", ("small", "large")), ("Sat-NeRF", "satnerf", ("small", "large")),
             ("surface", "surface", ("small", "large")))
POSES = ("colmap", "true")

#: the paper's published numbers: (scene, model, poses) -> metrics
PAPER = {("small", "nerf", "true"): {"psnr": 20.149, "msd_m": 0.0036},
         ("large", "gaussnerf", "true"): {"psnr": 20.419, "msd_m": 0.646}}
#: published numbers without a matching row
PAPER_OTHER = ({"what": "S-NeRF on lunar data (as quoted by the seed paper)", "psnr": 21.2, "ssim": 0.48,
                "altitude_mae_m": 33.24},)

#: one Sun for every view (azimuth, elevation in degrees): COLMAP matches features under one light
SUN = (135.0, 40.0)
_ONE_SUN = {"views__sun__azimuth_deg": (SUN[0], SUN[0]), "views__sun__elevation_deg": (SUN[1], SUN[1])}

#: the scenes: preset, simulate overrides, and the terrain posting in ground sample distances
SCENES = {
    "small": {"preset": "small", "terrain_gsd": 2.0, "overrides": {
        "views": 100, "size": 512, "views__rig": "hemisphere", "views__emission_deg": (5.0, 60.0),
        "views__distance_m": 10.0, **_ONE_SUN}},
    "large": {"preset": "large", "terrain_gsd": 2.0, "overrides": {
        "views": 20, "size": 1200, "views__rig": "orbital-ring", "views__off_nadir_deg": 30.0,
        "views__sensor": "pinhole", "views__distance_m": 617_000.0, "views__focal_px": 2_055_674.48, **_ONE_SUN}},
}
#: seconds-long versions of the scenes (``--smoke``): the same rigs, tiny
SMOKE_SCENES = {
    "small": {"preset": "small", "terrain_gsd": 1.5, "overrides": {
        "views": 8, "size": 192, "views__rig": "hemisphere", "views__emission_deg": (5.0, 45.0),
        "views__distance_m": 10.0, "effects": "", "altimetry__enabled": False, "output__quicklook": False,
        **_ONE_SUN}},
    "large": {"preset": "large", "terrain_gsd": 2.0, "overrides": {
        "views": 5, "size": 24, "views__rig": "orbital-ring", "views__off_nadir_deg": 30.0,
        "views__sensor": "pinhole", "views__distance_m": 617_000.0, "effects": "", "altimetry__enabled": False,
        "output__quicklook": False, **_ONE_SUN}},
}


def experiments():
    """Every row: ``(label, model, scene, poses, paper?)``, the paper's 16 first."""
    rows = []
    for group, paper in ((EXPERIMENTS, True), (BASELINES, False)):
        for label, model, scenes in group:
            for scene in scenes:
                for poses in POSES:
                    rows.append((label, model, scene, poses, paper))
    return rows


def available_models() -> set:
    from lunar_satnerf.models.registry import MODELS

    return set(MODELS)


# ---- the scenes --------------------------------------------------------------------------------


def simulate_scene(name: str, cfg: dict, work: Path) -> tuple[Path, float]:
    from lunar_satnerf.scene import preset, simulate, with_overrides

    spec = with_overrides(preset(cfg["preset"]), **cfg["overrides"])
    res = cfg["terrain_gsd"] * spec.nominal_gsd_m
    t = time.perf_counter()
    path = simulate(spec, work / "scenes" / name, overwrite=True, terrain__resolution_m=res)
    return path, time.perf_counter() - t


def _cut_bounds_to_views(path: Path) -> dict:
    """Restrict the dataset's bounds to the ground every training view sees; the bounds written."""
    from lunar_satnerf.dataset import load_dataset, write_manifest
    from lunar_satnerf.nerf_import import common_footprint

    ds = load_dataset(path)
    cams = [ds.load_camera(i) for i in ds.split_indices("train")]
    seen = common_footprint(cams, ds.frame, 0.5 * sum(ds.altitude_range))
    e0, e1, n0, n1 = ds.local_bounds()
    cut = (max(e0, seen[0]), min(e1, seen[1]), max(n0, seen[2]), min(n1, seen[3]))
    manifest = dict(ds.manifest, bounds={"east": [cut[0], cut[1]], "north": [cut[2], cut[3]]})
    write_manifest(path, {k: v for k, v in manifest.items() if k not in ("format", "version")})
    return manifest["bounds"]


def colmap_poses(path: Path, threads: int) -> tuple[Path | None, dict]:
    from lunar_satnerf.poses import PoseError, estimate_poses, load_pycolmap

    t = time.perf_counter()
    try:
        load_pycolmap().logging.minloglevel = 2
        result = estimate_poses(path, path.parent / f"{path.name}_colmap", threads=threads, overwrite=True)
    except PoseError as exc:
        return None, {"error": str(exc), "seconds": time.perf_counter() - t}
    r = result.report
    reg = [row for row in r["images"] if row["registered"]]
    median = (lambda k: sorted(row[k] for row in reg)[len(reg) // 2])
    return result.dataset_dir, {
        "seconds": time.perf_counter() - t, "registered": r["registered"], "total": r["total"],
        "max_rotation_error_deg": r["max_rotation_error_deg"], "median_rotation_error_deg": median("rotation_error_deg"),
        "max_centre_error_m": r["max_centre_error_m"], "max_centre_error_gsd": r["max_centre_error_gsd"],
        "median_centre_error_gsd": median("centre_error_gsd"), "mean_reprojection_px": r["mean_reprojection_px"]}


def prepare_scene(name: str, cfg: dict, work: Path, threads: int) -> dict:
    """Simulate a scene and estimate its poses once; reused from ``WORK/scenes/NAME.json`` after
    (a saved scene whose pose estimation failed tries it again: the failure may have been ours)."""
    record = work / "scenes" / f"{name}.json"
    if record.is_file():
        info = json.loads(record.read_text())
        if Path(info["true"]).is_dir():
            if info["colmap"] is None:
                colmap, info["poses"] = colmap_poses(Path(info["true"]), threads)
                info["colmap"] = None if colmap is None else str(colmap)
                record.write_text(json.dumps(info, indent=2) + "\n")
            return info
    (work / "scenes").mkdir(parents=True, exist_ok=True)
    path, sim_s = simulate_scene(name, cfg, work)
    bounds = _cut_bounds_to_views(path)
    colmap, pose_report = colmap_poses(path, threads)
    from lunar_satnerf.dataset import load_dataset

    ds = load_dataset(path)
    info = {"name": name, "true": str(path), "colmap": None if colmap is None else str(colmap),
            "simulate_s": sim_s, "poses": pose_report, "bounds": bounds, "gsd_m": ds.gsd_m,
            "views": len(ds.images), "test_views": len(ds.split_indices("test")),
            "size_px": ds.load_camera(0).width, "rig": ds.manifest["generator"].get("rig"),
            "spec": {k: list(v) if isinstance(v, tuple) else v for k, v in cfg["overrides"].items()},
            "terrain_gsd": cfg["terrain_gsd"]}
    record.write_text(json.dumps(info, indent=2) + "\n")
    return info


# ---- one row -----------------------------------------------------------------------------------


def mean_signed_distance(dem_path: Path, ds) -> dict | None:
    """The paper's metric on the DEM: its cells' surface points against the truth point cloud."""
    import numpy as np

    from cameras import lonlat_to_xyz
    from dem import read_dem, signed_distance
    from dem.pointcloud import read_ply

    if "points" not in ds.truth:
        return None
    dem = read_dem(dem_path)
    lon, lat = dem.grid.lonlat()
    h = np.asarray(dem.heights, dtype=np.float64)
    ok = np.isfinite(h)
    pred = lonlat_to_xyz(lon[ok], lat[ok], h[ok], ds.body)
    truth, normals = read_ply(ds.truth["points"])
    # points farther than three postings of the build's default grid (3 GSD) from any truth point are
    # off the truth's footprint, not errors of the surface
    return signed_distance(pred, truth, normals, max_distance=3.0 * 3.0 * ds.gsd_m)


def run_row(label: str, model: str, scene: dict, poses: str, args, work: Path) -> dict:
    """Build one experiment and measure it; a row that cannot run says why."""
    from lunar_satnerf.dataset import load_dataset
    from lunar_satnerf.errors import SatNerfError
    from lunar_satnerf.pipeline import build

    row = {"label": label, "model": model, "scene": scene["name"], "poses": poses,
           "paper": PAPER.get((scene["name"], model, poses))}
    if model not in available_models():
        return {**row, "status": "not available in this build"}
    data = scene["colmap"] if poses == "colmap" else scene["true"]
    if data is None:
        return {**row, "status": f"COLMAP failed: {scene['poses'].get('error')}"}
    out = work / "builds" / f"{scene['name']}_{model}_{poses}"
    t = time.perf_counter()
    try:
        report = build(data, out, model=model, quality=args.quality, max_seconds=args.seconds, iters=args.iters,
                       seed=args.seed, overwrite=True, progress=False)
    except SatNerfError as exc:
        return {**row, "status": f"build failed: {exc}", "wall_s": time.perf_counter() - t}
    truth, nv = report.get("truth") or {}, report.get("novel_view") or {}
    msd = mean_signed_distance(out / "dem.tif", load_dataset(data))
    row.update(status="ok", wall_s=time.perf_counter() - t, train_s=report["training"]["seconds"],
               iters=report["training"]["iters"], psnr=nv.get("psnr"), ssim=nv.get("ssim"),
               msd_m=None if msd is None else msd["mean_signed"], mad_m=None if msd is None else msd["mean_abs"],
               mae_m=truth.get("mae"), mae_gsd=truth.get("mae_gsd"), plane_mae_m=(truth.get("plane") or {}).get("mae"),
               gsd_m=truth.get("gsd_m"))
    if poses == "colmap":
        row["pose_errors"] = {k: v for k, v in scene["poses"].items() if k != "seconds"}
    if not args.keep_builds:
        shutil.rmtree(out, ignore_errors=True)
    return row


def stale_row(path: Path, scene: dict) -> bool:
    """A saved row that failed for want of COLMAP poses the scene now has."""
    row = json.loads(path.read_text())
    return row["poses"] == "colmap" and row["status"].startswith("COLMAP failed") and scene["colmap"] is not None


def row_file(work: Path, label: str, scene: str, poses: str) -> Path:
    return work / "rows" / f"{scene}_{label}_{poses}.json"


# ---- the report --------------------------------------------------------------------------------


def fmt(v, nd: int = 3) -> str:
    if v is None or (isinstance(v, float) and not math.isfinite(v)):
        return "-"
    return f"{v:.{nd}f}" if isinstance(v, float) else str(v)


def _pose_text(r: dict) -> str:
    p = r.get("pose_errors")
    if not p:
        return "-"
    return (f"{p['registered']}/{p['total']} reg., rot {p['median_rotation_error_deg']:.3f}/"
            f"{p['max_rotation_error_deg']:.3f} deg, centre {p['median_centre_error_gsd']:.2f}/"
            f"{p['max_centre_error_gsd']:.2f} GSD")


def _paper(r: dict, key: str, nd: int) -> str:
    return fmt((r.get("paper") or {}).get(key), nd)


def table_lines(rows: list[dict]) -> list[str]:
    lines = ["| # | experiment | scene | poses | PSNR dB | paper PSNR | SSIM | mean signed dist m | paper m | "
             "DEM MAE m | MAE GSD | plane MAE m | pose errors (median/max) | train s | status |",
             "|" + "---|" * 15]
    for k, r in enumerate(rows, 1):
        lines.append(f"| {k if r.get('in_paper') else ''} | {r['label']} | {r['scene']} | {r['poses']} | "
                     f"{fmt(r.get('psnr'), 2)} | {_paper(r, 'psnr', 3)} | {fmt(r.get('ssim'), 3)} | "
                     f"{fmt(r.get('msd_m'), 4)} | {_paper(r, 'msd_m', 4)} | {fmt(r.get('mae_m'), 3)} | "
                     f"{fmt(r.get('mae_gsd'), 2)} | {fmt(r.get('plane_mae_m'), 3)} | {_pose_text(r)} | "
                     f"{fmt(r.get('train_s'), 0)} | {r['status']} |")
    return lines


def _comparison(rows: list[dict]) -> list[str]:
    out = []
    for r in rows:
        p = r.get("paper")
        if not p:
            continue
        if r["status"] != "ok":
            out.append(f"- {r['label']}, {r['scene']}, {r['poses']} poses: not measured here ({r['status']}); the "
                       f"paper reports PSNR {p['psnr']} dB and a mean signed distance of {p['msd_m']} m.")
            continue
        out.append(f"- {r['label']}, {r['scene']}, {r['poses']} poses: PSNR {fmt(r['psnr'], 2)} dB here against "
                   f"{p['psnr']} dB in the paper; mean signed distance {fmt(r['msd_m'], 4)} m against {p['msd_m']} m "
                   f"(mean absolute {fmt(r.get('mad_m'), 4)} m; DEM MAE {fmt(r['mae_gsd'], 2)} GSD).")
    return out


DISCUSSION = """Why the numbers differ, and what they measure:

- **Scenes and renderer.** The paper's scenes are Blender models rendered by Blender; ours are the
  simulator's craters (the same sizes and reliefs) ray-traced with lunar-Lambert photometry, cast
  shadows and sensor noise (the small scene also keeps its 12-bit detector). PSNR depends on the
  image statistics as much as on the field: the same field scores differently on different renders.
- **Budgets.** Each row here trains for the time in its row on 2 shared CPU cores; the paper's
  fields trained for hours on a GPU. Density fields (NeRF-PE, NeRF-RFF, GaussNeRF) converge slowly,
  so these rows are lower bounds for them.
- **The surface metric.** The paper's mean signed distance compares point clouds from the fields;
  here the points are the DEM's cells (a height per cell), against the simulator's exact truth
  points, within three postings; a signed mean near zero can hide a large spread, so the mean
  absolute distance and the DEM MAE are given beside it.
- **COLMAP.** The views share one Sun so that features match. On the orbital ring (0.033 deg field of
  view at 617 km) the cameras are affine to a few parts in 10^4. COLMAP calls a camera whose focal
  length exceeds 10 image widths "bogus" (a guard for self-calibration) and would not start with
  it (every initial pair "triangulated no point"); with that guard widened to the known
  intrinsics' ratio (1713 here) its incremental mapper registers the whole ring but, starting
  from one pair of near-affine views whose relative pose the matches do not fix (the bas-relief
  ambiguity), converges to a distorted ring: rotations 1-5 deg and centres ~20 km off at 1 px of
  reprojection error, and no build can use it. `lunar-dem poses` therefore starts such rigs
  (`--mapper auto`: a field of view under 0.5 deg) from an affine factorisation of the tracks
  every view sees (Tomasi & Kanade), which fixes the rotations from all views at once, and
  hands those cameras to COLMAP's point triangulator and bundle adjuster. Along the line of
  sight a near-affine view fixes the distance to the scene only weakly, so the centres' errors
  in metres are large where the rotations' are small.
- **Published S-NeRF numbers** come from real lunar images, not these scenes; they are listed for
  reference only."""


def write_report(rows: list[dict], scenes: dict, meta: dict, docs: Path) -> list[Path]:
    docs.mkdir(parents=True, exist_ok=True)
    lines = ["# The seed paper's experiments, reproduced", "",
             f"Generated by `benchmarks/seed_table.py` (do not edit by hand) on {meta['date']}: {meta['machine']}; "
             f"training budget {meta['budget']} per run; {meta['total_s']:.0f} s in all (the scenes' simulation "
             f"and COLMAP and the rows' builds, summed)"
             f"{' (smoke configuration: tiny scenes, not the experiments)' if meta['smoke'] else ''}.", "",
             "Rows 1-16 are the paper's experiments; the rest are our models on the same data. `paper` columns "
             "give the published numbers where there are any. Mean signed distance: DEM surface points minus the "
             "truth point cloud along its normals (positive above). Pose errors: COLMAP's cameras against the "
             "true ones after the similarity (median / worst over the images).", "",
             f"![seed table]({NAME}.png)", ""]
    lines += ["## The scenes", "", "| scene | rig | views (test) | image px | GSD m | bounds m | simulate s | "
              "COLMAP |", "|---|---|---|---|---|---|---|---|"]
    for name, sc in scenes.items():
        b = sc["bounds"]
        col = sc["poses"]
        col_text = (f"failed: {col['error']}" if "error" in col else
                    f"{col['registered']}/{col['total']} registered, worst {col['max_rotation_error_deg']:.3f} deg / "
                    f"{col['max_centre_error_gsd']:.2f} GSD, {col['seconds']:.0f} s")
        lines.append(f"| {name} | {sc['rig']} | {sc['views']} ({sc['test_views']}) | {sc['size_px']} | "
                     f"{sc['gsd_m']:.4g} | {b['east'][1] - b['east'][0]:.4g} x {b['north'][1] - b['north'][0]:.4g} | "
                     f"{sc['simulate_s']:.0f} | {col_text} |")
    lines += ["", "## The table", ""] + table_lines(rows) + ["", "## Beside the paper", ""] + _comparison(rows)
    lines += ["", "Published numbers without a matching row:", ""]
    lines += [f"- {p['what']}: PSNR {p['psnr']} dB, SSIM {p['ssim']}, altitude MAE {p['altitude_mae_m']} m."
              for p in PAPER_OTHER]
    lines += ["", DISCUSSION, ""]
    md = docs / f"{NAME}.md"
    md.write_text("\n".join(lines) + "\n")
    js = docs / f"{NAME}.json"
    js.write_text(json.dumps({"meta": meta, "scenes": scenes, "rows": rows, "paper_other": PAPER_OTHER},
                             indent=2) + "\n")
    return [md, js, plot(rows, docs / f"{NAME}.png")]


def plot(rows: list[dict], path: Path) -> Path:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, 2, figsize=(13, 0.28 * len(rows) + 2.0), sharey=True)
    names = [f"{r['label']} / {r['scene']} / {r['poses']}" for r in rows]
    y = list(range(len(rows)))
    for ax, key, paper_key, title in ((axes[0], "psnr", "psnr", "novel-view PSNR (dB)"),
                                      (axes[1], "mae_gsd", None, "DEM MAE (GSD)")):
        vals = [r.get(key) if r.get(key) is not None else float("nan") for r in rows]
        ax.barh(y, vals, color=["C0" if r["poses"] == "true" else "C1" for r in rows])
        if paper_key:
            py = [(k, r["paper"][paper_key]) for k, r in enumerate(rows) if r.get("paper")]
            if py:
                ax.plot([v for _, v in py], [k for k, _ in py], "k*", ms=12, label="paper")
                ax.legend(loc="lower right")
        ax.set_title(title)
        ax.grid(axis="x", alpha=0.3)
    axes[0].set_yticks(y)
    axes[0].set_yticklabels(names, fontsize=7)
    axes[0].invert_yaxis()
    fig.suptitle("seed paper experiments (blue: true poses, orange: COLMAP poses; * the paper's number)")
    fig.tight_layout()
    fig.savefig(path, dpi=90)
    plt.close(fig)
    return path


# ---- main --------------------------------------------------------------------------------------


def machine_text(threads: int) -> str:
    import numpy
    import torch

    from machine_info import cpu_model

    cpu = cpu_model(platform.processor() or platform.machine())
    return (f"{os.cpu_count()} cores ({cpu}), Python {platform.python_version()}, numpy {numpy.__version__}, "
            f"torch {torch.__version__}, {threads} torch thread(s)")


#: training budget per row (``--seconds``), and with ``--smoke``
DEFAULT_SECONDS, SMOKE_SECONDS = 600.0, 5.0


def parse(argv=None):
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0],
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--seconds", type=float, default=None,
                   help=f"training budget per run, seconds (default {DEFAULT_SECONDS:.0f}; {SMOKE_SECONDS:.0f} with --smoke)")
    p.add_argument("--iters", type=int, default=None, help="training iterations per run (default: the quality's)")
    p.add_argument("--quality", default="standard", choices=("draft", "standard", "fine"))
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--models", default=None, help="comma-separated model names to run (default all)")
    p.add_argument("--scenes", default="small,large", help="comma-separated scenes (default small,large)")
    p.add_argument("--work", type=Path, default=ROOT / "bench_out" / NAME, help="scenes, builds and saved rows")
    p.add_argument("--docs", type=Path, default=DOCS, help="where the report goes (default docs/benchmarks)")
    p.add_argument("--threads", type=int, default=1, help="torch and COLMAP threads (default 1)")
    p.add_argument("--smoke", action="store_true", help="tiny scenes and budgets: checks the script in seconds")
    p.add_argument("--redo", action="store_true", help="run rows again even where a saved row exists")
    p.add_argument("--keep-builds", action="store_true", help="keep each build's products")
    p.add_argument("--collect", default=None, metavar="WORK_A,WORK_B",
                   help="write the report from the rows saved in these work folders, running nothing")
    args = p.parse_args(argv)
    if args.seconds is None:
        args.seconds = SMOKE_SECONDS if args.smoke else DEFAULT_SECONDS
    return args


def collect(works: list[Path]) -> tuple[list[dict], dict]:
    """Rows and scenes saved in work folders, in the table's order (missing rows marked)."""
    saved, scenes = {}, {}
    for w in works:
        for f in sorted((w / "rows").glob("*.json")):
            r = json.loads(f.read_text())
            saved[(r["label"], r["scene"], r["poses"])] = r
        for name in SCENES:
            f = w / "scenes" / f"{name}.json"
            if f.is_file():
                scenes.setdefault(name, json.loads(f.read_text()))
    rows = []
    for label, model, scene, poses, in_paper in experiments():
        r = saved.get((label, scene, poses)) or {"label": label, "model": model, "scene": scene, "poses": poses,
                                                 "paper": PAPER.get((scene, model, poses)), "status": "not run"}
        rows.append({**r, "in_paper": in_paper})
    return rows, scenes


def trained_budget(rows: list[dict]) -> str:
    """The training budgets the saved rows ran for (a collecting run trains nothing itself)."""
    budgets = sorted({round(float(r["train_s"])) for r in rows if r.get("train_s")})
    return ", ".join(f"{b} s" for b in budgets) or "none"


def spent_seconds(rows: list[dict], scenes: dict) -> float:
    """What the table cost: every scene's simulation and COLMAP run and every row's build, as
    saved (so a table collected from several processes counts them all, not the collecting run)."""
    return (sum(float(r.get("wall_s") or 0.0) for r in rows)
            + sum(float(sc.get("simulate_s") or 0.0) + float((sc.get("poses") or {}).get("seconds") or 0.0)
                  for sc in scenes.values()))


def main(argv=None) -> int:
    args = parse(argv)
    import torch

    torch.set_num_threads(args.threads)
    works = [Path(w) for w in args.collect.split(",")] if args.collect else [args.work]
    if not args.collect:
        wanted = None if args.models is None else set(args.models.split(","))
        configs = SMOKE_SCENES if args.smoke else SCENES
        scene_names = [s for s in args.scenes.split(",") if s]
        scenes = {s: prepare_scene(s, configs[s], args.work, args.threads) for s in scene_names}
        (args.work / "rows").mkdir(parents=True, exist_ok=True)
        for label, model, scene, poses, _ in experiments():
            if scene not in scenes or (wanted is not None and model not in wanted):
                continue
            path = row_file(args.work, label, scene, poses)
            if path.is_file() and not args.redo and not stale_row(path, scenes[scene]):
                continue
            row = run_row(label, model, scenes[scene], poses, args, args.work)
            path.write_text(json.dumps(row, indent=2) + "\n")
            print(f"{label:>9} {scene:>5} {poses:>6}: {row['status']}  PSNR {fmt(row.get('psnr'), 2)}  "
                  f"MAE {fmt(row.get('mae_gsd'), 2)} GSD", flush=True)
    rows, scenes = collect(works)
    meta = {"date": datetime.now(timezone.utc).strftime("%Y-%m-%d %H:%M UTC"), "machine": machine_text(args.threads),
            "budget": trained_budget(rows) if args.collect else (f"{args.seconds:.0f} s"
                                                                  + (f", {args.iters} iterations" if args.iters else "")),
            "quality": args.quality, "smoke": args.smoke, "total_s": spent_seconds(rows, scenes),
            "collected_from": [str(w) for w in works]}
    for path in write_report(rows, scenes, meta, args.docs):
        print("wrote", path)
    return 0


if __name__ == "__main__":
    sys.exit(main())
