"""Surface-aware sampling: a terrain band prior and proposal density fields.

Lunar terrain is a 2.5-D surface inside a thin altitude slab, and almost every sample a
stratified sampler spends lies far from it. The proposal sampler (``sampler="proposal"``) puts
the field's few samples (``n_samples``, 8-24) within a few GSD of the surface in three moves:

1. **Terrain band prior** (:class:`TerrainBand`). The anchors say where the ground is before
   any image is used: a plane ``z = a + b x + c y`` through the LOLA shots (or the tie points),
   and a half-width ``w`` from their spread about it (and the slab: ``w`` never exceeds it).
   Along a ray ``p(t) = o + t d`` the plane's offset ``g(t) = p_z - (a + b p_x + c p_y)`` is
   linear in ``t``, so the band ``|g| <= w`` is one interval ``[t_a, t_b]``. The first proposal
   level draws its ``n`` edges by inverse transform from the mixture
   ``(1 - eps) U[t_a, t_b] + eps U[near, far]``: most samples in the band, a share ``eps``
   (``band_floor``) anywhere in the slab, so terrain outside the band is still seen.
2. **Proposal density fields** (:class:`ProposalField`, mip-NeRF 360 / nerfacto, Barron et al.
   2022). Each level is a small density field (a coarse planar grid and a 16-wide MLP on top of
   the same flat-ground start as the main field) evaluated at its level's samples; its
   rendering weights ``w^`` are a histogram from which the next level's edges are drawn
   (:func:`~lunar_satnerf.sampling.sample_pdf`, with mip-NeRF's max-blur and a floor), and the
   last level's histogram gives the main field's ``n_samples`` intervals. Each level thus
   concentrates the samples where it believes the surface is; as the proposals learn, the
   sampled interval shrinks from the band to a few GSD around the surface.
3. **Interlevel loss** (:func:`interlevel_loss`, mip-NeRF 360 eq. 13). The proposals are
   trained to bound the main field's weights from above: for each main interval ``I_i`` with
   weight ``w_i`` (detached) the proposal's *outer measure* ``W^(I_i) = sum of w^_j over the
   proposal intervals that overlap I_i`` should be at least ``w_i``;
   ``L = sum_i max(0, w_i - W^(I_i))^2 / (w_i + 1e-7)``. Its gradient reaches the proposals
   only, so they follow the main field and never shape it.

Rays that graze the slab get a band interval of zero length at worst (then every edge comes
from the slab-wide share); a band that misses the ray's segment entirely does the same.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch
import torch.nn.functional as F
from torch import nn

from .activations import MLP
from .encodings import PlanarGrid, UnitBox
from .errors import ConfigError

__all__ = ["TerrainBand", "terrain_band", "plane_inside_slab", "PLANE_SLAB_MARGIN", "ProposalField", "ProposalSampler",
           "band_edges", "interlevel_loss", "outer_measure"]


# ---------------------------------------------------------------------------------------------
# the terrain band prior


@dataclass(frozen=True)
class TerrainBand:
    """A plane ``z = a + b x + c y`` (normalised frame) and a half-width ``w`` around it.

    Attributes
    ----------
    plane:
        ``(a, b, c)``.
    halfwidth:
        ``w`` in normalised units (``> 0``).
    source:
        What the plane came from (``"lola"``, ``"tiepoints"`` or ``"slab"``), for reports.
    """

    plane: tuple[float, float, float]
    halfwidth: float
    source: str = "slab"

    def height(self, xy: torch.Tensor) -> torch.Tensor:
        """The plane's ``z`` at lateral points ``xy`` ``(..., 2)``."""
        a, b, c = self.plane
        return a + b * xy[..., 0] + c * xy[..., 1]

    def interval(self, origins: torch.Tensor, dirs: torch.Tensor, near: torch.Tensor, far: torch.Tensor):
        """``(t_a, t_b)`` ``(R,)``: the part of ``[near, far]`` within the band (``t_a <= t_b``;
        equal where the ray misses the band)."""
        a, b, c = self.plane
        g0 = origins[:, 2] - (a + b * origins[:, 0] + c * origins[:, 1])
        g1 = dirs[:, 2] - (b * dirs[:, 0] + c * dirs[:, 1])
        w = float(self.halfwidth)
        flat = g1.abs() < 1e-9
        safe = torch.where(flat, torch.ones_like(g1), g1)
        ta = (w - g0) / safe
        tb = (-w - g0) / safe
        lo = torch.minimum(ta, tb)
        hi = torch.maximum(ta, tb)
        inside = g0.abs() <= w
        lo = torch.where(flat, torch.where(inside, near, far), lo)
        hi = torch.where(flat, torch.where(inside, far, far), hi)
        lo = torch.clamp(torch.maximum(lo, near), max=far)
        hi = torch.clamp(torch.minimum(hi, far), min=lo)
        return lo, hi

    def to_dict(self) -> dict:
        return {"plane": [float(v) for v in self.plane], "halfwidth": float(self.halfwidth), "source": self.source}

    @classmethod
    def from_dict(cls, d: dict) -> "TerrainBand":
        return cls(tuple(float(v) for v in d["plane"]), float(d["halfwidth"]), str(d.get("source", "slab")))


def _l1_plane(x: np.ndarray, y: np.ndarray, z: np.ndarray, iters: int = 30) -> tuple[np.ndarray, np.ndarray]:
    """Least-absolute-deviations plane ``z ~ a + b x + c y`` by iteratively reweighted least
    squares; returns ``(coef (3,), residuals)``."""
    a = np.c_[np.ones_like(x), x, y]
    w = np.ones_like(z)
    coef = np.zeros(3)
    for _ in range(iters):
        coef, *_ = np.linalg.lstsq(a * w[:, None], z * w, rcond=None)
        r = z - a @ coef
        w = 1.0 / np.sqrt(np.maximum(np.abs(r), 1e-9))
    return coef, z - a @ coef


#: share of the slab's thickness the anchors' plane keeps from the slab's top and bottom over the
#: scene box (:func:`plane_inside_slab`)
PLANE_SLAB_MARGIN = 0.1


def plane_inside_slab(coef, centre_xy, box, slab, margin: float = PLANE_SLAB_MARGIN) -> tuple[float, float, float]:
    """The plane ``(a, b, c)`` kept inside the slab over the lateral ``box`` ``(x0, x1, y0, y1)``.

    The altitude range says the ground lies inside the slab, so a plane fitted to few anchors of
    a small area (a tile) whose tilt carries it out of the slab at the box's corners is wrong
    there: its height at ``centre_xy`` (the anchors' centroid) is clipped to the slab less
    ``margin`` of its thickness on each side, and its tilt scaled down, about that point, until
    the four corners are inside too. A plane already inside is returned unchanged.

    >>> plane_inside_slab((0.0, 2.0, 0.0), (0.0, 0.0), (-1.0, 1.0, -1.0, 1.0), (-1.0, 1.0))
    (0.0, 0.8, 0.0)
    """
    a, b, c = (float(v) for v in coef)
    z_lo, z_hi = float(slab[0]), float(slab[1])
    m = margin * (z_hi - z_lo)
    lo, hi = z_lo + m, z_hi - m
    cx, cy = (float(v) for v in centre_xy)
    z0 = a + b * cx + c * cy
    zc = min(max(z0, lo), hi)
    scale = 1.0
    for x in box[:2]:
        for y in box[2:]:
            dz = b * (float(x) - cx) + c * (float(y) - cy)
            if zc + dz > hi:
                scale = min(scale, (hi - zc) / dz)
            elif zc + dz < lo:
                scale = min(scale, (lo - zc) / dz)
    if zc == z0 and scale == 1.0:
        return a, b, c
    b, c = b * scale, c * scale
    return zc - b * cx - c * cy, b, c


def terrain_band(points: np.ndarray | None, slab: tuple[float, float], *, gsd: float, margin_gsd: float = 3.0,
                 spread_quantile: float = 0.98, spread_factor: float = 1.5, source: str = "lola",
                 box=None) -> TerrainBand:
    """The band prior from anchor points ``(N, 3)`` (normalised) inside the slab ``(z_lo, z_hi)``.

    The plane is the least-absolute-deviations plane through the points (robust to the odd bad
    shot), kept inside the slab over the lateral ``box`` ``(x0, x1, y0, y1)`` where one is given
    (:func:`plane_inside_slab`); the half-width is ``spread_factor`` times the
    ``spread_quantile`` of the absolute residuals plus ``margin_gsd`` GSDs (``gsd`` in
    normalised units), at most half the slab. Without three finite points the band is the slab
    itself (plane at its middle).
    """
    z_lo, z_hi = float(slab[0]), float(slab[1])
    if not z_hi > z_lo:
        raise ConfigError(f"the altitude slab must have z_lo < z_hi, got {slab}")
    half_slab = 0.5 * (z_hi - z_lo)
    pts = None if points is None else np.asarray(points, dtype=np.float64).reshape(-1, 3)
    if pts is not None:
        pts = pts[np.all(np.isfinite(pts), axis=1)]
    if pts is None or len(pts) < 3:
        return TerrainBand((0.5 * (z_lo + z_hi), 0.0, 0.0), half_slab, "slab")
    coef, resid = _l1_plane(pts[:, 0], pts[:, 1], pts[:, 2])
    spread = float(np.quantile(np.abs(resid), spread_quantile))
    w = min(spread_factor * spread + margin_gsd * float(gsd), half_slab)
    if box is not None:
        coef = plane_inside_slab(coef, pts[:, :2].mean(0), box, (z_lo, z_hi))
    return TerrainBand((float(coef[0]), float(coef[1]), float(coef[2])), max(w, 1e-6), source)


def band_edges(band: TerrainBand, origins, dirs, near, far, n: int, floor: float, perturb: bool,
               generator: torch.Generator | None = None) -> torch.Tensor:
    """``n + 1`` sorted edges ``(R, n + 1)`` per ray from the band mixture (module docstring).

    The mixture's CDF is piecewise linear on ``near <= t_a <= t_b <= far``; stratified uniforms
    (jittered when ``perturb``) are mapped through its inverse, and the first and last edges are
    pinned to ``near`` and ``far`` so the intervals tile the whole segment.
    """
    if n < 1:
        raise ConfigError(f"the proposal needs at least one sample per ray, got {n}")
    if not 0.0 < floor <= 1.0:
        raise ConfigError(f"band_floor must lie in (0, 1], got {floor}")
    ta, tb = band.interval(origins, dirs, near, far)
    length = (far - near).clamp_min(1e-12)
    band_len = tb - ta
    has_band = band_len > 1e-9 * length
    eps = torch.where(has_band, torch.full_like(near, floor), torch.ones_like(near))
    # CDF at the breakpoints near, t_a, t_b, far
    c_a = eps * (ta - near) / length
    c_b = c_a + (1.0 - eps) + eps * band_len / length
    r = near.shape[0]
    k = torch.arange(n + 1, dtype=near.dtype, device=near.device)
    if perturb:
        u = (k[None, :-1] + torch.rand((r, n), generator=generator, dtype=near.dtype, device=near.device)) / n
        u = torch.cat([torch.zeros_like(u[:, :1]), u[:, 1:], torch.ones_like(u[:, :1])], 1)
    else:
        u = (k / n).expand(r, n + 1)
    u = u.contiguous()
    dens_mid = (1.0 - eps) / band_len.clamp_min(1e-12) + eps / length   # pdf inside the band
    dens_out = eps / length                                             # pdf outside it
    t_first = near[:, None] + u / dens_out[:, None].clamp_min(1e-30)
    t_mid = ta[:, None] + (u - c_a[:, None]) / dens_mid[:, None]
    t_last = tb[:, None] + (u - c_b[:, None]) / dens_out[:, None].clamp_min(1e-30)
    t = torch.where(u < c_a[:, None], t_first, torch.where(u <= c_b[:, None], t_mid, t_last))
    t = torch.minimum(torch.maximum(t, near[:, None]), far[:, None])
    t, _ = torch.sort(t, dim=-1)
    t[:, 0] = near
    t[:, -1] = far
    return t.detach()


# ---------------------------------------------------------------------------------------------
# the interlevel loss


def outer_measure(edges: torch.Tensor, prop_edges: torch.Tensor, prop_w: torch.Tensor) -> torch.Tensor:
    """For each interval of ``edges`` ``(R, S + 1)``, the summed weight ``(R, S)`` of the
    proposal intervals (``prop_edges`` ``(R, P + 1)``, ``prop_w`` ``(R, P)``) that overlap it."""
    cum = torch.cat([torch.zeros_like(prop_w[:, :1]), torch.cumsum(prop_w, -1)], -1)  # (R, P + 1)
    lo = edges[:, :-1].contiguous()
    hi = edges[:, 1:].contiguous()
    pe = prop_edges.contiguous()
    p = prop_w.shape[-1]
    # first proposal interval that ends after lo, last one that starts before hi
    j0 = (torch.searchsorted(pe, lo, right=True) - 1).clamp(0, p)
    j1 = torch.searchsorted(pe, hi, right=False).clamp(0, p)
    return (cum.gather(-1, j1) - cum.gather(-1, j0)).clamp_min(0.0)


def interlevel_loss(edges: torch.Tensor, weights: torch.Tensor, prop_edges: torch.Tensor,
                    prop_w: torch.Tensor) -> torch.Tensor:
    """mip-NeRF 360's proposal loss (module docstring), mean over rays; the main field's
    ``edges`` / ``weights`` are detached, so only the proposal receives a gradient."""
    w = weights.detach()
    bound = outer_measure(edges.detach(), prop_edges.detach(), prop_w)
    return torch.mean(torch.sum(torch.clamp(w - bound, min=0.0) ** 2 / (w + 1e-7), -1))


# ---------------------------------------------------------------------------------------------
# proposal fields


class ProposalField(nn.Module):
    """A small density field: coarse planar grid + height encoding -> one-layer MLP -> density.

    ``sigma = softplus(r + g (z_p(x, y) + z_o - z) / thickness) / thickness`` with ``z_p`` the
    band's plane, ``z_o`` the ``ground_offset`` that puts the soft ground's median depth on the
    plane (:func:`lunar_satnerf.models.density.prior_median_depth`), ``g`` a learnable gain
    starting at ``ground_gain`` and ``r`` the MLP's output: it starts as a soft ground at the
    anchors' plane, as the main field does.
    """

    def __init__(self, box, thickness: float, band: TerrainBand, *, levels: int = 4, features: int = 2,
                 base_resolution: int = 8, max_resolution: int = 64, height_frequencies: int = 4,
                 hidden: int = 16, ground_gain: float = 30.0, ground_offset: float = 0.0, seed: int = 0):
        super().__init__()
        lo, hi = box
        self.box = UnitBox(lo, hi)
        self.encoding = PlanarGrid(levels, features, base_resolution, max_resolution, height_frequencies, seed=seed)
        self.mlp = MLP(self.encoding.out_dim, hidden, 1, 1)
        self.register_buffer("inv_thickness", torch.tensor(1.0 / max(float(thickness), 1e-9)))
        a, b, c = (float(v) for v in band.plane)
        self.register_buffer("plane", torch.tensor([a + float(ground_offset), b, c]))
        self.gain = nn.Parameter(torch.tensor(float(ground_gain)))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        z_p = self.plane[0] + self.plane[1] * x[:, 0] + self.plane[2] * x[:, 1]
        raw = self.mlp(self.encoding(self.box(x)))[:, 0] + self.gain * (z_p - x[:, 2]) * self.inv_thickness
        return F.softplus(raw) * self.inv_thickness


class ProposalSampler(nn.Module):
    """The band prior and ``len(samples)`` proposal levels (see the module docstring).

    Parameters
    ----------
    box, thickness:
        The scene box ``(lo, hi)`` and the slab thickness (normalised units).
    band:
        The :class:`TerrainBand`.
    samples:
        Samples per ray at each proposal level, e.g. ``(32, 24)``.
    band_floor:
        Share ``eps`` of the first level's samples spread over the whole slab.
    seed:
        Seeds the proposal grids.
    """

    def __init__(self, box, thickness: float, band: TerrainBand, samples=(32, 24), band_floor: float = 0.1,
                 ground_gain: float = 30.0, ground_offset: float = 0.0, seed: int = 0):
        super().__init__()
        samples = tuple(int(s) for s in samples)
        if not samples or min(samples) < 2:
            raise ConfigError(f"proposal_samples must list at least one level of >= 2 samples, got {samples!r}")
        self.samples = samples
        # buffers, so that a field rebuilt from its state dict gets the trained run's band back
        self.register_buffer("band_plane", torch.tensor([float(v) for v in band.plane], dtype=torch.float64))
        self.register_buffer("band_halfwidth", torch.tensor(float(band.halfwidth), dtype=torch.float64))
        self.band_source = band.source
        self.band_floor = float(band_floor)
        self.fields = nn.ModuleList([
            ProposalField(box, thickness, band, max_resolution=32 * 2 ** min(k, 1), ground_gain=ground_gain,
                          ground_offset=ground_offset, seed=seed + 17 * (k + 1)) for k in range(len(samples))])

    @property
    def band(self) -> TerrainBand:
        """The :class:`TerrainBand` the first level samples from."""
        return TerrainBand(tuple(float(v) for v in self.band_plane), float(self.band_halfwidth), self.band_source)

    def sample(self, rays, n_out: int, *, perturb: bool = False, generator=None):
        """Main-field edges ``(R, n_out + 1)``, their samples ``(R, n_out)`` and the proposal
        histograms ``[(edges, weights), ...]`` (weights carry the proposals' gradient)."""
        from .render import weights_from_density
        from .sampling import midpoints, sample_pdf

        if n_out < 1:
            raise ConfigError(f"n_samples must be >= 1, got {n_out}")
        edges = band_edges(self.band, rays.origins, rays.dirs, rays.near, rays.far, self.samples[0],
                           self.band_floor, perturb, generator)
        hist = []
        for k, field_ in enumerate(self.fields):
            t = midpoints(edges, perturb, generator)
            sigma = field_(rays.points(t).reshape(-1, 3)).reshape(t.shape)
            w, _, _ = weights_from_density(sigma, edges)
            hist.append((edges, w))
            n_next = self.samples[k + 1] if k + 1 < len(self.samples) else n_out
            edges = sample_pdf(edges, w.detach(), n_next + 1, perturb, generator)
        return edges, midpoints(edges, perturb, generator), hist

    def extra_repr(self) -> str:
        return f"samples={self.samples}, band={self.band.to_dict()}"

