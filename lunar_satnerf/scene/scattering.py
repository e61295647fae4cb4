"""Secondary illumination (``secondary_illumination``): one bounce of sunlight off the terrain.

What makes a permanently shadowed floor visible at all is sunlight scattered once by the sunlit
terrain around it (Mahanti et al. 2023). The terrain over the scene (its bounds and a quarter of
its width around them; farther terrain contributes little) is divided into a coarse grid of
patches (block means of the height field); for patches ``i`` (receiver) and ``j`` (source) with centres
``x``, normals ``n``, areas ``A`` (projected cell area over ``n_u``), distance ``r`` and mutual
visibility ``V``, the point-to-disc form factor (Lambertian exchange, regularised so adjacent
patches stay finite) is

    ``F_ij = V_ij max(cos t_i, 0) max(cos t_j, 0) A_j / (pi r^2 + A_j)``,

``cos t_i = n_i . (x_j - x_i) / r``, ``cos t_j = n_j . (x_i - x_j) / r``. These depend only on
the terrain and are precomputed once per scene (:class:`FormFactors`); per view only the source
term changes. A patch is often only partly sunlit (at a 1 deg Sun only the top of a crater's
wall is), so its direct illumination is averaged over a lattice of ``k x k`` points on the
full-resolution surface (their own normals, and their solar-disc visibility when
``cast_shadows`` is on): ``m_j = mean(max(mu0, 0) V)``. Patch ``j`` then sends toward ``i`` the
radiance factor of the scene's own reflectance model, ``a_j R(m_j, cos t_j, alpha_ji)``, with
the phase ``alpha_ji`` between the Sun and the direction from ``j`` to ``i``
(``cos alpha_ji = (s . x_i - s . x_j) / r``), and the irradiance reaching ``i``, in units of
the solar irradiance, is

    ``E_i = sum_j F_ij a_j R(m_j, cos t_j, alpha_ji)``,

and a surface point receiving it appears with ``I/F = a R(1, 1, 0) E`` (a Lambertian response to
diffuse light, scaled by the model's normal albedo; 1 for the Lambert-normalised models).

Further bounces (``bounces`` > 1, :func:`multiple_bounces`): a patch lit by scattered light
``E^(k)`` sends that same Lambertian response ``a_j R(1, 1, 0) E^(k)_j`` on, so

    ``E^(k+1)_i = sum_j F_ij a_j R(1, 1, 0) E^(k)_j``,   ``E = E^(1) + ... + E^(bounces)``,

one matrix-vector product per bounce (the form factors are reused). Each bounce adds a share of
the previous one of the order of ``a F`` (albedo ~0.1 times the patch's view of the terrain),
so a couple of bounces exhaust what the terrain can add.

Mutual visibility uses horizon profiles: from each patch, the running maximum of the terrain's
elevation angle is marched outward in ``azimuths`` directions, one patch spacing per step;
``j`` is visible from ``i`` when its elevation exceeds ``i``'s horizon up to (not including) the
step of ``j``, and vice versa (0.5 deg tolerance).
"""

from __future__ import annotations

import math

import numpy as np
from scipy import ndimage

from ..photometry import reflectance
from .terrain import TerrainHeights, up_from_height

__all__ = ["FormFactors", "multiple_bounces"]

_VIS_TOL = math.radians(0.5)


class FormFactors:
    """Patch geometry, visibility and form factors of a terrain (see the module docstring).

    Parameters
    ----------
    hf:
        The terrain.
    albedo:
        The :class:`~.albedo.AlbedoMap` on the same grid.
    patches:
        Patches per side (the coarse grid is ``hf`` block-averaged by ``min(rows, cols) //
        patches`` nodes).
    azimuths:
        Azimuth sectors of the horizon profiles.
    samples:
        ``k``: points per patch side at which the direct illumination is averaged.
    region:
        ``(east_min, east_max, north_min, north_max)`` of the terrain to divide (local metres);
        the whole field by default.
    """

    def __init__(self, hf: TerrainHeights, albedo, patches: int = 32, azimuths: int = 32, samples: int = 6,
                 region=None):
        if region is not None:
            hf_full = hf
            hf = hf.crop(*region)
            albedo = albedo.crop(*region)
        else:
            hf_full = hf
        rows, cols = hf.shape
        self.factor = max(1, min(rows, cols) // int(patches))
        coarse = hf.block_mean(self.factor) if self.factor > 1 else hf
        self.coarse = coarse
        hc = coarse.heights
        self.rows, self.cols = hc.shape
        ec, nc = np.meshgrid(coarse.east_coords(), coarse.north_coords())
        self.east, self.north = ec.ravel(), nc.ravel()
        up = up_from_height(ec, nc, hc, hf.radius)
        self.points = np.stack([ec, nc, up], axis=-1).reshape(-1, 3)
        gy, gx = np.gradient(hc, coarse.spacing)
        a = up + hf.radius
        rr = np.sqrt(ec * ec + nc * nc + a * a)
        g = np.stack([ec / rr - gx, nc / rr - gy, a / rr], axis=-1).reshape(-1, 3)
        self.normals = g / np.linalg.norm(g, axis=-1, keepdims=True)
        self.area = coarse.spacing ** 2 / np.maximum(self.normals[:, 2], 0.05)
        blocks = albedo.block_mean(self.factor).values if self.factor > 1 else albedo.values
        self.albedo = blocks.ravel() if blocks.shape == hc.shape else albedo(self.east, self.north)
        self._build(coarse, int(azimuths))
        # sample lattice inside each patch, on the full-resolution surface
        k = max(1, min(int(samples), self.factor))
        off = (np.arange(k) + 0.5) / k - 0.5
        de, dn = np.meshgrid(off * coarse.spacing, off * coarse.spacing)
        se = (self.east[:, None] + de.ravel()[None, :]).ravel()
        sn = (self.north[:, None] + dn.ravel()[None, :]).ravel()
        self.n_samples = k * k
        self.sample_points = hf_full.surface_points(se, sn)
        self.sample_normals = hf_full.normals(self.sample_points)

    def _build(self, coarse: TerrainHeights, n_az: int) -> None:
        p = self.points
        npatch = p.shape[0]
        step = coarse.spacing
        diag = math.hypot(self.rows, self.cols)
        n_steps = int(math.ceil(diag)) + 1
        az = (np.arange(n_az) + 0.5) * (2.0 * math.pi / n_az)
        # horizon profiles prof[i, k, m]: max elevation over steps 1..m in azimuth k from patch i
        dist = step * np.arange(1, n_steps + 1)
        qe = p[:, 0, None, None] + np.sin(az)[None, :, None] * dist[None, None, :]
        qn = p[:, 1, None, None] + np.cos(az)[None, :, None] * dist[None, None, :]
        inside = coarse.contains(qe, qn)
        qu = coarse.up(np.where(inside, qe, p[:, 0, None, None]), np.where(inside, qn, p[:, 1, None, None]), order=1)
        elev = np.where(inside, np.arctan2(qu - p[:, 2, None, None], dist[None, None, :]), -np.inf)
        prof = np.maximum.accumulate(elev, axis=2)
        # pair geometry
        d = p[None, :, :] - p[:, None, :]                   # d[i, j] = x_j - x_i
        r = np.linalg.norm(d, axis=-1)
        np.fill_diagonal(r, np.inf)
        cos_i = np.einsum("ijk,ik->ij", d, self.normals) / r
        cos_j = -np.einsum("ijk,jk->ij", d, self.normals) / r
        dh = np.hypot(d[..., 0], d[..., 1])
        elev_ij = np.arctan2(d[..., 2], dh)
        az_ij = np.mod(np.arctan2(d[..., 0], d[..., 1]), 2.0 * math.pi)
        k = np.minimum((az_ij / (2.0 * math.pi / n_az)).astype(np.intp), n_az - 1)
        m = np.clip(np.floor(dh / step).astype(np.intp) - 2, -1, n_steps - 1)
        ii = np.broadcast_to(np.arange(npatch)[:, None], m.shape)
        hor = np.where(m >= 0, prof[ii, k, np.maximum(m, 0)], -np.inf)
        vis = elev_ij >= hor - _VIS_TOL
        vis &= vis.T
        ok = vis & (cos_i > 0.0) & (cos_j > 0.0) & np.isfinite(r)
        ff = np.where(ok, cos_i * cos_j * self.area[None, :] / (math.pi * r * r + self.area[None, :]), 0.0)
        self.form = ff.astype(np.float32)
        self.cos_src = np.where(ok, cos_j, 0.0).astype(np.float32)   # emission cosine at the source j
        self.dist = np.where(np.isfinite(r), r, 0.0).astype(np.float32)
        self.visible_pairs = int(ok.sum())

    def irradiance(self, sun_local, model: str, params: dict, visibility=None, bounces: int = 1) -> np.ndarray:
        """Scattered irradiance ``E`` on every patch, ``(rows, cols)``, solar-irradiance units.

        ``visibility(points, normals) -> fractions`` gives the solar-disc fraction seen from
        surface points (the shadow caster), or ``None`` for an unshadowed Sun. ``bounces``
        counts the scatterings (the module docstring); 1 is the single bounce.
        """
        s = np.asarray(sun_local, dtype=np.float64)
        s = s / np.linalg.norm(s)
        mu0_s = np.maximum(self.sample_normals @ s, 0.0)
        if visibility is not None:
            lit_s = mu0_s > 0.0
            vis = np.zeros_like(mu0_s)
            if lit_s.any():
                vis[lit_s] = visibility(self.sample_points[lit_s], self.sample_normals[lit_s])
            mu0_s = mu0_s * vis
        mu0 = mu0_s.reshape(-1, self.n_samples).mean(axis=1)
        src = self.albedo * mu0
        lit = np.flatnonzero(src > 0.0)
        if lit.size == 0:
            return np.zeros((self.rows, self.cols))
        sx = self.points @ s
        # radiance factor from each lit source j toward each receiver i
        dist = self.dist[:, lit].astype(np.float64)
        with np.errstate(divide="ignore", invalid="ignore"):
            cos_a = np.where(dist > 0, (sx[:, None] - sx[None, lit]) / dist, 1.0)
        alpha = np.degrees(np.arccos(np.clip(cos_a, -1.0, 1.0)))
        cos_src = self.cos_src[:, lit].astype(np.float64)
        r = reflectance(model, np.broadcast_to(mu0[lit], alpha.shape), cos_src, alpha, **params)
        e = np.einsum("ij,ij->i", self.form[:, lit].astype(np.float64), r * self.albedo[lit][None, :])
        if bounces > 1:
            normal = float(reflectance(model, 1.0, 1.0, 0.0, **params))
            e = e + multiple_bounces(self.form, self.albedo * normal, e, bounces)
        return e.reshape(self.rows, self.cols)

    def sample(self, grid_values: np.ndarray, e, n) -> np.ndarray:
        """Bilinear interpolation of a patch-grid field at local ``(e, n)``."""
        c = self.coarse
        idx = np.stack([(np.asarray(n) - c.north0) / c.spacing, (np.asarray(e) - c.east0) / c.spacing])
        return ndimage.map_coordinates(grid_values, idx, order=1, mode="nearest", prefilter=False)


def multiple_bounces(form: np.ndarray, response: np.ndarray, first: np.ndarray, bounces: int) -> np.ndarray:
    """The irradiance of bounces 2 ... ``bounces`` (module docstring), ``(npatch,)``.

    ``form`` is ``F`` ``(npatch, npatch)``, ``response`` each patch's ``a R(1, 1, 0)``, ``first``
    the single-bounce irradiance ``E^(1)``.

    >>> f = np.array([[0.0, 0.5], [0.5, 0.0]])
    >>> np.round(multiple_bounces(f, np.array([0.2, 0.2]), np.array([1.0, 0.0]), 3), 12).tolist()   # E2 + E3
    [0.01, 0.1]
    """
    f = np.asarray(form, dtype=np.float64)
    ek = np.asarray(first, dtype=np.float64).ravel()
    total = np.zeros_like(ek)
    for _ in range(int(bounces) - 1):
        ek = f @ (response * ek)
        total += ek
    return total
