"""Where the training views see the ground: the height field's extent and the cells no ray reaches.

A 2.5-D height field can learn every piece of ground its views image, not only the scene's
nominal bounds: orbital views cover a margin around the site (the simulator's presets image
1.15 times the scene's width at nadir), and a map grid that is rotated against the local frame
(polar stereographic near a pole) has corners outside the bounds. The ``surface`` model
therefore spans the **footprint** of its training views, capped at a margin around the bounds,
and leaves a hole in its DEM only where no training view reaches.

A ground point ``(e, n)`` (local metres) is *reached* by a view when the view's image holds
its projection at some height of the altitude slab (``h_min``, the middle or ``h_max``): the
pixel's ray then crosses the slab over that point. Counting views this way is exact for the
slab's three heights and needs no terrain; :func:`views_covering` is the count for arbitrary
body-fixed points (the scorer uses it with the truth DEM's heights, adding occlusion).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from cameras import lonlat_to_xyz

__all__ = ["views_covering", "Footprint", "view_footprint", "FOOTPRINT_NODES"]

#: nodes per side of the raster on which a footprint's view counts are kept
FOOTPRINT_NODES = 129
#: nodes per side of the first, coarse search for the footprint's box
_SEARCH_NODES = 65


def views_covering(dataset, indices, points_body: np.ndarray, cameras: dict | None = None) -> np.ndarray:
    """For each body-fixed point ``(..., 3)`` (m), the views of ``indices`` whose image holds it.

    Returns a bool array ``(len(indices), ...)``: the projection of the point into the view is
    finite and inside the image (pixel-centre convention: ``0 <= col <= width``,
    ``0 <= row <= height``). Occlusion by terrain is not tested. ``cameras`` may hold already
    loaded cameras by index.
    """
    pts = np.asarray(points_body, dtype=np.float64)
    out = np.zeros((len(indices),) + pts.shape[:-1], dtype=bool)
    for k, i in enumerate(indices):
        cam = cameras[i] if cameras is not None and i in cameras else dataset.load_camera(i)
        pix = cam.project(pts)
        with np.errstate(invalid="ignore"):
            out[k] = (np.all(np.isfinite(pix), axis=-1) & (pix[..., 0] >= 0) & (pix[..., 0] <= cam.width)
                      & (pix[..., 1] >= 0) & (pix[..., 1] <= cam.height))
    return out


@dataclass
class Footprint:
    """The ground the training views reach.

    Attributes
    ----------
    box:
        ``(e_min, e_max, n_min, n_max)`` local metres: the bounding box of the reached ground
        (within the cap), never smaller than the scene's bounds plus 2 %.
    counts:
        ``(N, N)`` uint8: views reaching each node of a regular raster over ``box`` (rows along
        north, node ``(i, j)`` at ``e_min + j (e_max - e_min) / (N - 1)``, ...).
    """

    box: tuple[float, float, float, float]
    counts: np.ndarray


def _reach(dataset, norm, indices, cameras, box, nodes: int) -> np.ndarray:
    """View counts ``(nodes, nodes)`` of a raster over ``box``, at the slab's three heights."""
    e = np.linspace(box[0], box[1], nodes)
    n = np.linspace(box[2], box[3], nodes)
    ee, nn = np.meshgrid(e, n)
    h0, h1 = norm.altitude
    seen = np.zeros((len(indices), nodes, nodes), dtype=bool)
    frame = norm.frame
    for h in (h0, 0.5 * (h0 + h1), h1):
        lon, lat, _ = frame.local_to_lonlat(np.stack([ee, nn, np.zeros_like(ee)], -1))
        body = lonlat_to_xyz(lon, lat, np.full_like(lon, h), norm.body)
        seen |= views_covering(dataset, indices, body, cameras)
    return seen.sum(0).astype(np.uint8)


def view_footprint(dataset, norm, indices, *, margin: float = 0.5, nodes: int = FOOTPRINT_NODES) -> Footprint:
    """The :class:`Footprint` of the views ``indices`` of ``dataset``.

    The search covers the scene's bounds widened by ``margin`` times their extent on every side
    (the cap: 0 keeps the bounds); the box is the bounding box of the nodes some view reaches,
    one search node wider, and at least the bounds plus 2 % (what the training rays of the
    bounds need).

    >>> fp = view_footprint(ds, norm, ds.split_indices("train"))  # doctest: +SKIP
    >>> fp.box, int(fp.counts.max())  # doctest: +SKIP
    """
    e0, e1 = norm.east
    n0, n1 = norm.north
    w, h = e1 - e0, n1 - n0
    base = (*norm.east_pad, *norm.north_pad)
    cameras = {i: dataset.load_camera(i) for i in indices}
    if margin <= 0:
        box = base
    else:
        search = (e0 - margin * w, e1 + margin * w, n0 - margin * h, n1 + margin * h)
        cnt = _reach(dataset, norm, indices, cameras, search, _SEARCH_NODES)
        rows, cols = np.nonzero(cnt > 0)
        if rows.size == 0:
            box = base
        else:
            de = (search[1] - search[0]) / (_SEARCH_NODES - 1)
            dn = (search[3] - search[2]) / (_SEARCH_NODES - 1)
            box = (max(search[0], min(base[0], search[0] + (cols.min() - 1) * de)),
                   min(search[1], max(base[1], search[0] + (cols.max() + 1) * de)),
                   max(search[2], min(base[2], search[2] + (rows.min() - 1) * dn)),
                   min(search[3], max(base[3], search[2] + (rows.max() + 1) * dn)))
    box = (min(box[0], base[0]), max(box[1], base[1]), min(box[2], base[2]), max(box[3], base[3]))
    box = tuple(float(v) for v in box)
    return Footprint(box=box, counts=_reach(dataset, norm, indices, cameras, box, nodes))
