"""Tiles of a site: the grid of overlapping boxes, the cameras that see each, and one tile's build.

A site's local East-North bounds are cut into square tiles of ``size_m`` (the last row and column
are cut short at the site's edge), counted from the north-west corner: tile ``(row, col)`` has its
*core* ``[e0 + col s, e0 + (col + 1) s] x [n1 - (row + 1) s, n1 - row s]`` and trains on its core
grown by half the overlap on each side, clipped to the site, so two neighbours share a strip
``overlap_m`` wide. A tile larger than the site is one tile whose box *is* the site's.

Each tile is an ordinary dataset: the site's ``scene.json`` with the tile's ``bounds``, absolute
paths, and only the images whose camera sees the tile (:func:`tile_manifest`: the footprint of the
tile's box over the altitude range projects into the image, :func:`~lunar_satnerf.imagesource.footprint_window`,
and the camera sees part of the box as :func:`~lunar_satnerf.pipeline.check_dataset` asks). Its
training reads only that footprint window of each image (:func:`~lunar_satnerf.rays.dataset_rays`).
A tile that no training camera sees is skipped (and said so).

:func:`run_tile` builds one tile with :func:`lunar_satnerf.pipeline.build` into
``OUT/tiles/<row>_<col>/`` (dem.tif, report.json, checkpoints); it is the task a Dask worker runs
(:mod:`lunar_satnerf.distributed`), with torch's threads set to the worker's.
"""

from __future__ import annotations

import json
import math
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from .errors import ConfigError

__all__ = ["TileOptions", "Tile", "TileJob", "tile_grid", "tile_manifest", "run_tile", "TILES_DIR",
           "TILE_DATASETS_DIR"]

#: folder of OUT holding one build folder per tile
TILES_DIR = "tiles"
#: folder of OUT holding the tiles' manifests (outside every tile's build folder)
TILE_DATASETS_DIR = "tile_datasets"


@dataclass(frozen=True)
class TileOptions:
    """How a build is cut into tiles and where the tiles run (``lunar-dem build --tile-size ...``)."""

    #: side of a tile's core, metres (``--tile-size``)
    size_m: float
    #: width of the strip two neighbouring tiles share, metres (``--tile-overlap``)
    overlap_m: float = 0.0
    #: local Dask workers (processes) of the embedded cluster (``--workers``; None: one per core, at
    #: most one per tile)
    workers: int | None = None
    #: threads of each local worker, and torch threads of each tile (``--threads-per-worker``)
    threads_per_worker: int = 1
    #: address of a running Dask scheduler, ``tcp://HOST:PORT`` (``--scheduler``; None: embedded cluster)
    scheduler: str | None = None
    #: seconds to wait for ``scheduler`` to answer
    connect_timeout_s: float = 5.0
    #: times a tile is started again after its worker died under it
    retries: int = 3
    #: how neighbouring tiles agree in their overlap (``--tile-seams``, :mod:`lunar_satnerf.tileseams`):
    #: ``anchored`` trains them in four waves, each tile anchored on its finished neighbours' heights
    #: there; ``independent`` trains every tile at once
    seams: str = "anchored"
    #: standard deviation of those neighbour heights, in GSD
    seam_sigma_gsd: float = 0.05

    def check(self) -> None:
        """Raise :class:`ConfigError` for a value out of range."""
        for name, v, lo in (("--tile-size", self.size_m, 0.0), ("--tile-overlap", self.overlap_m, None),
                            ("scheduler connect timeout", self.connect_timeout_s, 0.0)):
            if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v) or (
                    v <= lo if lo is not None else v < 0):
                raise ConfigError(f"{name} must be a {'positive' if lo is not None else 'non-negative'} number of "
                                  f"{'metres' if 'tile' in name else 'seconds'}, got {v!r}")
        if self.overlap_m >= self.size_m:
            raise ConfigError(f"--tile-overlap {self.overlap_m:g} m must be smaller than --tile-size {self.size_m:g} m")
        for name, v in (("--workers", self.workers), ("--threads-per-worker", self.threads_per_worker)):
            if v is not None and (isinstance(v, bool) or not isinstance(v, int) or v < 1):
                raise ConfigError(f"{name} must be a positive integer, got {v!r}")
        if not isinstance(self.retries, int) or self.retries < 0:
            raise ConfigError(f"tile retries must be a non-negative integer, got {self.retries!r}")
        from .tileseams import SEAM_MODES

        if self.seams not in SEAM_MODES:
            raise ConfigError(f"--tile-seams must be one of {', '.join(SEAM_MODES)}, got {self.seams!r}")
        if isinstance(self.seam_sigma_gsd, bool) or not isinstance(self.seam_sigma_gsd, (int, float)) or not (
                math.isfinite(self.seam_sigma_gsd) and self.seam_sigma_gsd > 0):
            raise ConfigError(f"the seam control sigma must be a positive number of GSDs, got {self.seam_sigma_gsd!r}")
        if self.scheduler is not None and (not isinstance(self.scheduler, str) or "://" not in self.scheduler):
            raise ConfigError(f"--scheduler must be an address like tcp://HOST:PORT, got {self.scheduler!r}")


@dataclass(frozen=True)
class Tile:
    """One tile: its place in the tile grid and its boxes (east_min, east_max, north_min, north_max)."""

    row: int
    col: int
    #: the part of the site this tile stands for (no overlap)
    core: tuple
    #: the box it trains on: the core grown by half the overlap, clipped to the site
    bounds: tuple

    @property
    def name(self) -> str:
        return f"{self.row}_{self.col}"


def tile_grid(bounds, size_m: float, overlap_m: float = 0.0) -> list[Tile]:
    """The tiles of the site box ``bounds`` (module docstring), row by row from the north-west.

    >>> [t.name for t in tile_grid((0.0, 250.0, 0.0, 100.0), 100.0, 10.0)]
    ['0_0', '0_1', '0_2']
    >>> tile_grid((0.0, 250.0, 0.0, 100.0), 100.0, 10.0)[1].bounds
    (95.0, 205.0, 0.0, 100.0)
    """
    e0, e1, n0, n1 = (float(v) for v in bounds)
    ncol = max(1, math.ceil((e1 - e0) / size_m - 1e-9))
    nrow = max(1, math.ceil((n1 - n0) / size_m - 1e-9))
    half = 0.5 * overlap_m
    tiles = []
    for r in range(nrow):
        for c in range(ncol):
            core = (e0 + c * size_m, min(e1, e0 + (c + 1) * size_m), max(n0, n1 - (r + 1) * size_m), n1 - r * size_m)
            if c == ncol - 1:
                core = (core[0], e1, core[2], core[3])
            if r == nrow - 1:
                core = (core[0], core[1], n0, core[3])
            box = (max(e0, core[0] - half), min(e1, core[1] + half), max(n0, core[2] - half), min(n1, core[3] + half))
            tiles.append(Tile(r, c, core, box))
    return tiles


_IMAGE_PATHS = ("image", "camera", "true_camera", "shadow_mask")


def _absolute(root: Path, rel):
    return str((root / rel).resolve()) if isinstance(rel, str) else rel


def tile_manifest(ds, tile: Tile) -> tuple[dict | None, dict]:
    """The tile's ``scene.json`` (absolute paths, the tile's bounds, the images that see it) and
    ``{"images": [kept names], "dropped": [names that do not see it]}``; the manifest is None
    where no training image sees the tile."""
    from .imagesource import footprint_window
    from .pipeline import _scene_points

    manifest = json.loads(json.dumps(ds.manifest))
    root = ds.root
    e0, e1, n0, n1 = tile.bounds
    pts = _scene_points(ds, bounds=tile.bounds)
    kept, dropped, entries = [], [], []
    for i, (rec, entry) in enumerate(zip(ds.images, manifest["images"])):
        cam = ds.load_camera(i)
        if footprint_window(cam, ds.frame, tile.bounds, ds.altitude_range) is None or not np.any(cam.sees(pts)):
            dropped.append(rec.name)
            continue
        kept.append(rec)
        entries.append({k: (_absolute(root, v) if k in _IMAGE_PATHS else v) for k, v in entry.items()})
    info = {"images": [r.name for r in kept], "dropped": dropped}
    if not any(r.split == "train" for r in kept):
        return None, info
    manifest["images"] = entries
    manifest["bounds"] = {"east": [e0, e1], "north": [n0, n1]}
    if "altimetry" in manifest:  # the files with shots on the tile (the build refuses one without)
        files = [p for p, path in zip(manifest["altimetry"], ds.altimetry) if _shots_inside(ds, path, tile.bounds)]
        manifest["altimetry"] = [_absolute(root, p) for p in files]
        info["altimetry"] = len(files)
    if "control_heights" in manifest:
        manifest["control_heights"] = _absolute(root, manifest["control_heights"])
    truth = manifest.get("truth") or {}
    for k, v in list(truth.items()):
        if k == "shadow_masks":
            truth[k] = [_absolute(root, p) for p in v]
        elif k != "spec":
            truth[k] = _absolute(root, v)
    return manifest, info


def _shots_inside(ds, path, bounds) -> bool:
    from dem import read_altimetry

    shots = read_altimetry(path)
    enu = ds.frame.lonlat_to_local(shots.lon, shots.lat, np.zeros_like(shots.lon))
    e0, e1, n0, n1 = bounds
    return bool(np.any((enu[..., 0] >= e0) & (enu[..., 0] <= e1) & (enu[..., 1] >= n0) & (enu[..., 1] <= n1)))


@dataclass(frozen=True)
class TileJob:
    """What one tile's task needs (plain data: it travels to a Dask worker)."""

    name: str
    dataset: str
    out: str
    #: :class:`~lunar_satnerf.pipeline.BuildOptions` fields for the tile's build
    options: dict = field(default_factory=dict)
    resume: bool = False


def _worker_threads(default: int) -> int:
    """Threads of the Dask worker running this task (``default`` outside a worker)."""
    try:
        from distributed import get_worker

        w = get_worker()
    except (ImportError, ValueError):
        return default
    state = getattr(w, "state", w)
    return int(getattr(state, "nthreads", default) or default)


def run_tile(job: TileJob, threads: int = 1) -> dict:
    """Build one tile (module docstring); ``{"name", "status": "done", "seconds", "iters", "truth",
    "products", "timings"}``.

    A tile folder with a checkpoint but no report (an interrupted or failed run) is continued
    from the checkpoint; one with neither is built again (it is ours: the tile build writes it).
    """
    import torch

    from .pipeline import BuildOptions, build

    out = Path(job.out)
    report_path = out / "report.json"
    t0 = time.perf_counter()
    torch.set_num_threads(max(1, _worker_threads(threads)))
    resume = out.is_dir() and (out / "checkpoints" / "field.pt").is_file() and not report_path.is_file()
    opts = BuildOptions(**{**job.options, "resume": resume, "overwrite": out.is_dir() and not resume,
                           "allow_outside_paths": True, "progress": False})
    report = build(job.dataset, out, opts)
    return {"name": job.name, "status": "done", "seconds": time.perf_counter() - t0,
            "iters": report.get("training", {}).get("iters"), "truth": report.get("truth"),
            "products": report.get("products", {}), "timings": report.get("timings")}
