"""Camera poses: estimated from images alone (COLMAP), and refined through the surface model.

Two parts, one report (``docs/benchmarks/poses.md``); ``--part`` picks what runs, the other
part's section is rewritten from its saved results.

**Part 1, ``colmap``** (``lunar-dem poses``): how close COLMAP gets, and what it costs a DEM.
Issue 12's check of :func:`lunar_satnerf.poses.estimate_poses`: on a simulated pinhole dataset of at
least 8 views, every view registered with a rotation error under 0.05 deg and a centre error under
one ground sample distance after the similarity, and a DEM built on the estimated poses within 1.5x
the MAE of the one built on the true poses (same model, budget and seed).

The configuration (``CONFIG``): the ``small`` preset (5 x 5 m, 0.75 m relief, cast shadows, 12-bit
sensor noise) seen by the hemisphere rig, 12 pinhole views of 512 px, 5-45 deg off nadir, 10 m from
the crater (a 32 deg field of view, a Blender default camera's), all under one Sun (azimuth 135,
elevation 40 deg: features only match under similar light), the terrain posted at two GSDs (the
simulator casts one ray per pixel, and relief finer than a pixel aliases into view-dependent
speckle: at its default 2/3 GSD the worst rotation error was 0.051 deg instead of 0.029).

Writes ``poses.json``::

    .venv/bin/python benchmarks/bench_poses.py --part colmap                # ~10 minutes on 2 cores
    .venv/bin/python benchmarks/bench_poses.py --part colmap --seconds 30   # shorter builds

**Part 2, ``refine``** (issue 14: ``lunar-dem build --bundle-adjust`` / ``--refine-poses``): camera
error against the simulator's ``true_camera`` before and after tie-point bundle adjustment,
photometric refinement through the surface model, and both (tie points first), and the DEM's
MAE and NMAD against the truth for builds on the true cameras, the biased ones and each
correction. Methods (``METHODS``, ``VARIANTS``): the true and the delivered
cameras, tie points, ``build --refine-poses`` with its defaults, both, and on the done-when scenes
the refinement's other datums and passes. Scenes (``REFINE_SCENES``): ``large`` and ``polar`` at 8 views of 128 px with the
presets' spread of Sun azimuths (where tie points fail) and a pointing bias of 2, 5 and 10 px
(attitude error per axis, RMS, in IFOVs; no position error), ``large`` with one Sun for every
view (where tie points work), ``large-dw-exact-lola`` (the large done-when scene with exact LOLA
track geolocation: the absolute-pointing floor LOLA's 10 m track errors set), and the two
done-when scenes of the issue: ``lunar-dem simulate
--preset large --views 8 --size 128 --seed 3 --effects cast_shadows,pointing_bias`` and the same
for ``polar`` (its effects plus ``pointing_bias``; the simulator's default bias, 3 px attitude
and 2 GSD position). Every build is :func:`lunar_satnerf.pipeline.build` with the same model,
quality, iteration budget and seed; a refinement trains with the same budget before the build.
Camera errors are :func:`lunar_satnerf.refine.truth_errors` of the cameras each build trained on
(median and max over a 21 x 21 ground grid, per camera; the table gives the median of the
per-camera medians and the largest max). Rows are saved one JSON file each (``WORK/refine_rows/``)
as they finish; a rerun skips saved rows, so the runs can go in the background and resume::

    .venv/bin/python benchmarks/bench_poses.py --part refine                       # hours on 2 cores
    .venv/bin/python benchmarks/bench_poses.py --part refine --scenes large-dw --methods true,refine
    .venv/bin/python benchmarks/bench_poses.py --part refine --smoke --docs /tmp/p  # minutes: tiny scenes
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import sys
import time
from datetime import datetime, timezone
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "benchmarks"))

from seed_table import SUN, colmap_poses, machine_text, simulate_scene  # noqa: E402

DOCS = ROOT / "docs" / "benchmarks"

#: the simulated configuration (see the module docstring)
CONFIG = {"preset": "small", "terrain_gsd": 2.0, "overrides": {
    "views": 12, "size": 512, "views__rig": "hemisphere", "views__emission_deg": (5.0, 45.0),
    "views__distance_m": 10.0, "views__sun__azimuth_deg": (SUN[0], SUN[0]),
    "views__sun__elevation_deg": (SUN[1], SUN[1])}}
#: the issue's thresholds
MAX_ROTATION_DEG, MAX_CENTRE_GSD, MAX_MAE_RATIO = 0.05, 1.0, 1.5

# ---- part 2: refinement ------------------------------------------------------------------------

_BASE = {"views": 8, "size": 128, "seed": 3}
_LARGE_FX = "cast_shadows,pointing_bias"
_POLAR_FX = "cast_shadows,secondary_illumination,sensor_noise,pointing_bias"


def _biased(preset: str, effects: str, px: float, **more) -> dict:
    return {"preset": preset, "bias_px": px, "overrides": {**_BASE, "effects": effects, "pointing_bias__attitude_px": px,
                                                           "pointing_bias__position_gsd": 0.0, **more}}


#: the refinement scenes: preset and simulate overrides (``bias_px`` None: the simulator's default bias)
REFINE_SCENES = {
    "large-dw": {"preset": "large", "bias_px": None, "overrides": {**_BASE, "effects": _LARGE_FX}},
    "polar-dw": {"preset": "polar", "bias_px": None, "overrides": {**_BASE, "effects": _POLAR_FX}},
    # the large done-when scene with LOLA's track geolocation error (10 m per axis) set to 0: what
    # the shots' own horizontal error costs the absolute pointing (4 tracks cross the scene)
    "large-dw-exact-lola": {"preset": "large", "bias_px": None,
                            "overrides": {**_BASE, "effects": _LARGE_FX, "altimetry__geolocation_m": 0.0}},
    **{f"large-{b}px": _biased("large", _LARGE_FX, b) for b in (2, 5, 10)},
    **{f"polar-{b}px": _biased("polar", _POLAR_FX, b) for b in (2, 5, 10)},
    "large-1sun-5px": _biased("large", _LARGE_FX, 5, views__sun__azimuth_deg=(135.0, 135.0),
                              views__sun__elevation_deg=(40.0, 40.0)),
}
#: seconds-long versions (``--smoke``)
SMOKE_REFINE_SCENES = {
    "large-dw": {"preset": "large", "bias_px": None, "overrides": {"views": 4, "size": 48, "seed": 3,
                                                                   "effects": _LARGE_FX}},
}
#: what each build does to the cameras first: (bundle_adjust, refine_poses); ``true`` trains on true_camera
METHODS = {"true": (False, False), "biased": (False, False), "ba": (True, False), "refine": (False, True),
           "ba+refine": (True, True), "refine-mean": (False, False), "refine-mean-x3": (False, False),
           "refine-median": (False, False), "refine-median-x3": (False, False)}
#: methods that refine with other options than the defaults (``lunar-dem refine-poses --datum D
#: --passes N``: PoseOptions, RefineOptions), then build on the refined dataset; measured on the
#: done-when scenes only (``VARIANT_SCENES``). The ``refine-mean`` rows were measured as chained
#: ``refine-poses`` runs (commit 3067a74), which is what ``--passes`` does
VARIANTS = {"refine-mean": ({"datum": "mean"}, {"passes": 1}), "refine-mean-x3": ({"datum": "mean"}, {"passes": 3}),
            "refine-median": ({"datum": "median"}, {"passes": 1}),
            "refine-median-x3": ({"datum": "median"}, {"passes": 3})}
VARIANT_SCENES = ("large-dw", "polar-dw")
#: the done-when thresholds: median camera error (px) and DEM MAE / MAE on the true cameras
DONE_MEDIAN_PX = 0.5
DONE_MAE_RATIO = {"large-dw": 1.25, "polar-dw": 1.5}


def build_on(dataset: Path, out: Path, args) -> dict:
    from lunar_satnerf.pipeline import build

    t = time.perf_counter()
    report = build(dataset, out, model=args.model, quality=args.quality, max_seconds=args.seconds, seed=args.seed,
                   overwrite=True, progress=False)
    truth = report["truth"]
    return {"wall_s": time.perf_counter() - t, "train_s": report["training"]["seconds"],
            "iters": report["training"]["iters"], "mae_m": truth["mae"], "mae_gsd": truth["mae_gsd"],
            "nmad_m": truth["nmad"], "plane_mae_m": truth["plane"]["mae"],
            "psnr": (report.get("novel_view") or {}).get("psnr")}


def colmap_lines(result: dict) -> list[str]:
    """Part 1's section of the report, from its saved result (``poses.json``)."""
    p, true, est = result["poses"], result["builds"]["true"], result["builds"]["colmap"]
    ratio = est["mae_m"] / true["mae_m"]
    ok_pose = _poses_met(p)
    lines = ["## Part 1: poses from images alone (COLMAP)", "",
             f"Generated by `benchmarks/bench_poses.py --part colmap` (do not edit by hand) on {result['date']}: "
             f"{result['machine']}.", "", "The `small` preset under the hemisphere rig: "
             f"{result['scene']['views']} pinhole views of {result['scene']['size_px']} px, 5-45 deg off nadir, 10 m "
             f"from the crater, one Sun (azimuth {SUN[0]:g}, elevation {SUN[1]:g} deg), terrain posted at 2 GSD, "
             f"cast shadows and sensor noise; GSD {result['scene']['gsd_m'] * 100:.2f} cm; simulated in "
             f"{result['scene']['simulate_s']:.0f} s, poses estimated in {p['seconds']:.0f} s "
             f"(`lunar_satnerf.poses.estimate_poses`, SIFT peak threshold 0.002, intrinsics known).", "",
             "| image | registered | rotation error deg | centre error m | centre error GSD | reprojection px | points |",
             "|---|---|---|---|---|---|---|"]
    for row in result["images"]:
        if not row["registered"]:
            lines.append(f"| {row['name']} | no | - | - | - | - | - |")
            continue
        lines.append(f"| {row['name']} | yes | {row['rotation_error_deg']:.4f} | {row['centre_error_m']:.4f} | "
                     f"{row['centre_error_gsd']:.3f} | {row['reprojection_px']:.3f} | {row['points']} |")
    lines += ["", f"- registered {p['registered']} of {p['total']} views; worst rotation error "
              f"{p['max_rotation_error_deg']:.4f} deg (goal < {MAX_ROTATION_DEG}), worst centre error "
              f"{p['max_centre_error_gsd']:.3f} GSD (goal < {MAX_CENTRE_GSD}): {'met' if ok_pose else 'MISSED'}.",
              "", f"## DEMs built on the true and on the estimated poses (`{result['model']}`, {result['quality']}, "
              f"{result['seconds']:.0f} s of training each, seed {result['seed']})", "",
              "| poses | DEM MAE m | MAE GSD | NMAD m | best-fit plane MAE m | PSNR dB | train s | iterations |",
              "|---|---|---|---|---|---|---|---|"]
    for name, b in (("true", true), ("COLMAP", est)):
        psnr = "-" if b["psnr"] is None else f"{b['psnr']:.2f}"
        lines.append(f"| {name} | {b['mae_m']:.4f} | {b['mae_gsd']:.3f} | {b['nmad_m']:.4f} | {b['plane_mae_m']:.4f} | "
                     f"{psnr} | {b['train_s']:.0f} | {b['iters']} |")
    lines += ["", f"- MAE on the estimated poses / on the true poses = {ratio:.3f} (goal < {MAX_MAE_RATIO}): "
              f"{'met' if ratio < MAX_MAE_RATIO else 'MISSED'}.", ""]
    return lines


def run_colmap(args) -> None:
    """Part 1: COLMAP poses and the two builds; writes ``poses.json``."""
    from lunar_satnerf.dataset import load_dataset

    path, sim_s = simulate_scene("hemisphere", CONFIG, args.work)
    colmap, poses = colmap_poses(path, args.threads)
    if colmap is None:
        raise SystemExit(f"COLMAP failed: {poses['error']}")
    report = json.loads((colmap / "poses_report.json").read_text())
    builds = {name: build_on(data, args.work / f"build_{name}", args) for name, data in
              (("true", path), ("colmap", colmap))}
    ds = load_dataset(path)
    result = {"date": datetime.now(timezone.utc).strftime("%Y-%m-%d %H:%M UTC"), "machine": machine_text(args.threads),
              "scene": {"views": len(ds.images), "size_px": ds.load_camera(0).width, "gsd_m": ds.gsd_m,
                        "simulate_s": sim_s, "config": {k: list(v) if isinstance(v, tuple) else v
                                                        for k, v in CONFIG["overrides"].items()}},
              "poses": poses, "images": report["images"], "similarity": report["similarity"], "builds": builds,
              "model": args.model, "quality": args.quality, "seconds": args.seconds, "seed": args.seed}
    ratio = result["builds"]["colmap"]["mae_m"] / result["builds"]["true"]["mae_m"]
    (args.docs / "poses.json").write_text(json.dumps({**result, "mae_ratio": ratio, "poses_met": _poses_met(poses)},
                                                     indent=2) + "\n")


def _poses_met(p: dict) -> bool:
    return p["registered"] == p["total"] and p["max_rotation_error_deg"] < MAX_ROTATION_DEG \
        and p["max_centre_error_gsd"] < MAX_CENTRE_GSD


# ---- part 2: the refinement runs ----------------------------------------------------------------


def prepare_refine_scene(name: str, cfg: dict, work: Path) -> dict:
    """Simulate a refinement scene once (and a manifest of it on the true cameras); reused after."""
    from lunar_satnerf.dataset import load_dataset
    from lunar_satnerf.scene import preset, simulate

    record = work / "refine_scenes" / f"{name}.json"
    if record.is_file():
        info = json.loads(record.read_text())
        if Path(info["dataset"]).is_dir() and Path(info["true"]).is_dir():
            return info
    record.parent.mkdir(parents=True, exist_ok=True)
    t = time.perf_counter()
    path = simulate(preset(cfg["preset"]), work / "refine_scenes" / name, overwrite=True, **cfg["overrides"])
    sim_s = time.perf_counter() - t
    true = true_camera_dataset(load_dataset(path), work / "refine_scenes" / f"{name}_true")
    ds = load_dataset(path)
    suns = [r.extra.get("sun_azimuth_deg") for r in ds.images]
    info = {"name": name, "dataset": str(path), "true": str(true), "simulate_s": sim_s, "gsd_m": ds.gsd_m,
            "preset": cfg["preset"], "bias_px": cfg["bias_px"], "views": len(ds.images),
            "size_px": ds.load_camera(0).width, "sun_azimuths_deg": suns,
            "overrides": {k: list(v) if isinstance(v, tuple) else v for k, v in cfg["overrides"].items()}}
    record.write_text(json.dumps(info, indent=2) + "\n")
    return info


def true_camera_dataset(ds, out: Path) -> Path:
    """A manifest of ``ds`` whose cameras are its ``true_camera`` files (every path absolute)."""
    from lunar_satnerf.adjust import _adjusted_manifest
    from lunar_satnerf.dataset import write_manifest

    out.mkdir(parents=True, exist_ok=True)
    m = _adjusted_manifest(ds, [r.true_camera for r in ds.images])
    write_manifest(out, {k: v for k, v in m.items() if k not in ("format", "version")})
    return out


def camera_errors(ds_true, trained_on: Path) -> dict:
    """Per-camera truth errors of the cameras a build trained on: ``{"median", "max", "per_camera"}``."""
    from lunar_satnerf.dataset import load_dataset
    from lunar_satnerf.refine import truth_errors

    used = load_dataset(trained_on)
    by_name = {r.name: i for i, r in enumerate(used.images)}
    mid = 0.5 * sum(ds_true.altitude_range)
    per = {}
    for i, rec in enumerate(ds_true.images):
        if rec.name in by_name:
            per[rec.name] = truth_errors(used.load_camera(by_name[rec.name]), ds_true.load_camera(i, true=True), mid)
    return {"median": float(np.median([v["median"] for v in per.values()])) if per else None,
            "max": max((v["max"] for v in per.values()), default=None), "per_camera": per}


def refine_row(scene: dict, method: str, args, work: Path) -> dict:
    """One build of ``scene`` with ``method``'s camera correction; the row's numbers."""
    from lunar_satnerf.dataset import load_dataset
    from lunar_satnerf.errors import SatNerfError
    from lunar_satnerf.pipeline import build

    ba, refine = METHODS[method]
    data = Path(scene["true"] if method == "true" else scene["dataset"])
    out = work / "refine_builds" / f"{scene['name']}__{method.replace('+', '_')}"
    row = {"scene": scene["name"], "method": method, "bias_px": scene["bias_px"], "model": args.model,
           "quality": args.quality, "iters": args.iters, "seed": args.seed, "commit": _git_commit()}
    ds = load_dataset(scene["dataset"])
    before = camera_errors(ds, Path(scene["dataset"])) if method != "true" else None
    t = time.perf_counter()
    try:  # the true-camera manifest points at the dataset's files, outside its own folder
        data, variant_s, lola = variant_refinement(data, out, method, args)
        report = build(data, out, model=args.model, quality=args.quality, iters=args.iters, seed=args.seed,
                       bundle_adjust=ba, refine_poses=refine, overwrite=True, progress=False,
                       allow_outside_paths=True)
    except SatNerfError as exc:
        return {**row, "status": "failed", "error": " ".join(str(exc).split())[:300],
                "camera_before": before, "wall_s": time.perf_counter() - t}
    after = camera_errors(ds, Path(report["inputs"]["trained_on"])) if method != "true" else None
    truth, tm = report["truth"], report["timings"]
    row.update(status="ok", camera_before=before, camera_after=after,
               mae_m=truth["mae"], nmad_m=truth["nmad"], bias_m=truth["mean"], mae_gsd=truth["mae_gsd"],
               correction_s=tm.get("bundle_adjust", 0.0) + tm.get("refine_poses", 0.0) + variant_s, train_s=tm["train"],
               total_s=tm["total"] + variant_s, wall_s=time.perf_counter() - t,
               lola=lola if method in VARIANTS else (report.get("refine_poses") or {}).get("lola"),
               ba_inliers=(report.get("bundle_adjust") or {}).get("n_inliers"))
    if not args.keep_builds:
        shutil.rmtree(out, ignore_errors=True)
        if method in VARIANTS:
            shutil.rmtree(_refined_dir(out), ignore_errors=True)
    return row


def _refined_dir(out: Path) -> Path:
    """Where a :data:`VARIANTS` refinement writes its refined dataset (beside the build)."""
    return out.parent / f"{out.name}__refined"


def variant_refinement(data: Path, out: Path, method: str, args) -> tuple[Path, float, dict | None]:
    """For a :data:`VARIANTS` method: ``(refined dataset, seconds, its LOLA alignment)`` after
    ``refine_poses`` with that method's options; otherwise ``(data, 0, None)``."""
    from lunar_satnerf.pointing import PoseOptions
    from lunar_satnerf.refine import RefineOptions, refine_poses

    if method not in VARIANTS:
        return data, 0.0, None
    poses, options = VARIANTS[method]
    t = time.perf_counter()
    res = refine_poses(data, _refined_dir(out), RefineOptions(**options), PoseOptions(**poses), model=args.model,
                       quality=args.quality, seed=args.seed, iters=args.iters, overwrite=True, progress=False)
    return res.dataset_dir, time.perf_counter() - t, res.report.get("lola")


def _git_commit() -> str | None:
    import subprocess

    try:
        return subprocess.run(["git", "rev-parse", "--short", "HEAD"], cwd=ROOT, capture_output=True, text=True,
                              check=True).stdout.strip()
    except (OSError, subprocess.CalledProcessError):
        return None


def run_refine(args) -> None:
    """Part 2: every (scene, method) row not saved yet; each saved as it finishes."""
    configs = SMOKE_REFINE_SCENES if args.smoke else REFINE_SCENES
    names = [n for n in (args.scenes.split(",") if args.scenes else configs) if n]
    methods = [m for m in (args.methods.split(",") if args.methods else METHODS) if m]
    rows_dir = args.work / "refine_rows"
    rows_dir.mkdir(parents=True, exist_ok=True)
    for name in names:
        scene = prepare_refine_scene(name, configs[name], args.work)
        for method in methods:
            if method in VARIANTS and name not in VARIANT_SCENES and not args.smoke:
                continue
            path = rows_dir / f"{name}__{method.replace('+', '_')}.json"
            if path.is_file() and not args.redo:
                continue
            row = refine_row(scene, method, args, args.work)
            path.write_text(json.dumps(row, indent=2) + "\n")
            print(f"{name:>15} {method:>9}: {row['status']}  camera {_px(row.get('camera_after'))} px  "
                  f"MAE {fmt_num(row.get('mae_m'), 3)} m", flush=True)


# ---- the report ----------------------------------------------------------------------------------


def fmt_num(v, nd: int = 3) -> str:
    return "-" if v is None else f"{v:.{nd}f}"


def _px(e) -> str:
    return "-" if not e else f"{fmt_num(_median(e), 2)} / {fmt_num(e['max'], 2)}"


def _median(e) -> float:
    """The median of a row's per-camera medians (recomputed: rows of an earlier version stored the upper
    middle value for an even count)."""
    per = e.get("per_camera") or {}
    return float(np.median([v["median"] for v in per.values()])) if per else e["median"]


def collect_refine(work: Path) -> tuple[list[dict], dict]:
    rows = [json.loads(f.read_text()) for f in sorted((work / "refine_rows").glob("*.json"))]
    scenes = {json.loads(f.read_text())["name"]: json.loads(f.read_text())
              for f in sorted((work / "refine_scenes").glob("*.json"))}
    order = {}
    for i, n in enumerate(list(REFINE_SCENES) + list(SMOKE_REFINE_SCENES)):
        order.setdefault(n, i)
    rows.sort(key=lambda r: (order.get(r["scene"], 99), list(METHODS).index(r["method"])))
    return rows, scenes


def refine_lines(rows: list[dict], scenes: dict, meta: dict) -> list[str]:
    """Part 2's section of the report."""
    lines = ["## Part 2: camera pointing refined through the surface model (issue 14)", "",
             f"Generated by `benchmarks/bench_poses.py --part refine` (do not edit by hand) on {meta['date']}: "
             f"{meta['machine']}; {meta['load']}. Every build: model `{meta['model']}`, quality `{meta['quality']}`, "
             f"{meta['iters']} iterations, seed {meta['seed']}; a refinement trains with the same budget first.", "",
             "Camera error: against the simulator's `true_camera`, median / max pixels over a 21 x 21 ground grid "
             "(the median of the per-camera medians / the largest max), of the delivered cameras (before) and of "
             "the cameras the build trained on (after). DEM: the build's `dem.tif` against the truth DEM. "
             "Methods: `true` and `biased` build on the true and the delivered cameras; `ba` adjusts on tie points, "
             "`refine` is `build --refine-poses` (its defaults: the `lola` datum on these scenes, the LOLA anchors "
             "hold the field and the cameras follow it; one pass), `ba+refine` both. On the done-when scenes only, "
             "`refine-poses` with other options, then a build on its cameras (correction seconds: the "
             "refinement's): `refine-mean` is `--datum mean` (the corrections' mean never translates the scene; "
             "after the pass the DEM's 3-D offset from LOLA is taken out of the cameras), `refine-median` "
             "`--datum median` (the same with their geometric median), and `-x3` adds `--passes 3` (three "
             "refinements in a row, each a fresh field on the cameras the pass before refined; the `refine-mean-x3` "
             "row was measured as three chained `refine-poses` runs at commit 3067a74).", "",
             "| scene | bias | suns (azimuth, deg) | method | camera before px | camera after px | DEM MAE m | "
             "DEM NMAD m | correction s | total s | note |", "|---|---|---|---|---|---|---|---|---|---|---|"]
    for r in rows:
        sc = scenes.get(r["scene"], {})
        suns = sc.get("sun_azimuths_deg") or []
        spread = "one" if len({round(a or 0) for a in suns}) == 1 else f"{min(suns):.0f}-{max(suns):.0f}" if suns else "-"
        bias = "3 px + 2 GSD" if r.get("bias_px") is None else f"{r['bias_px']} px"
        note = _short_error(r.get("error", "")) if r["status"] != "ok" else (
            f"LOLA shift {r['lola']['shift_m']:.2f} m" if r.get("lola") else "")
        lines.append(f"| {r['scene']} | {bias} | {spread} | {r['method']} | {_px(r.get('camera_before'))} | "
                     f"{_px(r.get('camera_after'))} | {fmt_num(r.get('mae_m'))} | {fmt_num(r.get('nmad_m'))} | "
                     f"{fmt_num(r.get('correction_s'), 0)} | {fmt_num(r.get('total_s'), 0)} | {note} |")
    have = {(r["scene"], r["method"]) for r in rows}
    missing = [f"{n} {m}" for n in REFINE_SCENES for m in METHODS
               if (n, m) not in have and (m not in VARIANTS or n in VARIANT_SCENES)]
    if missing and not all(r["scene"] in SMOKE_REFINE_SCENES and r["scene"] not in REFINE_SCENES for r in rows):
        lines += ["", f"Not measured (no saved row): {', '.join(missing)}."]
    lines += [""] + done_when_lines(rows)
    return lines


def _short_error(text: str) -> str:
    """A failed row's error without the dataset path it starts with."""
    return text.split(": ", 1)[1] if text.startswith("/") and ": " in text else text


def done_when_lines(rows: list[dict]) -> list[str]:
    """The issue's done-when checks, from the done-when scenes' rows."""
    by = {(r["scene"], r["method"]): r for r in rows if r["status"] == "ok"}
    out = ["### Done when", ""]
    for scene, limit in DONE_MAE_RATIO.items():
        true, biased, ref = by.get((scene, "true")), by.get((scene, "biased")), by.get((scene, "refine"))
        if not (true and ref):
            out.append(f"- `{scene}`: not run.")
            continue
        med = _median(ref["camera_after"])
        ratio = ref["mae_m"] / true["mae_m"]
        worse = None if biased is None else biased["mae_m"] / true["mae_m"]
        ok = med < DONE_MEDIAN_PX and ratio < limit and (worse is None or worse > ratio)
        out.append(f"- `{scene}`: `build --refine-poses` median camera error {med:.3f} px (goal < {DONE_MEDIAN_PX}), "
                   f"DEM MAE {ref['mae_m']:.3f} m = {ratio:.3f} x the true cameras' {true['mae_m']:.3f} m (goal < "
                   f"{limit}); without refinement " + ("not run" if worse is None else
                                                      f"{biased['mae_m']:.3f} m = {worse:.3f} x") +
                   f": {'met' if ok else 'MISSED'}.")
    return out + [""]


def write_report(docs: Path, work: Path, meta: dict) -> Path:
    """``poses.md``: part 1 from ``poses.json``, part 2 from the saved rows (``poses_refine.json``)."""
    docs.mkdir(parents=True, exist_ok=True)
    lines = ["# Camera poses: estimated from images, refined through the surface model", ""]
    colmap = docs / "poses.json"
    if colmap.is_file():
        result = json.loads(colmap.read_text())
        lines += colmap_lines(result)
    rows, scenes = collect_refine(work)
    if rows:
        lines += refine_lines(rows, scenes, meta)
        (docs / "poses_refine.json").write_text(json.dumps({"meta": meta, "scenes": scenes, "rows": rows},
                                                           indent=2) + "\n")
    elif (docs / "poses_refine.json").is_file():
        saved = json.loads((docs / "poses_refine.json").read_text())
        lines += refine_lines(saved["rows"], saved["scenes"], saved["meta"])
    md = docs / "poses.md"
    md.write_text("\n".join(lines) + "\n")
    return md


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--part", default="refine", choices=("colmap", "refine", "report"),
                   help="what to run: COLMAP poses, the refinement rows, or only rewrite the report (default refine)")
    p.add_argument("--seconds", type=float, default=120.0, help="COLMAP part: training budget of each build (120 s)")
    p.add_argument("--iters", type=int, default=3000, help="refine part: iterations of each training (3000)")
    p.add_argument("--model", default="surface")
    p.add_argument("--quality", default="standard")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--threads", type=int, default=1, help="torch and COLMAP threads (default 1)")
    p.add_argument("--scenes", default=None, help="refine part: comma-separated scenes (default all)")
    p.add_argument("--methods", default=None, help="refine part: comma-separated methods (default all)")
    p.add_argument("--redo", action="store_true", help="refine part: run saved rows again")
    p.add_argument("--keep-builds", action="store_true", help="refine part: keep each build's folder")
    p.add_argument("--smoke", action="store_true", help="refine part: a tiny scene, to check the script")
    p.add_argument("--work", type=Path, default=ROOT / "bench_out" / "poses")
    p.add_argument("--docs", type=Path, default=DOCS)
    args = p.parse_args(argv)
    import torch

    torch.set_num_threads(args.threads)
    if args.part == "colmap":
        run_colmap(args)
    elif args.part == "refine":
        run_refine(args)
    meta = {"date": datetime.now(timezone.utc).strftime("%Y-%m-%d %H:%M UTC"), "machine": machine_text(args.threads),
            "load": f"load average {os.getloadavg()[0]:.1f} when the report was written (the machine is shared; "
                    "budgets are iterations, seconds are wall time)",
            "model": args.model, "quality": args.quality, "iters": args.iters, "seed": args.seed}
    print("wrote", write_report(args.docs, args.work, meta))
    return 0


if __name__ == "__main__":
    sys.exit(main())
