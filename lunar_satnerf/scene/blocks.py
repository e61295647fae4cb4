"""A view rendered, blurred, detected and written block by block of rows: any size, bounded memory.

A view of ``W x H`` pixels is cut into blocks of whole rows of at most ``block_pixels`` pixels
(:data:`BLOCK_PIXELS` by default, a constant of the code, not of the machine, so the same spec
and seed give the same files everywhere). Each block is rendered
(:meth:`.render.ViewRenderer.rows`), blurred by the PSF (``psf_blur``), passed through the
detector (``sensor_noise``) and appended to the image file and the shadow-mask file
(:class:`lunar_satnerf.imageio.ImageWriter`); the memory held is one block's rays and
temporaries (~1 KB per pixel), whatever the view's size: a 5064 x 20000 pushbroom view is ~100
blocks.

What a block cannot see by itself:

* **the PSF's reach**: ``scipy.ndimage.gaussian_filter`` reaches ``int(4 sigma + 0.5)`` pixels,
  so each block is rendered with that many rows more above and below (clipped at the image's
  edges, where the whole-image blur extends the nearest row too) and cropped after blurring:
  the blurred block equals the blurred whole image, value for value;
* **the exposure** (``auto``: the 99.5th percentile of the view's I/F; ``psr``: the 99th of its
  shadowed terrain, :func:`.noise.choose_exposure`): from the whole image where the view is one
  block; else from a decimated render of the view -- every ``k``-th row and column, ``k`` chosen
  so about :data:`EXPOSURE_SAMPLE_PIXELS` pixels are rendered, blurred by ``sigma / k`` -- whose
  percentiles are those of the view to within sampling (a few tenths of a percent for 2^18
  pixels);
* **the noise**: each block draws from its own random stream (``noise_rng(b)``, block ``b``),
  where the view has more than one block; a one-block view draws from ``noise_rng(None)``, the
  view's stream, as the whole-image simulator always did;
* **the quicklook preview**: every ``k``-th row and column, ``k = ceil(max(W, H) / 1024)``.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass

import numpy as np

from . import noise as _noise
from . import psf as _psf
from .render import RenderResult, ViewRenderer

__all__ = ["BLOCK_PIXELS", "EXPOSURE_SAMPLE_PIXELS", "ViewImage", "block_rows", "psf_halo", "write_view"]

#: most pixels of one rendered block (its rays and temporaries take ~1 KB per pixel)
BLOCK_PIXELS = 1 << 20
#: about this many pixels of a multi-block view are rendered to choose its exposure
EXPOSURE_SAMPLE_PIXELS = 1 << 18
#: the quicklook preview of a view has at most about this many pixels on a side
PREVIEW_SIDE = 1024


@dataclass
class ViewImage:
    """What writing a view gave: its units, the detector's calibration and a small preview."""

    units: str                   # "DN" (sensor_noise) or "I/F"
    exposure_s: float | None
    radiometric_scale: float | None
    radiometric_offset: float | None
    preview: np.ndarray          # I/F, every preview_step-th row and column
    blocks: int


def block_rows(width: int, height: int, block_pixels: int = BLOCK_PIXELS) -> list[tuple[int, int]]:
    """``[(r0, r1), ...]``: the view's rows in blocks of at most ``block_pixels`` pixels (at least
    one row each), top to bottom.

    >>> block_rows(100, 25, 1000)
    [(0, 10), (10, 20), (20, 25)]
    """
    n = max(1, int(block_pixels) // int(width))
    return [(r0, min(r0 + n, height)) for r0 in range(0, height, n)]


def psf_halo(sigma_px: float) -> int:
    """Rows beyond a block that its PSF blur reads: ``int(4 sigma + 0.5)``, the reach of
    ``scipy.ndimage.gaussian_filter`` (truncate 4)."""
    return int(4.0 * float(sigma_px) + 0.5)


def preview_step(width: int, height: int) -> int:
    return max(1, math.ceil(max(width, height) / PREVIEW_SIDE))


def _blurred_block(renderer: ViewRenderer, r0: int, r1: int, sigma) -> tuple[np.ndarray, RenderResult]:
    """Rows ``r0 .. r1 - 1``: the (blurred, where ``sigma``) I/F and the render's masks."""
    if sigma is None:
        res = renderer.rows(r0, r1)
        return res.i_over_f, res
    halo = psf_halo(sigma)
    a, b = max(0, r0 - halo), min(renderer.camera.height, r1 + halo)
    res = renderer.rows(a, b)
    img = renderer.scene.timed("psf_blur", _psf.apply_psf, res.i_over_f, sigma)
    crop = slice(r0 - a, r1 - a)
    return img[crop], RenderResult(res.i_over_f[crop], res.shadow_mask[crop], res.hit[crop],
                                   res.visible_fraction[crop])


def _sampled_exposure(spec, view, renderer: ViewRenderer, sigma, block_pixels: int) -> float:
    """The exposure of a view too large for one block, from a decimated render of it (itself
    rendered in blocks of at most ``block_pixels`` pixels)."""
    cam = renderer.camera
    k = max(1, math.ceil(math.sqrt(cam.width * cam.height / EXPOSURE_SAMPLE_PIXELS)))
    starts = np.arange(0, cam.height, k)
    per = max(1, block_pixels // len(np.arange(0.5, cam.width, k)))
    parts = [renderer.rows(int(starts[i]), int(starts[min(i + per, len(starts)) - 1]) + 1, step=k)
             for i in range(0, len(starts), per)]
    img = np.concatenate([r.i_over_f for r in parts])
    shadowed = np.concatenate([(r.shadow_mask > 0) & r.hit for r in parts])
    if sigma is not None:
        img = _psf.apply_psf(img, sigma / k)
    return _noise.choose_exposure(spec.noise, view.exposure, img, shadowed)


def write_view(spec, scene, view, image_path, mask_path, noise_rng, block_pixels: int = BLOCK_PIXELS) -> ViewImage:
    """Render ``view`` (its rendering camera ``view.camera``, its Sun ``view.sun_body``) into
    ``image_path`` (uint16 DN with ``sensor_noise``, else float32 I/F) and its shadow mask into
    ``mask_path`` (uint8), block by block (module docstring). ``noise_rng(b)`` gives block ``b``'s
    random stream (``None``: the view's, for a one-block view)."""
    from ..imageio import ImageWriter

    cam = view.camera
    w, h = cam.width, cam.height
    renderer = ViewRenderer(scene, cam, view.sun_body)
    blocks = block_rows(w, h, block_pixels)
    sigma = float(spec.psf.sigma_px) if spec.has("psf_blur") else None
    noisy = spec.has("sensor_noise")
    exposure = scale = offset = None
    if noisy and len(blocks) > 1:
        exposure = scene.timed("sensor_noise", _sampled_exposure, spec, view, renderer, sigma, block_pixels)
    step = preview_step(w, h)
    previews = []
    with ImageWriter(image_path, w, h, np.uint16 if noisy else np.float32, datetime=view.time_iso) as out, \
            ImageWriter(mask_path, w, h, np.uint8, datetime=view.time_iso) as masks:
        for b, (r0, r1) in enumerate(blocks):
            img, res = _blurred_block(renderer, r0, r1, sigma)
            if noisy:
                t0 = time.perf_counter()
                if exposure is None:
                    exposure = _noise.choose_exposure(spec.noise, view.exposure, img, (res.shadow_mask > 0) & res.hit)
                rng = noise_rng(b if len(blocks) > 1 else None)
                dn, scale, offset = _noise.apply_sensor_noise(spec.noise, img, exposure, rng)
                scene.add_time("sensor_noise", time.perf_counter() - t0)
                out.write_rows(dn)
                seen = dn.astype(np.float64) * scale + offset
            else:
                out.write_rows(img.astype(np.float32))
                seen = img
            masks.write_rows(res.shadow_mask)
            previews.append(seen[np.arange(r0, r1) % step == 0, ::step])
    return ViewImage("DN" if noisy else "I/F", exposure, scale, offset, np.concatenate(previews, axis=0), len(blocks))
