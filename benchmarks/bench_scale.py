"""How cost grows with the work: image size, tiles, workers -> docs/benchmarks/scale.md (+ JSON, PNG).

Parts (``--parts``, each saves its rows into ``docs/benchmarks/scale.json``, replacing that part's
earlier rows; the Markdown is rewritten from all rows, so parts can run at different times):

``simulate``
    ``lunar-dem simulate --preset small`` with 4 views of 128, 256 and 512 px: wall time and peak
    RSS against the pixel count.
``images``
    ``lunar-dem build`` (the default model, ``--quality draft``, ``--iters`` fixed steps) on 4
    views of 512 ... 4096 px: the 256 px ``small`` views enlarged by whole factors
    (:func:`lunar_satnerf.scene.upscale.upscale_dataset`: every pixel repeated, the pinhole
    intrinsics scaled; ``gsd_m`` and so the DEM grid kept, so that only the images grow), with the default
    ``--memory-gb`` (past it rays are cast per batch from pixel indices), and 2048 px
    (``--stored-factor``) once more with a budget that stores every ray. Peak RSS of the build process and the
    report's stage times (load, train, extract).
``pushbroom``
    one near-nadir pushbroom view 5064 samples wide (an LROC NAC line) and 2048 ... 20000 lines
    long (``--lines``), at 0.59 m GSD over a strip scene sized to it (the ``large`` preset's
    terrain and crater density, terrain nodes every 2 m, cast shadows, PSF and detector):
    ``lunar-dem simulate --spec`` (which renders and writes the view block by block) and
    ``lunar-dem build`` on it (``--iters`` fixed steps): wall time and peak RSS of each against
    the image's pixels.
``tiles``
    the ``large`` preset (700 x 700 m, 4 pushbroom views of 384 px) built untiled and as 4 x 4
    tiles (``--tile-size 175 --tile-overlap 25``; part ``tiles-2x2``: 2 x 2 tiles of 350 + 50 m; the same
    ``--iters`` per tile) with 1 and 2 local workers, once through a ``dask scheduler`` +
    ``dask worker`` started here, and once with ``--tile-seams independent`` (``--tile-modes``):
    wall time, peak RSS, seam RMS in every overlap, the mosaic's MAE against the truth, and the
    issue's test (every seam < 0.1 GSD, MAE within 10 % of the untiled build's).

Fitted exponents are least-squares slopes of log(cost) against log(pixels). The 20 x 20 km
estimate scales the measured per-tile costs (training per step, extraction per DEM cell, the
per-tile overhead) to 1 km tiles at 1 m posting.

Every measured process runs with ``nice -n 19``, one BLAS/torch thread per process; the machine
is shared (its load is recorded beside each part). Run from the repository root:
``.venv/bin/python benchmarks/bench_scale.py`` (``--parts images`` etc.; ``--quick`` for a small
smoke run into a temporary folder, writing nothing under docs/).
"""

from __future__ import annotations

import argparse
import json
import math
import os
import shutil
import socket
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

import numpy as np  # noqa: E402

PARTS = ("simulate", "images", "pushbroom", "tiles", "tiles-2x2")
#: part pushbroom: samples per line (LROC NAC), GSD (m), terrain node spacing (m), craters per km^2
NAC_SAMPLES, NAC_GSD_M, NAC_TERRAIN_M, NAC_CRATERS_PER_KM2 = 5064, 0.59, 2.0, 300.0
#: the tile sites: 4 x 4 and 2 x 2 tiles of the large preset (part -> --tile-size, --tile-overlap args)
TILE_GRIDS = {"tiles": ["--tile-size", "175", "--tile-overlap", "25"],
              "tiles-2x2": ["--tile-size", "350", "--tile-overlap", "50"]}
#: a 20 x 20 km site at 1 m posting, cut into tiles of this core side (m) and overlap (m)
PAPER_SITE_M, PAPER_POSTING_M, PAPER_TILE_M, PAPER_OVERLAP_M = 20000.0, 1.0, 1000.0, 50.0

#: the child's own peak is /proc's VmHWM: getrusage's ru_maxrss survives fork + exec, so it would
#: report this script's size at the fork whenever that is the larger
_CHILD = """
import json, re, resource, sys, time
from cli.main import main
t = time.perf_counter()
rc = main(sys.argv[1:])
wall = time.perf_counter() - t
hwm_kb = int(re.search(r"VmHWM:\\s*(\\d+)", open("/proc/self/status").read()).group(1))
print(json.dumps({"rc": rc, "wall_s": wall, "rss_self_mb": hwm_kb / 1024,
                  "rss_children_mb": resource.getrusage(resource.RUSAGE_CHILDREN).ru_maxrss / 1024}))
"""


def _env() -> dict:
    return {**os.environ, "PYTHONPATH": str(ROOT), "OMP_NUM_THREADS": "1", "OPENBLAS_NUM_THREADS": "1",
            "MKL_NUM_THREADS": "1"}


def run_cli(argv: list) -> dict:
    """``lunar-dem ARGV`` in a niced child process: its rc, wall seconds and peak RSS (MiB)."""
    res = subprocess.run(["nice", "-n", "19", sys.executable, "-c", _CHILD, *map(str, argv)], env=_env(),
                         capture_output=True, text=True)
    lines = [ln for ln in res.stdout.splitlines() if ln.startswith("{\"rc\"")]
    if not lines:
        raise RuntimeError(f"lunar-dem {' '.join(map(str, argv))} gave no result: {res.stderr[-3000:]}")
    return json.loads(lines[-1])


def loadavg() -> list:
    return [round(v, 2) for v in os.getloadavg()]


def fit_exponent(x, y) -> float | None:
    """Slope of log y against log x (None with fewer than 2 points)."""
    x, y = np.asarray(x, float), np.asarray(y, float)
    ok = (x > 0) & (y > 0)
    if ok.sum() < 2:
        return None
    return float(np.polyfit(np.log(x[ok]), np.log(y[ok]), 1)[0])


# ---------------------------------------------------------------------------------------------
# parts


def part_simulate(work: Path, sizes, emit) -> None:
    for px in sizes:
        out = work / f"sim_{px}"
        r = run_cli(["simulate", "--preset", "small", "--out", out, "--views", 4, "--size", px, "-q"])
        emit({"part": "simulate", "px": px, "views": 4, "pixels": 4 * px * px, "wall_s": r["wall_s"],
              "rss_mb": r["rss_self_mb"], "rc": r["rc"], "load": loadavg()})
        print(f"simulate {px} px: {r['wall_s']:.1f} s, {r['rss_self_mb']:.0f} MiB", flush=True)


def _simulated(folder: Path, preset: str, px: int) -> Path:
    """A 4-view dataset of ``preset`` at ``px`` in ``folder`` (simulated unless already there)."""
    if not (folder / "scene.json").is_file():
        r = run_cli(["simulate", "--preset", preset, "--out", folder, "--views", 4, "--size", px, "-q"])
        if r["rc"] != 0:
            raise RuntimeError(f"lunar-dem simulate --preset {preset} --size {px} failed")
    return folder


def _build_row(part: str, r: dict, out: Path, **extra) -> dict:
    rep = json.loads((out / "report.json").read_text()) if (out / "report.json").is_file() else {}
    truth = rep.get("truth") or {}
    return {"part": part, **extra, "rc": r["rc"], "wall_s": r["wall_s"], "rss_mb": r["rss_self_mb"],
            "rss_children_mb": r["rss_children_mb"], "timings": rep.get("timings"), "mae_m": truth.get("mae"),
            "mae_gsd": truth.get("mae_gsd"), "seams": rep.get("seams"), "seams_unaligned": rep.get("seams_unaligned"), "seam_rms_max_gsd": rep.get("seam_rms_max_gsd"),
            "tiles": [{k: t.get(k) for k in ("name", "status", "seconds", "iters", "timings", "bounds", "wave",
                                             "seam_control_points")}
                      for t in (rep.get("tiles") or {}).get("items", [])],
            "grid_shape": (rep.get("grid") or {}).get("shape"), "posting_m": rep.get("posting_m"), "load": loadavg()}


def part_images(work: Path, base_px: int, factors, iters: int, emit, stored_factor: int, anchors: str | None) -> None:
    from lunar_satnerf.scene.upscale import upscale_dataset

    base = _simulated(work / f"img_base_{base_px}", "small", base_px)
    runs = [(f, None) for f in factors] + [(stored_factor, 64.0)]
    for f, mem in runs:
        ds = work / f"img_{base_px * f}"
        if not ds.exists():
            upscale_dataset(base, ds, f, scale_gsd=False)
        out = work / f"img_build_{base_px * f}_{mem}"
        shutil.rmtree(out, ignore_errors=True)
        argv = ["build", ds, "--out", out, "--quality", "draft", "--iters", iters, "-q"]
        if anchors is not None:
            argv += ["--anchors", anchors]
        if mem is not None:
            argv += ["--memory-gb", mem]
        r = run_cli(argv)
        px = base_px * f
        row = _build_row("images", r, out, px=px, views=4, pixels=4 * px * px, memory_gb=mem, iters=iters,
                         anchors=anchors or "default")
        emit(row)
        print(f"build 4 x {px} px (memory {mem or 'default'}): rc {r['rc']}, {r['wall_s']:.1f} s, "
              f"{r['rss_self_mb']:.0f} MiB, timings {row['timings']}", flush=True)
        shutil.rmtree(out, ignore_errors=True)


def nac_spec(lines: int, samples: int = NAC_SAMPLES) -> dict:
    """The scene spec (a dict) of part ``pushbroom``: one view of ``samples x lines`` (module docstring)."""
    from lunar_satnerf.scene.presets import preset
    from lunar_satnerf.scene.spec import spec_to_dict, with_overrides

    coverage = 1.15
    east, north = samples * NAC_GSD_M / coverage, lines * NAC_GSD_M / coverage
    spec = with_overrides(
        preset("large"), views=1, name=f"nac-strip-{lines}", extent_m=[east, north],
        terrain__resolution_m=NAC_TERRAIN_M, terrain__craters__d_min_m=10.0,
        terrain__craters__count=int(round(NAC_CRATERS_PER_KM2 * east * north / 1e6)),
        views__size_px=samples, views__lines_px=lines, views__coverage=coverage,
        # heading north (azimuth 270 + 90), so the strip's lines run along the scene's long side
        views__explicit=[{"emission_deg": 5.0, "azimuth_deg": 270.0, "sun_elevation_deg": 25.0,
                          "sun_azimuth_deg": 120.0}],
        effects=["cast_shadows", "psf_blur", "sensor_noise"])
    return spec_to_dict(spec)


def part_pushbroom(work: Path, lines_list, iters: int, emit, samples: int = NAC_SAMPLES) -> None:
    for lines in lines_list:
        spec_path, ds, out = work / f"nac_{lines}.json", work / f"nac_{lines}", work / f"nac_build_{lines}"
        spec_path.write_text(json.dumps(nac_spec(lines, samples), indent=1))
        shutil.rmtree(ds, ignore_errors=True)
        shutil.rmtree(out, ignore_errors=True)
        sim = run_cli(["simulate", "--spec", spec_path, "--out", ds, "-q"])
        row = {"part": "pushbroom", "samples": samples, "lines": lines, "pixels": samples * lines,
               "sim_rc": sim["rc"], "sim_wall_s": sim["wall_s"], "sim_rss_mb": sim["rss_self_mb"]}
        if sim["rc"] == 0:
            m = json.loads((ds / "scene.json").read_text())
            row.update(effect_seconds=m.get("effect_seconds"), gsd_m=m.get("gsd_m"),
                       extent_m=nac_spec(lines, samples)["extent_m"],
                       terrain_margin_m=(m.get("generator") or {}).get("terrain_margin_m"),
                       image_mb=(ds / m["images"][0]["image"]).stat().st_size / 2 ** 20)
            r = run_cli(["build", ds, "--out", out, "--quality", "draft", "--iters", iters, "-q"])
            row.update({k: v for k, v in _build_row("pushbroom", r, out).items() if k != "part"}, iters=iters)
        else:
            row.update(rc=None, load=loadavg())
        emit(row)
        print(f"pushbroom {samples} x {lines}: simulate rc {sim['rc']} {sim['wall_s']:.0f} s "
              f"{sim['rss_self_mb']:.0f} MiB; build rc {row.get('rc')} {row.get('wall_s') or 0:.0f} s "
              f"{row.get('rss_mb') or 0:.0f} MiB, MAE {row.get('mae_gsd')} GSD", flush=True)
        shutil.rmtree(out, ignore_errors=True)
        shutil.rmtree(ds, ignore_errors=True)


def _start_scheduler(work: Path):
    sched_file = work / "scheduler.json"
    sched_file.unlink(missing_ok=True)
    sched = subprocess.Popen(["nice", "-n", "19", sys.executable, "-m", "distributed.cli.dask_scheduler",
                              "--scheduler-file", str(sched_file), "--no-dashboard", "--host", "127.0.0.1"],
                             env=_env(), stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    for _ in range(300):
        if sched_file.is_file() and json.loads(sched_file.read_text() or "{}").get("address"):
            break
        time.sleep(0.1)
    address = json.loads(sched_file.read_text())["address"]
    worker = subprocess.Popen(["nice", "-n", "19", sys.executable, "-m", "distributed.cli.dask_worker", address,
                               "--nthreads", "1", "--no-dashboard"], env=_env(), stdout=subprocess.DEVNULL,
                              stderr=subprocess.DEVNULL)
    return address, [worker, sched]


def part_tiles(work: Path, px: int, iters: int, modes, emit, part: str = "tiles") -> None:
    """The tiled site: each of ``modes`` is ``untiled``, ``N-worker(s)`` or ``scheduler``, optionally
    with ``:independent`` (``--tile-seams independent``; default the build's, anchored)."""
    site = _simulated(work / f"site_{px}", "large", px)
    tile_args = TILE_GRIDS[part]
    for mode in modes:
        run, _, seams = mode.partition(":")
        out = work / f"{part}_{run}_{seams or 'anchored'}"
        shutil.rmtree(out, ignore_errors=True)
        argv = ["build", site, "--out", out, "--quality", "draft", "--iters", iters, "-q"]
        procs = []
        if run == "untiled":
            pass
        elif run == "scheduler":
            address, procs = _start_scheduler(work)
            argv += [*tile_args, "--scheduler", address]
        else:
            argv += [*tile_args, "--workers", run.split("-")[0]]
        if run != "untiled":
            argv += ["--tile-seams", seams or "anchored"]
        try:
            r = run_cli(argv)
        finally:
            for p in procs:
                p.terminate()
                p.wait(timeout=60)
        row = _build_row(part, r, out, mode=run, seam_mode=None if run == "untiled" else (seams or "anchored"),
                         px=px, iters=iters, tile_size_m=float(tile_args[1]), tile_overlap_m=float(tile_args[3]))
        emit(row)
        print(f"site {mode}: rc {r['rc']}, {r['wall_s']:.1f} s, {r['rss_self_mb']:.0f} MiB (children "
              f"{r['rss_children_mb']:.0f}), MAE {row['mae_m']}, seam max {row['seam_rms_max_gsd']} GSD", flush=True)


# ---------------------------------------------------------------------------------------------
# the report


def _fmt(v, spec=".2f"):
    return "-" if v is None else format(v, spec)


def paper_estimate(rows: list) -> dict | None:
    """The 20 x 20 km estimate from the tiled rows (module docstring)."""
    tiled = sorted((r for r in rows if r["part"] == "tiles" and r["mode"] != "untiled" and r["tiles"]),
                   key=lambda r: r["mode"] != "1-worker")  # one worker's tiles had the cores to themselves
    if not tiled:
        return None
    r = tiled[0]
    done = [t for t in r["tiles"] if t["timings"]]
    train_per_step = float(np.median([t["timings"]["train"] / max(1, t["iters"]) for t in done]))
    posting = r["posting_m"]
    # extraction = a + b cells, fitted over the tiles and the untiled build of the same site
    cells = [(t["bounds"][1] - t["bounds"][0]) * (t["bounds"][3] - t["bounds"][2]) / posting ** 2 for t in done]
    secs = [t["timings"]["extract"] for t in done]
    for u in (u for u in rows if u["part"] == "tiles" and u["mode"] == "untiled" and u["timings"]):
        cells.append(float(np.prod(u["grid_shape"])))
        secs.append(u["timings"]["extract"])
    b, a = np.polyfit(cells, secs, 1) if len(set(cells)) > 1 else (secs[-1] / cells[-1], 0.0)
    extract_per_cell, extract_fixed = (float(b), float(a)) if b > 0 else (secs[-1] / cells[-1], 0.0)
    # the tiles' grids hardly differ in size, so their line is noise; the NAC-size builds' grids
    # (0.9-3.5 M cells) measure the cost per cell where it dominates
    big = [(float(np.prod(u["grid_shape"])), u["timings"]["extract"]) for u in rows
           if u["part"] == "pushbroom" and u.get("rc") == 0 and u.get("timings") and u.get("grid_shape")]
    extract_from = "tiles"
    if big:
        extract_per_cell = float(np.median([t / c for c, t in big]))
        extract_fixed, extract_from = 0.0, "pushbroom"
    overhead = float(np.median([t["seconds"] - sum(t["timings"].get(k, 0.0) for k in ("train", "extract"))
                                for t in done])) + extract_fixed
    n_side = math.ceil(PAPER_SITE_M / PAPER_TILE_M)
    n_tiles = n_side * n_side
    tile_cells = ((PAPER_TILE_M + PAPER_OVERLAP_M) / PAPER_POSTING_M) ** 2
    from lunar_satnerf.config import make_config

    steps = {q: make_config("surface", q).train.iters for q in ("draft", "standard")}
    per_tile = {q: steps[q] * train_per_step + tile_cells * extract_per_cell + overhead for q in steps}
    return {"from": r["mode"], "extract_from": extract_from, "tiles": n_tiles, "tile_cells": tile_cells, "train_s_per_step": train_per_step,
            "extract_s_per_cell": extract_per_cell, "overhead_s": overhead, "steps": steps, "per_tile_s": per_tile,
            "wall_h": {q: {n: math.ceil(n_tiles / n) * per_tile[q] / 3600 for n in (1, 2, 16, 64, 400)}
                       for q in per_tile}}


def _section(title: str, header: str, align: str) -> list:
    """A Markdown section's title and its table's first two lines."""
    return [f"## {title}", "", header, align]


def _tile_criteria(r: dict, untiled: dict | None) -> str:
    """The issue's test of a tiled run: every seam RMS < 0.1 GSD, mosaic MAE within 10 % of the untiled build's."""
    if r["mode"] == "untiled" or r.get("seam_rms_max_gsd") is None or r.get("mae_m") is None:
        return "-"
    ok = r["seam_rms_max_gsd"] < 0.1 and untiled is not None and untiled.get("mae_m") and (
        r["mae_m"] <= 1.1 * untiled["mae_m"])
    ratio = f"{r['mae_m'] / untiled['mae_m']:.2f} x untiled" if untiled and untiled.get("mae_m") else "no untiled row"
    return f"{'met' if ok else 'MISSED'} ({ratio})"


def _tile_section(til: list) -> list:
    size, overlap = til[0].get("tile_size_m", 175.0), til[0].get("tile_overlap_m", 25.0)
    side = math.ceil(700.0 / size - 1e-9)
    L = _section(f"a site of {side * side} tiles (`large` preset, 700 x 700 m, 4 pushbroom views of {til[0]['px']} px; "
                 f"{side} x {side} tiles of {size:g} m + {overlap:g} m overlap; {til[0]['iters']} steps per tile)",
                 "| run | seams | rc | wall s | peak RSS MiB (main / largest child) | mosaic MAE m | MAE GSD | "
                 "worst seam RMS GSD | criteria | machine load |", "|---|---|---:|---:|---|---:|---:|---:|---|---|")
    untiled = next((r for r in til if r["mode"] == "untiled"), None)
    for r in til:
        L.append(f"| {r['mode']} | {r.get('seam_mode') or '-'} | {r['rc']} | {r['wall_s']:.1f} | {r['rss_mb']:.0f} / "
                 f"{r['rss_children_mb']:.0f} | {_fmt(r['mae_m'], '.3f')} | {_fmt(r['mae_gsd'])} | "
                 f"{_fmt(r['seam_rms_max_gsd'])} | {_tile_criteria(r, untiled)} | {r['load'][0]} |")
    L += ["", "`criteria`: the issue's test, every overlap's seam RMS < 0.1 GSD and the mosaic's MAE within 10 % of the "
          "untiled build's. `anchored` seams: tiles in four waves, each anchored on its finished neighbours' heights in "
          "the overlap (lunar_satnerf.tileseams); `independent`: every tile at once, aligned afterwards by a vertical "
          "offset per tile only."]
    one = next((r for r in til if r["mode"] == "1-worker" and r.get("seam_mode") != "independent"), None)
    two = next((r for r in til if r["mode"] == "2-workers" and r.get("seam_mode") != "independent"), None)
    if one and two:
        L += ["", f"Speed-up of 2 local workers over 1: {one['wall_s'] / two['wall_s']:.2f} x (2 cores, shared)."]
        waves = {}
        for t in two.get("tiles") or []:
            if t.get("wave") is not None:
                waves[t["wave"]] = waves.get(t["wave"], 0) + 1
        if waves and max(waves.values()) < 2:
            L[-1] += (f" The anchored waves hold {', '.join(str(waves[k]) for k in sorted(waves))} tile(s): with one "
                      "tile per wave the second worker has nothing to run, so no speed-up is possible on this grid.")
    first = next((r for r in til if r.get("seams_unaligned") and r["mode"] == "2-workers"
                  and r.get("seam_mode") != "independent"), None) or next(
        (r for r in til if r.get("seams_unaligned")), None)
    if first:
        raw = {tuple(s["tiles"]): s for s in first.get("seams_unaligned") or []}
        L += ["", f"Seams of the {first['mode']} ({first.get('seam_mode') or 'anchored'}) run: RMS of the two tiles' DEM "
              "difference in each overlap after the tiles' joint vertical alignment (before it where recorded):", "",
              "| tiles | cells | mean m | RMS m | RMS GSD | before: mean m | RMS GSD |", "|---|---:|---:|---:|---:|---:|---:|"]
        for s in first["seams"]:
            b = raw.get(tuple(s["tiles"]))
            L.append(f"| {s['tiles'][0]} / {s['tiles'][1]} | {s['n']} | {s['mean']:+.3f} | {s['rms']:.3f} | "
                     f"{s['rms_gsd']:.2f} | {_fmt(b and b['mean'], '+.3f')} | {_fmt(b and b['rms_gsd'])} |")
    L.append("")
    return L


def _pushbroom_section(rows: list) -> list:
    if not rows:
        return []
    r0 = rows[0]
    L = _section(f"one NAC-size pushbroom view ({r0['samples']} samples, {NAC_GSD_M} m GSD; simulate, then build: "
                 "default model, draft, fixed steps)",
                 "| lines | Mpx | scene km | simulate s | simulate RSS MiB | image MiB | build rc | build s | load s | "
                 "train s | extract s | build RSS MiB | DEM grid | MAE GSD | machine load |",
                 "|---:|---:|---|---:|---:|---:|---:|---:|---:|---:|---:|---:|---|---:|---|")
    for r in rows:
        t = r.get("timings") or {}
        ext = r.get("extent_m") or [0, 0]
        L.append(f"| {r['lines']} | {r['pixels'] / 1e6:.1f} | {ext[0] / 1e3:.2f} x {ext[1] / 1e3:.2f} | "
                 f"{r['sim_wall_s']:.0f} | {r['sim_rss_mb']:.0f} | {_fmt(r.get('image_mb'), '.0f')} | "
                 f"{_fmt(r.get('rc'), 'd')} | {_fmt(r.get('wall_s'), '.0f')} | {_fmt(t.get('load'), '.1f')} | "
                 f"{_fmt(t.get('train'), '.0f')} | {_fmt(t.get('extract'), '.0f')} | {_fmt(r.get('rss_mb'), '.0f')} | "
                 f"{r.get('grid_shape')} | {_fmt(r.get('mae_gsd'))} | {r['load'][0]} |")
    ok = [r for r in rows if r.get("rc") == 0 and r.get("timings")]
    px = [r["pixels"] for r in ok]
    L += ["", "Fitted exponents against pixels: simulate wall "
          f"{_fmt(fit_exponent(px, [r['sim_wall_s'] for r in ok]))}, simulate RSS {_fmt(fit_exponent(px, [r['sim_rss_mb'] for r in ok]))}, "
          f"build wall {_fmt(fit_exponent(px, [r['wall_s'] for r in ok]))}, build load "
          f"{_fmt(fit_exponent(px, [r['timings']['load'] for r in ok]))}, extract {_fmt(fit_exponent(px, [r['timings']['extract'] for r in ok]))}, "
          f"build RSS {_fmt(fit_exponent(px, [r['rss_mb'] for r in ok]))}. The scene grows with the view (same GSD), so "
          "the terrain (2 m nodes), the truth products and the DEM grid grow with the pixels too: what is bounded is "
          "the image's share (one block of rows while simulating, the training rays while building).", ""]
    return L


def write_markdown(doc: dict, path: Path) -> None:
    rows = doc["rows"]
    L = ["# How cost grows: image size, tiles, workers", "",
         "Written by `benchmarks/bench_scale.py` (issue 13); do not edit by hand. Machine: "
         f"{doc.get('machine')}; every measured process niced and single-threaded, on a machine shared "
         "with other engineers (the 1-minute load average is recorded beside each row).", ""]
    sim = [r for r in rows if r["part"] == "simulate"]
    if sim:
        L += _section("simulate (4 views of the `small` preset)", "| px | Mpx (4 views) | wall s | peak RSS MiB | load |",
                      "|---:|---:|---:|---:|---|")
        L += [f"| {r['px']} | {r['pixels'] / 1e6:.2f} | {r['wall_s']:.1f} | {r['rss_mb']:.0f} | {r['load'][0]} |" for r in sim]
        L += ["", f"Fitted exponents against pixels: wall {_fmt(fit_exponent([r['pixels'] for r in sim], [r['wall_s'] for r in sim]))}, "
              f"RSS {_fmt(fit_exponent([r['pixels'] for r in sim], [r['rss_mb'] for r in sim]))}.", ""]
    img = [r for r in rows if r["part"] == "images"]
    if img:
        L += _section("build against image size (4 views, default model, draft, fixed steps, "
                      f"anchors: {img[0].get('anchors', 'default')})",
                      "| px | Mpx | --memory-gb | rc | wall s | load s | train s | extract s | peak RSS MiB | DEM grid | "
                      "MAE GSD | machine load |", "|---:|---:|---:|---:|---:|---:|---:|---:|---:|---|---:|---|")
        for r in img:
            t = r["timings"] or {}
            L.append(f"| {r['px']} | {r['pixels'] / 1e6:.1f} | {r['memory_gb'] or 'default'} | {r['rc']} | {r['wall_s']:.1f} | "
                     f"{_fmt(t.get('load'), '.1f')} | {_fmt(t.get('train'), '.1f')} | {_fmt(t.get('extract'), '.1f')} | "
                     f"{r['rss_mb']:.0f} | {r['grid_shape']} | {_fmt(r['mae_gsd'])} | {r['load'][0]} |")
        d = [r for r in img if r["memory_gb"] is None and r["timings"]]
        px = [r["pixels"] for r in d]
        L += ["", "Fitted exponents against pixels (default budget): "
              + ", ".join(f"{k} {_fmt(fit_exponent(px, [r['timings'].get(k, 0) for r in d]))}" for k in ("load", "train", "extract"))
              + f", peak RSS {_fmt(fit_exponent(px, [r['rss_mb'] for r in d]))}.", ""]
    L += _pushbroom_section([r for r in rows if r["part"] == "pushbroom"])
    for part in TILE_GRIDS:
        til = [r for r in rows if r["part"] == part]
        if til:
            L += _tile_section(til)
    est = paper_estimate(rows)
    if est:
        L += ["## paper estimate: a 20 x 20 km site at 1 m posting", "",
              f"{est['tiles']} tiles of {PAPER_TILE_M:.0f} m (+{PAPER_OVERLAP_M:.0f} m overlap), "
              f"{est['tile_cells'] / 1e6:.2f} M cells each. From the {est['from']} tiled run: training "
              f"{est['train_s_per_step'] * 1e3:.0f} ms per step (the train stage over its steps; a fixed batch, so "
              "independent of the tile's area, but it holds the tile's one-off anchor set-up - tie-point matching - "
              "which more steps would spread), "
              f"extraction {est['extract_s_per_cell'] * 1e6:.1f} us per DEM cell ("
              + ("the median over the NAC-size pushbroom builds above, whose grids of 0.9 M cells and more make "
                 "the per-cell cost dominate" if est.get("extract_from") == "pushbroom" else
                 "a line through the tiles' and the untiled build's extraction times")
              + f"), {est['overhead_s']:.1f} s per tile otherwise (start, load, compare, write"
              + (", and the line's intercept" if est.get("extract_from") != "pushbroom" else "")
              + "). CPU only: no GPU was available to this task.", "",
              "| quality (steps) | per tile s | 1 worker h | 2 | 16 | 64 | 400 |", "|---|---:|---:|---:|---:|---:|---:|"]
        for q, s in est["per_tile_s"].items():
            w = est["wall_h"][q]
            L.append(f"| {q} ({est['steps'][q]}) | {s:.0f} | " + " | ".join(f"{w[n]:.1f}" for n in (1, 2, 16, 64, 400)) + " |")
        L += ["", "Assumptions, not measurements: that the preset's steps give a 1 km tile the accuracy they give an "
              "untiled build of that size (the tiles above had far fewer steps), and that workers do not share "
              "cores. Reading the images is in the per-tile overhead (each tile reads only its footprint windows)."]
    path.write_text("\n".join(L) + "\n")


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--parts", default=",".join(PARTS), help="comma-separated from " + ", ".join(PARTS))
    p.add_argument("--work", default=None, help="scratch folder (default a temporary one)")
    p.add_argument("--iters", type=int, default=100, help="training steps per build / per tile")
    p.add_argument("--factors", default="2,4,8,16", help="image enlargement factors of the 256 px views")
    p.add_argument("--tile-modes", default="untiled,1-worker,2-workers,scheduler,2-workers:independent",
                   help="tiled runs: untiled, N-worker(s) or scheduler, each optionally :independent "
                        "(--tile-seams independent; default anchored)")
    p.add_argument("--lines", default="2048,8192,20000",
                   help="part pushbroom: the views' line counts (rows of other line counts are kept)")
    p.add_argument("--anchors", default=None, help="--anchors of the image-size builds (default: the model's)")
    p.add_argument("--stored-factor", type=int, default=8, help="the enlargement also built with every ray stored")
    p.add_argument("--quick", action="store_true", help="small sizes, nothing written under docs/")
    p.add_argument("--out", default=str(ROOT / "docs" / "benchmarks" / "scale.md"))
    p.add_argument("--merge", nargs="*", default=[], metavar="JSON[:PARTS]",
                   help="take the parts measured into other runs' scale.json files (run at the same time "
                        "in other --work folders; only PARTS, comma-separated, where given), replacing those "
                        "parts here, and rewrite the Markdown")
    a = p.parse_args()
    from machine_info import cpu_model

    parts = [s for s in a.parts.split(",") if s] if not a.merge else []
    work = Path(a.work or tempfile.mkdtemp(prefix="bench_scale_"))
    work.mkdir(parents=True, exist_ok=True)
    out_md = Path(a.out) if not a.quick else work / "scale.md"
    out_json = out_md.with_suffix(".json")
    doc = json.loads(out_json.read_text()) if out_json.is_file() else {"rows": []}
    doc["machine"] = f"{cpu_model('unknown CPU')}, {os.cpu_count()} cores, {socket.gethostname()}"
    factors = [int(v) for v in a.factors.split(",")]
    for other in a.merge:
        path, _, only = other.partition(":")
        rows = json.loads(Path(path).read_text())["rows"]
        if only:
            rows = [r for r in rows if r["part"] in only.split(",")]
        got = {r["part"] for r in rows}
        doc["rows"] = [r for r in doc["rows"] if r["part"] not in got] + rows
        parts = [q for q in parts if q not in got]
    def save() -> None:
        out_json.write_text(json.dumps(doc, indent=1) + "\n")
        write_markdown(doc, out_md)

    lines = [int(v) for v in a.lines.split(",")]
    for part in parts:
        # a part's rows are replaced; part pushbroom keeps the rows of line counts not measured now
        doc["rows"] = [r for r in doc["rows"] if r["part"] != part or (part == "pushbroom" and r.get("lines") not in lines)]

        def emit(row):
            doc["rows"].append(row)
            doc["rows"].sort(key=lambda r: (r["part"], r.get("lines", 0)))
            save()

        if part == "simulate":
            part_simulate(work, [64, 128] if a.quick else [128, 256, 512], emit)
        elif part == "images":
            part_images(work, 32 if a.quick else 256, [1, 2] if a.quick else factors, 5 if a.quick else a.iters, emit,
                        stored_factor=a.stored_factor, anchors=a.anchors)
        elif part == "pushbroom":
            part_pushbroom(work, [64, 128] if a.quick else lines,
                           5 if a.quick else a.iters, emit, samples=48 if a.quick else NAC_SAMPLES)
        elif part in TILE_GRIDS:
            part_tiles(work, 128 if a.quick else 384, 5 if a.quick else a.iters, a.tile_modes.split(","), emit, part)
        else:
            raise SystemExit(f"unknown part {part!r}; use {', '.join(PARTS)}")
    if a.merge:
        save()
    print(f"wrote {out_md}")
    return 0


if __name__ == "__main__":
    sys.path.insert(0, str(Path(__file__).resolve().parent))
    raise SystemExit(main())
