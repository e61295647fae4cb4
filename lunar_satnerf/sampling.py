"""Where along each ray the field is evaluated.

Two schemes, chosen by :attr:`lunar_satnerf.config.SamplingConfig.sampler`:

``hierarchical``
    ``n_coarse`` stratified samples in ``[near, far]`` (one uniform draw inside each of equal
    intervals while training, interval middles otherwise); a density-only pass of the field over
    them without gradients gives weights; ``n_fine`` new edges are drawn from the piecewise
    constant distribution of those weights by inverse transform sampling (NeRF's hierarchical
    volume sampling, Mildenhall et al. 2020, sec. 5.2, with one network as in mip-NeRF), and the
    field is evaluated once, with gradients, in the ``n_coarse + n_fine`` intervals of the merged
    edges.
``occupancy``
    ``n_coarse`` stratified samples, of which only those inside cells of an
    :class:`OccupancyGrid` marked occupied are evaluated (packed into one flat batch); the
    others count as empty. The grid keeps an exponential moving maximum of the field's density
    per cell, refreshed every few steps (the scheme of Instant-NGP / nerfacc), which suits the
    hash-grid models whose evaluation is the cost.
"""

from __future__ import annotations

import math

import torch
from torch import nn

from .errors import ConfigError

__all__ = ["stratified", "sample_pdf", "resample", "midpoints", "OccupancyGrid", "SAMPLERS"]

SAMPLERS = ("hierarchical", "occupancy")


def _uniform(shape, like: torch.Tensor, generator: torch.Generator | None) -> torch.Tensor:
    return torch.rand(shape, generator=generator, dtype=like.dtype, device=like.device)


def stratified(near: torch.Tensor, far: torch.Tensor, n: int, perturb: bool = False,
               generator: torch.Generator | None = None) -> tuple[torch.Tensor, torch.Tensor]:
    """Edges ``(R, n + 1)`` of ``n`` equal intervals of ``[near, far]`` and a sample in each.

    The sample is the interval middle, or (``perturb``) a uniform draw inside it.
    """
    if n < 1:
        raise ConfigError(f"the number of samples per ray must be >= 1, got {n}")
    s = torch.linspace(0.0, 1.0, n + 1, dtype=near.dtype, device=near.device)
    edges = near[:, None] + (far - near)[:, None] * s
    if perturb:
        u = _uniform((near.shape[0], n), near, generator)
    else:
        u = torch.full((near.shape[0], n), 0.5, dtype=near.dtype, device=near.device)
    t = edges[:, :-1] + u * (edges[:, 1:] - edges[:, :-1])
    return edges, t


def midpoints(edges: torch.Tensor, perturb: bool = False, generator: torch.Generator | None = None) -> torch.Tensor:
    """One sample per interval of ``edges`` ``(R, S + 1)``: the middle, or a uniform draw."""
    if perturb:
        u = _uniform(edges[:, 1:].shape, edges, generator)
    else:
        u = torch.full_like(edges[:, 1:], 0.5)
    return edges[:, :-1] + u * (edges[:, 1:] - edges[:, :-1])


def sample_pdf(edges: torch.Tensor, weights: torch.Tensor, n: int, perturb: bool = False,
               generator: torch.Generator | None = None, floor: float = 0.01) -> torch.Tensor:
    """``n`` sorted draws ``(R, n)`` from the piecewise-constant density of ``weights`` on ``edges``.

    The weights are first widened to their neighbours with mip-NeRF's max-blur
    ``w'_i = (max(w_{i-1}, w_i) + max(w_i, w_{i+1})) / 2`` (Barron et al. 2021, eq. 18): a
    density sampled at one point per interval can put a surface's weight in the interval below
    the one that holds it, and the blur sends fine samples to both. Each interval ``i`` of
    ``edges`` ``(R, S + 1)`` then holds probability proportional to
    ``w'_i + floor * mean(w') + 1e-8`` (the floor keeps every interval reachable, so an all-zero
    ray samples uniformly). Draws are the inverse CDF of stratified uniforms (``perturb``) or of
    their middles, interpolated linearly inside the interval.
    """
    w = weights.detach().clamp_min(0.0)
    if w.shape[-1] > 1:
        pad = torch.cat([w[:, :1], w, w[:, -1:]], -1)
        left = torch.maximum(pad[:, :-2], pad[:, 1:-1])
        right = torch.maximum(pad[:, 1:-1], pad[:, 2:])
        w = 0.5 * (left + right)
    w = w + floor * w.mean(-1, keepdim=True) + 1e-8
    pdf = w / w.sum(-1, keepdim=True)
    cdf = torch.cat([torch.zeros_like(pdf[:, :1]), torch.cumsum(pdf, -1)], -1).clamp(max=1.0)
    cdf[:, -1] = 1.0
    r = edges.shape[0]
    if perturb:
        u = (torch.arange(n, dtype=edges.dtype, device=edges.device) + _uniform((r, n), edges, generator)) / n
    else:
        u = ((torch.arange(n, dtype=edges.dtype, device=edges.device) + 0.5) / n).expand(r, n)
    u = u.contiguous()
    idx = torch.searchsorted(cdf, u, right=True).clamp(1, cdf.shape[-1] - 1)
    c0, c1 = cdf.gather(-1, idx - 1), cdf.gather(-1, idx)
    e0, e1 = edges.gather(-1, idx - 1), edges.gather(-1, idx)
    frac = ((u - c0) / (c1 - c0).clamp_min(1e-12)).clamp(0.0, 1.0)
    return (e0 + frac * (e1 - e0)).detach()


def resample(edges: torch.Tensor, weights: torch.Tensor, n_fine: int, perturb: bool = False,
             generator: torch.Generator | None = None) -> tuple[torch.Tensor, torch.Tensor]:
    """Merge ``n_fine`` importance-sampled edges into ``edges``: new ``(R, S + n_fine + 1)`` edges
    and one sample per new interval (:func:`midpoints`)."""
    if n_fine <= 0:
        return edges, midpoints(edges, perturb, generator)
    new = sample_pdf(edges, weights, n_fine, perturb, generator)
    merged, _ = torch.sort(torch.cat([edges.detach(), new], -1), -1)
    return merged, midpoints(merged, perturb, generator)


class OccupancyGrid(nn.Module):
    """A coarse grid over the scene box marking where the field has density.

    Parameters
    ----------
    lo, hi:
        ``(3,)`` normalised corners of the box it covers (points outside are never occupied).
    resolution:
        ``(nx, ny, nz)`` cells.
    threshold:
        A cell is occupied while its stored density times ``step`` exceeds this opacity-like
        number (nerfacc's ``occ_thre``), ``step`` being the typical sample spacing.
    step:
        The typical sample spacing (normalised units) the threshold refers to.
    decay:
        Each update keeps ``max(decay * old, new)``.

    The densities (``density``) and the mask (``occupied``) are buffers, saved in checkpoints.
    A fresh grid is fully occupied.
    """

    def __init__(self, lo, hi, resolution=(64, 64, 32), threshold: float = 0.01, step: float = 1e-3,
                 decay: float = 0.95):
        super().__init__()
        res = tuple(int(r) for r in resolution)
        if len(res) != 3 or min(res) < 1:
            raise ConfigError(f"occupancy resolution must be three positive ints, got {resolution!r}")
        if not (threshold > 0 and step > 0 and 0 < decay <= 1):
            raise ConfigError(f"occupancy threshold and step must be > 0 and decay in (0, 1], got "
                              f"{threshold}, {step}, {decay}")
        self.res = res
        self.threshold = float(threshold)
        self.step = float(step)
        self.decay = float(decay)
        self.register_buffer("lo", torch.as_tensor(lo, dtype=torch.float32).reshape(3))
        self.register_buffer("hi", torch.as_tensor(hi, dtype=torch.float32).reshape(3))
        self.register_buffer("density", torch.full(res, math.inf))
        self.register_buffer("occupied", torch.ones(res, dtype=torch.bool))
        self.register_buffer("updates", torch.zeros((), dtype=torch.int64))

    @property
    def n_cells(self) -> int:
        return self.res[0] * self.res[1] * self.res[2]

    def _cells(self, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        res = torch.tensor(self.res, device=x.device)
        u = (x - self.lo) / (self.hi - self.lo)
        inside = ((u >= 0) & (u <= 1)).all(-1)
        ijk = (u * res).floor().long().clamp(torch.zeros_like(res), res - 1)
        flat = (ijk[..., 0] * self.res[1] + ijk[..., 1]) * self.res[2] + ijk[..., 2]
        return flat, inside

    def query(self, x: torch.Tensor) -> torch.Tensor:
        """Boolean ``(...)``: the points ``x`` ``(..., 3)`` lie in occupied cells."""
        flat, inside = self._cells(x)
        return self.occupied.reshape(-1)[flat] & inside

    def fraction(self) -> float:
        """Share of the cells marked occupied."""
        return float(self.occupied.float().mean())

    @torch.no_grad()
    def update(self, density_fn, generator: torch.Generator | None = None, max_cells: int = 32768) -> None:
        """Refresh the stored densities from ``density_fn(points (N, 3)) -> (N,)``.

        Evaluates one random point in each of up to ``max_cells`` random cells plus up to as
        many currently occupied cells (all cells while the grid has fewer than ``max_cells``),
        then ``occupied = density * step > min(threshold, mean density * step)``.
        """
        n = self.n_cells
        dens = self.density.reshape(-1)
        if n <= max_cells:
            cells = torch.arange(n, device=dens.device)
        else:
            rand = torch.randint(0, n, (max_cells,), generator=generator, device=dens.device)
            occ = torch.nonzero(self.occupied.reshape(-1)).reshape(-1)
            if occ.numel() > max_cells:
                pick = torch.randint(0, occ.numel(), (max_cells,), generator=generator, device=dens.device)
                occ = occ[pick]
            cells = torch.unique(torch.cat([rand, occ]))
        k = cells % self.res[2]
        j = (cells // self.res[2]) % self.res[1]
        i = cells // (self.res[1] * self.res[2])
        ijk = torch.stack([i, j, k], -1).float()
        jitter = torch.rand(ijk.shape, generator=generator, device=dens.device)
        res = torch.tensor(self.res, dtype=torch.float32, device=dens.device)
        x = self.lo + (ijk + jitter) / res * (self.hi - self.lo)
        new = density_fn(x).reshape(-1).float().clamp_min(0.0)
        old = dens[cells]
        old = torch.where(torch.isinf(old), torch.zeros_like(old), old)
        dens[cells] = torch.maximum(old * self.decay, new)
        # cells never evaluated keep +inf (occupied) until their first visit
        finite = dens[torch.isfinite(dens)]
        mean = float(finite.mean()) if finite.numel() else math.inf
        thr = min(self.threshold, mean * self.step)
        self.occupied.copy_((self.density * self.step > thr) | torch.isinf(self.density))
        self.updates += 1
