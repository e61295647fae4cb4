"""The density trunk shared by the density models, and the physically shaded option.

:class:`DensityField` maps a normalised point ``x`` through the scene box to ``u`` in
``[0, 1]^3`` (:class:`~lunar_satnerf.encodings.UnitBox`), an encoding, and an MLP trunk to a raw
density ``r`` and a feature vector ``f``. Density is ``sigma = g(r) / thickness`` with ``g``
softplus or a clamped truncated exp, and ``thickness`` the altitude slab's thickness in
normalised units, so a raw output of 0 gives an optical depth of order 1 across the slab for
any scene size.

Flat-ground start (``options.ground_prior = g0``): the raw density gets a term
``g (z_0 - z) / thickness`` with a learnable gain ``g`` (initially ``g0``), ``z_0`` the middle
of the altitude slab, or the median height of the dataset's altimetry shots where it has any
(LOLA fixes the datum far better than the slab's middle, which is a margin choice). The term's
zero is raised by the depth ``d`` at which the prior alone reaches an optical depth of ln 2
(:func:`prior_median_depth`; 0.33 of the slab for ``g0 = 10``, 0.21 for 30, with softplus), so the
rendered (median) surface starts *at* that height, not ``d`` below it: training starts from a
soft ground at the datum, with upward
normals, instead of from a uniform fog that puts every ray's light on the slab's floor. It is
the terrain analogue of the sphere initialisation of SDF networks (Atzmon & Lipman 2020); the
MLP reshapes it from the first step.

Physically shaded option (``options.shading`` a reflectance model name): the surface normal is
``n = -grad r / |grad r|`` (density grows into the ground; ``r`` and ``sigma`` share their level
sets, and ``r`` has no vanishing softplus factor), taken by automatic differentiation in the
normalised frame (a similarity of the local frame, so angles are those in metres). With
``v = -d`` toward the camera and ``s`` toward the Sun, ``mu0 = n . s``, ``mu = n . v``, the
phase angle ``alpha = angle(s, v)``, and the reflectance ``R(mu0, mu, alpha)`` comes from
:mod:`lunar_satnerf.photometry` (McEwen's lunar-Lambert by default). While training the
gradient is taken with ``create_graph``, so the photometric loss shapes the geometry through
the normals (a second-order pass, about 2-3x the cost of a plain step).
"""

from __future__ import annotations

import abc
import math

import torch
import torch.nn.functional as F
from torch import nn

from ..activations import MLP
from ..encodings import UnitBox, frequency_encoding, make_encoding
from ..errors import ConfigError
from ..anchors import check_anchor_names
from ..ground import CoarseGround
from ..proposal import ProposalSampler, terrain_band
from .base import FieldModel, LossContext, SceneInfo

__all__ = ["DensityField", "TruncExp", "trunc_exp", "encode_direction", "prior_median_depth",
           "proposal_losses", "depth_supervision"]

_EXP_MAX = 20.0   # forward clamp of the truncated exp: density stays below e^20 / thickness
_GRAD_MAX = 15.0  # backward clamp (Instant-NGP's trunc_exp clamps the gradient at 15)


class TruncExp(torch.autograd.Function):
    """``exp(min(x, 20))`` whose gradient is ``exp(clamp(x, -15, 15))`` (no overflow, no NaN)."""

    @staticmethod
    def forward(ctx, x):
        ctx.save_for_backward(x)
        return torch.exp(x.clamp(max=_EXP_MAX))

    @staticmethod
    def backward(ctx, g):
        (x,) = ctx.saved_tensors
        return g * torch.exp(x.clamp(-_GRAD_MAX, _GRAD_MAX))


def trunc_exp(x: torch.Tensor) -> torch.Tensor:
    """Clamped truncated exponential (see :class:`TruncExp`)."""
    return TruncExp.apply(x)


def encode_direction(d: torch.Tensor, n_frequencies: int) -> torch.Tensor:
    """Unit directions ``(P, 3)`` -> ``(P, 3 (1 + 2 n_frequencies))`` frequency encoding.

    Directions repeat along rays (every sample of a ray shares its view direction and sun), so
    the encoding is computed once per distinct direction and gathered; no gradient flows to
    ``d`` (directions are data)."""
    d = d.detach()
    if d.shape[0] > 64:
        uniq, inverse = torch.unique(d, dim=0, return_inverse=True)
        if uniq.shape[0] * 4 < d.shape[0]:
            return frequency_encoding(uniq, n_frequencies, include_input=True)[inverse]
    return frequency_encoding(d, n_frequencies, include_input=True)


def prior_median_depth(gain: float, activation: str = "softplus") -> float:
    """Depth ``U`` below the ground term's zero, in slab thicknesses, where the flat-ground prior
    ``sigma(u) = act(gain u) / thickness`` alone reaches an optical depth of ln 2 from above.

    ``tau(U) = (1/gain) int_{-inf}^{gain U} act(v) dv``: for ``trunc_exp`` ``exp(gain U) / gain``,
    solved in closed form; for softplus the integral is the dilogarithm ``-Li2(-e^V)`` (scipy's
    ``spence``), inverted by bisection on [-40, 50] / gain.
    """
    target = math.log(2.0) * gain
    if activation == "trunc_exp":
        return math.log(target) / gain
    from scipy.special import spence

    def integral(v_hi: float) -> float:
        # int_{-inf}^{V} log(1 + e^v) dv = -Li2(-e^V), and Li2(z) = spence(1 - z)
        return float(-spence(1.0 + math.exp(v_hi)))

    lo, hi = -40.0, 50.0
    for _ in range(80):
        m = 0.5 * (lo + hi)
        lo, hi = (m, hi) if integral(m) < target else (lo, m)
    return 0.5 * (lo + hi) / gain


def _extent_gsd(scene: SceneInfo) -> float | None:
    """The scene box's larger lateral side in ground sample distances (``None`` without a GSD)."""
    if not scene.gsd_m:
        return None
    lo, hi = scene.box
    return float(max(hi[0] - lo[0], hi[1] - lo[1]) * scene.normalization.scale / float(scene.gsd_m))


class DensityField(FieldModel):
    """Encoding + MLP trunk -> density and features; subclasses add heads in :meth:`shade`.

    Subclasses implement ``shade(feat, x, dirs, sun, image, normal, shadow_free) -> dict`` of
    per-sample channels: ``"radiance"`` (learned shading, or physical shading with per-sample
    normals), or ``"direct"`` and ``"indirect"`` (physical shading with one normal per ray: the
    radiance is ``R(n*) direct + indirect``, formed in :meth:`shade_composite`).

    Built with it (see the module docstring and :mod:`lunar_satnerf.proposal`,
    :mod:`lunar_satnerf.depth`): the flat-ground start on the anchors' plane, the proposal
    sampler (``sampler="proposal"``), and depth supervision on anchor rays.
    """

    #: the depth at accumulated weight 0.5: robust to the light a soft surface lets through, which
    #: pulls the expected depth down (measured on ``large``: bias -0.7 m expected, -0.4 m median)
    dem_method = "median"
    #: whether the model has a sun-visibility term (S-NeRF and its descendants); ``auto`` sun
    #: visibility turns it on only for these
    shadow_aware = False

    def __init__(self, config, scene: SceneInfo):
        super().__init__(config, scene)
        net, opts = config.network, config.options
        lo, hi = scene.box
        self.box = UnitBox(lo, hi)
        self.encoding = make_encoding(config.encoding, seed=config.seed, extent_gsd=_extent_gsd(scene))
        if config.encoding.coarse_to_fine > 0:
            self.encoding.set_progress(0.0)
        self.trunk = MLP(self.encoding.out_dim, net.hidden, net.layers, 1 + net.feature_dim, net.activation,
                         net.gaussian_scale, skips=net.skips)
        if net.density_activation not in ("softplus", "trunc_exp"):
            raise ConfigError(f"density_activation must be softplus or trunc_exp, got {net.density_activation!r}")
        self.density_activation = net.density_activation
        thickness = max(scene.slab_thickness, 1e-9)
        self.register_buffer("inv_thickness", torch.tensor(1.0 / thickness))
        self.anchor_names = check_anchor_names(config.model, opts.anchors)
        self.anchor_rays = self._anchor_rays(scene, opts)
        band = self._terrain_band(scene, config)
        self.use_ground_prior = float(opts.ground_prior) != 0.0
        offset = self.ground_offset(thickness)
        a, b, c = band.plane
        # the ground term's zero: the anchors' plane raised by the soft ground's median depth, a
        # learnable coarse map when ground_cells > 0 (state: a rebuilt field gets it back)
        lo, hi = scene.box
        self.ground = CoarseGround((lo[0], hi[0], lo[1], hi[1]), (a + offset, b, c), opts.ground_cells)
        #: the anchors' plane the rendered surface starts on (the flat start), ``(a, b, c)``
        self.register_buffer("start_plane", torch.tensor([a, b, c], dtype=torch.float64))
        if self.use_ground_prior:
            self.ground_gain = nn.Parameter(torch.tensor(float(opts.ground_prior)))
        self.raw_scale = float(opts.raw_scale)
        self.proposal = None
        if config.sampler == "proposal":
            smp = config.sampling
            self.proposal = ProposalSampler(scene.box, thickness, band, smp.proposal_samples, smp.band_floor,
                                            ground_gain=float(opts.ground_prior) or 30.0,
                                            ground_offset=prior_median_depth(float(opts.ground_prior) or 30.0)
                                            * thickness, seed=config.seed)
        self.shading = opts.shading
        self.physical = opts.shading != "learned"
        self.per_ray_normal = self.physical and opts.shading_normal == "surface"
        if self.physical:
            from ..photometry import check_model

            check_model(opts.shading)
        self.visibility_mode = self._visibility_mode(opts, scene)
        self.normal_eps = float(opts.normal_eps)

    # ---- construction helpers ------------------------------------------------------------
    def _anchor_rays(self, scene: SceneInfo, opts):
        from ..depth import AnchorRays, anchor_rays

        if scene.dataset is None or not self.anchor_names or not self.uses_anchor_rays(opts):
            return AnchorRays.empty()
        return anchor_rays(scene.dataset, scene.normalization, self.anchor_names, scene.train_images,
                           floor_gsd=opts.depth_sigma_gsd, tiepoints_with_lola=opts.tiepoints_with_lola)

    def _visibility_mode(self, opts, scene: SceneInfo) -> str:
        """``"geometric"``, ``"learned"`` or ``"off"`` (see the ``sun_visibility`` option)."""
        mode = opts.sun_visibility
        if mode == "auto":
            if not (self.shadow_aware and scene.has_cast_shadows):
                return "off"
            return "geometric" if self.per_ray_normal else "learned"
        if mode == "geometric" and not self.per_ray_normal:
            raise ConfigError("sun_visibility 'geometric' needs physical shading with one normal per ray "
                              "(shading a reflectance model, shading_normal 'surface')")
        return {"on": "learned"}.get(mode, mode)

    def uses_anchor_rays(self, opts) -> bool:
        """Whether any loss of the model needs the anchor rays (depth supervision is on)."""
        return opts.depth_weight > 0

    def _terrain_band(self, scene: SceneInfo, config):
        """The anchors' plane and band (:func:`lunar_satnerf.proposal.terrain_band`): LOLA shots
        where the dataset has them and ``"lola"`` is an anchor, else the tie points' anchor-ray
        targets, else the slab's middle."""
        norm = scene.normalization
        z_lo, z_hi = (float((h - norm.centre[2]) / norm.scale) for h in norm.altitude)
        gsd = float(scene.gsd_m or norm.scale / 128.0) / float(norm.scale)
        points, source = None, "slab"
        if scene.dataset is not None and "lola" in self.anchor_names:
            from ..surface.anchors import dataset_altimetry_shots, lola_anchors

            anc = lola_anchors(*dataset_altimetry_shots(scene.dataset), norm)
            if len(anc) >= 3:
                points, source = torch.cat([anc.xy, anc.z[:, None]], 1).double().numpy(), "lola"
        if points is None and len(self.anchor_rays):
            r = self.anchor_rays
            points, source = (r.origins + r.depth[:, None] * r.dirs).double().numpy(), "tiepoints"
        lo, hi = scene.box
        return terrain_band(points, (z_lo, z_hi), gsd=gsd, source=source, box=(lo[0], hi[0], lo[1], hi[1]))

    def ground_offset(self, thickness: float) -> float:
        """How far above the anchors' plane the ground term's zero sits, normalised units: the
        soft ground's median depth (:func:`prior_median_depth`), so its rendered surface starts
        on the plane."""
        opts = self.config.options
        if not float(opts.ground_prior) != 0.0:
            return 0.0
        return prior_median_depth(float(opts.ground_prior), self.density_activation) * thickness

    # ---- capabilities --------------------------------------------------------------------
    def proposal_sampler(self):
        return self.proposal

    @property
    def anchor_report(self) -> dict:
        """Per requested anchor name: used (it gave anchor rays), points, rays and what was
        dropped; an anchor the model had no use for (depth supervision off) says so."""
        out = {}
        for name in self.anchor_names:
            info = dict(self.anchor_rays.info.get(name, {}))
            if not info:
                info["reason"] = "depth supervision is off" if not self.uses_anchor_rays(self.config.options) \
                    else "the dataset provides none"
            info["used"] = int(info.get("rays", 0)) > 0
            out[name] = info
        return out

    @property
    def photometry_report(self) -> dict:
        """``{"model": ...}`` of the physical shading (``{}`` for learned radiance)."""
        return {"model": self.shading, "parameters": {}} if self.physical else {}

    def on_step(self, step: int, progress: float) -> None:
        """Coarse to fine: open the encoding's bands over ``coarse_to_fine`` of the budget."""
        c2f = self.config.encoding.coarse_to_fine
        if c2f > 0:
            self.encoding.set_progress(progress / c2f)

    # ---- density -------------------------------------------------------------------------
    def _trunk(self, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        out = self.trunk(self.encoding(self.box(x)))
        raw = out[:, 0] * self.raw_scale
        if self.use_ground_prior:
            raw = raw + self.ground_gain * (self.ground(x[:, :2]) - x[:, 2]) * self.inv_thickness
        return raw, out[:, 1:]

    def _activate(self, raw: torch.Tensor) -> torch.Tensor:
        g = F.softplus(raw) if self.density_activation == "softplus" else trunc_exp(raw)
        return g * self.inv_thickness

    def density(self, x: torch.Tensor) -> torch.Tensor:
        raw, _ = self._trunk(x)
        return self._activate(raw)

    def _trunk_with_normal(self, x: torch.Tensor):
        """``(raw, feat, normal)``; the normal ``-grad raw / |grad raw|`` by autograd.

        Under ``torch.no_grad`` (rendering) the gradient is still taken, then everything is
        detached; while training it keeps its graph (``create_graph``)."""
        keep_graph = torch.is_grad_enabled()
        with torch.enable_grad():
            xg = x.detach().requires_grad_(True)
            raw, feat = self._trunk(xg)
            (grad,) = torch.autograd.grad(raw.sum(), xg, create_graph=keep_graph)
            norm = grad.norm(dim=-1, keepdim=True).clamp_min(self.normal_eps)
            normal = -grad / norm
        if not keep_graph:
            raw, feat, normal = raw.detach(), feat.detach(), normal.detach()
        return raw, feat, normal

    def footprint_normal(self, x: torch.Tensor, step: float) -> torch.Tensor:
        """``-grad raw / |grad raw|`` at ``x`` ``(P, 3)`` by central differences over ``step``
        (normalised units) along each axis: the normal of the density averaged over a pixel's
        footprint, smoother than the point gradient of a bilinear grid (constant per finest
        cell), and first-order (six extra evaluations, no double backward)."""
        eye = torch.eye(3, dtype=x.dtype, device=x.device) * step
        pts = torch.cat([x[:, None, :] + eye[None], x[:, None, :] - eye[None]], 1).reshape(-1, 3)
        raw = self._trunk(pts)[0].reshape(-1, 2, 3)
        grad = (raw[:, 0] - raw[:, 1]) / (2.0 * step)
        return -grad / grad.norm(dim=-1, keepdim=True).clamp_min(self.normal_eps)

    def reflectance(self, normal: torch.Tensor, dirs: torch.Tensor, sun: torch.Tensor) -> torch.Tensor:
        """``R(mu0, mu, alpha)`` ``(P,)`` of the configured model for unit ``normal``, ``dirs``, ``sun``."""
        from ..photometry import photometric_angles, reflectance

        mu0, mu, alpha = photometric_angles(normal, sun, -dirs)
        return reflectance(self.shading, mu0, mu, alpha)

    # ---- the per-sample pass -------------------------------------------------------------
    def forward(self, x, dirs, sun, image, *, shadow_free: bool = False) -> dict:
        if self.physical and not self.per_ray_normal:
            grad_on = torch.is_grad_enabled()
            raw, feat, normal = self._trunk_with_normal(x)
            with torch.set_grad_enabled(grad_on):
                out = self.shade(feat, x, dirs, sun, image, normal, shadow_free)
            out["normal_z"] = normal[:, 2]
        else:
            raw, feat = self._trunk(x)
            out = self.shade(feat, x, dirs, sun, image, None, shadow_free)
        out["sigma"] = self._activate(raw)
        return out

    def physical_radiance(self, terms: dict, normal, dirs, sun) -> dict:
        """Per-sample radiance ``R(normal) direct + indirect`` when ``normal`` is known, else the
        terms as they are (radiance is formed per ray in :meth:`shade_composite`)."""
        if normal is None:
            return terms
        terms.pop("shadowed", None)
        terms["radiance"] = terms.pop("direct") * self.reflectance(normal, dirs, sun) + terms.pop("indirect")
        return terms

    def sun_transmittance(self, x: torch.Tensor, sun: torch.Tensor, perturb: bool = False,
                          generator: torch.Generator | None = None) -> torch.Tensor:
        """Geometric sun visibility ``(R,)`` of points ``x`` ``(R, 3)``: ``exp(-int sigma)`` of the
        density along the ray toward the Sun, from ``shadow_offset_gsd`` GSDs off the point (a
        soft surface would otherwise shadow itself), lifted to at least ``shadow_clearance_gsd``
        GSDs above it (under a Sun 1 deg high the offset alone rises 0.03 GSD, and a ray through
        a soft surface for ~100 GSDs saw no Sun anywhere) to where the ray leaves the scene box, with
        ``shadow_samples`` (jittered) samples; density below ``shadow_haze_per_gsd`` per GSD (that
        haze) is left out, so only near-opaque terrain casts a shadow. Its gradient reaches the density of the occluders:
        cast shadows shape the geometry. (Starting one GSD straight above the point instead: MAE
        3.9 m, NMAD 1.8 m on ``large`` after 564 steps, where this start had 1.7 m / 1.1 m after 504.)"""
        opts = self.config.options
        n = int(opts.shadow_samples)
        gsd = float(self.scene.gsd_m or 0.0) / self.scene.normalization.scale
        start = float(opts.shadow_offset_gsd) * gsd
        # a low Sun's ray rises start * sin(elevation) over the offset: lift the start straight up
        # by what it lacks of the clearance (nothing at the presets' 25-55 deg suns)
        lift = (float(opts.shadow_clearance_gsd) * gsd - start * sun[:, 2]).clamp_min(0.0)
        x = torch.cat([x[:, :2], x[:, 2:] + lift[:, None]], dim=-1)
        lo, hi = (torch.as_tensor(v, dtype=x.dtype, device=x.device) for v in self.scene.box)
        safe = torch.where(sun.abs() < 1e-9, torch.full_like(sun, 1e-9), sun)
        t_exit = torch.where(safe > 0, (hi - x) / safe, (lo - x) / safe).amin(-1).clamp_min(start + 1e-6)
        k = torch.arange(n + 1, dtype=x.dtype, device=x.device) / n
        edges = start + (t_exit[:, None] - start) * k
        if perturb:
            u = torch.rand((x.shape[0], n), generator=generator, dtype=x.dtype, device=x.device)
        else:
            u = torch.full((x.shape[0], n), 0.5, dtype=x.dtype, device=x.device)
        t = edges[:, :-1] + u * (edges[:, 1:] - edges[:, :-1])
        pts = (x[:, None, :] + t[..., None] * sun[:, None, :]).reshape(-1, 3)
        sigma = self.density(pts).reshape(t.shape)
        haze = float(opts.shadow_haze_per_gsd) / gsd if gsd > 0 else 0.0
        if haze > 0:
            sigma = (sigma - haze).clamp_min(0.0)
        return torch.exp(-(sigma * (edges[:, 1:] - edges[:, :-1])).sum(-1))

    def surface_point(self, comp, rays) -> torch.Tensor:
        """Each ray's expected surface point ``o + d sum(w t) / sum(w)`` ``(R, 3)``, detached (the
        far end for a ray without weight)."""
        w_sum = comp.weights.sum(-1)
        t_bar = ((comp.weights * comp.t).sum(-1) / w_sum.clamp_min(1e-6)).detach()
        t_bar = torch.where(w_sum > 1e-6, t_bar, rays.far)
        return (rays.origins + t_bar[:, None] * rays.dirs).detach()

    def shading_normal(self, x: torch.Tensor, rays) -> torch.Tensor:
        """The shading normal at the surface points ``x`` ``(R, 3)``: central differences over
        ``normal_step_gsd`` GSDs (:meth:`footprint_normal`), or the point gradient (step 0)."""
        step = float(self.config.options.normal_step_gsd) * float(self.scene.gsd_m or 0.0)
        step /= self.scene.normalization.scale
        if step > 0:
            return self.footprint_normal(x, step)
        return self._trunk_with_normal(x)[2]

    def shade_composite(self, comp, rays, *, shadow_free: bool = False, generator=None):
        """One shading normal per ray: ``n*`` at the ray's expected surface point, the geometric
        sun visibility ``V`` there (``sun_visibility`` geometric), and
        ``radiance = R(n*) V direct + (1 - V) shadowed + indirect`` from the composited terms."""
        if not (self.physical and self.per_ray_normal) or "direct" not in comp.channels:
            return comp
        x_star = self.surface_point(comp, rays)
        normal = self.shading_normal(x_star, rays)
        refl = self.reflectance(normal, rays.dirs, rays.sun)
        ch = comp.channels
        lit = ch.pop("direct") * refl
        shadowed = ch.pop("shadowed", None)
        if self.visibility_mode == "geometric" and not shadow_free:
            vis = self.sun_transmittance(x_star, rays.sun, perturb=self.training, generator=generator)
            lit = lit * vis
            if shadowed is not None:
                lit = lit + (1.0 - vis) * shadowed
            ch["visibility"] = vis
        ch["radiance"] = lit + ch.pop("indirect")
        ch["normal_z"] = normal[:, 2]
        return comp

    @abc.abstractmethod
    def shade(self, feat, x, dirs, sun, image, normal, shadow_free) -> dict:
        """Per-sample channels (``"radiance"`` and the model's others) from trunk features."""

    # ---- losses ---------------------------------------------------------------------------
    def photometric_loss(self, result, target: torch.Tensor) -> tuple[torch.Tensor, dict]:
        """The mean squared error, or with ``photometric_loss="cauchy"`` the mean Cauchy loss
        ``c^2 log(1 + (r / c)^2)`` (equal to r^2 for small residuals, growing only as log r^2
        beyond ``c``); ``mse`` is reported either way."""
        err2 = (result.channels["radiance"] - target) ** 2
        mse = err2.mean()
        if self.config.options.photometric_loss != "cauchy":
            return mse, {"mse": mse.detach()}
        c2 = float(self.config.options.cauchy_scale) ** 2
        return (c2 * torch.log1p(err2 / c2)).mean(), {"mse": mse.detach()}

    def auxiliary_losses(self, ctx: LossContext) -> dict:
        """The interlevel loss of the proposal fields and the depth supervision of anchor rays."""
        return {**proposal_losses(self, ctx), **depth_supervision(self, ctx)}


def proposal_losses(model, ctx: LossContext) -> dict:
    """``{"proposal": weight x sum of interlevel losses}`` of a proposal-sampled batch, else ``{}``."""
    from ..proposal import interlevel_loss

    w = float(model.config.options.proposal_weight)
    props = getattr(ctx.result, "proposals", None)
    if not props or w <= 0:
        return {}
    loss = sum(interlevel_loss(ctx.result.edges, ctx.result.weights, e, pw) for e, pw in props)
    return {"proposal": w * loss}


def depth_supervision(model, ctx: LossContext) -> dict:
    """``{"depth": weight x DS-NeRF loss}`` on ``depth_rays`` anchor rays drawn at random."""
    from ..depth import anchor_edges, depth_loss
    from ..render import RayBatch

    opts = model.config.options
    anc = model.anchor_rays
    if not len(anc) or not opts.depth_weight > 0:
        return {}
    dev = ctx.target.device
    k = min(int(opts.depth_rays), len(anc))
    idx = torch.randint(0, len(anc), (k,), generator=ctx.generator, device=dev)
    img = anc.image[idx]
    batch = RayBatch(anc.origins[idx], anc.dirs[idx], anc.near[idx], anc.far[idx],
                     ctx.scene.sun[img].to(dev), img)
    extra = anchor_edges(anc.depth[idx], anc.sigma[idx], batch.near, batch.far)
    comp = ctx.render(batch, extra_edges=extra)
    return {"depth": float(opts.depth_weight) * depth_loss(comp.weights, comp.edges, anc.depth[idx],
                                                           anc.sigma[idx])}
