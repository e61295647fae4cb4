"""Image metrics and the evaluation renders of a trained field.

Metrics
-------
``psnr(pred, ref, peak)``
    ``10 log10(peak^2 / MSE)`` over the finite pixels of both.
``ssim(pred, ref, data_range)``
    Wang et al. (2004) structural similarity with an 11-tap Gaussian window of sigma 1.5,
    ``K1 = 0.01``, ``K2 = 0.03``, averaged over the pixels whose window lies on finite values:

    .. math::

        \\mathrm{SSIM} = \\frac{(2 \\mu_x \\mu_y + C_1)(2 \\sigma_{xy} + C_2)}
                              {(\\mu_x^2 + \\mu_y^2 + C_1)(\\sigma_x^2 + \\sigma_y^2 + C_2)},
        \\qquad C_i = (K_i L)^2 .

Both use the field's intensity scale (the 99.9th percentile of the training I/F) as peak /
data range, as the training history's PSNR does, so the numbers compare.

Renders
-------
:func:`novel_view` (any camera), :func:`shadow_free_view` (sun visibility 1),
:func:`relit_view` (another sun direction) and :func:`evaluate_views` (PSNR / SSIM of dataset
views, the held-out ``test`` split by default). :func:`shadow_free_gain` measures what a
shadow-free render does inside and outside a view's cast shadows.
"""

from __future__ import annotations

import math

import numpy as np

from .errors import SatNerfError

__all__ = ["psnr", "ssim", "novel_view", "shadow_free_view", "relit_view", "evaluate_views", "shadow_free_gain"]


def _pair(pred, ref, name: str):
    a = np.asarray(pred, dtype=np.float64)
    b = np.asarray(ref, dtype=np.float64)
    if a.shape != b.shape:
        raise SatNerfError(f"{name}: images must have the same shape, got {a.shape} and {b.shape}")
    return a, b


def psnr(pred, ref, peak: float = 1.0) -> float:
    """PSNR in dB over pixels finite in both images (``inf`` for identical ones)."""
    a, b = _pair(pred, ref, "psnr")
    ok = np.isfinite(a) & np.isfinite(b)
    if not ok.any():
        raise SatNerfError("psnr: no pixel is finite in both images")
    mse = float(np.mean((a[ok] - b[ok]) ** 2))
    return math.inf if mse == 0 else 10.0 * math.log10(peak * peak / mse)


def ssim(pred, ref, data_range: float = 1.0, sigma: float = 1.5, radius: int = 5) -> float:
    """Mean SSIM of two ``(H, W)`` images (see the module docstring)."""
    from scipy.ndimage import gaussian_filter

    a, b = _pair(pred, ref, "ssim")
    if a.ndim != 2:
        raise SatNerfError(f"ssim wants (H, W) images, got shape {a.shape}")
    ok = np.isfinite(a) & np.isfinite(b)
    if not ok.any():
        raise SatNerfError("ssim: no pixel is finite in both images")
    fill = float(np.mean(b[ok]))
    a = np.where(ok, a, fill)
    b = np.where(ok, b, fill)

    def blur(x):
        return gaussian_filter(x, sigma, mode="reflect", truncate=radius / sigma)

    c1 = (0.01 * data_range) ** 2
    c2 = (0.03 * data_range) ** 2
    mu_a, mu_b = blur(a), blur(b)
    va = blur(a * a) - mu_a**2
    vb = blur(b * b) - mu_b**2
    cov = blur(a * b) - mu_a * mu_b
    smap = ((2 * mu_a * mu_b + c1) * (2 * cov + c2)) / ((mu_a**2 + mu_b**2 + c1) * (va + vb + c2))
    # only pixels whose whole window is on valid data count
    valid = blur(ok.astype(np.float64)) > 1.0 - 1e-9
    if not valid.any():
        valid = ok
    return float(np.mean(smap[valid]))


def novel_view(field_, camera, *, sun_direction=None, step: float = 1.0) -> dict:
    """Render ``camera`` (any :class:`cameras.Camera`): ``{name: (rows, cols)}`` arrays."""
    return field_.render_view(camera, sun_direction=sun_direction, step=step)


def shadow_free_view(field_, index: int, *, step: float = 1.0) -> dict:
    """Dataset view ``index`` rendered with sun visibility 1 (its own sun and camera)."""
    _need_sun_terms(field_, "shadow-free")
    return field_.render_image(index, shadow_free=True, step=step)


def relit_view(field_, index: int, sun_direction, *, step: float = 1.0) -> dict:
    """Dataset view ``index`` rendered under another body-fixed ``sun_direction``."""
    _need_sun_terms(field_, "relit")
    return field_.render_image(index, sun_direction=sun_direction, step=step)


def _need_sun_terms(field_, what: str) -> None:
    if not getattr(field_.model, "has_sun_terms", False):
        raise SatNerfError(f"model {field_.config.model!r} with shading {getattr(field_.config.options, 'shading', '?')!r} "
                           f"has no explicit sun terms, so a {what} render would be meaningless; use snerf, satnerf "
                           "or a physically shaded model (shading='lunar-lambert')")


def evaluate_views(field_, split: str = "test", indices=None, step: float = 1.0) -> dict:
    """PSNR and SSIM of dataset views rendered with their own cameras and suns.

    Returns ``{"views": [{"index", "name", "psnr", "ssim"}], "psnr": mean, "ssim": mean,
    "split": split}``; the means are NaN where there is no view to evaluate.
    """
    ds = field_.dataset
    if indices is None:
        indices = ds.split_indices(split)
    peak = field_.scene.intensity_scale
    views = []
    for i in indices:
        cam = ds.load_camera(i)
        ref = ds.load_image(i, check_camera=cam)
        out = field_.render_view(cam, sun_direction=ds.images[i].sun_direction, image=i, step=1.0)
        pred = out["radiance"]
        views.append({"index": int(i), "name": ds.images[i].name, "psnr": psnr(pred, ref, peak),
                      "ssim": ssim(pred, ref, peak)})
    mean = (lambda k: float(np.mean([v[k] for v in views])) if views else math.nan)
    return {"split": split, "views": views, "psnr": mean("psnr"), "ssim": mean("ssim")}


def shadow_free_gain(field_, index: int, shadow_mask, *, step: float = 1.0) -> dict:
    """How a shadow-free render of view ``index`` compares with the input image.

    ``shadow_mask`` ``(H, W)`` is true in cast shadow. Returns the mean I/F of input and
    render inside the shadows (``shadow_input``, ``shadow_render``) and in lit areas
    (``lit_input``, ``lit_render``), and ``lit_change`` = ``lit_render / lit_input - 1``.
    """
    ds = field_.dataset
    ref = ds.load_image(index)
    mask = np.asarray(shadow_mask, dtype=bool)
    if mask.shape != ref.shape:
        raise SatNerfError(f"shadow mask is {mask.shape}, the image {ref.shape}; pass the view's own mask")
    out = shadow_free_view(field_, index, step=1.0)["radiance"]
    ok = np.isfinite(out)
    sh, lit = mask & ok, ~mask & ok
    if not sh.any() or not lit.any():
        raise SatNerfError("the view has no shadowed or no lit pixels to compare")
    res = {"shadow_input": float(ref[sh].mean()), "shadow_render": float(out[sh].mean()),
           "lit_input": float(ref[lit].mean()), "lit_render": float(out[lit].mean())}
    res["lit_change"] = res["lit_render"] / res["lit_input"] - 1.0 if res["lit_input"] > 0 else math.nan
    return res
