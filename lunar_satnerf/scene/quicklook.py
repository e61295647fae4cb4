"""The PNG quick-look written beside each dataset: every view and the truth hillshade.

Each tile is scaled to at most ``tile`` pixels (bilinear zoom) and stretched on its own between
its 0.5th and 99.5th percentiles; where more than 2 % of a view sits at its maximum (a long PSR
exposure, sunlit terrain saturated) those pixels are left out of the stretch, so the shadowed
terrain the exposure was made for shows. The last tile is the
hillshade of the truth DEM (:func:`dem.hillshade`, light from the north-west at 45 deg). Tiles
sit on a grid of ``ceil(sqrt(n + 1))`` columns on a mid-grey background.
"""

from __future__ import annotations

import math

import numpy as np
from scipy import ndimage

__all__ = ["mosaic", "write_quicklook"]


def _tile(img: np.ndarray, tile: int) -> np.ndarray:
    a = np.asarray(img, dtype=np.float64)
    scale = tile / max(a.shape)
    if scale != 1.0:
        a = ndimage.zoom(np.nan_to_num(a, nan=0.0), scale, order=1)
    finite = np.isfinite(a)
    if not finite.any():
        return np.zeros(a.shape, dtype=np.uint8)
    vals = a[finite]
    top = vals.max()
    if np.mean(vals >= top) > 0.02 and np.any(vals < top):
        vals = vals[vals < top]
    lo, hi = np.percentile(vals, [0.5, 99.5])
    if hi <= lo:
        hi = lo + 1e-12
    out = np.clip((np.where(finite, a, lo) - lo) / (hi - lo), 0.0, 1.0)
    return np.rint(255.0 * out).astype(np.uint8)


def mosaic(images, tile: int = 256, gap: int = 4) -> np.ndarray:
    """uint8 ``(H, W)`` mosaic of 2-D arrays (any scale; each stretched on its own)."""
    tiles = [_tile(im, tile) for im in images]
    n = len(tiles)
    cols = max(1, math.ceil(math.sqrt(n)))
    rows = math.ceil(n / cols)
    th = max(t.shape[0] for t in tiles)
    tw = max(t.shape[1] for t in tiles)
    out = np.full((rows * th + (rows + 1) * gap, cols * tw + (cols + 1) * gap), 128, dtype=np.uint8)
    for k, t in enumerate(tiles):
        r, c = divmod(k, cols)
        y, x = gap + r * (th + gap), gap + c * (tw + gap)
        out[y:y + t.shape[0], x:x + t.shape[1]] = t
    return out


def write_quicklook(path, images, hillshade=None, tile: int = 256):
    """Write the mosaic of ``images`` (and ``hillshade``, last) as an 8-bit PNG; returns the path.

    Tiles are at most ``tile`` pixels and no larger than the largest view, so the hillshade of
    a fine truth DEM does not dwarf small views.
    """
    from ..imageio import write_image

    images = list(images)
    if images:
        tile = min(tile, max(max(np.shape(im)) for im in images))
    items = images + ([hillshade] if hillshade is not None else [])
    return write_image(path, mosaic(items, tile))
