"""Distance fields: NeuS (signed) and NeUDF (unsigned), for terrain.

Both models represent the surface as the zero level of a distance function of the point and
share everything else with the density models (:class:`~lunar_satnerf.models.snerf.SNeRF`'s
albedo, sun-visibility and ambient heads, any encoding, the proposal sampler, depth
supervision, the per-ray shading normal); only geometry and the density it implies differ.

**Plane initialisation.** The distance is

.. math::

    f(x) = \\big(x_z - z_p(x_x, x_y)\\big) + T\\, m(x),

with ``z_p`` the coarse ground (:mod:`lunar_satnerf.ground`: the anchors' LOLA plane at the start,
a learnable coarse height map), ``T`` the
slab thickness and ``m`` the MLP's distance output, whose last-layer weights start at zero: the
field starts as the signed distance (vertically) to the datum plane, the terrain's analogue of
the sphere initialisation of SDF networks (Atzmon & Lipman 2020), and learns the relief as a
residual.

**NeuS** (``model="neus"``; Wang et al. 2021). With the logistic CDF ``Phi_s(f) =
sigmoid(s f)`` the discrete opacity of the section between edges ``t_i`` and ``t_{i+1}`` is
``alpha_i = max((Phi_s(f_i) - Phi_s(f_{i+1})) / Phi_s(f_i), 0)`` (NeuS eq. 13), i.e. the
optical depth

.. math::

    \\tau_i = \\max\\big(\\mathrm{softplus}(-s f_{i+1}) - \\mathrm{softplus}(-s f_i), 0\\big),

evaluated at the section *edges* (no gradient is needed to render), finite for any ``s f``. The
weights are unbiased: they peak at the zero crossing for every ``s``. The sharpness
``s = exp(log_s)`` (1 / normalised units) is learned, clamped to
``[1 / (width_max_gsd GSD), 1 / (width_min_gsd GSD)]`` (logistic widths 20 to 0.05 GSD by
default): a schedule shrinks the width from ``width_start_gsd`` to ``width_end_gsd`` GSD over
``width_ramp`` of the budget and a learned factor ``exp(log_s_extra)`` multiplies it (NeuS learns
``s`` alone, which in a few hundred CPU steps barely moves).

**NeUDF** (``model="neudf"``; Liu et al. 2023). The unsigned distance is the smooth absolute
value ``u = sqrt(g^2 + e^2) - e`` of the same residual network ``g`` (``e`` = ``udf_epsilon_gsd``
GSD, 0.5 by default): ``u >= 0`` with ``u = 0`` on the surface, where its gradient vanishes, as a
UDF's does; within ``e`` of the zero set ``u`` is the parabola ``g^2 / 2e``, so the kink of ``|g|``
that the images cannot place is smoothed over half a GSD.
NeUDF replaces the sigmoid by an inverse-proportional map of ``[0, inf)`` onto ``[0, 1)``,
``Psi_s(u) = s u / (1 + s u)``, whose opaque density makes the transmittance fall to 0 at the
zero set and whose weight ``-dPsi_s / dt`` peaks there (unbiased, occlusion-aware) without an
inside and an outside:

.. math::

    \\tau_i = \\max\\big(\\log \\Psi_s(u_i) - \\log \\Psi_s(u_{i+1}), 0\\big),\\qquad
    \\log \\Psi_s(u) = \\log(s u) - \\log(1 + s u),

with ``s u`` floored at ``1e-6`` (a section that ends on the zero set becomes opaque, not
infinite). A UDF's gradient is unreliable at the zero set, so its shading normal is taken at a
point one logistic width before the surface along the ray (where ``|grad u|`` is near 1) and
turned to face the camera, and a *normal-consistency* term asks normals at nearby points near
the surface to agree (NeUDF's care for UDF normals).

**Anchors on the zero set.** Besides the rays' depth supervision (DS-NeRF's weight
distribution, :mod:`lunar_satnerf.depth`), the anchors lie on the surface: a pseudo-Huber loss
of ``f(p_k) / sigma_k`` at the anchor points (``zero_set_weight``). NeUDF's inverse-proportional
weights have a long tail toward the camera (half the light is stopped one logistic width above
the zero set), so a target on the weight distribution pulls its zero set below the anchors; its
default supervises the zero set only (``depth_weight = 0``).

**Regularisers.** The eikonal loss ``mean((|grad f| - 1)^2)`` (Gropp et al. 2020) on
``eikonal_points`` points per step, half of them the batch's samples and half uniform in the
slab, computed in the normalised frame (a similarity of the local metres, so the same loss at
5 m and 700 m scale); for NeUDF points within one logistic width of the zero set are left out
(the gradient vanishes there by construction).

**Products.** The DEM comes from the level set, not from rendered depth: the first zero crossing
of ``f`` (NeUDF: the first minimum of ``u`` below a logistic width) along each cell's local
vertical (:meth:`DistanceField.surface_depth`).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch
from torch import nn

from ..config import DensityOptions, option_field
from ..errors import ConfigError
from ..render import composite
from .base import LossContext, SceneInfo
from .snerf import SNeRF

__all__ = ["DistanceOptions", "DistanceField", "build_neus", "build_neudf", "sdf_optical_depth", "udf_optical_depth",
           "eikonal_loss", "first_root"]

#: floor of ``s u`` in NeUDF's log Psi (a section ending on the zero set stays finite)
_UDF_FLOOR = 1e-6


def sdf_optical_depth(f: torch.Tensor, s) -> torch.Tensor:
    """NeuS optical depth ``(R, S)`` of the sections between signed distances ``f`` ``(R, S + 1)``
    at the edges, sharpness ``s`` (module docstring)."""
    sp = torch.nn.functional.softplus
    return torch.clamp(sp(-s * f[:, 1:]) - sp(-s * f[:, :-1]), min=0.0)


def udf_optical_depth(u: torch.Tensor, s) -> torch.Tensor:
    """NeUDF optical depth ``(R, S)`` of the sections between unsigned distances ``u``
    ``(R, S + 1)`` at the edges, sharpness ``s`` (module docstring)."""
    su = torch.clamp(s * u, min=_UDF_FLOOR)
    log_psi = torch.log(su) - torch.log1p(su)
    return torch.clamp(log_psi[:, :-1] - log_psi[:, 1:], min=0.0)


def eikonal_loss(grad: torch.Tensor) -> torch.Tensor:
    """``mean((|grad| - 1)^2)`` of gradients ``(P, 3)`` (0 for none)."""
    if grad.shape[0] == 0:
        return grad.sum() * 0.0
    return torch.mean((grad.norm(dim=-1) - 1.0) ** 2)


@torch.no_grad()
def first_root(fn, origins: torch.Tensor, dirs: torch.Tensor, t: torch.Tensor, *, refine: int = 30,
               unsigned: bool = False, threshold: float = 0.0):
    """Ray parameter ``(R,)`` of each ray's first surface point of the distance ``fn(points)``.

    ``t`` ``(R, K)`` are sorted ray parameters to search. Signed: the first sign change from
    ``> 0`` to ``<= 0`` of ``f`` between consecutive ``t``, refined by bisection. Unsigned: the
    first interior local minimum of ``u`` below ``threshold``, refined by golden-section search.
    Returns ``(t*, hit)``; rays without a surface point get the last ``t`` and ``hit = False``.
    """
    r, k = t.shape
    vals = fn((origins[:, None, :] + t[..., None] * dirs[:, None, :]).reshape(-1, 3)).reshape(r, k)

    def at(tt):
        return fn(origins + tt[:, None] * dirs)

    if not unsigned:
        cross = (vals[:, :-1] > 0) & (vals[:, 1:] <= 0)
        hit = cross.any(-1)
        j = torch.argmax(cross.to(torch.int8), -1)
        lo, hi = t.gather(1, j[:, None])[:, 0], t.gather(1, j[:, None] + 1)[:, 0]
        for _ in range(refine):
            mid = 0.5 * (lo + hi)
            above = at(mid) > 0
            lo, hi = torch.where(above, mid, lo), torch.where(above, hi, mid)
        return torch.where(hit, 0.5 * (lo + hi), t[:, -1]), hit
    inner = (vals[:, 1:-1] <= vals[:, :-2]) & (vals[:, 1:-1] <= vals[:, 2:]) & (vals[:, 1:-1] < threshold)
    hit = inner.any(-1)
    j = torch.argmax(inner.to(torch.int8), -1) + 1
    lo, hi = t.gather(1, j[:, None] - 1)[:, 0], t.gather(1, j[:, None] + 1)[:, 0]
    g = (math.sqrt(5.0) - 1.0) / 2.0
    for _ in range(refine):
        a, b = hi - g * (hi - lo), lo + g * (hi - lo)
        left = at(a) < at(b)
        lo, hi = torch.where(left, lo, a), torch.where(left, b, hi)
    return torch.where(hit, 0.5 * (lo + hi), t[:, -1]), hit


@dataclass(frozen=True)
class DistanceOptions(DensityOptions):
    """Options of ``neus`` and ``neudf``: the density models' and the distance's own."""

    width_start_gsd: float = option_field(4.0, "logistic width 1 / s of the distance's density at the start, GSD",
                                          gt=0)
    width_end_gsd: float = option_field(0.5, "logistic width at the end of its schedule, GSD (learning may change "
                                             "it)", gt=0)
    width_ramp: float = option_field(0.5, "share of the budget over which the scheduled width shrinks, "
                                          "geometrically", gt=0, le=1)
    width_min_gsd: float = option_field(0.05, "smallest logistic width s may reach (the clamp of s), GSD", gt=0)
    width_max_gsd: float = option_field(20.0, "largest logistic width (the other clamp of s), GSD", gt=0)
    eikonal_weight: float = option_field(0.1, "weight of the eikonal loss mean((|grad f| - 1)^2)", ge=0)
    eikonal_points: int = option_field(1024, "points per step the eikonal loss is evaluated at", ge=2)
    # at 0.05 GSD the UDF's kink at the zero set left metre-high blobs between the anchors: on
    # `large` (120 CPU-s) NMAD 1.71 m at 0.05, 0.98 m at 0.5, 1.23 m at 1.0 (docs/benchmarks/field.md)
    udf_epsilon_gsd: float = option_field(0.5, "neudf: smoothing e of the unsigned distance sqrt(g^2 + e^2) - e, "
                                               "GSD", gt=0)
    normal_consistency_weight: float = option_field(0.05, "neudf: weight of the normal-consistency term", ge=0)
    zero_set_weight: float = option_field(0.05, "weight of the anchors-on-the-zero-set loss (f = 0 at LOLA shots "
                                                "and tie points)", ge=0)


class DistanceField(SNeRF):
    """NeuS (``kind="sdf"``) or NeUDF (``kind="udf"``) geometry under S-NeRF shading.

    Options: :class:`DistanceOptions`.
    """

    def __init__(self, config, scene: SceneInfo, kind: str):
        if kind not in ("sdf", "udf"):
            raise ConfigError(f"distance kind must be 'sdf' or 'udf', got {kind!r}")
        self.kind = kind
        super().__init__(config, scene)
        opts = config.options
        gsd = float(scene.gsd_m or scene.normalization.scale / 128.0) / float(scene.normalization.scale)
        self.register_buffer("gsd_u", torch.tensor(gsd))
        if not opts.width_min_gsd < opts.width_max_gsd:
            raise ConfigError(f"width_min_gsd must be below width_max_gsd, got {opts.width_min_gsd}, "
                              f"{opts.width_max_gsd}")
        self.log_s_min = -math.log(opts.width_max_gsd * gsd)
        self.log_s_max = -math.log(opts.width_min_gsd * gsd)
        # s = s_schedule(progress) * exp(log_s_extra), clamped: the schedule sharpens the surface
        # as the relief is learned (a NeuS-style learned s alone moves too slowly in a few hundred
        # steps), the learned factor lets the images sharpen or soften it further
        self.log_s_extra = nn.Parameter(torch.tensor(0.0))
        self.register_buffer("progress", torch.zeros(()))
        self.register_buffer("distance_scale", torch.tensor(max(scene.slab_thickness, 1e-9)))
        with torch.no_grad():  # the plane initialisation: m(x) = 0
            self.trunk.out.weight[0].zero_()
            self.trunk.out.bias[0] = 0.0
        self.has_sun_terms = True

    has_level_set = True

    # ---- geometry -------------------------------------------------------------------------
    def uses_anchor_rays(self, opts) -> bool:
        return opts.depth_weight > 0 or opts.zero_set_weight > 0

    def ground_offset(self, thickness: float) -> float:
        return 0.0  # distance weights are unbiased: the zero level sits on the plane itself

    def on_step(self, step: int, progress: float) -> None:
        super().on_step(step, progress)
        self.progress.fill_(min(max(float(progress), 0.0), 1.0))

    def sharpness(self) -> torch.Tensor:
        """``s`` (1 / normalised units): the scheduled width ``w0 (w1 / w0)^q`` (``q`` the share of
        the ramp done) times the learned factor, clamped to the documented range."""
        opts = self.config.options
        q = min(float(self.progress) / float(opts.width_ramp), 1.0)
        width = opts.width_start_gsd * (opts.width_end_gsd / opts.width_start_gsd) ** q * float(self.gsd_u)
        log_s = -math.log(width) + self.log_s_extra
        return torch.exp(log_s.clamp(self.log_s_min, self.log_s_max))

    def _residual(self, x: torch.Tensor):
        out = self.trunk(self.encoding(self.box(x)))
        g = (x[:, 2] - self.ground(x[:, :2])) + self.distance_scale * out[:, 0]
        return g, out[:, 1:]

    def distance(self, x: torch.Tensor) -> torch.Tensor:
        """The signed distance ``f`` (NeuS) or unsigned ``u`` (NeUDF) at points ``x`` ``(P, 3)``."""
        g, _ = self._residual(x)
        return self._to_distance(g)

    def _to_distance(self, g: torch.Tensor) -> torch.Tensor:
        if self.kind == "sdf":
            return g
        e = float(self.config.options.udf_epsilon_gsd) * self.gsd_u
        return torch.sqrt(g * g + e * e) - e

    def optical_depth(self, d_edges: torch.Tensor) -> torch.Tensor:
        s = self.sharpness()
        return sdf_optical_depth(d_edges, s) if self.kind == "sdf" else udf_optical_depth(d_edges, s)

    def density(self, x: torch.Tensor) -> torch.Tensor:
        """A direction-free density for point-only callers: the logistic density of ``f`` (or of
        ``u`` for NeUDF) at ``x``."""
        s = self.sharpness()
        d = self.distance(x)
        return s * torch.sigmoid(-s * d)

    def _trunk(self, x: torch.Tensor):
        """Density models' interface: ``(raw, feat)`` with ``raw`` such that the density is
        ``_activate(raw)``; here ``raw`` is minus the distance (used only by generic callers)."""
        g, feat = self._residual(x)
        return -self._to_distance(g), feat

    def _trunk_with_normal(self, x: torch.Tensor):
        """``(-distance, feat, normal)``, the normal ``grad f / |grad f|`` (up, out of the ground)."""
        keep_graph = torch.is_grad_enabled()
        with torch.enable_grad():
            xg = x.detach().requires_grad_(True)
            g, feat = self._residual(xg)
            d = self._to_distance(g)
            (grad,) = torch.autograd.grad(d.sum(), xg, create_graph=keep_graph)
            normal = grad / grad.norm(dim=-1, keepdim=True).clamp_min(self.normal_eps)
        if not keep_graph:
            d, feat, normal = d.detach(), feat.detach(), normal.detach()
        return -d, feat, normal

    # ---- rendering ------------------------------------------------------------------------
    def forward(self, x, dirs, sun, image, *, shadow_free: bool = False) -> dict:
        g, feat = self._residual(x)
        out = self.shade(feat, x, dirs, sun, image, None, shadow_free)
        if "direct" in out:  # no per-sample normal here: shade as if flat-lit (generic callers only)
            out.pop("shadowed", None)
            out["radiance"] = out.pop("direct") + out.pop("indirect")
        s = self.sharpness()
        out["sigma"] = s * torch.sigmoid(-s * self._to_distance(g))
        return out

    def render_rays(self, rays, sampling, *, train: bool = False, generator=None, occupancy=None,
                    shadow_free: bool = False, opaque_floor=None, n_coarse=None, n_fine=None, extra_edges=None):
        """Sample (:func:`~lunar_satnerf.render.sample_rays`), evaluate the distance and the heads
        at the section edges, composite the sections' optical depths (module docstring); the
        sections' channels are the means of their two edges'."""
        from ..render import sample_rays

        floor = sampling.opaque_floor if opaque_floor is None else bool(opaque_floor)
        edges, t, _, proposals = sample_rays(self, rays, sampling, train=train, generator=generator,
                                             opaque_floor=floor, n_coarse=n_coarse, n_fine=n_fine,
                                             extra_edges=extra_edges)
        r, e = edges.shape
        x = rays.points(edges).reshape(r * e, 3)
        g, feat = self._residual(x)
        d = self._to_distance(g).reshape(r, e)

        def per_edge(v):
            return v[:, None].expand(r, e, *v.shape[1:]).reshape(r * e, *v.shape[1:])

        terms = self.shade(feat, x, per_edge(rays.dirs), per_edge(rays.sun), per_edge(rays.image), None, shadow_free)
        channels = {k: v.reshape(r, e) for k, v in terms.items()}
        channels = {k: 0.5 * (v[:, 1:] + v[:, :-1]) for k, v in channels.items()}
        tau = self.optical_depth(d)
        delta = (edges[:, 1:] - edges[:, :-1]).clamp_min(1e-12)
        comp = composite(tau / delta, edges, t, channels, opaque_floor=floor)
        comp.samples = {"distance": d, **channels}
        comp.proposals = proposals
        return self.shade_composite(comp, rays, shadow_free=shadow_free, generator=generator)

    def surface_point(self, comp, rays) -> torch.Tensor:
        """The expected surface point; for NeUDF one logistic width before it along the ray, where
        the unsigned distance's gradient is reliable (it vanishes on the zero set)."""
        x = super().surface_point(comp, rays)
        if self.kind == "udf":
            x = x - (1.0 / self.sharpness()).detach() * rays.dirs
        return x

    def shading_normal(self, x: torch.Tensor, rays) -> torch.Tensor:
        """The normal of the distance's level sets (out of the ground); NeUDF's is turned to face
        the camera (an unsigned distance's gradient points away from the zero set on both sides)."""
        normal = super().shading_normal(x, rays)
        if self.kind == "udf":
            facing = (normal * -rays.dirs).sum(-1, keepdim=True)
            normal = torch.where(facing < 0, -normal, normal)
        return normal

    # ---- products -------------------------------------------------------------------------
    @torch.no_grad()
    def surface_depth(self, origins: torch.Tensor, dirs: torch.Tensor, near: torch.Tensor, far: torch.Tensor):
        """Ray parameter of each ray's first surface point (the level set; module docstring).

        The search runs over the edges the model's own sampler places on the ray (where it was
        trained to find the surface: distance values far from every sample are unconstrained),
        refined between them; rays whose samples hold no surface point fall back to 128 even
        steps over ``[near, far]``.
        """
        from ..render import RayBatch, sample_rays

        width = float(1.0 / self.sharpness())
        n = origins.shape[0]
        rays = RayBatch(origins, dirs, near, far, torch.zeros_like(origins), torch.zeros(n, dtype=torch.long,
                                                                                        device=origins.device))
        edges, _, _, _ = sample_rays(self, rays, self.config.sampling, train=False)
        kw = {"unsigned": self.kind == "udf", "threshold": width}
        t, hit = first_root(self.distance, origins, dirs, edges, **kw)
        if not bool(hit.all()):
            miss = ~hit
            frac = torch.linspace(0.0, 1.0, 129, dtype=origins.dtype, device=origins.device)
            grid = near[miss, None] + (far - near)[miss, None] * frac
            t2, h2 = first_root(self.distance, origins[miss], dirs[miss], grid, **kw)
            t[miss], hit[miss] = t2, h2
        return t, hit

    # ---- losses ---------------------------------------------------------------------------
    def auxiliary_losses(self, ctx: LossContext) -> dict:
        """Proposal and depth terms (as every density model), the anchors on the zero set, the
        eikonal loss and, for NeUDF, the normal consistency."""
        out = super().auxiliary_losses(ctx)
        opts = self.config.options
        if opts.zero_set_weight > 0 and len(self.anchor_rays):
            out["zero_set"] = float(opts.zero_set_weight) * self._zero_set_loss(ctx)
        if not (opts.eikonal_weight > 0 or (self.kind == "udf" and opts.normal_consistency_weight > 0)):
            return out
        pts = self._regulariser_points(ctx, int(opts.eikonal_points))
        with torch.enable_grad():
            xg = pts.detach().requires_grad_(True)
            g, _ = self._residual(xg)
            d = self._to_distance(g)
            (grad,) = torch.autograd.grad(d.sum(), xg, create_graph=True)
        if opts.eikonal_weight > 0:
            keep = torch.ones_like(d, dtype=torch.bool) if self.kind == "sdf" else d.detach() > 1.0 / self.sharpness()
            out["eikonal"] = float(opts.eikonal_weight) * eikonal_loss(grad[keep])
        if self.kind == "udf" and opts.normal_consistency_weight > 0:
            out["normal_consistency"] = float(opts.normal_consistency_weight) * self._normal_consistency(ctx, pts)
        return out

    def _zero_set_loss(self, ctx: LossContext) -> torch.Tensor:
        """Mean pseudo-Huber loss of the distance at anchor points, in units of their sigma:
        the anchors lie on the surface, ``f = 0`` (a level-set form of depth supervision that
        no weight distribution's shape can bias)."""
        from ..surface.anchors import pseudo_huber

        anc = self.anchor_rays
        k = min(int(self.config.options.depth_rays), len(anc))
        idx = torch.randint(0, len(anc), (k,), generator=ctx.generator, device=anc.depth.device)
        pts = anc.origins[idx] + anc.depth[idx, None] * anc.dirs[idx]
        sigma = (anc.sigma[idx] * anc.dirs[idx, 2].abs()).clamp_min(1e-9)  # back to a height sigma
        return pseudo_huber(self.distance(pts) / sigma).mean()

    def _regulariser_points(self, ctx: LossContext, n: int) -> torch.Tensor:
        """Half the batch's sample points (detached), half uniform in the scene box's slab."""
        comp = ctx.result
        x = ctx.rays.points(comp.t).reshape(-1, 3).detach()
        k = min(n // 2, x.shape[0])
        pick = torch.randint(0, x.shape[0], (k,), generator=ctx.generator, device=x.device)
        lo, hi = (torch.as_tensor(v, dtype=x.dtype, device=x.device) for v in self.scene.box)
        u = torch.rand((n - k, 3), generator=ctx.generator, device=x.device, dtype=x.dtype)
        return torch.cat([x[pick], lo + u * (hi - lo)], 0)

    def _normal_consistency(self, ctx: LossContext, pts: torch.Tensor) -> torch.Tensor:
        """``mean(1 - |n(x) . n(x + delta)|)`` over the batch points near the surface, ``delta`` a
        random offset of one logistic width (orientation-free: a UDF's normals flip across its
        zero set)."""
        width = (1.0 / self.sharpness()).detach()
        near_pts = pts[: pts.shape[0] // 2]
        jitter = (torch.rand(near_pts.shape, generator=ctx.generator, device=pts.device) - 0.5) * 2.0 * width
        _, _, n0 = self._trunk_with_normal(near_pts)
        _, _, n1 = self._trunk_with_normal(near_pts + jitter)
        return torch.mean(1.0 - (n0 * n1).sum(-1).abs())


def build_neus(config, scene: SceneInfo) -> DistanceField:
    """Builder of ``neus`` (signed distance)."""
    return DistanceField(config, scene, "sdf")


def build_neudf(config, scene: SceneInfo) -> DistanceField:
    """Builder of ``neudf`` (unsigned distance)."""
    return DistanceField(config, scene, "udf")
