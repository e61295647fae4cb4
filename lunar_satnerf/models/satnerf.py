"""Sat-NeRF (Mari, Facciolo & Ehret 2022): S-NeRF plus uncertainty and solar correction.

On top of :class:`~lunar_satnerf.models.snerf.SNeRF`:

* **uncertainty** ``beta``: a head on ``[f(x), t_j]`` with ``t_j`` a learned embedding of image
  ``j`` gives ``beta_i = softplus(head)`` per sample; the ray's
  ``beta = sum_i w_i beta_i + beta_min`` weighs the data term (Sat-NeRF eq. 8)

  .. math::

      \\mathcal L = \\frac{(c - \\hat c)^2}{2 \\beta^2} + \\frac{\\log \\beta + 3}{2}

  (the ``+3`` keeps the term positive for ``beta_min = 0.05``), so pixels the field cannot
  explain in one view (transients, badly modelled shadows) are down-weighted;
* **solar correction** (S-NeRF's, as Sat-NeRF writes it): from each ray's expected surface
  point (detached) a ray is cast along the sun direction, through the whole altitude slab in
  the same normalised frame; its transmittance ``T_k`` from the Sun side and weights ``w_k``
  (both detached) supervise the predicted visibility ``s_k`` at its samples:

  .. math::

      \\mathcal L_{sc} = \\frac{\\lambda}{3} \\sum_k (T_k - s_k)^2
                      + \\frac{\\lambda}{3} \\Big(1 - \\sum_k w_k s_k\\Big)

  with ``lambda = options.solar_weight`` on ``options.solar_fraction`` of the batch.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import nn

from ..activations import MLP
from ..errors import ConfigError
from ..render import RayBatch
from .base import LossContext, SceneInfo
from .snerf import SNeRF

__all__ = ["SatNeRF", "build_satnerf", "solar_correction_rays"]


def solar_correction_rays(scene: SceneInfo, rays: RayBatch, depth: torch.Tensor) -> RayBatch:
    """Rays along the sun direction through the surface points ``o + depth d`` (detached).

    Each ray travels from the Sun side (direction ``-sun``) through the point and on to the
    bottom of the slab; its ``near`` / ``far`` come from :func:`~lunar_satnerf.rays.slab_interval`
    in float64 local metres. Rays that miss the slab inside the lateral bounds are dropped.
    """
    from ..rays import slab_interval_normalized

    pts = (rays.origins + depth.detach()[:, None] * rays.dirs).detach()
    toward = -rays.sun
    near, far, valid, _ = slab_interval_normalized(scene.normalization, pts, toward, lateral=True)
    return RayBatch(pts[valid], toward[valid], near[valid], far[valid], rays.sun[valid], rays.image[valid])


class SatNeRF(SNeRF):
    """S-NeRF + per-ray uncertainty + solar correction. Extra channel: ``beta``."""

    def __init__(self, config, scene: SceneInfo):
        if config.options.photometric_loss != "mse":
            raise ConfigError(f"satnerf's image loss is its own uncertainty-weighted likelihood; "
                              f"photometric_loss {config.options.photometric_loss!r} would be ignored: drop it, or "
                              "use snerf or the NeRF family for a robust loss")
        super().__init__(config, scene)
        net, opts = config.network, config.options
        self.beta_min = float(opts.beta_min)
        #: the share of the budget used (``on_step``): the uncertainty weighting starts at ``beta_start``
        self.register_buffer("progress", torch.zeros((), dtype=torch.float64))
        self.embedding = nn.Embedding(max(scene.n_images, 1), opts.image_embedding)
        nn.init.normal_(self.embedding.weight, std=0.1)
        self.beta_head = MLP(net.feature_dim + opts.image_embedding, net.head_hidden, 1, 1, net.activation,
                             net.gaussian_scale, out_bias=-3.0)

    def shade(self, feat, x, dirs, sun, image, normal, shadow_free):
        out = super().shade(feat, x, dirs, sun, image, normal, shadow_free)
        emb = self.embedding(image.clamp(0, self.embedding.num_embeddings - 1))
        out["beta"] = F.softplus(self.beta_head(torch.cat([feat, emb], dim=-1))[:, 0])
        return out

    def on_step(self, step: int, progress: float) -> None:
        super().on_step(step, progress)
        self.progress.fill_(min(max(float(progress), 0.0), 1.0))

    def photometric_loss(self, result, target):
        """Sat-NeRF's data term (module docstring) per pixel, weighted as in beta-NLL (Seitzer et
        al. 2022) by ``(beta / beta_min)^(2 p)`` (detached; ``p = beta_nll_power``, 0 is Sat-NeRF's
        own loss), times ``2 beta_min^2``: a pixel at the floor ``beta_min`` weighs as in the
        other models' mean squared error, so the weights of the auxiliary terms (depth,
        distortion, ...) mean the same for every model. Before ``beta_start`` of the budget: the
        mean squared error alone.

        Why the weight: at its optimum ``beta = sqrt(2) |error|`` Sat-NeRF's term is flat in the
        error, so a learned beta of ~2 ``beta_min`` quarters the images' pull against the anchors'
        and the priors' (docs/benchmarks/field.md measures the default)."""
        err2 = (result.channels["radiance"] - target) ** 2
        if self.training and float(self.progress) < float(self.config.options.beta_start):
            return err2.mean(), {"mse": err2.mean().detach(), "beta": result.channels["beta"].mean().detach()}
        beta = result.channels["beta"] + self.beta_min
        nll = err2 / (2.0 * beta * beta) + 0.5 * (3.0 + torch.log(beta))
        power = float(self.config.options.beta_nll_power)
        if power > 0:
            nll = nll * (beta.detach() / self.beta_min) ** (2.0 * power)
        scale = 2.0 * self.beta_min * self.beta_min
        return scale * nll.mean(), {"mse": err2.mean().detach(), "beta": beta.mean().detach()}

    def auxiliary_losses(self, ctx: LossContext) -> dict:
        """S-NeRF's losses (proposal, depth) and the solar correction of a learned visibility head."""
        losses = super().auxiliary_losses(ctx)
        opts = self.config.options
        lam = float(opts.solar_weight)
        if lam <= 0 or not self.use_visibility:
            return losses
        k = max(1, int(round(len(ctx.rays) * float(opts.solar_fraction))))
        sel = ctx.rays.select(slice(0, k))  # batches are drawn at random: the first k are a random subset
        sc = solar_correction_rays(ctx.scene, sel, ctx.result.depth[:k])
        if len(sc) == 0:
            return losses
        comp = ctx.render(sc, opaque_floor=False, n_coarse=self.config.sampling.solar_samples, n_fine=0,
                          occupancy=None)
        vis = comp.samples["visibility"]
        trans = comp.transmittance.detach()
        w = comp.weights.detach()
        term_t = torch.mean(torch.sum((trans - vis) ** 2, dim=-1))
        term_w = torch.mean(1.0 - torch.sum(w * vis, dim=-1))
        # relative to the data term as in Sat-NeRF (its data term is scaled by 2 beta_min^2 here)
        lam = lam * 2.0 * self.beta_min * self.beta_min
        return {**losses, "solar_T": lam / 3.0 * term_t, "solar_w": lam / 3.0 * term_w}


def build_satnerf(config, scene: SceneInfo) -> SatNeRF:
    """Builder of ``satnerf`` (anchors: ``config.options.anchors``)."""
    return SatNeRF(config, scene)
