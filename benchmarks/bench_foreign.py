"""Images nobody here rendered: ``lunar-dem build`` on Mitsuba 3 renders of real lunar terrain
-> docs/benchmarks/foreign.md (+ foreign.json, one row per build).

The scenes (:func:`scenes`) are a 3 x 3 km piece of the USGS NAC DEM of the Apollo 15 site
(Hadley Rille's bend and the mare east of it, ~350 m of relief; 30 m posting, rendered as a
7.5 m mesh of its cubic spline), rendered by Mitsuba's path tracer
(:mod:`lunar_satnerf.scene.foreign`: Lambertian regolith with a smooth albedo field, a point Sun,
up to three bounces of scattered light, 64 paths per pixel) in six 256 x 256 pinhole views
from 50 km (13.5 m GSD; five train, one test), with a LOLA-like shot file of LOLA's error
budget. One scene per Sun band: ``low`` (5-12 deg), ``mid`` (15-25 deg), ``high`` (30-45 deg).

Each scene is built with ``lunar-dem build``'s defaults (no reflectance hint in the dataset,
the default model and anchors) at several training budgets (``--budgets``: seconds, and
``default`` for the budget ``build`` uses when given none), and each DEM is scored on its own
grid against the truth DEM (:class:`lunar_satnerf.scoring.TruthScorer`): MAE, NMAD, RMSE, LE90
(90th percentile of |error|) in metres and GSD, the L1 best-fit plane's MAE (the baseline a
DEM must beat), and separately on cells lit in every view and cells in shadow (point Sun: cast
or attached) in at least one view, with the largest height excess of a shadow cell (a shadowed
floor "filled in"). Rows are appended to ``docs/benchmarks/foreign.json`` as each build ends, so
a long run can be stopped and resumed (``--skip-done``); ``--report`` only rewrites the page.

Budgets are wall-clock seconds of training on a shared 2-core machine: each row records the
iterations reached and the load average, and the page says how busy the machine was.

    nohup nice -n 19 .venv/bin/python benchmarks/bench_foreign.py --skip-done > bench_out/foreign.log 2>&1 &
"""

from __future__ import annotations

import argparse
import datetime
import json
import os
import platform
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

DOCS = ROOT / "docs" / "benchmarks"
DEM_NAME = "dem/USGS_A15_Q111_LRO_NAC_DEM_26N004E_150cmp.30mpp.tif"
#: the scene centre: the DEM's pixel (col 92, row 455), on Hadley Rille's bend
SITE = (3.6048862, 26.0856286)
#: camera (emission, azimuth) of the six views; the last is held out
CAMERAS = [(0.0, 0.0), (18.0, 80.0), (22.0, 250.0), (25.0, 160.0), (20.0, 330.0), (12.0, 120.0)]
#: per Sun band, the (elevation, azimuth) of each view's Sun (morning east, evening west)
SUNS = {
    "low": [(5.0, 95.0), (12.0, 265.0), (8.0, 100.0), (10.0, 275.0), (6.0, 260.0), (9.0, 90.0)],
    "mid": [(15.0, 100.0), (25.0, 265.0), (20.0, 85.0), (18.0, 275.0), (22.0, 120.0), (17.0, 250.0)],
    "high": [(30.0, 110.0), (45.0, 250.0), (38.0, 140.0), (42.0, 220.0), (35.0, 95.0), (40.0, 270.0)],
}
BUDGETS = ("60", "120", "300", "600", "default")
#: the done-when of issue 15, in GSD
TARGETS = {"low": 0.5, "high": 0.3}


def _parse(argv=None):
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--scenes", default="low,high,mid", help="Sun bands, in the order to run")
    p.add_argument("--budgets", default=",".join(BUDGETS), help="training budgets: seconds, or 'default'")
    p.add_argument("--cache", default=str(ROOT / "bench_out" / "foreign"), help="datasets and builds")
    p.add_argument("--rows", default=str(DOCS / "foreign.json"))
    p.add_argument("--out", default=str(DOCS / "foreign.md"))
    p.add_argument("--size", type=int, default=256)
    p.add_argument("--spp", type=int, default=64)
    p.add_argument("--threads", type=int, default=1, help="torch threads of each build (the machine is shared)")
    p.add_argument("--skip-done", action="store_true", help="skip (scene, budget) pairs already in --rows")
    p.add_argument("--report", action="store_true", help="only rewrite the page from --rows")
    p.add_argument("--rescore", action="store_true",
                   help="score every row's saved DEM again against its dataset (re-rendered if its spec or "
                        "revision changed: Mitsuba's renders are deterministic, only the truth layers change)")
    return p.parse_args(argv)


def scenes(size: int = 256, spp: int = 64) -> dict:
    """The benchmark's :class:`~lunar_satnerf.scene.foreign.ForeignSceneSpec` per Sun band."""
    from lunar_satnerf.scene.foreign import ForeignSceneSpec
    from lunar_satnerf.scene.spec import SiteSpec, ViewSpec, ViewsSpec

    dem = _dem_path()
    out = {}
    for band, suns in SUNS.items():
        views = tuple(ViewSpec(emission_deg=e, azimuth_deg=a, sun_elevation_deg=se, sun_azimuth_deg=sa,
                               split="test" if k == len(CAMERAS) - 1 else "train")
                      for k, ((e, a), (se, sa)) in enumerate(zip(CAMERAS, suns)))
        out[band] = ForeignSceneSpec(dem=str(dem), site=SiteSpec(*SITE), extent_m=(3000.0, 3000.0),
                                     name=f"apollo15-{band}", seed=15, mesh_spacing_m=7.5, spp=spp, max_depth=5,
                                     views=ViewsSpec(sensor="pinhole", size_px=size, distance_m=50000.0,
                                                     coverage=1.15, explicit=views))
    return out


def _dem_path() -> Path:
    for base in (ROOT / "tests" / "data", Path(os.environ.get("LUNAR_SATNERF_SHARED_DATA", ROOT.parent / "shared" / "data"))):
        if (base / DEM_NAME).is_file():
            return base / DEM_NAME
    raise SystemExit(f"{DEM_NAME} not found in tests/data or ../shared/data")


def dataset(band: str, spec, cache: Path) -> Path:
    """The rendered dataset of ``band`` (rendered once; reused while its spec is unchanged)."""
    from lunar_satnerf.scene.foreign import REVISION, render_foreign_dataset
    from lunar_satnerf.scene.spec import spec_to_dict

    out = cache / band
    manifest = out / "scene.json"
    if manifest.is_file():
        gen = json.loads(manifest.read_text())["generator"]
        if gen.get("spec") == spec_to_dict(spec) and gen.get("revision") == REVISION:
            return out
    t0 = time.perf_counter()
    render_foreign_dataset(spec, out, overwrite=True)
    print(f"rendered {band} in {time.perf_counter() - t0:.0f} s", flush=True)
    return out


def _stats(err: np.ndarray, gsd: float) -> dict | None:
    from dem import error_stats

    err = err[np.isfinite(err)]
    if err.size < 3:
        return None
    s = dict(error_stats(err))
    s.update({f"{k}_gsd": s[k] / gsd for k in ("mae", "nmad", "rmse", "le90")})
    return s


def score(ds_dir: Path, dem_path: Path) -> dict:
    """The statistics of a DEM against the truth of its dataset (see the module docstring)."""
    from dem import read_dem
    from lunar_satnerf.dataset import load_dataset
    from lunar_satnerf.scoring import TruthScorer

    ds = load_dataset(ds_dir)
    scorer = TruthScorer(ds)
    dem = read_dem(dem_path)
    rep = scorer.score(dem)
    err = scorer.errors(dem)
    lon, lat = dem.grid.lonlat()
    half_view = 0.5 / len(ds.images)
    frac = scorer.shadow.sample(lon, lat)
    cast_path = ds.truth.get("cast_shadow_fraction")
    cast = read_dem(cast_path).sample(lon, lat) >= half_view if cast_path is not None else None
    gsd = float(ds.gsd_m)
    lit, shadow = frac < half_view, frac >= half_view
    out = {"all": _stats(err, gsd), "lit": _stats(np.where(lit, err, np.nan), gsd),
           "shadow": _stats(np.where(shadow, err, np.nan), gsd),
           "cast": None if cast is None else _stats(np.where(cast, err, np.nan), gsd),
           "plane_l1_mae": rep["plane_l1"]["mae"], "plane_mae": rep["plane"]["mae"],
           "beats_l1_plane": rep["beats_l1_plane"], "gsd_m": gsd,
           "coverage": float(np.isfinite(err).sum() / max(np.isfinite(scorer.truth_on(dem.grid)).sum(), 1)),
           "shadow_cells": int(np.sum(shadow & np.isfinite(err)))}
    for name, mask in (("shadow", shadow), ("cast", cast)):
        sel = err[mask & np.isfinite(err)] if mask is not None else np.zeros(0)
        out[f"{name}_max_too_high_gsd"] = float(sel.max() / gsd) if sel.size else None
        out[f"{name}_over_2gsd"] = int(np.sum(sel > 2.0 * gsd))      # cells more than 2 GSD too high
    if cast is not None:
        out["cast_by_edge"] = _by_edge_distance(err, cast, gsd)
    return out


#: bands of a cell's distance from the DEM grid's edge, in cells (the last one open)
EDGE_BANDS = (0, 1, 2, 3)


def _by_edge_distance(err: np.ndarray, mask: np.ndarray, gsd: float) -> list[dict]:
    """Cast-shadow cells by their distance from the grid's edge (cells): count, largest height
    excess (GSD) and cells more than 2 GSD too high, per band of :data:`EDGE_BANDS`."""
    rows, cols = np.indices(err.shape)
    edge = np.minimum(np.minimum(rows, err.shape[0] - 1 - rows), np.minimum(cols, err.shape[1] - 1 - cols))
    out = []
    for k, lo in enumerate(EDGE_BANDS):
        band = edge >= lo if k == len(EDGE_BANDS) - 1 else edge == lo
        sel = err[band & mask & np.isfinite(err)]
        out.append({"edge_cells": f"{lo}+" if k == len(EDGE_BANDS) - 1 else str(lo), "n": int(sel.size),
                    "max_too_high_gsd": float(sel.max() / gsd) if sel.size else None,
                    "over_2gsd": int(np.sum(sel > 2.0 * gsd))})
    return out


def run_build(band: str, ds_dir: Path, budget: str, cache: Path, threads: int | None = None) -> dict:
    """One ``lunar-dem build`` with its defaults at ``budget``; its row."""
    from lunar_satnerf.pipeline import build

    out = cache / "builds" / f"{band}_{budget}"
    kw = {} if budget == "default" else {"max_seconds": float(budget)}
    load0 = os.getloadavg()
    t0 = time.perf_counter()
    report = build(ds_dir, out, overwrite=out.exists(), progress=False, threads=threads, **kw)
    wall = time.perf_counter() - t0
    row = {"scene": band, "budget": budget, "max_seconds": kw.get("max_seconds"),
           "sun_elevations_deg": [s[0] for s in SUNS[band]], "iters": report["training"]["iters"],
           "train_s": report["timings"]["train"], "total_s": wall, "load_start": load0[0],
           "load_end": os.getloadavg()[0], "threads": report.get("threads"), "date": datetime.datetime.now().isoformat(timespec="seconds"),
           "model": report["config"]["model"], "quality": report["config"]["quality"],
           "photometry": report.get("photometry"), "altimetry": _lola_summary(report)}
    row.update(score(ds_dir, out / "dem.tif"))
    row.update(albedo_score(ds_dir, out / "albedo.tif"))
    return row


def albedo_score(ds_dir: Path, albedo_path: Path) -> dict:
    """The recovered albedo against the truth's: the median ratio recovered / truth on the cells
    in shadow in every view (lit by scattered light alone) and on the cells lit in every view,
    and the first over the second (1: the shadowed ground's albedo is as right as the lit one's;
    the albedo's unit is the model's own, so only the ratio of ratios is meaningful)."""
    from dem import read_dem
    from lunar_satnerf.dataset import load_dataset

    ds = load_dataset(ds_dir)
    if not albedo_path.is_file() or ds.truth.get("albedo") is None:
        return {}
    rec = read_dem(albedo_path)
    lon, lat = rec.grid.lonlat()
    truth = read_dem(ds.truth["albedo"]).sample(lon, lat)
    frac = read_dem(ds.truth["shadow_fraction"]).sample(lon, lat)
    half_view = 0.5 / len(ds.images)
    with np.errstate(invalid="ignore", divide="ignore"):
        ratio = rec.heights / truth
    ok = np.isfinite(ratio)
    out = {}
    for name, mask in (("floor", frac > 1.0 - half_view), ("lit", frac < half_view)):
        sel = ratio[mask & ok]
        out[f"albedo_{name}_cells"] = int(sel.size)
        out[f"albedo_{name}_ratio"] = float(np.median(sel)) if sel.size else None
    f, lit = out["albedo_floor_ratio"], out["albedo_lit_ratio"]
    out["albedo_floor_over_lit"] = f / lit if f is not None and lit else None
    return out


def _lola_summary(report: dict) -> dict | None:
    """The report's headline LOLA check (held-out shots), with the residuals on the anchored shots
    beside it (``anchor_shots``: how well the DEM fits what it was anchored on)."""
    a = report.get("altimetry")
    if not a or not a.get("n"):
        return None
    keep = ("shots", "n", "median", "nmad", "rmse", "le90", "n_outliers_excluded")
    out = {k: a.get(k) for k in keep if k in a}
    b = report.get("altimetry_anchor_shots")
    if b and b.get("n"):
        out["anchor_shots"] = {k: b.get(k) for k in keep if k in b}
    return out


def _row_dates(latest: dict) -> str:
    """When the shown rows were measured: per scene, the day (or first and last day) of its rows."""
    days = {}
    for (scene, _), r in latest.items():
        days.setdefault(scene, set()).add(str(r.get("date", "-"))[:10])
    if not days:
        return "no rows"
    return "rows of " + ", ".join(f"{scene} {min(d)}" + (f" to {max(d)}" if len(d) > 1 else "")
                                  for scene, d in days.items())


def _load_rows(path: Path) -> list:
    return json.loads(path.read_text()) if path.is_file() else []


def _save_rows(path: Path, rows: list) -> None:
    tmp = path.with_suffix(".json.tmp")
    tmp.write_text(json.dumps(rows, indent=1) + "\n")
    os.replace(tmp, path)


def _fmt(v, nd=2) -> str:
    return "-" if v is None else f"{v:.{nd}f}"


def write_report(rows: list, path: Path) -> None:
    """docs/benchmarks/foreign.md from the rows (latest row per scene and budget)."""
    import torch

    from lunar_satnerf.config import make_config

    latest = {}
    for r in rows:
        latest[(r["scene"], r["budget"])] = r
    lines = ["# Images nobody here rendered: builds on Mitsuba 3 renders of the Apollo 15 DEM", "",
             f"Generated by `benchmarks/bench_foreign.py` ({_row_dates(latest)}; "
             f"{platform.machine()}, {os.cpu_count()} cores, torch {torch.__version__}). "
             "Every row is one `lunar-dem build` with its defaults (no reflectance hint: the scenes' manifests "
             "declare neither `reflectance` nor `effects`), scored on the DEM's own grid (3 x GSD posting) "
             "against the truth DEM that Mitsuba's own ray queries give (`lunar_satnerf.scoring.TruthScorer`).",
             "", _scene_paragraph(), ""]
    lines += _targets(latest)
    for band in SUNS:
        band_rows = [latest[(band, b)] for b in _budget_order(latest, band)]
        if not band_rows:
            continue
        r0 = band_rows[0]
        lines += [f"## `{band}`: Sun at {min(r0['sun_elevations_deg']):.0f}-{max(r0['sun_elevations_deg']):.0f} deg "
                  f"(GSD {r0['gsd_m']:.1f} m; L1 best-fit plane MAE {r0['plane_l1_mae']:.1f} m)", "",
                  "| budget | steps | train s | MAE m | MAE GSD | NMAD GSD | RMSE GSD | LE90 GSD | lit MAE GSD | "
                  "lit LE90 GSD | shadow MAE GSD | cast MAE GSD | cast LE90 GSD | cast max too high GSD | "
                  "cast cells > 2 GSD high | beats L1 plane | load |",
                  "|---|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---|---:|"]
        for r in band_rows:
            a, li, sh, ca = r["all"], r["lit"] or {}, r["shadow"] or {}, r.get("cast") or {}
            lines.append(f"| {r['budget']} | {r['iters']} | {r['train_s']:.0f} | {a['mae']:.2f} | {a['mae_gsd']:.2f} | "
                         f"{a['nmad_gsd']:.2f} | {a['rmse_gsd']:.2f} | {a['le90_gsd']:.2f} | "
                         f"{_fmt(li.get('mae_gsd'))} | {_fmt(li.get('le90_gsd'))} | {_fmt(sh.get('mae_gsd'))} | "
                         f"{_fmt(ca.get('mae_gsd'))} | {_fmt(ca.get('le90_gsd'))} | "
                         f"{_fmt(r.get('cast_max_too_high_gsd'))} | {_count(r, 'cast')} | "
                         f"{'yes' if r['beats_l1_plane'] else 'no'} | {r['load_start']:.1f}-{r['load_end']:.1f} |")
        lines.append("")
        lola = [r for r in band_rows if r.get("altimetry")]
        if lola:
            a = lola[-1]["altimetry"]
            lines += [f"DEM vs LOLA as the last build's report headlines it ({a.get('shots', 'all')} shots): "
                      f"n {a.get('n')}, median {_fmt(a.get('median'))} m, NMAD {_fmt(a.get('nmad'))} m, "
                      f"RMSE {_fmt(a.get('rmse'))} m" + _anchored_lola(a.get("anchor_shots")) + ".", ""]
    lines += _edge_table(latest)
    lines += _albedo_table(latest)
    lines += _budget_choice(latest, make_config("surface").train.iters)
    path.write_text("\n".join(lines) + "\n")


def _albedo_table(latest: dict) -> list:
    """The default builds' albedo on ground that only scattered light reaches, against the lit
    ground's (:func:`albedo_score`), with the images' learned exposure offsets."""
    rows = [latest[(band, "default")] for band in SUNS
            if (band, "default") in latest and latest[(band, "default")].get("albedo_lit_cells")]
    if not rows:
        return []
    out = ["## Albedo where only scattered light reaches (default budget)", "",
           "Median of the recovered albedo over the truth's on the cells in shadow in every view (`floor`) and on "
           "those lit in every view (`lit`); `floor / lit` is 1 where the shadowed ground's albedo is as right as "
           "the lit ground's (the recovered albedo's unit is the model's own). `offsets`: the learned per-image "
           "exposure offsets (I/F; each at most its image's dark level, the darkest pixel in a thousand).", "",
           "| scene | floor cells | floor ratio | lit cells | lit ratio | floor / lit | offsets I/F |",
           "|---|---:|---:|---:|---:|---:|---|"]
    for r in rows:
        exp = (r.get("photometry") or {}).get("exposure") or {}
        offs = exp.get("offset_if")
        offs = "-" if not exp.get("learned") or offs is None else ", ".join(f"{v:.1e}" for v in offs)
        out.append(f"| {r['scene']} | {r.get('albedo_floor_cells', 0)} | {_fmt(r.get('albedo_floor_ratio'))} | "
                   f"{r['albedo_lit_cells']} | {_fmt(r.get('albedo_lit_ratio'))} | "
                   f"{_fmt(r.get('albedo_floor_over_lit'))} | {offs} |")
    return out + [""]


def _anchored_lola(b: dict | None) -> str:
    if not b:
        return ""
    return (f"; on the {b.get('n')} shots it anchored on (labelled so in the report, not a check): median "
            f"{_fmt(b.get('median'))} m, NMAD {_fmt(b.get('nmad'))} m, RMSE {_fmt(b.get('rmse'))} m")


def _budget_order(latest, band):
    def key(b):
        return float("inf") if b == "default" else float(b)

    return sorted((b for (s, b) in latest if s == band), key=key)


def _scene_paragraph() -> str:
    return ("Scenes: 3 x 3 km of the USGS NAC DEM of the Apollo 15 site (30 m posting) around Hadley Rille's bend "
            f"(centre {SITE[0]:.4f} E, {SITE[1]:.4f} N; ~350 m of relief), a 7.5 m mesh of the DEM's cubic spline "
            "rendered by Mitsuba 3.9 (`scalar_rgb`, path tracer, max_depth 5: up to three bounces of scattered "
            "light; 64 paths per pixel; Lambertian BSDF with a smooth albedo field, mean 0.12; point Sun), six "
            "256 x 256 pinhole views from 50 km at 0-25 deg emission (five train, one test), LOLA-like shots with "
            "LOLA's error budget (`lunar_satnerf.scene.lola`). `lit`: cells lit in every view; `shadow`: cells in "
            "shadow (cast or attached) in at least one view; `cast`: cells in cast shadow (the Sun above their "
            "tangent plane, hidden by terrain) in at least one view (`truth/cast_shadow_fraction.tif`); "
            "`cast max too high`: the largest DEM-minus-truth over cast-shadow cells (a shadowed floor filled in). `load`: the machine's 1-minute load average at the build's start and end (2 cores; "
            "above 2, other work shared them: budgets are wall-clock seconds, so `steps` is what the build got).")


def _edge_table(latest) -> list:
    """Where the default builds' cast-shadow cells go wrong: by distance from the grid's edge."""
    rows = [(band, latest[(band, "default")]) for band in SUNS
            if (band, "default") in latest and latest[(band, "default")].get("cast_by_edge")]
    if not rows:
        return []
    out = ["## Cast-shadow cells by distance from the DEM's edge (default budget)", "",
           "The DEM grid's cells counted from its nearest edge (0: the border row or column; one cell is "
           "3 GSD); per band, the cast-shadow cells, the largest height excess and the cells more than "
           "2 GSD too high.", "",
           "| scene | cells from the edge | cast cells | max too high GSD | > 2 GSD high |", "|---|---|---:|---:|---:|"]
    for band, r in rows:
        for e in r["cast_by_edge"]:
            out.append(f"| {band} | {e['edge_cells']} | {e['n']} | {_fmt(e['max_too_high_gsd'])} | {e['over_2gsd']} |")
    return out + [""]


def _count(r: dict, name: str) -> str:
    n, cells = r.get(f"{name}_over_2gsd"), (r.get(name) or {}).get("n")
    return "-" if n is None or not cells else f"{n} of {cells}"


#: a budget is on the plateau of its scene's curve when its MAE is within this factor of the best
PLATEAU = 1.10


def _budget_choice(latest, default_iters: int) -> list:
    """The default budget against the curve: per scene, the fewest steps on the plateau."""
    out = ["## The default budget, from these curves", "",
           f"`default` is the budget `lunar-dem build` uses when given none: the standard quality's "
           f"{default_iters} steps (a step count, so a busy machine makes a build slower, never worse). Per scene: "
           f"the best MAE over its budgets, the fewest steps of a build within {PLATEAU:.2f}x of it (the "
           "plateau), and where the default stands.", "",
           "| scene | best MAE GSD | fewest steps on the plateau | most steps off the plateau | default MAE / best | "
           "default on the plateau |", "|---|---:|---:|---:|---:|---|"]
    for band in SUNS:
        rows = [latest[(band, b)] for b in _budget_order(latest, band)]
        if not rows:
            continue
        best = min(r["all"]["mae_gsd"] for r in rows)
        on = [r["iters"] for r in rows if r["all"]["mae_gsd"] <= PLATEAU * best]
        off = [r["iters"] for r in rows if r["all"]["mae_gsd"] > PLATEAU * best]
        d = latest.get((band, "default"))
        ratio = "-" if d is None else f"{d['all']['mae_gsd'] / best:.2f}"
        ok = "-" if d is None else ("yes" if d["all"]["mae_gsd"] <= PLATEAU * best else "no")
        out.append(f"| {band} | {best:.3f} | {min(on)} | {max(off) if off else '-'} | {ratio} | {ok} |")
    return out + [""]


def _targets(latest) -> list:
    out = ["## Against the done-when of issue 15 (with the defaults)", "",
           "| scene | target MAE | default-budget MAE GSD | LE90 GSD (< 1) | cast-shadow max too high GSD (< 2) | "
           "cast cells > 2 GSD high | met |", "|---|---:|---:|---:|---:|---:|---|"]
    for band, target in TARGETS.items():
        r = latest.get((band, "default"))
        if r is None:
            continue
        a = r["all"]
        high = r.get("cast_max_too_high_gsd")
        ok = a["mae_gsd"] < target and a["le90_gsd"] < 1.0 and high is not None and high < 2.0
        out.append(f"| {band} | < {target} GSD | {a['mae_gsd']:.2f} | {a['le90_gsd']:.2f} | "
                   f"{_fmt(high)} | {_count(r, 'cast')} | {'yes' if ok else 'no'} |")
    return out + [""]


def main(argv=None) -> None:
    args = _parse(argv)
    rows_path, cache = Path(args.rows), Path(args.cache)
    rows = _load_rows(rows_path)
    if args.report:
        write_report(rows, Path(args.out))
        return
    if args.rescore:
        specs, seen = scenes(args.size, args.spp), set()
        for r in reversed(rows):               # the latest row of a (scene, budget) owns its build folder
            if (r["scene"], r["budget"]) in seen:
                continue
            seen.add((r["scene"], r["budget"]))
            build_dir = cache / "builds" / f"{r['scene']}_{r['budget']}"
            ds_dir = dataset(r["scene"], specs[r["scene"]], cache)
            r.update(score(ds_dir, build_dir / "dem.tif"))
            r.update(albedo_score(ds_dir, build_dir / "albedo.tif"))
            r["altimetry"] = _lola_summary(json.loads((build_dir / "report.json").read_text()))
            r["rescored"] = datetime.datetime.now().isoformat(timespec="seconds")
        _save_rows(rows_path, rows)
        write_report(rows, Path(args.out))
        return
    specs = scenes(args.size, args.spp)
    done = {(r["scene"], r["budget"]) for r in rows}
    for band in [b.strip() for b in args.scenes.split(",") if b.strip()]:
        ds_dir = dataset(band, specs[band], cache)
        for budget in [b.strip() for b in args.budgets.split(",") if b.strip()]:
            if args.skip_done and (band, budget) in done:
                continue
            row = run_build(band, ds_dir, budget, cache, args.threads)
            rows.append(row)
            _save_rows(rows_path, rows)
            write_report(rows, Path(args.out))
            print(f"{band} {budget}: {row['iters']} steps, MAE {row['all']['mae']:.2f} m "
                  f"({row['all']['mae_gsd']:.2f} GSD), LE90 {row['all']['le90_gsd']:.2f} GSD", flush=True)


if __name__ == "__main__":
    main()
