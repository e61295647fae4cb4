"""How the tiles of a tiled build agree where they overlap: waves, and neighbours' heights as control.

Tiles trained independently disagree in their overlaps by about their own error (each tile's
field is least constrained at its edges, where fewer views and anchors reach): measured on the
16-tile ``large`` site, seam RMS 0.4-2.5 GSD after the best vertical alignment. With
``seams="anchored"`` (the default) the tiles are trained in four *waves* by the parity of their
row and column, ``wave = 2 (row mod 2) + (col mod 2)``: tiles of one wave never touch (not even
at a corner), so each wave runs in parallel, and a tile of a later wave anchors on the heights
its finished neighbours give the strip they share with it: every finished neighbour's DEM cell
whose centre lies inside the tile's box becomes a control height (:mod:`lunar_satnerf.control`)
of standard deviation ``seam_sigma_gsd`` GSDs, written into the tile's dataset as
``control.csv`` (with the user's own control heights on the tile, where the dataset has some).
The tile then explains its images *and* meets its neighbours, so the seam is the anchor fit's
residual rather than two fields' independent errors. The first wave anchors on nothing new; a
failed neighbour gives no points. ``seams="independent"`` trains every tile at once, as before.

On a site of ``R x C`` tiles (both at least 2) the four waves hold about a quarter of the tiles
each, so with ``W`` workers the wall time is about ``4 ceil(R C / (4 W))`` tile builds instead
of ``ceil(R C / W)``: no loss once each wave has at least ``W`` tiles (4 x 4 tiles on 2 workers).
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from .control import ControlHeights, read_control_heights, write_control_heights
from .errors import ConfigError

__all__ = ["SEAM_MODES", "tile_wave", "neighbour_control", "attach_control", "CONTROL_FILE"]

#: ``TileOptions.seams``: anchored (waves, neighbours as control heights) or independent
SEAM_MODES = ("anchored", "independent")
#: the control-height file a tile's dataset gets
CONTROL_FILE = "control.csv"


def tile_wave(row: int, col: int, mode: str) -> int:
    """The wave (0-3) tile ``(row, col)`` trains in under ``mode`` (module docstring).

    >>> [tile_wave(r, c, "anchored") for r in range(2) for c in range(3)]
    [0, 1, 0, 2, 3, 2]
    >>> tile_wave(1, 1, "independent")
    0
    """
    if mode not in SEAM_MODES:
        raise ConfigError(f"tile seams must be one of {', '.join(SEAM_MODES)}, got {mode!r}")
    return 0 if mode == "independent" else 2 * (int(row) % 2) + (int(col) % 2)


def neighbour_control(frame, bounds, neighbours, sigma_m: float) -> ControlHeights:
    """Control heights from the finished neighbours' DEMs: every finite cell whose centre lies
    inside ``bounds`` ``(e0, e1, n0, n1)`` (local metres of ``frame``, a :class:`cameras.LocalFrame`),
    its height with standard deviation ``sigma_m``. ``neighbours`` is a list of
    ``(heights (rows, cols), MapGrid)``; a cell two neighbours cover gives two points."""
    if not (np.isfinite(sigma_m) and sigma_m > 0):
        raise ConfigError(f"the seam control sigma must be a positive number of metres, got {sigma_m!r}")
    e0, e1, n0, n1 = bounds
    lon_all, lat_all, h_all = [np.zeros(0)], [np.zeros(0)], [np.zeros(0)]
    for values, grid in neighbours:
        values = np.asarray(values, dtype=np.float64)
        lon, lat = grid.lonlat()
        ok = np.isfinite(values) & np.isfinite(lon) & np.isfinite(lat)
        enu = frame.lonlat_to_local(lon[ok], lat[ok], np.zeros(int(ok.sum())))
        inside = (enu[:, 0] >= e0) & (enu[:, 0] <= e1) & (enu[:, 1] >= n0) & (enu[:, 1] <= n1)
        lon_all.append(lon[ok][inside])
        lat_all.append(lat[ok][inside])
        h_all.append(values[ok][inside])
    lon, lat, h = (np.concatenate(v) for v in (lon_all, lat_all, h_all))
    return ControlHeights(lon, lat, h, np.full(lon.size, float(sigma_m)))


def attach_control(folder, points: ControlHeights) -> int:
    """Add ``points`` to the control heights of the tile dataset in ``folder`` (its
    ``scene.json`` is rewritten to list ``CONTROL_FILE``, which holds the user's control heights
    it listed before, if any, and ``points``); the number of points written (0: nothing changed)."""
    from .dataset import write_manifest

    if not len(points):
        return 0
    folder = Path(folder)
    manifest = json.loads((folder / "scene.json").read_text())
    own = manifest.get("control_heights")
    own = None if own is None else (Path(own) if Path(own).is_absolute() else folder / own).resolve()
    if own is not None and own != (folder / CONTROL_FILE).resolve():
        user = read_control_heights(own)
        points = ControlHeights(*(np.concatenate([getattr(user, k), getattr(points, k)])
                                  for k in ("lon", "lat", "height_m", "sigma_m")))
    write_control_heights(folder / CONTROL_FILE, points)
    manifest["control_heights"] = CONTROL_FILE
    write_manifest(folder, manifest)
    return len(points)
