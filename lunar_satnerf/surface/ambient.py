"""Light scattered by nearby sunlit terrain: one bounce computed from the height field.

The ``surface`` model's ambient term is **one bounce from the height field itself**, not a
learned low-frequency field. On the Moon there is no sky: the only light that reaches a
shadowed floor (a permanently shadowed region, PSR) is sunlight reflected by terrain that the
Sun does reach (Mahanti et al. 2023). A learned field would be a free per-image brightness that
trades against the albedo (``albedo x ambient`` is all the data constrain) and can absorb
shading and shadow signal; the bounce is fixed by the geometry, the albedo and the Sun, so it
has no parameters of its own, vanishes for convex terrain, and lets the floor's albedo be
recovered where only scattered light informs it.

The terrain is cut into patches (the nodes of a coarse raster of the height field) with centres
``x``, unit normals ``n`` and areas ``a`` (map cell area over ``n_z``). Patch ``j`` sends toward
patch ``i`` the radiance factor ``A_j R(mu0_j, cos t_j, alpha_ji) V_j`` of the scene's
reflectance model (``mu0_j = n_j . s``, emission ``cos t_j = n_j . (x_i - x_j) / r``, phase
``cos alpha_ji = s . (x_i - x_j) / r``, solar-disc visibility ``V_j``), and the irradiance at
``i`` in units of the solar irradiance is

.. math::

    E_i = \\sum_{j \\ne i} M_{ij} \\, \\frac{\\max(\\cos t_i, 0) \\max(\\cos t_j, 0) \\, a_j}{\\pi r^2 + a_j}
          \\; A_j R(\\mu_{0,j}, \\cos t_j, \\alpha_{ji}) V_j,

the point-to-disc form factor (regularised so neighbouring patches stay finite), with ``M_ij``
the mutual visibility of the two patches: ``j`` rises above the horizon profile of ``i`` in its
direction and vice versa (horizons marched on the height raster, a few azimuth sectors). A
surface point receiving ``E`` appears with ``I/F = A R(1, 1, 0) E`` (a Lambertian response to
diffuse light, scaled by the model's normal albedo). Only one bounce is summed (the next is
``~A ~ 0.1`` times smaller). The sums are detached and refreshed during training; the model
multiplies them by its differentiable albedo.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch

from .. import photometry

__all__ = ["PatchGeometry", "patch_geometry", "scattered_irradiance", "one_bounce_irradiance", "AmbientRaster"]

_VIS_TOL = math.radians(0.5)


@dataclass
class PatchGeometry:
    """Pair quantities of ``M`` patches (all ``(M, M)``, receiver ``i`` by source ``j``).

    ``form``: the visibility-masked, regularised form factor; ``cos_src``: the emission cosine
    at the source toward the receiver; ``unit``: unit vectors ``(M, M, 3)`` from source to
    receiver.
    """

    form: torch.Tensor
    cos_src: torch.Tensor
    unit: torch.Tensor


@torch.no_grad()
def patch_geometry(points: torch.Tensor, normals: torch.Tensor, area: torch.Tensor, height_fn=None,
                   azimuths: int = 16, step: float | None = None, steps: int = 0) -> PatchGeometry:
    """Form factors and mutual visibility of patches (see the module docstring).

    Parameters
    ----------
    points, normals:
        ``(M, 3)`` patch centres (normalised units) and unit normals.
    area:
        ``(M,)`` patch areas.
    height_fn:
        Callable ``xy (K, 2) -> heights (K,)`` used for the horizon profiles; ``None`` skips the
        visibility test (every pair facing each other counts).
    azimuths, step, steps:
        Horizon profile sectors, march step and number of steps.
    """
    m = points.shape[0]
    d = points[None, :, :] - points[:, None, :]  # d[i, j] = x_j - x_i
    r = d.norm(dim=-1)
    eye = torch.eye(m, dtype=torch.bool, device=points.device)
    r = torch.where(eye, torch.ones_like(r), r)
    cos_i = (d * normals[:, None, :]).sum(-1) / r
    cos_j = -(d * normals[None, :, :]).sum(-1) / r
    ok = (cos_i > 0) & (cos_j > 0) & ~eye
    if height_fn is not None and steps > 0:
        az = (torch.arange(azimuths, dtype=points.dtype, device=points.device) + 0.5) * (2 * math.pi / azimuths)
        dist = step * torch.arange(1, steps + 1, dtype=points.dtype, device=points.device)
        qe = points[:, 0, None, None] + torch.sin(az)[None, :, None] * dist[None, None, :]
        qn = points[:, 1, None, None] + torch.cos(az)[None, :, None] * dist[None, None, :]
        qu = height_fn(torch.stack([qe, qn], -1).reshape(-1, 2)).view(m, azimuths, steps)
        elev = torch.atan2(qu - points[:, 2, None, None], dist[None, None, :])
        prof = torch.cummax(elev, dim=2).values  # (M, K, S): horizon up to each step
        dh = torch.hypot(d[..., 0], d[..., 1])
        elev_ij = torch.atan2(d[..., 2], dh)
        az_ij = torch.remainder(torch.atan2(d[..., 0], d[..., 1]), 2 * math.pi)
        k = torch.clamp((az_ij / (2 * math.pi / azimuths)).long(), max=azimuths - 1)
        s = torch.clamp(torch.floor(dh / step).long() - 2, min=-1, max=steps - 1)
        ii = torch.arange(m, device=points.device)[:, None].expand(m, m)
        hor = prof[ii, k, s.clamp(min=0)]
        hor = torch.where(s >= 0, hor, torch.full_like(hor, -math.inf))
        vis = elev_ij >= hor - _VIS_TOL
        ok &= vis & vis.T
    form = torch.where(ok, cos_i * cos_j * area[None, :] / (math.pi * r * r + area[None, :]), torch.zeros_like(r))
    unit = -d / r[..., None]  # from source j to receiver i
    return PatchGeometry(form=form, cos_src=torch.where(ok, cos_j, torch.zeros_like(r)), unit=unit)


@torch.no_grad()
def scattered_irradiance(geom: PatchGeometry, albedo: torch.Tensor, normals: torch.Tensor, sun: torch.Tensor,
                         direct: torch.Tensor, model="lunar-lambert", *, bounces: int = 1, diffuse: float = 1.0,
                         vector: bool = False, **params) -> torch.Tensor:
    """Light scattered by the terrain onto every patch for one sun, over ``bounces`` bounces.

    ``albedo`` ``(M,)`` physical (normal) albedo, ``sun`` ``(3,)`` unit vector toward the Sun,
    ``direct`` ``(M,)`` the patch's direct illumination factor: the mean of ``max(mu0, 0) V`` over
    the patch (a patch is often only partly sunlit: at a 1 deg Sun only the top of a crater's
    wall is). ``model`` is a reflectance name (with ``params``) or a callable ``R(mu0, mu, alpha)``.

    Bounce 1 is the sunlit terrain: patch ``j`` sends toward ``i`` the radiance factor
    ``A_j R(m_j, cos t_j, alpha_ji)`` with ``m_j`` = ``direct_j`` standing for the incidence
    cosine, and ``E1_i = sum_j F_ij A_j R(...)``. Bounce ``k > 1`` re-emits what bounce ``k - 1``
    brought: patch ``j`` glows diffusely (no phase dependence) with the radiance factor
    ``A_j diffuse E(k-1)_j`` (``diffuse`` = ``R(1, 1, 0)`` of the model, the response to diffuse
    light), ``Ek_i = sum_j F_ij A_j diffuse E(k-1)_j``. The result is the sum over bounces. Each
    bounce costs one ``(M, M)`` product; with lunar albedos (~0.1) each adds about a tenth of the
    previous one, but inside a crater the walls see each other and the second bounce lights the
    parts of the floor the lit wall does not see.

    Returns ``E`` ``(M,)``, or with ``vector`` the irradiance vectors ``G`` ``(M, 3)``:
    ``G_i = sum_j F_ij / cos t_i * L_j * w_ij`` with ``w_ij`` the unit vector from ``i`` toward
    ``j``, so that a surface element of normal ``n`` at ``i`` receives ``max(n . G_i, 0)``
    (exact for the patch's own normal; to first order for a tilted one). That lets the
    renderer differentiate the scattered light with respect to the local normal.
    """
    m = albedo.shape[0]
    contrib = torch.zeros(m, m, dtype=albedo.dtype, device=albedo.device)  # (receiver, source)
    lit = torch.nonzero(albedo * direct > 0).flatten()
    if lit.numel():
        cos_a = (geom.unit[:, lit, :] * sun).sum(-1)  # (M, L): sun vs direction source -> receiver
        alpha = torch.rad2deg(torch.arccos(torch.clamp(cos_a, -1.0, 1.0)))
        cos_src = geom.cos_src[:, lit]
        m0 = direct[lit].expand_as(cos_src)
        r = model(m0, cos_src, alpha) if callable(model) else photometry.reflectance(model, m0, cos_src, alpha,
                                                                                     **params)
        contrib[:, lit] = geom.form[:, lit] * r * albedo[lit][None, :]
    step = contrib
    for _ in range(int(bounces) - 1):
        glow = albedo * float(diffuse) * step.sum(-1)  # what each patch re-emits
        step = geom.form * glow[None, :]
        contrib = contrib + step
    if not vector:
        return contrib.sum(-1)
    to_src = -geom.unit
    cos_rcv = (to_src * normals[:, None, :]).sum(-1)
    k = torch.where(cos_rcv > 0, contrib / cos_rcv.clamp_min(1e-12), torch.zeros_like(contrib))
    return (k[..., None] * to_src).sum(1)


def one_bounce_irradiance(geom: PatchGeometry, albedo: torch.Tensor, normals: torch.Tensor, sun: torch.Tensor,
                          visibility: torch.Tensor, model="lunar-lambert", vector: bool = False,
                          **params) -> torch.Tensor:
    """:func:`scattered_irradiance` of one bounce with each patch's direct illumination taken at
    its centre: ``max(n . s, 0) V`` for ``visibility`` ``V`` ``(M,)``."""
    direct = torch.clamp((normals * sun).sum(-1), min=0.0) * visibility
    return scattered_irradiance(geom, albedo, normals, sun, direct, model, bounces=1, vector=vector, **params)


class AmbientRaster:
    """Per-image scattered-light rasters over a rectangle, with bilinear lookups.

    Parameters
    ----------
    values:
        ``(J, H, W)`` scalar ``E`` or ``(J, H, W, C)`` vector ``G`` rasters, one per image
        (rows along y), already multiplied by ``R(1, 1, 0)``.
    bounds:
        ``(x0, x1, y0, y1)`` of the node rectangle (normalised units).
    """

    def __init__(self, values: torch.Tensor, bounds):
        self.values = values.detach()
        self.bounds = tuple(float(b) for b in bounds)

    def __call__(self, image: torch.Tensor, xy: torch.Tensor) -> torch.Tensor:
        """Values ``(B,)`` or ``(B, C)`` at points ``xy (B, 2)`` of images ``image (B,)`` (int)."""
        x0, x1, y0, y1 = self.bounds
        h, w = self.values.shape[1:3]
        gx = ((xy[:, 0] - x0) / (x1 - x0) * (w - 1)).clamp(0, w - 1)
        gy = ((xy[:, 1] - y0) / (y1 - y0) * (h - 1)).clamp(0, h - 1)
        ix = torch.clamp(gx.floor().long(), max=w - 2)
        iy = torch.clamp(gy.floor().long(), max=h - 2)
        tx = (gx - ix).to(self.values.dtype)
        ty = (gy - iy).to(self.values.dtype)
        if self.values.ndim == 4:
            tx, ty = tx[:, None], ty[:, None]
        v = self.values
        top = v[image, iy, ix] * (1 - tx) + v[image, iy, ix + 1] * tx
        bottom = v[image, iy + 1, ix] * (1 - tx) + v[image, iy + 1, ix + 1] * tx
        return (top * (1 - ty) + bottom * ty).to(xy.dtype)
