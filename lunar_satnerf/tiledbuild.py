"""``lunar-dem build --tile-size``: a site built as tiles on Dask and mosaicked.

The stages (each timed in ``report.json``'s ``timings``):

``load``
    the dataset, the options and the output folder are checked as for an untiled build
    (:func:`lunar_satnerf.pipeline.build`); the mosaic's grid is the site's grid at the posting
    (``--tr``, or 3 x GSD), and every tile's product grid is a sub-grid of it;
``tiles``
    the tile grid (:func:`lunar_satnerf.tiles.tile_grid`); each tile seen by a training camera gets
    a manifest in ``OUT/tile_datasets/<row>_<col>/`` and a task (:func:`lunar_satnerf.tiles.run_tile`)
    that builds it into ``OUT/tiles/<row>_<col>/`` with the same options (budgets apply per tile);
    the tasks run on Dask (:mod:`lunar_satnerf.distributed`), wave by wave with ``seams="anchored"``
    (each tile of a later wave anchored on its finished neighbours' heights in their overlap,
    :mod:`lunar_satnerf.tileseams`; ``seam_control_points`` in its record). With ``resume`` the
    tiles whose report exists are kept, the others continued from their checkpoints or built;
``mosaic``
    in every overlap of two finished neighbours the count, mean and RMS of their DEM difference
    (``seams_unaligned``); the tiles' vertical offsets solved jointly from those means
    (:func:`dem.mosaic.solve_offsets`: datum differences the shared anchors left, zero on average,
    ``offset_m`` of each tile) and added to their DEMs; the seams again (``seams``, RMS also in
    GSD); then the tiles' DEM, albedo, shadow-free and uncertainty rasters feathered into
    ``OUT/<product>.tif`` and a hillshade of the mosaic DEM, block by block of rows from
    windows of the tiles' files (:class:`dem.mosaic.TileStack`: neither a whole tile nor the
    whole mosaic is held; the seams read only the overlaps);
``compare``
    the mosaic against the truth DEM where the dataset has one.

A tile that raised, or whose worker died more often than allowed, is listed in
``tiles_failed`` with its error; the mosaic is made of the others, and a rerun with ``resume``
builds only what is missing. A tile no training camera sees is listed as ``skipped``.
"""

from __future__ import annotations

import json
import logging
import shutil
import time
from dataclasses import asdict
from pathlib import Path

import numpy as np

from cameras.files import json_ready

from .errors import ConfigError, SatNerfError
from .tiles import TILE_DATASETS_DIR, TILES_DIR, TileJob, tile_grid, tile_manifest

__all__ = ["build", "build_tiled", "MOSAIC_PRODUCTS"]

log = logging.getLogger("lunar_satnerf.tiledbuild")

#: the tile products blended into the mosaic (the hillshade is recomputed from the mosaic DEM)
MOSAIC_PRODUCTS = ("dem", "albedo", "shadowfree", "uncertainty")
#: rows of the mosaic computed at a time for its hillshade (the other products: dem.write_raster's windows)
MOSAIC_BLOCK_ROWS = 512


def _mosaic_grid(ds, opts):
    from dem import MapGrid

    posting = opts.posting_m if opts.posting_m is not None else MapGrid.posting_from_gsd(ds.gsd_m)
    lon, lat, _ = ds.site
    return MapGrid.for_site(lon, lat, ds.local_bounds(), float(posting), body=ds.body, crs=opts.t_srs), float(posting)


def _open_out(plan):
    """The output folder, emptied where it replaces an earlier build, locked and marked incomplete."""
    from .outputs import OutputLock, write_marker

    out = plan.path
    if plan.state == "replace":  # check_out found only our products there
        shutil.rmtree(out)
    out.mkdir(parents=True, exist_ok=plan.state in ("empty", "resume"))
    lock = OutputLock(out).acquire()
    write_marker(out, "build", [TILES_DIR, TILE_DATASETS_DIR], complete=False)
    return lock


def _jobs(ds, out: Path, opts, tiles) -> tuple[list, list]:
    """The tile tasks, and the record of every tile (skipped ones with why)."""
    from .dataset import write_manifest

    tile_opts = {k: v for k, v in asdict(opts).items() if k not in ("resume", "overwrite", "progress")}
    jobs, records = [], []
    for tile in tile_grid(ds.local_bounds(), float(tiles.size_m), float(tiles.overlap_m)):
        manifest, info = tile_manifest(ds, tile)
        rec = {"name": tile.name, "row": tile.row, "col": tile.col, "core": list(tile.core),
               "bounds": list(tile.bounds), **info}
        records.append(rec)
        if manifest is None:
            rec.update(status="skipped", reason="no training camera sees this tile")
            log.warning("tile %s: no training camera sees it; skipped", tile.name)
            continue
        folder = out / TILE_DATASETS_DIR / tile.name
        folder.mkdir(parents=True, exist_ok=True)
        write_manifest(folder, manifest)
        if opts.resume and (out / TILES_DIR / tile.name / "report.json").is_file():
            rec.update(status="kept", **_kept(out / TILES_DIR / tile.name / "report.json"))
            continue
        jobs.append(TileJob(tile.name, str(folder), str(out / TILES_DIR / tile.name), tile_opts, opts.resume))
    return jobs, records


def _kept(report_path: Path) -> dict:
    """What the record of a tile finished by an earlier run says (from its report)."""
    report = json.loads(report_path.read_text())
    return {"iters": report.get("training", {}).get("iters"), "truth": report.get("truth"),
            "timings": report.get("timings")}


def _seams(done: dict, paths: dict, gsd: float, offsets: dict | None = None) -> list:
    """Seam statistics of every pair of neighbouring finished tiles, read from their DEM files
    (only the cells they share), with the tiles' vertical ``offsets`` where given."""
    from dem.mosaic import seam_stats_files

    offsets = offsets or {}
    names = sorted(done)
    seams = []
    for i, a in enumerate(names):
        for b in names[i + 1:]:
            ra, ca = done[a]["row"], done[a]["col"]
            rb, cb = done[b]["row"], done[b]["col"]
            if max(abs(ra - rb), abs(ca - cb)) != 1:
                continue
            s = seam_stats_files(paths[a], paths[b], offsets.get(a, 0.0), offsets.get(b, 0.0))
            if s["n"]:
                seams.append({"tiles": [a, b], **s, "rms_gsd": s["rms"] / gsd})
    return seams


def _tile_files(out: Path, done: dict, fname: str) -> dict:
    """``{tile: path}`` of one product of every finished tile, or {} when a tile lacks it."""
    paths = {n: out / TILES_DIR / n / fname for n in done}
    return paths if all(p.is_file() for p in paths.values()) else {}


def _write_hillshade(path: Path, dem_path: Path, grid, tags: dict) -> None:
    """The hillshade of the mosaic DEM as written (``dem_path``), block by block of rows, each
    read with a row above and below (the slope stencil's reach), so the blocks join as one
    hillshade of the whole."""
    from dem import DEM, RasterWriter, hillshade, read_raster

    rows = MOSAIC_BLOCK_ROWS
    with RasterWriter(path, grid, kind="hillshade", units="1", tags=tags) as w:
        for r0 in range(0, grid.height, rows):
            r1 = min(grid.height, r0 + rows)
            a, b = max(0, r0 - 1), min(grid.height, r1 + 1)
            heights, sub, _ = read_raster(dem_path, window=(a, 0, b - a, grid.width))
            shade = hillshade(DEM(heights, sub))
            w.write(np.asarray(shade[r0 - a:r1 - a], dtype=np.float32), row_off=r0)


def _mosaic(out: Path, stage: Path, done: dict, grid, gsd: float, tags: dict) -> tuple[dict, dict]:
    """Feather the finished tiles' products into ``stage``, block by block of rows (each tile is
    read by windows, the mosaic never held whole: :class:`dem.mosaic.TileStack`): the products
    written, and the seams before and after the tiles' joint vertical alignment and the offsets."""
    from dem import write_heights, write_raster
    from dem.mosaic import TileStack, solve_offsets

    from .pipeline import PRODUCTS

    dem_files = _tile_files(out, done, PRODUCTS["dem"][0])
    raw = _seams(done, dem_files, gsd)
    offsets = solve_offsets(sorted(done), raw)
    seams = _seams(done, dem_files, gsd, offsets)
    written = {}
    for product in MOSAIC_PRODUCTS:
        fname, units = PRODUCTS[product]
        files = _tile_files(out, done, fname)
        if not files:
            continue
        stack = TileStack(grid, files, offsets if product == "dem" else None)
        if product == "dem":
            write_heights(stage / fname, stack, grid, tags=tags)
        else:
            write_raster(stage / fname, stack, grid, kind=product, units=units, tags=tags)
        written[product] = fname
    _write_hillshade(stage / PRODUCTS["hillshade"][0], stage / written["dem"], grid, tags)
    written["hillshade"] = PRODUCTS["hillshade"][0]
    return written, {"seams": seams, "seams_unaligned": raw, "tile_offsets_m": offsets}


def _run(jobs: list, tiles, client, ds, out: Path, records: list) -> dict:
    """Run the tile tasks wave by wave (:mod:`lunar_satnerf.tileseams`); ``{name: (status, value)}``."""
    from .distributed import open_client, run_tasks
    from .tiles import run_tile
    from .tileseams import tile_wave

    if not jobs:
        return {}
    by_name = {r["name"]: r for r in records}
    waves: dict = {}
    for job in jobs:
        rec = by_name[job.name]
        rec["wave"] = tile_wave(rec["row"], rec["col"], tiles.seams)
        waves.setdefault(rec["wave"], []).append(job)
    finished = {r["name"] for r in records if r.get("status") == "kept"}
    results: dict = {}
    with open_client(tiles, max(len(w) for w in waves.values()), client) as c:
        for wave in sorted(waves):
            if tiles.seams == "anchored":
                for job in waves[wave]:
                    by_name[job.name]["seam_control_points"] = _anchor_on_neighbours(job, by_name, finished, ds,
                                                                                     out, tiles)
            done = run_tasks(c, run_tile, waves[wave], retries=0, threads=int(tiles.threads_per_worker))
            results.update(done)
            finished |= {name for name, (status, _) in done.items() if status == "done"}
    return results


def _anchor_on_neighbours(job, by_name: dict, finished: set, ds, out: Path, tiles) -> int:
    """Write the control heights the finished neighbours give ``job``'s tile into its dataset; their count."""
    from dem import read_raster

    from .pipeline import PRODUCTS
    from .tileseams import attach_control, neighbour_control

    rec = by_name[job.name]
    near = [n for n in sorted(finished) if max(abs(by_name[n]["row"] - rec["row"]),
                                               abs(by_name[n]["col"] - rec["col"])) == 1]
    dems = [read_raster(out / TILES_DIR / n / PRODUCTS["dem"][0])[:2] for n in near
            if (out / TILES_DIR / n / PRODUCTS["dem"][0]).is_file()]
    points = neighbour_control(ds.frame, rec["bounds"], dems, float(tiles.seam_sigma_gsd) * float(ds.gsd_m))
    n = attach_control(job.dataset, points)
    log.info("tile %s (wave %d): %d control heights from %d finished neighbours", job.name, rec["wave"], n, len(dems))
    return n


def _finish(out: Path, ds, opts, tiles, records: list, results: dict, grid, posting: float, timings: dict) -> dict:
    """Mosaic, compare and write ``report.json``; the report."""
    from . import __version__
    from .outputs import make_staging, write_marker
    from .pipeline import _publish_files

    by_name = {r["name"]: r for r in records}
    for name, (status, value) in results.items():
        if status == "done":
            by_name[name].update(status=value["status"], seconds=value["seconds"], iters=value["iters"],
                                 truth=value["truth"], timings=value.get("timings"))
        else:
            by_name[name].update(status="failed", error=value)
    done = {r["name"]: r for r in records if r.get("status") in ("done", "kept")}
    failed = [{"name": r["name"], "error": r["error"]} for r in records if r.get("status") == "failed"]
    if not done:
        why = "; ".join(f"{f['name']}: {f['error']}" for f in failed) or "no training camera sees any tile"
        raise SatNerfError(f"no tile was built ({why}); nothing was mosaicked: fix the cause and rerun with --resume")
    stage = make_staging(out, "build", inside=True)
    try:
        t = time.perf_counter()
        tags = {"MODEL": opts.model or "", "TILES": [r["name"] for r in done.values()]}
        written, seams = _mosaic(out, stage, done, grid, ds.gsd_m, tags)
        for r in records:
            if r["name"] in seams["tile_offsets_m"]:
                r["offset_m"] = seams["tile_offsets_m"][r["name"]]
        timings["mosaic"] = time.perf_counter() - t
        t = time.perf_counter()
        truth = None
        if "dem" in ds.truth:
            from .scoring import TruthScorer

            from dem import read_dem

            truth = TruthScorer(ds).score(read_dem(stage / written["dem"]))  # the product as written
        timings["compare"] = time.perf_counter() - t
        timings["total"] = sum(v for k, v in timings.items() if k != "total")
        report = json_ready({
            "software": {"name": "lunar-satnerf", "version": __version__},
            "dataset": str(ds.root),
            "options": {k: v for k, v in asdict(opts).items() if k != "progress"},
            "tiles": {"size_m": tiles.size_m, "overlap_m": tiles.overlap_m, "seams": tiles.seams,
                      "seam_sigma_gsd": tiles.seam_sigma_gsd, "scheduler": tiles.scheduler,
                      "workers": tiles.workers, "threads_per_worker": tiles.threads_per_worker, "items": records},
            "tiles_failed": failed,
            "seams": seams["seams"],
            "seams_unaligned": seams["seams_unaligned"],
            "seam_rms_max_gsd": max((s["rms_gsd"] for s in seams["seams"]), default=None),
            "grid": grid.to_dict(), "posting_m": posting,
            "products": written, "timings": timings,
            **({"truth": truth} if truth is not None else {}),
        })
        (stage / "report.json").write_text(json.dumps(report, indent=2) + "\n")
        names = sorted(p.name for p in stage.iterdir() if not p.name.startswith("."))
        _publish_files(stage, out)
    finally:
        if stage.exists():
            shutil.rmtree(stage, ignore_errors=True)
    write_marker(out, "build", [*names, TILES_DIR, TILE_DATASETS_DIR], complete=True)
    return report


def build_tiled(dataset_dir, out_dir, opts, tiles, client=None) -> dict:
    """Build the dataset as tiles (module docstring); the report (also ``OUT/report.json``).

    ``opts`` is a :class:`~lunar_satnerf.pipeline.BuildOptions`, ``tiles`` a
    :class:`~lunar_satnerf.tiles.TileOptions`, ``client`` a :class:`distributed.Client` to use
    (None: ``tiles.scheduler``'s, or an embedded cluster's).
    """
    from .dataset import load_dataset
    from .outputs import check_out
    from .pipeline import MIN_GRID_SIDE, _check_inputs, _check_options, _dataset_inputs

    t0 = time.perf_counter()
    _check_options(opts)
    tiles.check()
    ds = load_dataset(Path(dataset_dir).resolve(), allow_outside_paths=opts.allow_outside_paths)
    plan = check_out(out_dir, subcommand="build", overwrite=opts.overwrite, resume=opts.resume,
                     inputs=_dataset_inputs(ds))
    _check_inputs(ds, opts)
    grid, posting = _mosaic_grid(ds, opts)
    if tiles.size_m < MIN_GRID_SIDE * posting:
        raise ConfigError(f"--tile-size {tiles.size_m:g} m holds fewer than {MIN_GRID_SIDE} cells of the {posting:g} m "
                          f"posting; give a --tile-size of at least {MIN_GRID_SIDE * posting:g} m (or a finer --tr)")
    timings = {"load": time.perf_counter() - t0}
    lock = _open_out(plan)
    try:
        t = time.perf_counter()
        jobs, records = _jobs(ds, plan.path, opts, tiles)
        results = _run(jobs, tiles, client, ds, plan.path, records)
        timings["tiles"] = time.perf_counter() - t
        return _finish(plan.path, ds, opts, tiles, records, results, grid, posting, timings)
    finally:
        lock.release()



def build(dataset_dir, out_dir, options=None, *, tiles=None, client=None, **changes) -> dict:
    """``lunar-dem build`` as a function: :func:`lunar_satnerf.pipeline.build` (its parameters,
    report and errors), or with ``tiles`` the tiled build of this module.

    Parameters
    ----------
    dataset_dir, out_dir, options, changes:
        As :func:`lunar_satnerf.pipeline.build` (a :class:`~lunar_satnerf.pipeline.BuildOptions`
        whose fields ``changes`` replace).
    tiles:
        A :class:`~lunar_satnerf.tiles.TileOptions`: build the site as tiles on Dask and mosaic
        them (:func:`build_tiled`; the module docstring says what the report holds).
    client:
        With ``tiles``: a :class:`distributed.Client` to run the tiles on (None: the
        ``tiles.scheduler``'s, or an embedded ``LocalCluster``).
    """
    from dataclasses import replace

    from . import pipeline

    if tiles is None:
        if client is not None:
            raise ConfigError("a Dask client runs tiles only; give tiles=TileOptions(size_m=...) with it")
        return pipeline.build(dataset_dir, out_dir, options, **changes)
    return build_tiled(dataset_dir, out_dir, replace(options or pipeline.BuildOptions(), **changes), tiles, client)
