"""Density of the ``surface`` model: a NeuS-style logistic S-density of ``f = z - h(x, y)``.

The surface is the zero level of the distance-like function ``f(p) = p_z - h(p_x, p_y)``
(positive above the ground). Following NeuS (Wang et al. 2021, "unbiased, occlusion-aware"
weights), a ray ``p(t) = o + t d`` sees the opaque density

.. math::

    \\rho(t) = \\max\\left(-\\frac{d\\Phi_s(f(p(t)))/dt}{\\Phi_s(f(p(t)))}, 0\\right)
             = s \\, (1 - \\Phi_s(f)) \\, \\max(-\\partial_t f, 0),
    \\qquad \\Phi_s(f) = \\mathrm{sigmoid}(s f),

whose transmittance is ``Phi_s(f(t)) / Phi_s(f(t_0))`` where ``f`` decreases: the weights peak
exactly at the zero crossing for any sharpness ``s`` (1 / metres), and ``s`` grows during
training so the surface sharpens. Over a section ``[t_i, t_{i+1}]`` the optical depth is exact:

.. math::

    \\tau_i = \\int \\rho \\, dt = \\log \\Phi_s(f_i) - \\log \\Phi_s(f_{i+1})
            = \\mathrm{softplus}(-s f_{i+1}) - \\mathrm{softplus}(-s f_i) \\;\\ge 0,

written with ``softplus`` so it stays finite for ``s f`` of any size; ``sigma = tau / delta`` is
the density handed to the field issue's renderer (:func:`lunar_satnerf.render.composite`),
which composites it exactly as any other density. ``f`` at the section ends comes from the value and
the exact slope ``df/dt = d_z - h_x d_x - h_y d_y`` at the section middle (as NeuS does), the
slope clamped to ``<= 0`` (a ray only enters the ground).

Sampling: the height field says where the surface is, so each ray gets a few samples in a band
around its first crossing ``t*`` (found by :func:`first_crossing` on a detached height lookup),
``|f| <= band`` wide: a handful of samples per ray instead of a hundred across the slab.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F

__all__ = ["section_optical_depth", "first_crossing", "band_sections"]


def section_optical_depth(f_mid: torch.Tensor, dfdt: torch.Tensor, delta: torch.Tensor,
                          s) -> torch.Tensor:
    """Optical depth ``tau`` of each section from the S-density (see the module docstring).

    Parameters
    ----------
    f_mid:
        ``(..., N)`` value of ``f = z - h`` at the section middles (same units as ``1 / s``).
    dfdt:
        ``(..., N)`` its derivative along the ray (units of ``f`` per unit of ``t``).
    delta:
        ``(..., N)`` section lengths in ``t``.
    s:
        Sharpness (scalar tensor or broadcastable), 1 / units of ``f``.

    Returns
    -------
    ``tau`` ``(..., N)``, >= 0 and finite for any finite input.
    """
    slope = torch.clamp(dfdt, max=0.0)
    half = 0.5 * slope * delta
    f_prev = f_mid - half
    f_next = f_mid + half
    return torch.clamp(F.softplus(-s * f_next) - F.softplus(-s * f_prev), min=0.0)


@torch.no_grad()
def first_crossing(height_fn, origins: torch.Tensor, dirs: torch.Tensor, near: torch.Tensor,
                   far: torch.Tensor, steps: int = 24, refine: int = 5):
    """Ray parameter ``t*`` of each ray's first crossing of ``z = h(x, y)`` in ``[near, far]``.

    ``g(t) = o_z + t d_z - h(o_xy + t d_xy)`` is marched at ``steps + 1`` even points; the first
    interval where ``g`` goes from > 0 to <= 0 is refined by ``refine`` Illinois (regula falsi)
    steps. Rays that never cross get ``t* = far`` if they stay above the ground and ``near`` if
    they start below it.

    Parameters
    ----------
    height_fn:
        Callable mapping points ``(M, 2)`` to heights ``(M,)`` (no gradient is taken).
    origins, dirs:
        ``(B, 3)`` ray origins and directions (normalised frame).
    near, far:
        ``(B,)`` the ray segment to search.

    Returns
    -------
    ``(t_star (B,), hit (B,) bool)``.
    """
    b = origins.shape[0]
    frac = torch.linspace(0.0, 1.0, steps + 1, dtype=origins.dtype, device=origins.device)
    t = near[:, None] + (far - near)[:, None] * frac  # (B, S+1)
    pts = origins[:, None, :] + t[..., None] * dirs[:, None, :]
    g = pts[..., 2] - height_fn(pts[..., :2].reshape(-1, 2)).view(b, steps + 1)
    above = g > 0
    cross = above[:, :-1] & ~above[:, 1:]
    hit = cross.any(-1)
    k = torch.argmax(cross.to(torch.int8), dim=-1)  # first crossing (0 where none)
    ta = t.gather(1, k[:, None])[:, 0]
    tb = t.gather(1, k[:, None] + 1)[:, 0]
    ga = g.gather(1, k[:, None])[:, 0]
    gb = g.gather(1, k[:, None] + 1)[:, 0]
    side = torch.zeros_like(ga)
    for _ in range(refine):
        denom = ga - gb
        tc = torch.where(denom.abs() > 0, (ta * (-gb) + tb * ga) / torch.where(denom.abs() > 0, denom, 1.0),
                         0.5 * (ta + tb))
        pc = origins + tc[:, None] * dirs
        gc = pc[:, 2] - height_fn(pc[:, :2])
        left = gc > 0  # the root lies in [tc, tb]
        ta = torch.where(left, tc, ta)
        ga = torch.where(left, gc, ga)
        tb = torch.where(left, tb, tc)
        gb = torch.where(left, gb, gc)
        # Illinois: halve the value kept twice in a row so the bracket shrinks from both sides
        gb = torch.where(left & (side > 0), 0.5 * gb, gb)
        ga = torch.where(~left & (side < 0), 0.5 * ga, ga)
        side = torch.where(left, torch.ones_like(side), -torch.ones_like(side))
    denom = ga - gb
    root = torch.where(denom.abs() > 0, (ta * (-gb) + tb * ga) / torch.where(denom.abs() > 0, denom, 1.0),
                       0.5 * (ta + tb))
    miss = torch.where(above[:, 0], far, near)
    return torch.where(hit, root, miss), hit


def band_sections(t_star: torch.Tensor, halfwidth_t: torch.Tensor, n: int, jitter: bool = False,
                  generator: torch.Generator | None = None):
    """``n`` equal sections covering ``[t* - w, t* + w]`` per ray.

    ``jitter`` shifts each ray's set of sections by a uniform fraction of one section
    (stratified sampling, used in training). Returns ``(edges (B, n + 1), t_mid (B, n))``, the
    layout of :func:`lunar_satnerf.render.composite`.
    """
    b = t_star.shape[0]
    width = 2.0 * halfwidth_t / n  # (B,)
    k = torch.arange(n + 1, dtype=t_star.dtype, device=t_star.device)
    start = t_star - halfwidth_t
    if jitter:
        start = start + (torch.rand(b, dtype=t_star.dtype, device=t_star.device, generator=generator) - 0.5) * width
    edges = start[:, None] + width[:, None] * k
    return edges, 0.5 * (edges[:, 1:] + edges[:, :-1])
