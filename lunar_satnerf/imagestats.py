"""Whole-image statistics in bounded memory: a pass over the strips, or a bounded sample.

The build looks at every image before it trains: its signal (the survey), whether it saturates,
its noise level, its median brightness. Read whole as float64, a 5064 x 20000 px NAC strip is
810 MB, and the statistics' temporaries (masks, copies of the finite values) several times that.
Here:

* :func:`scan_image` reads the image once, strip by strip (:class:`.imagesource.WindowedImage`),
  and keeps running sums: the I/F minimum, maximum, mean and finite fraction, and the stored
  (raw) maximum with the share of pixels at it. These are exact, whatever the image's size;
* :func:`sampled_image` is every ``k``-th row and column (``k`` the smallest whole number that
  leaves at most ``max_pixels``) for the order statistics (medians, percentiles), which a sample
  of millions of pixels gives to a fraction of a percent; exact (``k = 1``) for images up to
  ``max_pixels``;
* :func:`central_rows` is the image's middle rows, at most ``max_pixels`` of them in full width,
  for statistics of neighbouring pixels (the noise estimate's convolution), which a contiguous
  window needs; the whole image when it is small enough.

:data:`SAMPLE_PIXELS` (4 Mpx: 32 MB of float64) is the default bound, so every image up to
2048 x 2048 px is used whole, as before.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from .imagesource import WindowedImage, strip_rows

__all__ = ["SAMPLE_PIXELS", "ImageScan", "scan_image", "sampled_image", "central_rows"]

#: most pixels a statistic of one image holds at once (sampled or central rows beyond it)
SAMPLE_PIXELS = 1 << 22


@dataclass(frozen=True)
class ImageScan:
    """Exact statistics of one image (:func:`scan_image`); the I/F ones over its finite pixels
    (NaN where it has none)."""

    width: int
    height: int
    finite_fraction: float
    min_if: float
    max_if: float
    mean_if: float
    raw_max: float          # the largest stored value (DN or I/F as stored), over finite pixels
    raw_max_share: float    # the fraction of all pixels that hold it


def _reader(rec) -> WindowedImage:
    return WindowedImage(rec.image, rec.radiometric_scale, rec.radiometric_offset)


def scan_image(rec) -> ImageScan:
    """One pass over the strips of the image of dataset record ``rec`` (its ``image`` path and
    radiometric ``radiometric_scale`` / ``radiometric_offset``)."""
    with _reader(rec) as img:
        w, h = img.width, img.height
        n_fin, total = 0, 0.0
        lo, hi = math.inf, -math.inf
        top, at_top = -math.inf, 0
        step = strip_rows(w, 24)
        for r0 in range(0, h, step):
            raw = img.read_raw((0, r0, w, min(h, r0 + step))).astype(np.float64)
            fin = np.isfinite(raw)
            if not fin.any():
                continue
            vals = raw[fin]
            n_fin += vals.size
            s_top = float(vals.max())
            if s_top > top:
                top, at_top = s_top, 0
            if s_top == top:
                at_top += int(np.count_nonzero(vals == top))
            i_f = vals * img.scale + img.offset
            lo, hi = min(lo, float(i_f.min())), max(hi, float(i_f.max()))
            total += float(i_f.sum())
    n = w * h
    if n_fin == 0:
        return ImageScan(w, h, 0.0, math.nan, math.nan, math.nan, math.nan, 0.0)
    return ImageScan(w, h, n_fin / n, lo, hi, total / n_fin, top, at_top / n)


def sampled_image(rec, max_pixels: int = SAMPLE_PIXELS) -> np.ndarray:
    """I/F ``(rows, cols)`` float64 of every ``k``-th row and column of the image (module
    docstring); the whole image where it has at most ``max_pixels`` pixels."""
    with _reader(rec) as img:
        w, h = img.width, img.height
        k = max(1, math.ceil(math.sqrt(w * h / max(1, int(max_pixels)))))
        if k == 1:
            return img.read((0, 0, w, h))
        parts = []
        for r0, strip in img.strips((0, 0, w, h), max(k, strip_rows(w, 8))):
            keep = (r0 + np.arange(strip.shape[0])) % k == 0
            parts.append(strip[keep, ::k])
        return np.concatenate(parts, axis=0)


def central_rows(rec, max_pixels: int = SAMPLE_PIXELS) -> np.ndarray:
    """I/F ``(rows, width)`` float64 of the image's middle rows, at most ``max_pixels`` pixels
    (at least 3 rows); the whole image where it is small enough."""
    with _reader(rec) as img:
        w, h = img.width, img.height
        rows = min(h, max(3, int(max_pixels) // w))
        r0 = (h - rows) // 2
        return img.read((0, r0, w, r0 + rows))
