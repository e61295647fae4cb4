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

__all__ = ["feather_weights", "offset_in", "Mosaic", "seam_stats", "solve_offsets", "ALIGN_TOL_CELLS"]

#: how far (fraction of a cell) a sub-grid's origin may be from a whole number of cells
ALIGN_TOL_CELLS = 1e-6


def feather_weights(shape) -> np.ndarray:
    """``(rows, cols)`` float64 distance of each cell to the nearest raster edge, from 1 (module docstring).

    >>> feather_weights((3, 4)).tolist()
    [[1.0, 1.0, 1.0, 1.0], [1.0, 2.0, 2.0, 1.0], [1.0, 1.0, 1.0, 1.0]]
    """
    rows, cols = (int(v) for v in shape)
    r = np.minimum(np.arange(rows) + 1, rows - np.arange(rows)).astype(np.float64)
    c = np.minimum(np.arange(cols) + 1, cols - np.arange(cols)).astype(np.float64)
    return np.minimum(r[:, None], c[None, :])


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
        r0, c0 = offset_in(self.grid, sub)
        w = np.where(np.isfinite(v), feather_weights(v.shape), 0.0)
        rows, cols = self.grid.shape
        ra, rb = max(0, r0), min(rows, r0 + v.shape[0])
        ca, cb = max(0, c0), min(cols, c0 + v.shape[1])
        if ra >= rb or ca >= cb:
            return
        vs, ws = v[ra - r0:rb - r0, ca - c0:cb - c0], w[ra - r0:rb - r0, ca - c0:cb - c0]
        self._num[ra:rb, ca:cb] += np.where(ws > 0, vs, 0.0) * ws
        self._den[ra:rb, ca:cb] += ws

    def values(self) -> np.ndarray:
        """The mosaic, float64, NaN where no tile has a value."""
        out = np.full(self.grid.shape, np.nan)
        ok = self._den > 0
        out[ok] = self._num[ok] / self._den[ok]
        return out


def seam_stats(a, grid_a, b, grid_b) -> dict:
    """``{"n", "mean", "rms"}`` of ``a - b`` (metres) over the cells where the two tiles overlap and
    both are valid (``n = 0`` and None statistics where they do not)."""
    ra, ca = offset_in(grid_a, grid_b)  # b's first cell in a's frame
    a, b = np.asarray(a, dtype=np.float64), np.asarray(b, dtype=np.float64)
    r0, r1 = max(0, ra), min(a.shape[0], ra + b.shape[0])
    c0, c1 = max(0, ca), min(a.shape[1], ca + b.shape[1])
    if r0 >= r1 or c0 >= c1:
        return {"n": 0, "mean": None, "rms": None}
    d = a[r0:r1, c0:c1] - b[r0 - ra:r1 - ra, c0 - ca:c1 - ca]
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
