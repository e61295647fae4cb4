r"""Mosaics of rasters on aligned sub-grids: feathered (distance-weighted) blending and seam statistics.

The tiles of a tiled build are rasters on sub-grids of one map grid: the same CRS and cell size,
origins a whole number of cells apart (:meth:`dem.MapGrid.for_site` snaps every box of a site
outward to multiples of the posting, so this holds by construction). A mosaic cell is the
weighted mean of the tiles' valid values there,

.. math:: z = \frac{\sum_t w_t z_t}{\sum_t w_t}, \qquad
          w_t(i, j) = \min(i + 1,\; R_t - i,\; j + 1,\; C_t - j)

with ``w_t`` the distance (in cells, counted from 1) of the cell to the nearest edge of tile
``t``'s ``R_t x C_t`` raster, and ``w_t = 0`` where tile ``t`` has no value (NaN). In an overlap
of width ``W`` cells the weights ramp linearly across it, so the mosaic is continuous where both
tiles are; a hole (NaN) in one tile is filled by its neighbour's value; a cell outside every
overlap takes its one tile's value exactly.

:func:`seam_stats` compares two tiles where they overlap: count, mean and RMS of their difference
over the cells valid in both. :func:`solve_offsets` removes the tiles' datum differences jointly:
the vertical offsets ``o_t`` minimising

.. math:: \sum_{(a, b)} n_{ab} \left(\bar d_{ab} + o_a - o_b\right)^2

over the seams (``d_ab`` the mean of ``z_a - z_b`` over the ``n_ab`` shared cells), the
minimum-norm solution (:func:`numpy.linalg.lstsq`), so the offsets of each connected group of
tiles sum to zero and the group's mean datum, set by the absolute anchors, is kept.
"""

from __future__ import annotations

import math

import numpy as np

from .errors import DEMError

__all__ = ["feather_weights", "offset_in", "overlap_windows", "Mosaic", "TileStack", "seam_stats", "seam_stats_files",
           "solve_offsets", "ALIGN_TOL_CELLS"]

#: how far (fraction of a cell) a sub-grid's origin may be from a whole number of cells
ALIGN_TOL_CELLS = 1e-6


def _edge_distance(n: int, a: int, b: int) -> np.ndarray:
    """Distance from 1 of the cells ``a .. b - 1`` of a line of ``n`` cells to its nearer end."""
    i = np.arange(a, b)
    return np.minimum(i + 1, n - i).astype(np.float64)


def feather_weights(shape, window=None) -> np.ndarray:
    """``(rows, cols)`` float64 distance of each cell to the nearest raster edge, from 1 (module
    docstring); of the block ``window`` = ``(row_off, col_off, height, width)`` of the raster only,
    where given.

    >>> feather_weights((3, 4)).tolist()
    [[1.0, 1.0, 1.0, 1.0], [1.0, 2.0, 2.0, 1.0], [1.0, 1.0, 1.0, 1.0]]
    >>> feather_weights((3, 4), (1, 1, 2, 2)).tolist()
    [[2.0, 2.0], [1.0, 1.0]]
    """
    rows, cols = (int(v) for v in shape)
    r0, c0, h, w = (0, 0, rows, cols) if window is None else (int(v) for v in window)
    return np.minimum(_edge_distance(rows, r0, r0 + h)[:, None], _edge_distance(cols, c0, c0 + w)[None, :])


def _accumulate(num: np.ndarray, den: np.ndarray, values: np.ndarray, weights: np.ndarray) -> None:
    """Add a tile's ``values`` with its feather ``weights`` (0 where a value is missing) to the
    weighted sum ``num`` and the weights ``den`` of the same cells."""
    w = np.where(np.isfinite(values), weights, 0.0)
    num += np.where(w > 0, values, 0.0) * w
    den += w


def _blend(num: np.ndarray, den: np.ndarray) -> np.ndarray:
    out = np.full(num.shape, np.nan)
    ok = den > 0
    out[ok] = num[ok] / den[ok]
    return out


def overlap_windows(grid_a, grid_b):
    """The cells two aligned grids share: ``(window in a, window in b)``, each
    ``(row_off, col_off, height, width)``, or None where they do not overlap."""
    ra, ca = offset_in(grid_a, grid_b)  # b's first cell in a's frame
    r0, r1 = max(0, ra), min(grid_a.shape[0], ra + grid_b.shape[0])
    c0, c1 = max(0, ca), min(grid_a.shape[1], ca + grid_b.shape[1])
    if r0 >= r1 or c0 >= c1:
        return None
    return (r0, c0, r1 - r0, c1 - c0), (r0 - ra, c0 - ca, r1 - r0, c1 - c0)


def offset_in(grid, sub) -> tuple[int, int]:
    """``(row, col)`` of ``sub``'s first cell in ``grid``; :class:`DEMError` unless ``sub`` lies on
    ``grid``'s cells (same CRS and cell size, origin a whole number of cells away)."""
    from .grid import same_crs

    a, b = grid.transform, sub.transform
    if not same_crs(grid.crs, sub.crs):
        raise DEMError(f"a tile's CRS {sub.crs.name!r} is not the mosaic's {grid.crs.name!r}; give every tile the same --t-srs")
    if a.b != 0 or a.d != 0 or b.b != 0 or b.d != 0 or not (math.isclose(a.a, b.a, rel_tol=1e-9)
                                                            and math.isclose(a.e, b.e, rel_tol=1e-9)):
        raise DEMError(f"a tile's cells ({b.a:g} x {b.e:g}) are not the mosaic's ({a.a:g} x {a.e:g}); tiles must share "
                       "the posting")
    col, row = (b.c - a.c) / a.a, (b.f - a.f) / a.e
    ic, ir = round(col), round(row)
    if abs(col - ic) > ALIGN_TOL_CELLS or abs(row - ir) > ALIGN_TOL_CELLS:
        raise DEMError(f"a tile's origin is {col:.4f}, {row:.4f} cells from the mosaic's, not a whole number; tiles "
                       "must be cut from one grid (MapGrid.for_site of one site and posting)")
    return int(ir), int(ic)


class Mosaic:
    """A feathered mosaic on ``grid``, accumulated tile by tile (:meth:`add`), read with :meth:`values`.

    Holds two float64 arrays of the grid's size (the weighted sum and the weights).
    """

    def __init__(self, grid):
        self.grid = grid
        self._num = np.zeros(grid.shape, dtype=np.float64)
        self._den = np.zeros(grid.shape, dtype=np.float64)

    def add(self, values, sub) -> None:
        """Blend ``values`` ``(rows, cols)`` on ``sub`` (cells outside the mosaic's grid are dropped)."""
        v = np.asarray(values, dtype=np.float64)
        if v.shape != tuple(sub.shape):
            raise DEMError(f"values of shape {v.shape} for a tile grid of shape {tuple(sub.shape)}")
        both = overlap_windows(self.grid, sub)
        if both is None:
            return
        (ra, ca, h, w), (ta, tb, _, _) = both
        _accumulate(self._num[ra:ra + h, ca:ca + w], self._den[ra:ra + h, ca:ca + w],
                    v[ta:ta + h, tb:tb + w], feather_weights(v.shape, (ta, tb, h, w)))

    def values(self) -> np.ndarray:
        """The mosaic, float64, NaN where no tile has a value."""
        return _blend(self._num, self._den)


class TileStack:
    """The feathered mosaic of tile rasters on files, read block by block of rows: memory holds
    a block of the mosaic and the windows of the tiles that reach it, never a whole tile or the
    whole grid.

    ``tiles`` maps a name to a raster path (each on ``grid``'s cells, :func:`offset_in`);
    ``offsets`` (metres, by name) are added to the tiles' values. ``stack.rows(r0, r1)`` is the
    mosaic's rows ``r0 .. r1 - 1``; ``stack[..., r0:r1, :]`` the same, so a stack can be given to
    :func:`dem.write_raster` / :func:`dem.write_heights` as the array to write. The values are
    those of :class:`Mosaic` fed the same tiles, cell for cell.
    """

    def __init__(self, grid, tiles: dict, offsets: dict | None = None, band: int = 1):
        from .raster import raster_grid

        self.grid = grid
        self.shape = tuple(grid.shape)
        self.dtype = np.dtype(np.float64)
        self.band = int(band)
        self._tiles = []
        for name, path in tiles.items():
            sub = raster_grid(path)
            both = overlap_windows(grid, sub)
            if both is not None:
                self._tiles.append((path, sub, both, float((offsets or {}).get(name, 0.0))))

    def rows(self, r0: int, r1: int) -> np.ndarray:
        from .raster import read_raster

        r0, r1 = max(0, int(r0)), min(self.shape[0], int(r1))
        num = np.zeros((max(0, r1 - r0), self.shape[1]))
        den = np.zeros_like(num)
        for path, sub, ((ga, gc, h, w), (ta, tc, _, _)), offset in self._tiles:
            a, b = max(r0, ga), min(r1, ga + h)
            if a >= b:
                continue
            win = (ta + a - ga, tc, b - a, w)
            values = read_raster(path, self.band, window=win)[0] + offset
            _accumulate(num[a - r0:b - r0, gc:gc + w], den[a - r0:b - r0, gc:gc + w], values,
                        feather_weights(sub.shape, win))
        return _blend(num, den)

    def __getitem__(self, key) -> np.ndarray:
        key = key if isinstance(key, tuple) else (key,)
        if key and key[0] is Ellipsis:
            key = key[1:]
        rows = key[0] if key else slice(None)
        cols = key[1] if len(key) > 1 else slice(None)
        if not isinstance(rows, slice) or rows.step not in (None, 1):
            raise DEMError(f"a TileStack is read by ranges of rows, e.g. stack[r0:r1], got {key!r}")
        r0, r1, _ = rows.indices(self.shape[0])
        return self.rows(r0, r1)[:, cols]


def seam_stats_files(path_a, path_b, offset_a: float = 0.0, offset_b: float = 0.0) -> dict:
    """:func:`seam_stats` of two tile rasters on files (plus their vertical offsets), reading
    only the cells they share."""
    from .raster import raster_grid, read_raster

    both = overlap_windows(raster_grid(path_a), raster_grid(path_b))
    if both is None:
        return {"n": 0, "mean": None, "rms": None}
    a, ga, _ = read_raster(path_a, window=both[0])
    b, gb, _ = read_raster(path_b, window=both[1])
    return seam_stats(a + offset_a, ga, b + offset_b, gb)


def seam_stats(a, grid_a, b, grid_b) -> dict:
    """``{"n", "mean", "rms"}`` of ``a - b`` (metres) over the cells where the two tiles overlap and
    both are valid (``n = 0`` and None statistics where they do not)."""
    both = overlap_windows(grid_a, grid_b)
    if both is None:
        return {"n": 0, "mean": None, "rms": None}
    (ra, ca, h, w), (rb, cb, _, _) = both
    a, b = np.asarray(a, dtype=np.float64), np.asarray(b, dtype=np.float64)
    d = a[ra:ra + h, ca:ca + w] - b[rb:rb + h, cb:cb + w]
    d = d[np.isfinite(d)]
    if d.size == 0:
        return {"n": 0, "mean": None, "rms": None}
    return {"n": int(d.size), "mean": float(d.mean()), "rms": float(np.sqrt(np.mean(d * d)))}


def solve_offsets(names, seams) -> dict:
    """``{name: offset (m)}`` to add to each tile's heights (module docstring); ``seams`` are dicts
    with ``tiles`` ``[a, b]``, ``n`` and ``mean`` (of ``z_a - z_b``).

    >>> off = solve_offsets(["a", "b"], [{"tiles": ["a", "b"], "n": 4, "mean": 2.0}])
    >>> round(off["a"], 12), round(off["b"], 12)
    (-1.0, 1.0)
    """
    names = list(names)
    col = {n: i for i, n in enumerate(names)}
    rows, rhs = [], []
    for s in seams:
        if not s.get("n"):
            continue
        w = math.sqrt(float(s["n"]))
        r = np.zeros(len(names))
        r[col[s["tiles"][0]]], r[col[s["tiles"][1]]] = w, -w
        rows.append(r)
        rhs.append(-w * float(s["mean"]))
    if not rows:
        return {n: 0.0 for n in names}
    o = np.linalg.lstsq(np.array(rows), np.array(rhs), rcond=None)[0]
    return {n: float(o[col[n]]) for n in names}
