"""Volume rendering: compositing per-sample density and channels along rays.

A ray is cut into ``S`` intervals ``[e_i, e_{i+1}]`` (``edges``, ``(R, S + 1)``) with one sample
``t_i`` inside each. With density ``sigma_i`` (per normalised unit of length), the interval's
optical depth is ``tau_i = sigma_i delta_i``, ``delta_i = e_{i+1} - e_i`` (negative lengths count
as 0), and (Max 1995; Mildenhall et al. 2020, eq. 3)

.. math::

    \\alpha_i = 1 - e^{-\\tau_i},\\qquad T_i = e^{-\\sum_{j<i} \\tau_j},\\qquad w_i = T_i \\alpha_i,
    \\qquad \\hat c = \\sum_i w_i c_i .

``alpha`` is computed as ``-expm1(-tau)`` and ``T`` from an exclusive cumulative sum, so
densities up to 1e6 and more, zero-length intervals and empty rays give finite values and
gradients (``exp`` of a large negative number is 0, not NaN).

The light that passes every interval, ``T_S = e^{-sum tau}`` (the ``floor`` weight), ends at the
far edge ``e_S`` (the bottom of the altitude slab: terrain is opaque) for the depth statistics,
always. Only with ``opaque_floor`` does it also take the last sample's channels: a floor of any
colour lets a field paint the images onto the slab's bottom instead of building a surface, so
training leaves it off and rays the field does not stop render darker. ``opacity`` is always
``1 - T_S``, the field's own opacity.

Outputs per ray: every channel's weighted sum, expected depth ``d = sum w_i t_i + T_S e_S``, the
depth variance ``sum w_i (t_i - d)^2 + T_S (e_S - d)^2`` (the depth spread of the weights: the
uncertainty layer), ``opacity`` and the weights themselves.
:func:`quantile_depth` gives the depth where the accumulated weight crosses a level (0.5: the
median, the "depth at opacity 0.5").

>>> import torch
>>> sigma = torch.tensor([[0.0, 1e6, 0.0]])
>>> edges = torch.tensor([[0.0, 1.0, 2.0, 3.0]])
>>> out = composite(sigma, edges, torch.tensor([[0.5, 1.5, 2.5]]), {"radiance": torch.tensor([[9.0, 0.25, 7.0]])})
>>> round(float(out.depth), 4), round(float(out.channels["radiance"]), 4), round(float(out.opacity), 4)
(1.5, 0.25, 1.0)
"""

from __future__ import annotations

from dataclasses import dataclass, field

import torch

from .errors import ConfigError

__all__ = [
    "weights_from_density",
    "composite",
    "Composite",
    "quantile_depth",
    "distortion_loss",
    "RayBatch",
    "evaluate_samples",
    "sample_rays",
    "render_rays",
    "render_chunked",
]


def weights_from_density(sigma: torch.Tensor, edges: torch.Tensor, opaque_floor: bool = False):
    """Rendering weights of densities ``sigma`` ``(R, S)`` on intervals ``edges`` ``(R, S + 1)``.

    Returns ``(weights (R, S), transmittance (R, S), floor (R,))``: ``transmittance[:, i]`` is
    ``T_i`` (light reaching interval ``i``) and ``floor`` the light left after the last interval,
    ``T_S``. ``opaque_floor`` is accepted for symmetry with :func:`composite` and changes nothing
    here.
    """
    if sigma.shape[-1] + 1 != edges.shape[-1] or sigma.shape[:-1] != edges.shape[:-1]:
        raise ConfigError(f"sigma {tuple(sigma.shape)} needs edges of shape {(*sigma.shape[:-1], sigma.shape[-1] + 1)}, "
                          f"got {tuple(edges.shape)}")
    delta = (edges[..., 1:] - edges[..., :-1]).clamp_min(0.0)
    tau = sigma.clamp_min(0.0) * delta
    csum = torch.cumsum(tau, dim=-1)
    # exclusive sum by shifting, not csum - tau (which cancels to 0 after a huge tau)
    trans = torch.exp(-torch.cat([torch.zeros_like(csum[..., :1]), csum[..., :-1]], dim=-1))
    alpha = -torch.expm1(-tau)
    weights = trans * alpha
    floor = torch.exp(-csum[..., -1])
    return weights, trans, floor


@dataclass
class Composite:
    """Per-ray results of :func:`composite` (all tensors; ``R`` rays, ``S`` samples).

    Attributes
    ----------
    channels:
        name -> ``(R,)`` or ``(R, C)``: weighted sums of the per-sample channels.
    depth, depth_var:
        ``(R,)`` expected sample parameter and its variance under the weights.
    opacity:
        ``(R,)`` ``1 - T_S``, the field's opacity along the ray (the floor not counted).
    weights, transmittance:
        ``(R, S)``.
    floor:
        ``(R,)`` the light left after the last interval, ``T_S``, placed at the far edge.
    t, edges:
        ``(R, S)`` sample parameters and ``(R, S + 1)`` interval edges.
    samples:
        name -> ``(R, S, ...)`` per-sample values the model returned (for losses on samples).
    proposals:
        ``[(edges, weights), ...]`` of the proposal levels that placed the samples (proposal
        sampler only; the weights carry the proposal fields' gradient, for the interlevel loss).
    """

    channels: dict
    depth: torch.Tensor
    depth_var: torch.Tensor
    opacity: torch.Tensor
    weights: torch.Tensor
    transmittance: torch.Tensor
    floor: torch.Tensor
    t: torch.Tensor
    edges: torch.Tensor
    samples: dict = field(default_factory=dict)
    proposals: list = field(default_factory=list)

    def __getitem__(self, name: str) -> torch.Tensor:
        return self.channels[name]


def composite(sigma: torch.Tensor, edges: torch.Tensor, t: torch.Tensor, channels: dict,
              opaque_floor: bool = False) -> Composite:
    """Composite per-sample ``channels`` along rays (see the module docstring).

    Parameters
    ----------
    sigma:
        ``(R, S)`` densities, per normalised unit length, >= 0 (negative values count as 0).
    edges:
        ``(R, S + 1)`` interval edges along each ray, non-decreasing.
    t:
        ``(R, S)`` sample parameter inside each interval (its depth).
    channels:
        name -> ``(R, S)`` or ``(R, S, C)`` per-sample values (radiance, albedo, ...).
    opaque_floor:
        Give the light left after the last interval the last sample's channel values (it
        always counts at ``edges[:, -1]`` for the depth).

    Returns
    -------
    :class:`Composite`.
    """
    w, trans, floor = weights_from_density(sigma, edges, opaque_floor)
    out = {}
    for name, val in channels.items():
        if val.dim() == w.dim():
            acc = (w * val).sum(-1)
            out[name] = acc + floor * val[..., -1] if opaque_floor else acc
        else:
            acc = (w[..., None] * val).sum(-2)
            out[name] = acc + floor[..., None] * val[..., -1, :] if opaque_floor else acc
    far = edges[..., -1]
    depth = (w * t).sum(-1) + floor * far
    depth_var = (w * (t - depth[..., None]) ** 2).sum(-1) + floor * (far - depth) ** 2
    opacity = 1.0 - floor
    return Composite(channels=out, depth=depth, depth_var=depth_var, opacity=opacity, weights=w,
                     transmittance=trans, floor=floor, t=t, edges=edges)


def quantile_depth(weights: torch.Tensor, edges: torch.Tensor, level: float = 0.5) -> torch.Tensor:
    """Ray parameter where the accumulated weight first reaches ``level`` ``(R,)``.

    The weight of each interval is spread uniformly over it, so the crossing is interpolated
    linearly inside the interval where it happens. Rays whose field weights stay below
    ``level`` get the far edge (where an opaque floor would put the rest).
    """
    if not 0.0 < level < 1.0:
        raise ConfigError(f"quantile level must lie in (0, 1), got {level}")
    cum = torch.cumsum(weights, dim=-1)
    prev = cum - weights
    crossed = cum >= level
    idx = torch.where(crossed.any(-1), crossed.float().argmax(-1), torch.full_like(cum[..., 0], weights.shape[-1] - 1,
                                                                                    dtype=torch.long))
    w_i = weights.gather(-1, idx[..., None])[..., 0]
    p_i = prev.gather(-1, idx[..., None])[..., 0]
    e0 = edges.gather(-1, idx[..., None])[..., 0]
    e1 = edges.gather(-1, (idx + 1)[..., None])[..., 0]
    frac = ((level - p_i) / w_i.clamp_min(1e-12)).clamp(0.0, 1.0)
    out = e0 + frac * (e1 - e0)
    return torch.where(crossed.any(-1), out, edges[..., -1])


def distortion_loss(weights: torch.Tensor, edges: torch.Tensor) -> torch.Tensor:
    """mip-NeRF 360's distortion loss (Barron et al. 2022, eq. 15), mean over rays.

    With interval midpoints ``m_i`` and lengths ``l_i`` in the ray's own ``[0, 1]`` parameter
    (``s = (t - e_0) / (e_S - e_0)``, so the loss does not depend on the scene's size),

    .. math::

        \\mathcal L = \\sum_{i,j} w_i w_j |m_i - m_j| + \\tfrac13 \\sum_i w_i^2 l_i ,

    evaluated in O(S) as ``2 sum_i w_i (m_i W_i - M_i) + ...`` with the exclusive prefix sums
    ``W_i = sum_{j<i} w_j`` and ``M_i = sum_{j<i} w_j m_j``. It is small when each ray's weight
    sits in one short interval (a surface) and large for weight spread along the ray (fog).
    """
    span = (edges[..., -1:] - edges[..., :1]).clamp_min(1e-12)
    s = (edges - edges[..., :1]) / span
    mid = 0.5 * (s[..., 1:] + s[..., :-1])
    length = (s[..., 1:] - s[..., :-1]).clamp_min(0.0)
    wm = weights * mid
    w_before = torch.cumsum(weights, -1) - weights
    wm_before = torch.cumsum(wm, -1) - wm
    cross = 2.0 * torch.sum(weights * (mid * w_before - wm_before), -1)
    own = torch.sum(weights * weights * length, -1) / 3.0
    return torch.mean(cross + own)


@dataclass
class RayBatch:
    """A batch of rays in the normalised frame (torch).

    Attributes
    ----------
    origins, dirs:
        ``(R, 3)`` float32.
    near, far:
        ``(R,)`` the slab segment.
    sun:
        ``(R, 3)`` unit vectors toward the Sun (normalised frame).
    image:
        ``(R,)`` int64 image index (for per-image terms; 0 for synthetic rays).
    """

    origins: torch.Tensor
    dirs: torch.Tensor
    near: torch.Tensor
    far: torch.Tensor
    sun: torch.Tensor
    image: torch.Tensor

    def __len__(self) -> int:
        return int(self.origins.shape[0])

    def select(self, index) -> "RayBatch":
        """Rays ``index`` (slice, mask or index tensor)."""
        return RayBatch(*(getattr(self, k)[index] for k in ("origins", "dirs", "near", "far", "sun", "image")))

    def to(self, device) -> "RayBatch":
        return RayBatch(*(getattr(self, k).to(device) for k in ("origins", "dirs", "near", "far", "sun", "image")))

    def points(self, t: torch.Tensor) -> torch.Tensor:
        """``(R, S, 3)`` points ``o + t d`` for parameters ``t`` ``(R, S)``."""
        return self.origins[:, None, :] + t[..., None] * self.dirs[:, None, :]


# ---------------------------------------------------------------------------------------------
# sampling + evaluation + compositing


def evaluate_samples(model, rays: RayBatch, edges: torch.Tensor, t: torch.Tensor, *, mask=None,
                     shadow_free: bool = False, opaque_floor: bool = False, generator=None) -> Composite:
    """Evaluate ``model`` at the samples ``t`` ``(R, S)`` of ``rays`` and composite.

    ``mask`` ``(R, S)`` (bool) restricts evaluation to those samples, packed into one flat
    batch; the others count as empty (density 0, channels 0). ``generator`` draws what the
    model's per-ray shading draws (the jitter of its shadow rays).
    """
    r, s = t.shape
    x = rays.points(t).reshape(r * s, 3)

    def per_sample(v):
        return v[:, None].expand(r, s, *v.shape[1:]).reshape(r * s, *v.shape[1:])

    dirs, sun, image = per_sample(rays.dirs), per_sample(rays.sun), per_sample(rays.image)
    if mask is None:
        out = model(x, dirs, sun, image, shadow_free=shadow_free)
        out = {k: v.reshape(r, s, *v.shape[1:]) for k, v in out.items()}
    else:
        flat = mask.reshape(-1)
        idx = torch.nonzero(flat).reshape(-1)
        if idx.numel() == 0:  # nothing occupied: evaluate one sample so every channel exists
            idx = torch.zeros(1, dtype=torch.long, device=t.device)
        part = model(x[idx], dirs[idx], sun[idx], image[idx], shadow_free=shadow_free)
        out = {}
        for k, v in part.items():
            full = v.new_zeros((r * s, *v.shape[1:]))
            full = full.index_copy(0, idx, v) if flat.any() else full
            out[k] = full.reshape(r, s, *v.shape[1:])
    sigma = out.pop("sigma")
    comp = composite(sigma, edges, t, out, opaque_floor=opaque_floor)
    comp.samples = {"sigma": sigma, **out}
    return model.shade_composite(comp, rays, shadow_free=shadow_free, generator=generator)


def sample_rays(model, rays: RayBatch, sampling, *, train: bool = False, generator=None, occupancy=None,
                opaque_floor: bool = False, n_coarse: int | None = None, n_fine: int | None = None,
                extra_edges: torch.Tensor | None = None):
    """Where ``rays`` are evaluated: ``(edges, t, mask, proposals)`` (see :func:`render_rays`).

    ``extra_edges`` ``(R, E)`` are merged into the edges of any sampler (depth supervision
    puts edges around its targets this way); ``mask`` is the occupancy mask or ``None``.
    """
    from .sampling import midpoints, resample, stratified

    nc = sampling.n_coarse if n_coarse is None else int(n_coarse)
    nf = sampling.n_fine if n_fine is None else int(n_fine)
    perturb = bool(train and sampling.perturb)
    mask, proposals = None, []
    proposal = model.proposal_sampler() if n_coarse is None else None
    if proposal is not None:
        edges, t, proposals = proposal.sample(rays, sampling.n_samples, perturb=perturb, generator=generator)
    else:
        edges, t = stratified(rays.near, rays.far, nc, perturb, generator)
        if occupancy is not None:
            mask = occupancy.query(rays.points(t))
            if opaque_floor:
                mask[:, -1] = True
        elif nf > 0:
            with torch.no_grad():
                sigma_c = model.density(rays.points(t).reshape(-1, 3)).reshape(t.shape)
                w, _, _ = weights_from_density(sigma_c, edges, opaque_floor)
            edges, t = resample(edges, w, nf, perturb, generator)
    if extra_edges is not None:
        edges, _ = torch.sort(torch.cat([edges.detach(), extra_edges.detach()], -1), -1)
        t = midpoints(edges, perturb, generator)
        mask = None
    return edges, t, mask, proposals


def render_rays(model, rays: RayBatch, sampling, *, train: bool = False, generator=None, occupancy=None,
                shadow_free: bool = False, opaque_floor: bool | None = None, n_coarse: int | None = None,
                n_fine: int | None = None, extra_edges: torch.Tensor | None = None) -> Composite:
    """Render ``rays`` with ``model``: sample (see :mod:`lunar_satnerf.sampling`), evaluate, composite.

    Parameters
    ----------
    model:
        A :class:`~lunar_satnerf.models.base.FieldModel`.
    rays:
        A :class:`RayBatch`.
    sampling:
        A :class:`~lunar_satnerf.config.SamplingConfig` (sample counts, floor, jitter).
    train:
        Jitter samples (when ``sampling.perturb``); otherwise samples sit at interval middles.
    generator:
        Random generator of the jitter and the importance draws.
    occupancy:
        An :class:`~lunar_satnerf.sampling.OccupancyGrid`: only samples in occupied cells are
        evaluated (plus the last of each ray when the floor is opaque, which gives the floor its
        value); without one, hierarchical sampling with ``n_fine`` importance samples.
        A model with a proposal sampler (:meth:`~lunar_satnerf.models.base.FieldModel.proposal_sampler`)
        uses it instead (``sampling.n_samples`` samples from the terrain band and the proposal
        fields, :mod:`lunar_satnerf.proposal`), unless ``n_coarse`` is given (then stratified
        ``n_coarse`` samples, as the solar-correction rays want).
    shadow_free:
        Passed to the model (sun visibility 1 everywhere).
    opaque_floor, n_coarse, n_fine:
        Override the configuration's values.
    extra_edges:
        ``(R, E)`` edges merged into the sampler's (see :func:`sample_rays`).
    """
    floor = sampling.opaque_floor if opaque_floor is None else bool(opaque_floor)
    edges, t, mask, proposals = sample_rays(model, rays, sampling, train=train, generator=generator,
                                            occupancy=occupancy, opaque_floor=floor, n_coarse=n_coarse,
                                            n_fine=n_fine, extra_edges=extra_edges)
    comp = evaluate_samples(model, rays, edges, t, mask=mask, shadow_free=shadow_free, opaque_floor=floor,
                            generator=generator)
    comp.proposals = proposals
    return comp


def render_chunked(model, rays: RayBatch, sampling, *, chunk: int | None = None, keys=None, **kw) -> dict:
    """Render many rays without gradients, ``chunk`` rays at a time.

    Returns per-ray tensors: every composited channel plus ``depth``, ``depth_var``,
    ``opacity`` and ``floor``; with ``keys``, only those. ``kw`` go to ``model.render_rays``.
    """
    chunk = int(chunk or sampling.eval_rays)
    parts: dict[str, list] = {}
    was_training = model.training
    model.eval()
    try:
        with torch.no_grad():
            for a in range(0, len(rays), chunk):
                comp = model.render_rays(rays.select(slice(a, a + chunk)), sampling, **kw)
                vals = dict(comp.channels)
                vals.update(depth=comp.depth, depth_var=comp.depth_var, opacity=comp.opacity, floor=comp.floor)
                vals["median_depth"] = quantile_depth(comp.weights, comp.edges, 0.5)
                for k, v in vals.items():
                    if keys is None or k in keys:
                        parts.setdefault(k, []).append(v.detach())
    finally:
        model.train(was_training)
    return {k: torch.cat(v) for k, v in parts.items()}
