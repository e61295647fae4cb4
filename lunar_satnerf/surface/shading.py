"""Explicit lunar illumination of the height field: normal, photometric angles, radiance.

The radiance the ``surface`` model renders for a surface point seen by image ``j`` is

.. math::

    I = g_j \\, A(x, y) \\, \\big[ R(\\mu_0, \\mu, \\alpha) \\, V + E_j(x, y) / F \\big] + o_j,

with ``A`` the albedo, ``R`` the reflectance of :mod:`lunar_satnerf.photometry` (lunar-Lambert
by default; Lommel-Seeliger, Lambert or Hapke selectable) at the incidence ``mu0 = n . s``,
emission ``mu = n . v`` and phase ``alpha`` (degrees) of the normal ``n``, the known sun
direction ``s`` of the image and the direction ``v`` toward the camera; ``V`` the geometric sun
visibility (:mod:`.visibility`), ``E_j / F`` the one-bounce scattered irradiance
(:mod:`.ambient`) and ``g_j``, ``o_j`` an optional per-image gain and offset (exposure). There
is no sun-conditioned free shading head: shading is a function of the geometry only.

The normal of ``z = h(x, y)`` is ``n = (-h_x, -h_y, 1) / sqrt(1 + h_x^2 + h_y^2)``: with the
isotropic normalisation of :mod:`lunar_satnerf.rays` the slopes are the same in metres.
"""

from __future__ import annotations

import torch

from .. import photometry

__all__ = ["surface_normal", "direct_reflectance", "shade"]


def surface_normal(hx: torch.Tensor, hy: torch.Tensor) -> torch.Tensor:
    """Unit upward normal ``(..., 3)`` of the graph ``z = h(x, y)`` from its slopes ``(...)``."""
    n = torch.stack([-hx, -hy, torch.ones_like(hx)], dim=-1)
    return n / torch.sqrt(1.0 + hx * hx + hy * hy)[..., None]


def direct_reflectance(normal: torch.Tensor, sun: torch.Tensor, view: torch.Tensor,
                       model="lunar-lambert", **params) -> torch.Tensor:
    """``R(mu0, mu, alpha)`` ``(...)`` for unit ``normal``, ``sun`` and ``view`` ``(..., 3)``.

    ``sun`` points toward the Sun, ``view`` toward the camera (minus the ray direction).
    ``R = 0`` where the Sun is below the local tangent plane (attached shadow). ``model`` is a
    name of :data:`lunar_satnerf.photometry.REFLECTANCE_MODELS` (with its ``params``) or a
    callable ``R(mu0, mu, alpha_deg)`` (a learned
    :class:`~lunar_satnerf.photometry.LunarLambertFamily`).
    """
    mu0, mu, alpha = photometry.photometric_angles(normal, sun, view)
    if callable(model):
        return model(mu0, mu, alpha)
    return photometry.reflectance(model, mu0, mu, alpha, **params)


def shade(albedo: torch.Tensor, normal: torch.Tensor, sun: torch.Tensor, view: torch.Tensor,
          visibility: torch.Tensor, ambient: torch.Tensor | None = None, gain: torch.Tensor | None = None,
          offset: torch.Tensor | None = None, model: str = "lunar-lambert", **params) -> torch.Tensor:
    """Rendered intensity ``g A (R V + E/F) + o`` (see the module docstring), shape ``(...)``.

    ``visibility``, ``ambient``, ``gain`` and ``offset`` broadcast against ``albedo``;
    ``ambient = None`` means no scattered light, ``gain``/``offset`` None mean 1 and 0.
    """
    r = direct_reflectance(normal, sun, view, model, **params) * visibility
    if ambient is not None:
        r = r + ambient
    out = albedo * r
    if gain is not None:
        out = out * gain
    if offset is not None:
        out = out + offset
    return out
