"""Images read by windows, and the window of an image that a box of the scene can appear in.

A NAC image is 5064 x 52224 px: read whole as float64 it is 2 GB, and its rays as float64 another
12 GB. Nothing here reads more than a window of rows at a time:

* :class:`WindowedImage` opens an image file once (OpenImageIO, strip or tiled TIFF) and reads
  any rectangle ``(col0, row0, col1, row1)`` (half-open, pixel indices) in its own type, row
  strip by row strip (:meth:`WindowedImage.strips`), converting to I/F with the dataset's
  radiometric scale and offset;
* :func:`footprint_window` is the pixel rectangle of an image inside which a box of the scene
  (local East-North bounds over the altitude range) can appear: a lattice of the box's points at
  the lowest and highest altitude, projected through the camera, bounded, padded by
  :data:`FOOTPRINT_MARGIN_PX` and clipped to the image. A ray through a pixel outside it cannot
  reach the box, so training on a tile reads only that window of each image;
* :func:`strip_rows` is how many rows a strip holds for a memory budget.
"""

from __future__ import annotations

import math

import numpy as np

from .errors import DatasetError

__all__ = ["WindowedImage", "footprint_window", "strip_rows", "FOOTPRINT_MARGIN_PX", "FOOTPRINT_LATTICE",
           "STRIP_BYTES"]

#: pixels added on every side of a projected footprint (the lattice's chords and curvature)
FOOTPRINT_MARGIN_PX = 2.0
#: points along each side of the box projected for a footprint (per altitude)
FOOTPRINT_LATTICE = 9
#: bytes of float64 working arrays per strip a reader aims at (rays cast per strip: ~100 B/px)
STRIP_BYTES = 64 * 2 ** 20


def strip_rows(width: int, bytes_per_px: int = 100, budget: int = STRIP_BYTES) -> int:
    """Rows of a strip of ``width`` px whose working arrays fit ``budget`` bytes (at least 1)."""
    return max(1, int(budget // max(1, int(width) * int(bytes_per_px))))


class WindowedImage:
    """A single-band image file opened once and read by windows (module docstring).

    ``scale`` and ``offset`` map stored values to I/F (``I/F = scale * value + offset``). Use as a
    context manager, or call :meth:`close`.
    """

    def __init__(self, path, scale: float = 1.0, offset: float = 0.0):
        from .imageio import _open

        self.path = path
        self.scale, self.offset = float(scale), float(offset)
        self._inp = _open(path)
        spec = self._inp.spec()
        self.width, self.height, self.channels = int(spec.width), int(spec.height), int(spec.nchannels)
        fmt = str(spec.format)
        self._fmt = {"uint16": "uint16", "uint8": "uint8"}.get(fmt, "float")

    def __enter__(self) -> "WindowedImage":
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def close(self) -> None:
        if self._inp is not None:
            self._inp.close()
            self._inp = None

    def _check(self, window) -> tuple[int, int, int, int]:
        c0, r0, c1, r1 = (int(v) for v in window)
        if not (0 <= c0 < c1 <= self.width and 0 <= r0 < r1 <= self.height):
            raise DatasetError(f"window {tuple(window)} is not inside {self.path} ({self.width} x {self.height} px); "
                               "give (col0, row0, col1, row1) with 0 <= col0 < col1 <= width, 0 <= row0 < row1 <= height")
        return c0, r0, c1, r1

    def read_raw(self, window) -> np.ndarray:
        """The stored values ``(rows, cols)`` of ``window`` (its own dtype, first band)."""
        c0, r0, c1, r1 = self._check(window)
        if self._inp is None:
            raise DatasetError(f"{self.path} is closed; open a new WindowedImage")
        data = self._inp.read_scanlines(0, 0, r0, r1, 0, 0, 1, self._fmt)
        if data is None or np.size(data) == 0:
            raise DatasetError(f"cannot read rows {r0}-{r1} of {self.path}: {self._inp.geterror()}; the file is "
                               "damaged or truncated: copy it again from its source")
        return np.asarray(data).reshape(r1 - r0, self.width, -1)[:, c0:c1, 0]

    def read(self, window) -> np.ndarray:
        """I/F ``(rows, cols)`` float64 of ``window``."""
        return self.read_raw(window).astype(np.float64) * self.scale + self.offset

    def strips(self, window, rows: int):
        """``(row0, I/F strip)`` of ``window``, ``rows`` rows at a time (the last may be shorter)."""
        c0, r0, c1, r1 = self._check(window)
        for a in range(r0, r1, max(1, int(rows))):
            b = min(r1, a + max(1, int(rows)))
            yield a, self.read((c0, a, c1, b))


def _box_points(frame, body, bounds, altitude, n: int) -> np.ndarray:
    """Body-fixed points ``(2 n n, 3)`` of a lattice over ``bounds`` at both ends of ``altitude``."""
    from cameras import lonlat_to_xyz

    e0, e1, n0, n1 = bounds
    ee, nn = np.meshgrid(np.linspace(e0, e1, n), np.linspace(n0, n1, n))
    lon, lat, _ = frame.local_to_lonlat(np.stack([ee.ravel(), nn.ravel(), np.zeros(ee.size)], axis=-1))
    return np.concatenate([lonlat_to_xyz(lon, lat, float(h), body) for h in altitude])


def footprint_window(camera, frame, bounds, altitude, margin_px: float = FOOTPRINT_MARGIN_PX,
                     lattice: int = FOOTPRINT_LATTICE):
    """The pixel window ``(col0, row0, col1, row1)`` (half-open) of ``camera`` inside which the box
    ``bounds`` = ``(east_min, east_max, north_min, north_max)`` (metres in ``frame``) over
    ``altitude`` = ``(h_min, h_max)`` can appear; None where none of it is imaged.

    Where some lattice points do not project (behind the camera, off a pushbroom's lines) the
    window is the whole image whenever any point does: cropping on a partial projection could
    lose pixels that see the box.
    """
    pts = _box_points(frame, camera.body, bounds, altitude, lattice)
    pix = np.asarray(camera.project(pts), dtype=np.float64)
    ok = np.all(np.isfinite(pix), axis=-1)
    if not ok.any():
        return None
    if not ok.all():
        return (0, 0, int(camera.width), int(camera.height))
    c0 = max(0, math.floor(pix[:, 0].min() - margin_px))
    r0 = max(0, math.floor(pix[:, 1].min() - margin_px))
    c1 = min(int(camera.width), math.ceil(pix[:, 0].max() + margin_px))
    r1 = min(int(camera.height), math.ceil(pix[:, 1].max() + margin_px))
    if c0 >= c1 or r0 >= r1:
        return None
    return (int(c0), int(r0), int(c1), int(r1))
